"""Changes of the true arm at a given sample (issue 11): the truth, the simulators, the harness, the CLI."""

from __future__ import annotations

import argparse
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

from common import dh, robots
from common.changes import (
    LINK_CANDIDATES,
    Change,
    add_change_arguments,
    change_from_args,
    change_from_description,
    changed_model,
)
from common.noise import GeometricNoise
from components.simulator.core import GeometricSimulator
from tests.graphical import require_sapien

KINDS = [Change("offset", 4, seed=1), Change("length", 4, seed=2), Change("tool", 4), Change("drift", 4)]


@pytest.mark.parametrize("change", KINDS, ids=lambda c: c.kind)
def test_each_kind_changes_the_truth_from_its_sample_on_and_not_before(change: Change) -> None:
    truth = robots.get_model("thesis")
    q = truth.random_joints(np.random.default_rng(0), 50)
    for k in (0, 1, 3):
        assert changed_model(truth, change, k) is truth
    for k in (4, 5, 50):
        changed = changed_model(truth, change, k)
        assert changed.x is not truth.x and np.array_equal(changed.base, truth.base)
        assert np.array_equal(changed.tool, truth.tool) and np.array_equal(changed.lower, truth.lower)
        moved = np.linalg.norm(changed.fk(q, changed.x)[:, :3, 3] - truth.fk(q, truth.x)[:, :3, 3], axis=-1)
        assert moved.max() > 1e-4  # every kind moves the hand somewhere (drift: 0.01 deg of every joint)
    dx = changed_model(truth, change, 4).x - truth.x
    if change.kind == "offset":
        assert np.flatnonzero(dx).tolist() == [change.parameter]
        assert np.degrees(dx[change.parameter]) == pytest.approx(2.0)
    elif change.kind == "length":
        i = change.parameter
        assert np.flatnonzero(dx).tolist() == [i] and abs(dx[i]) == pytest.approx(0.005)
        assert abs(truth.x[i] + dx[i]) == pytest.approx(abs(truth.x[i]) + 0.005)  # longer, whatever its sign
    elif change.kind == "tool":
        assert np.flatnonzero(dx).tolist() == [24] and dx[24] == pytest.approx(0.020)  # a6, +20 mm


def test_tool_change_is_the_observed_frame_moved_along_its_own_x() -> None:
    truth = robots.get_model("urdf")
    q = truth.random_joints(np.random.default_rng(1), 20)
    shift = np.eye(4)
    shift[0, 3] = 0.020
    changed = changed_model(truth, Change("tool", 1), 1)
    assert np.abs(changed.fk(q, changed.x) - truth.fk(q, truth.x) @ shift).max() < 1e-12


def test_drift_grows_linearly_from_its_sample() -> None:
    truth = robots.get_model("thesis")
    change = Change("drift", 10, magnitude=0.05)
    for k, steps in ((9, 0), (10, 1), (11, 2), (30, 21)):
        offsets = changed_model(truth, change, k).x[dh.OFFSET :: dh.PARAMS_PER_LINK] - truth.x[dh.OFFSET :: 4]
        assert np.allclose(np.degrees(offsets), 0.05 * steps, atol=1e-12)
        others = np.delete(changed_model(truth, change, k).x - truth.x, np.s_[dh.OFFSET :: 4])
        assert not others.any()


def test_picks_are_seeded_reproducible_and_cover_the_links() -> None:
    assert Change("offset", 1, seed=3).describe() == Change("offset", 1, seed=3).describe()
    joints = {Change("offset", 1, seed=s).joint for s in range(60)}
    links = {Change("length", 1, seed=s).parameter for s in range(60)}
    assert joints == set(range(7)) and links == set(LINK_CANDIDATES)
    names = [dh.param_labels(7)[i] for i in LINK_CANDIDATES]
    assert names == ["d0", "a2", "d2", "a3", "d4", "a6", "d6"]
    assert Change("length", 2, seed=4).for_repetition(3) == Change("length", 2, seed=7)
    d = Change("offset", 5, seed=2, magnitude=-1.5).describe()
    assert d["kind"] == "offset" and d["at"] == 5 and d["seed"] == 2 and d["magnitude"] == -1.5 and d["joint"]
    again = change_from_description(d)
    assert again is not None and again.joint == Change("offset", 5, seed=2).joint and again.value == -1.5


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"kind": "twist", "at": 1}, "change kind must be one of"),
        ({"kind": "offset", "at": 0}, ">= 1"),
        ({"kind": "offset", "at": 1, "seed": -2}, ">= 0"),
        ({"kind": "length", "at": 1, "magnitude": -12.0}, "(-10, 50]"),
        ({"kind": "drift", "at": 1, "magnitude": 0.0}, "non-zero"),
    ],
)
def test_bad_changes_are_one_line_value_errors(kwargs: dict[str, object], message: str) -> None:
    with pytest.raises(ValueError, match=r"^[^\n]*$") as err:
        Change(**kwargs)  # type: ignore[arg-type]
    assert message in str(err.value)


