"""Multi-process tests: the compose services as local processes (``bodyschema up``), kills and restarts."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bodyschema import cli
from bodyschema.calibration import RunConfig, run_calibration
from bodyschema.compose import GEOMETRIC, load_compose, services_from_compose
from bodyschema.up import Stack
from bodyschema.watcher import RunWatcher
from common import metrics
from common.truth import draw_truth
from components.planner.core import PlannerConfig
from tests.zenoh_util import docker_compose_validates, free_port

COMPOSE = Path(__file__).resolve().parent.parent / "compose.yaml"


def test_up_finishes_a_20_sample_geometric_calibration(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = cli.main(
        [
            "up",
            "--compose",
            str(COMPOSE),
            "--data-dir",
            str(tmp_path),
            "--port",
            str(free_port()),
            "--samples",
            "20",
            "--timeout",
            "240",
            "--setting",
            "geometric",
        ]
    )
    out = capsys.readouterr().out
    assert rc == 0, out
    counts = out.split("samples 20, updates ")[1].replace(",", " ").split()
    assert int(counts[0]) + int(counts[2]) == 20  # every sample either updated the estimate or was gated
    after = float(out.split("after:  position error ")[1].split()[0])
    before = float(out.split("before: position error ")[1].split()[0])
    assert after < before / 10
    assert (tmp_path / "state").is_dir() and any((tmp_path / "state").iterdir())
    # The progress line of the last sample: k of N, its NIS, the estimate's own 1-sigma, the truth error.
    import re

    assert re.search(r"  sample 20/20: \d+ updates, .* NIS \d+\.\d; hand 1-sigma \d+\.\d\d mm; error ", out), out


def _run_with_kills(
    tmp_path: Path, samples: int, kills: dict[int, str]
) -> tuple[np.ndarray, list[int], dict[str, int]]:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    env = {
        "BODYSCHEMA_RUN_ID": "restart-test",
        "BODYSCHEMA_SAMPLES": str(samples),
        "BODYSCHEMA_SEED": "5",
        "BODYSCHEMA_LOG_LEVEL": "WARNING",
        **GEOMETRIC,
    }
    services = services_from_compose(load_compose(COMPOSE), endpoint, tmp_path, env)
    stack = Stack(services, tmp_path / "logs")
    stack.start_router(endpoint)
    watcher = RunWatcher(endpoint, "bodyschema/icub")
    try:
        stack.start_all()
        pending = dict(kills)
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline:
            for at, name in list(pending.items()):
                if watcher.latest_seq >= at:
                    stack.kill(name)  # SIGKILL mid-run; the on-failure policy restarts it
                    del pending[at]
            exited = stack.supervise()
            if exited.get("planner") == 0:
                break
            assert not exited, exited
            time.sleep(0.05)
        else:
            pytest.fail("run did not finish")
        final = watcher.final_estimate()
        history = watcher.history()
        return final.x, history.seqs, {s.name: s.restarts for s in services}
    finally:
        watcher.close()
        stack.stop_all()


def test_killing_each_component_once_loses_and_repeats_nothing(tmp_path: Path) -> None:
    samples = 16
    x, seqs, restarts = _run_with_kills(tmp_path, samples, {3: "estimator", 6: "simulator", 9: "vision", 12: "planner"})
    assert seqs == list(range(1, samples + 1))  # every sample applied once: no duplicate, no loss
    assert restarts == {"estimator": 1, "simulator": 1, "vision": 1, "planner": 1}
    # The uninterrupted run with the same seed and settings, in one process: the same estimate.
    rows = run_calibration(RunConfig(samples=samples, seed=5), PlannerConfig(method="ucsal"), rep=0)
    truth = draw_truth("thesis", 5, 0)
    pos, ori = metrics.pose_errors(truth.arm, truth.arm.x, x, truth.q_test)
    assert pos == pytest.approx(rows[-1]["pos_err_mm"], rel=1e-9)
    assert ori == pytest.approx(rows[-1]["ori_err_deg"], rel=1e-9)


def test_compose_file_validates_with_docker_compose() -> None:
    docker_compose_validates(COMPOSE)
    services = load_compose(COMPOSE)["services"]
    assert set(services) == {"router", "simulator", "vision", "estimator", "planner"}
    assert services["router"]["image"].startswith("eclipse/zenoh")


def test_a_component_stops_cleanly_on_sigterm_and_refuses_bad_config(tmp_path: Path) -> None:
    import signal
    import subprocess
    import sys

    port = free_port()
    from tests.zenoh_util import open_router

    router = open_router(port)
    try:
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "bodyschema.cli",
                "estimator",
                "--connect",
                f"tcp/127.0.0.1:{port}",
                "--state-dir",
                str(tmp_path),
                "--run-id",
                "sig",
            ],
            stderr=subprocess.PIPE,
            text=True,
        )
        from tests.zenoh_util import wait_alive

        wait_alive(port, ("estimator",))  # its handlers are installed before its token is declared
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=15)
        assert proc.returncode == 0, err
        assert "estimator stopped at sample 0" in err
    finally:
        router.close()
    bad = tmp_path / "bad.yaml"
    bad.write_text("samples: 5\nbogus_key: 1\n")
    done = subprocess.run(
        [sys.executable, "-m", "components.planner", "--config", str(bad)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 2
    assert done.stderr.strip().count("\n") == 0 and "unknown keys ['bogus_key']" in done.stderr


@pytest.mark.parametrize("target", ["estimator", "simulator", "vision", "planner", "router"])
def test_faults_at_random_moments_lose_and_repeat_nothing(tmp_path: Path, target: str) -> None:
    from bodyschema.faults import run_with_faults

    samples = 14
    rng = np.random.default_rng(["estimator", "simulator", "vision", "planner", "router"].index(target))
    kills = sorted(rng.choice(np.arange(2, samples - 1), size=2, replace=False).tolist())
    run = run_with_faults(target, samples, kills, seed=3, port=free_port(), work=tmp_path)
    assert run.completed and run.applied == samples and run.duplicates == 0 and run.lost == 0, run
    ref = run_calibration(RunConfig(samples=samples, seed=3), PlannerConfig(method="ucsal"), rep=0)[-1]
    assert run.pos_mm == pytest.approx(ref["pos_err_mm"], rel=1e-9)
    assert run.ori_deg == pytest.approx(ref["ori_err_deg"], rel=1e-9)


def _processes_of(run_id: str) -> list[int]:
    """The pids whose environment names this run (the components up started)."""
    import os

    marker = f"BODYSCHEMA_RUN_ID={run_id}\0".encode()
    out = []
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            if marker in Path(f"/proc/{pid}/environ").read_bytes():
                out.append(int(pid))
        except OSError:
            continue
    return out


@pytest.mark.parametrize("how", ["SIGTERM", "SIGHUP", "SIGKILL"])
def test_up_stops_what_it_started_however_it_is_stopped(tmp_path: Path, how: str) -> None:
    import signal
    import subprocess
    import sys

    run_id = f"orphans-{how.lower()}-{free_port()}"
    cmd = [sys.executable, "-m", "bodyschema.cli", "up", "--compose", str(COMPOSE), "--data-dir", str(tmp_path)]
    cmd += ["--port", str(free_port()), "--samples", "100000", "--run-id", run_id, "--timeout", "600"]
    cmd += ["--setting", "geometric"]
    up = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert up.stdout is not None
        for line in up.stdout:  # the run is under way once the first progress line is printed
            if line.startswith("  sample "):
                break
        assert len(_processes_of(run_id)) == 4, "the four components should be running"
        up.send_signal(getattr(signal, how))
        up.wait(timeout=60)
        left = _processes_of(run_id)
        deadline = time.monotonic() + 30
        while left and time.monotonic() < deadline:
            time.sleep(0.1)
            left = _processes_of(run_id)
        assert left == [], f"components left behind after {how} to up: {left}"
    finally:
        if up.poll() is None:
            up.kill()
        for pid in _processes_of(run_id):
            import os

            os.kill(pid, signal.SIGKILL)


def test_record_authenticates_like_the_components(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import subprocess
    import sys

    from bodyschema import recording
    from common import access

    creds = tmp_path / "secrets"
    access.make_credentials(creds)
    port = free_port()
    cmd = [sys.executable, "-m", "bodyschema.cli", "up", "--compose", str(COMPOSE), "--data-dir", str(tmp_path)]
    cmd += ["--port", str(port), "--samples", "100000", "--credentials", str(creds), "--timeout", "600"]
    cmd += ["--setting", "geometric"]
    up = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert up.stdout is not None
        for line in up.stdout:
            if line.startswith("  sample "):
                break
        endpoint = ["--connect", f"tcp/127.0.0.1:{port}"]
        # No credentials: refused by the router, one line, exit 2.
        assert cli.main(["record", str(tmp_path / "none.mcap"), *endpoint, "--duration", "1"]) == 2
        assert "cannot open a Zenoh session" in capsys.readouterr().err
        out = tmp_path / "run.mcap"
        assert cli.main(["record", str(out), *endpoint, "--duration", "3", "--credentials", str(creds)]) == 0
        rec = recording.read_recording(out)
        keys = {key for key, _ in rec.messages}
        assert any(k.endswith("/estimate") for k in keys) and any(k.endswith("/target") for k in keys)
        assert rec.settings == {}  # `record` knows no settings: replay takes the run id from the messages
        assert recording.inferred_settings(rec)["run_id"].startswith("up-")
        capsys.readouterr()  # (a replay needs the run from its start: this one began mid-run)
        assert cli.main(["replay", str(out), "--component", "simulator", "--set", "method=al"]) == 2
        assert "has no settings ['method']" in capsys.readouterr().err
    finally:
        up.terminate()
        up.wait(timeout=60)


def test_the_stress_schedules_cover_every_target_and_pairs() -> None:
    from bodyschema.faults import TARGETS, random_schedules

    schedules = random_schedules(50, 30, 0)
    assert random_schedules(50, 30, 0) == schedules  # seeded
    kills = [ts for s in schedules for _, ts in s]
    assert all(1 <= len(s) <= 5 and all(2 <= k < 29 for k, _ in s) for s in schedules)
    assert {t for ts in kills for t in ts} == set(TARGETS) and any(len(ts) == 2 for ts in kills)
    assert any("router" in ts and len(ts) == 2 for ts in kills)


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda d: d["services"]["planner"].update(healthcheck={"test": ["true"]}), "'planner': up does not implement"),
        (lambda d: d["services"]["vision"].update(deploy={"replicas": 2}), r"\['deploy'\]"),
        (lambda d: d["services"]["simulator"].update(restart="sometimes"), "restart 'sometimes'"),
        (lambda d: d["services"]["estimator"].update(volumes=["./here:/elsewhere"]), "only the /data volume"),
        (lambda d: d.update(networks={"lab": {}}), r"top-level keys \['networks'\]"),
    ],
)
def test_up_refuses_compose_keys_it_does_not_implement(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], edit: Any, match: str
) -> None:
    import re

    import yaml

    data = yaml.safe_load(COMPOSE.read_text())
    edit(data)
    bad = tmp_path / "compose.yaml"
    bad.write_text(yaml.safe_dump(data))
    assert cli.main(["up", "--compose", str(bad), "--data-dir", str(tmp_path), "--port", str(free_port())]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and re.search(match, err), err