def test_geometric_simulator_observes_the_arm_of_the_sample() -> None:
    truth = robots.get_model("thesis")
    change = Change("offset", 3, seed=0)
    sim = GeometricSimulator(truth, GeometricNoise(), change=change)
    q = truth.random_joints(np.random.default_rng(2))
    assert np.array_equal(sim.true_pose(q, seq=2), sim.true_pose(q))
    assert np.allclose(sim.true_pose(q, seq=2), truth.fk(q[None], truth.x)[0], atol=1e-12)
    assert np.allclose(
        sim.true_pose(q, seq=3),
        changed_model(truth, change, 3).fk(q[None], changed_model(truth, change, 3).x)[0],
        atol=1e-12,
    )
    assert not np.allclose(sim.true_pose(q, seq=3), sim.true_pose(q, seq=2), atol=1e-6)
    # the noise is drawn as before: the same stream gives the changed pose plus the same error
    a = sim.observe(q, np.random.default_rng(5), seq=3)
    b = GeometricSimulator(changed_model(truth, change, 3), GeometricNoise()).observe(q, np.random.default_rng(5))
    assert np.array_equal(a.position, b.position) and np.array_equal(a.rotation, b.rotation)


def test_harness_rows_are_measured_against_the_arm_of_each_sample(monkeypatch: pytest.MonkeyPatch) -> None:
    from bodyschema import calibration
    from bodyschema.calibration import RunConfig, calibrate, describe
    from components.planner.core import PlannerConfig

    seen: list[tuple[int, np.ndarray]] = []
    row = calibration._row

    def spy(k: int, truth: robots.RobotModel, *args: object) -> dict[str, object]:
        seen.append((k, truth.x.copy()))
        return row(k, truth, *args)  # type: ignore[arg-type]

    monkeypatch.setattr(calibration, "_row", spy)
    change = Change("length", 3, seed=1)
    config = RunConfig(samples=5, n_test=20, change=change)
    planner = PlannerConfig(method="random")
    run = calibrate(config, planner, rep=0)
    truth = run.truth.arm
    assert [k for k, _ in seen] == [0, 1, 2, 3, 4, 5]
    for k, x in seen:
        assert np.array_equal(x, changed_model(truth, change, k).x)
    assert not np.array_equal(seen[2][1], seen[3][1])
    # The observations themselves come from the changed arm from sample 3 on.
    q3 = run.samples[2].q
    arm3 = changed_model(truth, change, 3)
    t3 = arm3.fk(q3[None], arm3.x)[0]
    assert np.linalg.norm(run.samples[2].obs.position - t3[:3, 3]) < 0.01
    # Repetition r uses seed + r; the run files record the change and what it picked.
    seen.clear()
    calibrate(config, planner, rep=2)
    assert np.array_equal(seen[-1][1], changed_model(truth, change.for_repetition(2), 5).x)
    d = describe(config, planner)
    assert d["change"] == change.describe() and asdict(config)["change"]["kind"] == "length"
    with pytest.raises(ValueError, match="beyond the run's 5 samples"):
        RunConfig(samples=5, change=Change("tool", 6))


def _cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    from bodyschema import cli

    rc = cli.main(argv)
    return rc, capsys.readouterr().err


@pytest.mark.parametrize(
    "extra",
    [
        ["--change", "offset"],
        ["--change-at", "3"],
        ["--change", "warp", "--change-at", "3"],
        ["--change", "offset", "--change-at", "0"],
        ["--change", "offset", "--change-at", "three"],
        ["--change", "tool", "--change-at", "3", "--change-magnitude", "big"],
        ["--change", "drift", "--change-at", "99"],
    ],
)
@pytest.mark.parametrize("command", ["calibrate", "experiment", "up"])
def test_cli_change_errors_are_one_line_exit_2(
    command: str, extra: list[str], capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    argv = [command, *extra, "--samples", "10"]
    if command == "up":
        argv += ["--data-dir", str(tmp_path)]
    rc, err = _cli(argv, capsys)
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"bodyschema {command}: error: "), err


def test_change_arguments_parse() -> None:
    parser = argparse.ArgumentParser()
    add_change_arguments(parser)
    assert change_from_args(parser.parse_args([])) is None
    args = parser.parse_args(
        ["--change", "length", "--change-at", "7", "--change-seed", "3", "--change-magnitude", "4"]
    )
    assert change_from_args(args) == Change("length", 7, 3, 4.0)


def test_simulator_settings_validate_and_stay_with_the_simulator(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from bodyschema.compose import load_compose, services_from_compose
    from common.runtime import ConfigError, load_settings
    from components.estimator import node as est_node
    from components.planner import node as plan_node
    from components.simulator import node as sim_node

    parser = sim_node.build_parser()
    settings = load_settings(parser.parse_args(["--change", "tool", "--change-at", "4"]), sim_node.SimulatorSettings)
    assert settings["change"] == "tool" and settings["change_at"] == 4 and settings["change_seed"] == 0
    service = sim_node.SimulatorService(settings)
    assert service.change == Change("tool", 4)
    for bad in (["--change", "tool"], ["--change", "x", "--change-at", "2"], ["--change", "tool", "--change-at", "-1"]):
        with pytest.raises(ConfigError, match=r"^[^\n]*$"):
            load_settings(parser.parse_args(bad), sim_node.SimulatorSettings)
    monkeypatch.setenv("BODYSCHEMA_CHANGE", "offset")
    monkeypatch.setenv("BODYSCHEMA_CHANGE_AT", "60")
    with pytest.raises(ConfigError, match="beyond the run's 50 samples"):
        load_settings(parser.parse_args([]), sim_node.SimulatorSettings)
    # The estimator and the planner have no such settings: the environment does not reach them ...
    for node in (est_node, plan_node):
        assert "change" not in node.ALLOWED and "change" not in node.DEFAULTS
    monkeypatch.delenv("BODYSCHEMA_CHANGE")
    monkeypatch.delenv("BODYSCHEMA_CHANGE_AT")
    # ... and `up` puts the change into the simulator's environment only.
    compose = load_compose(Path(__file__).resolve().parent.parent / "compose.yaml")
    sim_env = {"simulator": {"BODYSCHEMA_CHANGE": "drift", "BODYSCHEMA_CHANGE_AT": "3"}}
    services = services_from_compose(compose, "tcp/127.0.0.1:1", tmp_path, {}, service_env=sim_env)
    for svc in services:
        has = any(k.startswith("BODYSCHEMA_CHANGE") for k in svc.environment)
        assert has == (svc.name == "simulator"), svc.name


def test_rendered_arm_is_the_changed_truth() -> None:
    """The renderer's own observed frame equals changed_model's FK, and the vision sees the moved mount."""
    require_sapien()
    from bodyschema.calibration import _graphical_simulator
    from common.markers import PALM_ID
    from common.noise import MarkerNoise, view_geometry
    from components.simulator.graphical import rendered_arm, truth_model
    from components.vision.core import MarkerDetector, estimate_hand

    sim = _graphical_simulator(None)
    truth = truth_model(None)
    rng = np.random.default_rng(4)
    # offset (beyond the upper limit too: no clipping after the delta), tool, two lengths (a joint origin
    # moved: d2 and a3), drift.
    changes = [Change("offset", 3, seed=1), Change("tool", 3), Change("length", 3, seed=5)]
    changes += [Change("length", 3, seed=2), Change("drift", 3, magnitude=0.5)]
    assert [c.describe()["parameter"] for c in changes[2:4]] == ["d2", "a3"]
    for change in changes:
        for k in (2, 3, 6):
            arm = changed_model(truth, change, k)
            for q in (truth.upper.copy(), *truth.random_joints(rng, 2)):
                frame = sim.capture(q, truth.fk(q[None], truth.x)[0, :3, 3], rendered_arm(change, k, None))
                assert np.abs(frame.t_root_hand_true - arm.fk(q[None], arm.x)[0]).max() < 1e-5, (change, k)
    # The tool change is what the vision reports: the markers' mount moved 20 mm along the hand's x.
    change = Change("tool", 1)
    arm = changed_model(truth, change, 1)
    detector = MarkerDetector(sim.layout.length)
    for _ in range(60):
        q = truth.random_joints(rng)
        frame = sim.capture(q, arm.fk(q[None], arm.x)[0, :3, 3], rendered_arm(change, 1, None))
        phi = view_geometry(frame.t_root_cam, frame.t_root_hand_true @ sim.layout.markers[PALM_ID])[1]
        if not (20.0 < phi < 60.0 and frame.gaze.on_target):
            continue
        est = estimate_hand(
            detector.detect(frame.pixels, frame.intrinsics), frame.t_root_cam, sim.layout, MarkerNoise()
        )
        assert not isinstance(est, str), est
        p = est.t_root_hand[:3, 3]
        assert np.linalg.norm(p - arm.fk(q[None], arm.x)[0, :3, 3]) < 0.006
        assert np.linalg.norm(p - truth.fk(q[None], truth.x)[0, :3, 3]) > 0.012
        break
    else:
        pytest.fail("no well-placed palm among 60 random configurations")


def test_length_changes_move_a_joint_origin_exactly_also_on_a_worn_arm(tmp_path: Path) -> None:
    """Pinocchio on the shifted URDF equals the DH truth with the longer link (every link but a6, the mount)."""
    pytest.importorskip("pinocchio")
    from common.truth import Wear
    from common.urdf_dh import PinocchioArm, pose_errors
    from components.simulator.graphical import length_shift, truth_model
    from components.simulator.scene import render_urdf

    for wear in (None, Wear(1)):
        truth = truth_model(wear)
        q = truth.random_joints(np.random.default_rng(6), 50)
        for p in LINK_CANDIDATES:
            if p == 24:
                continue
            delta = float(np.sign(truth.x[p]) * 0.005)
            shift = length_shift(wear, p, delta)
            x = truth.x.copy()
            x[p] += delta
            pos, rot = pose_errors(PinocchioArm(render_urdf(tmp_path, wear, shift)).fk(q), truth.fk(q, x))
            assert pos.max() < 1e-9 and rot.max() < 1e-9, (wear, p)
