"""``bodyschema up``: the services of compose.yaml as local processes, for machines without Docker.

The compose file is the one source of truth: each service's command, environment, dependencies and
restart policy are read from it. What a container engine would provide is supplied here instead: a
zenoh-python session in router mode stands in for the ``router`` service (listening on loopback), the
``router`` host name in endpoints becomes 127.0.0.1, the ``/data`` volume becomes a local folder, and
``python`` is this interpreter.

A change of the true arm (``--change``) goes into the simulator's environment only: the estimator and the
planner learn of it only through what the arm does. The errors after the run are measured against the
arm as it is at the last sample; the change is in the printed result, ``up-<run>.json`` and the recording.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bodyschema.compose import ComposeError, Service, load_compose, services_from_compose
from bodyschema.watcher import RunWatcher

CONFIG_EXIT = 2  # common.runtime.component_main's exit status for a ConfigError
log = logging.getLogger("bodyschema.up")

RESTARTING_POLICIES = ("on-failure", "always", "unless-stopped")


class Stopped(KeyboardInterrupt):
    """``up`` got SIGTERM or SIGHUP: it stops what it started, as on Ctrl-C."""


def _parent_death_signal() -> Any:
    """A ``preexec_fn`` by which the child gets SIGKILL when ``up`` dies, however it dies (SIGKILL too):
    Linux's parent-death signal. SIGKILL, not SIGTERM: with the router (in ``up``) gone, a graceful stop could
    hang on closing its session (seen once in CI), and every component survives a kill by design (the
    estimator's files are crash-consistent). A stop of ``up`` itself still stops them gracefully (stop_all).
    ``prctl`` is looked up here, in the parent: between fork and exec the child only calls it (no import, no
    dlopen while Zenoh's threads may hold locks). None elsewhere."""
    if not sys.platform.startswith("linux"):
        return None
    import ctypes

    prctl = ctypes.CDLL(None, use_errno=True).prctl
    parent = os.getpid()

    def arm() -> None:  # pragma: no cover (runs in the child)
        prctl(1, signal.SIGKILL, 0, 0, 0)  # PR_SET_PDEATHSIG
        if os.getppid() != parent:  # up died before the prctl: the signal will never come
            os._exit(1)

    return arm


def _stop_on_signals() -> dict[int, Any]:
    """SIGTERM and SIGHUP raise :class:`Stopped` in the main thread (the ``finally`` blocks stop the run)."""
    import threading

    def raise_stopped(signum: int, frame: Any) -> None:
        raise Stopped(signal.Signals(signum).name)

    if threading.current_thread() is not threading.main_thread():  # only the main thread may set handlers
        return {}
    return {sig: signal.signal(sig, raise_stopped) for sig in (signal.SIGTERM, signal.SIGHUP)}


@dataclass
class Stack:
    """The router session and the service processes; start, kill, restart and stop them."""

    services: list[Service]
    log_dir: Path
    max_restarts: int = 5
    router: Any = None
    _router_conf: Any = None
    by_name: dict[str, Service] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.by_name = {s.name: s for s in self.services}

    def start_router(
        self,
        endpoint: str,
        credentials: Path | None = None,
        prefix: str = "bodyschema/icub",
        robots: dict[str, Any] | None = None,
    ) -> None:
        """The stand-in for the router service: with credentials, user/password required and the ACL on (of
        one robot under ``prefix``, or of a fleet's ``robots``: robot -> its keys)."""
        import zenoh

        from common import access
        from common.keys import Keys
        from common.runtime import zenoh_config

        if credentials is None:
            self._router_conf = lambda: zenoh_config("router", [], [endpoint])
        else:
            auth = access.router_auth(credentials / access.DICTIONARY)
            acl = access.acl_config(Keys(prefix)) if robots is None else access.acl_config(robots=robots)
            self._router_conf = lambda: zenoh_config("router", [], [endpoint], auth, acl)
        self.router = zenoh.open(self._router_conf())

    def restart_router(self, down_s: float = 0.5) -> None:
        """The router crashes and comes back: every client reconnects by itself."""
        import zenoh

        if self.router is not None:
            self.router.close()
        time.sleep(down_s)
        self.router = zenoh.open(self._router_conf())

    def start(self, name: str) -> None:
        svc = self.by_name[name]
        self.log_dir.mkdir(parents=True, exist_ok=True)
        svc.log_path = self.log_dir / f"{name}.log"
        env = {**os.environ, **svc.environment, "PYTHONUNBUFFERED": "1"}
        with svc.log_path.open("ab") as fh:
            svc.process = subprocess.Popen(
                svc.command,
                env=env,
                stdout=fh,
                stderr=subprocess.STDOUT,
                preexec_fn=_parent_death_signal(),
            )
        log.info("started %s (pid %d)", name, svc.process.pid)

    def start_all(self) -> None:
        for svc in self.services:
            self.start(svc.name)

    def kill(self, name: str) -> None:
        """SIGKILL, as a crash would."""
        proc = self.by_name[name].process
        if proc is not None and proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
            proc.wait()

    def supervise(self) -> dict[str, int]:
        """Restart services that died under a restarting policy; returns the exit codes of the others."""
        exited: dict[str, int] = {}
        for svc in self.services:
            if svc.process is None:
                continue
            rc = svc.process.poll()
            if rc is None:
                continue
            restart = svc.restart in ("always", "unless-stopped") or (svc.restart == "on-failure" and rc != 0)
            # A configuration error (exit 2, before anything moved) fails the same way every time.
            if restart and rc != CONFIG_EXIT and svc.restarts < self.max_restarts:
                svc.restarts += 1
                log.warning("%s exited with %d: restarting (%d/%d)", svc.name, rc, svc.restarts, self.max_restarts)
                self.start(svc.name)
            else:
                exited[svc.name] = rc
        return exited

    def last_log_line(self, name: str) -> str:
        """The last non-empty line a service wrote to its log (a configuration error's one line)."""
        try:
            lines = [line for line in (self.log_dir / f"{name}.log").read_text(errors="replace").splitlines() if line]
        except OSError:
            return "exited with 2 (a configuration error)"
        return lines[-1][:300] if lines else "exited with 2 (a configuration error)"

    def stop_all(self, grace: float = 5.0) -> None:
        for svc in self.services:
            if svc.process is not None and svc.process.poll() is None:
                svc.process.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace
        for svc in self.services:
            if svc.process is None:
                continue
            try:
                svc.process.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                svc.process.kill()
                svc.process.wait()
        if self.router is not None:
            self.router.close()
            self.router = None


@dataclass
class UpResult:
    """What a finished run reports."""

    samples: int
    n_updates: int
    n_rejected: int
    pos_before_mm: float
    ori_before_deg: float
    pos_after_mm: float
    ori_after_deg: float
    pos_refined_mm: float
    ori_refined_deg: float
    movement_deg: float
    wall_s: float
    iteration_ms: float
    restarts: dict[str, int]
    change: dict[str, Any] | None = None  # what the simulator changed (common.changes), as recorded
    wear: dict[str, Any] | None = None  # the wear the simulator rendered (common.truth.Wear), or None


def _wait_for(condition: Any, timeout_s: float) -> bool:
    """Poll ``condition`` until it holds or ``timeout_s`` passes; whether it held."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


def _write_summary(data_dir: Path, run_id: str, result: UpResult) -> None:
    """``<data_dir>/up-<run>.json``: the printed result, with the change the simulator applied."""
    from dataclasses import asdict

    from common.runtime import write_text_atomic

    name = "".join(c if c.isalnum() or c in "-_." else "_" for c in run_id)
    write_text_atomic(data_dir / f"up-{name}.json", json.dumps(asdict(result), indent=2, default=str) + "\n")


def _progress_line(
    est: Any, samples: int, misses: int, nis: float | None, robot: Any, truth: Any, run_truth: Any
) -> str:
    """One line per sample: where the run is, the sample's NIS (its observation against the estimate
    before it), the estimate's own 1-sigma hand-position uncertainty at the sample's joints (no truth
    needed), and the truth error (the simulator's, for the person watching)."""
    from common import dh, metrics

    _, jac = dh.pose_jacobian(est.q[None], est.x, robot.base, robot.tool, robot.kinds)
    j_pos = jac[0][:3]
    sigma_mm = float(np.sqrt(max(0.0, np.trace(j_pos @ est.P @ j_pos.T)))) * 1e3
    pos, ori = metrics.pose_errors(truth, truth.x, est.x, run_truth.q_test)
    shown = "-" if nis is None else f"{nis:.1f}"
    return (
        f"  sample {est.seq}/{samples}: {est.n_updates} updates, {est.n_rejected} refused ({misses} misses), "
        f"last {est.last_status}, NIS {shown}; hand 1-sigma {sigma_mm:.2f} mm; "
        f"error {pos:.2f} mm / {ori:.2f} deg (truth)"
    )


def run_up(
    compose: Path,
    data_dir: Path,
    port: int,
    env_overrides: dict[str, str],
    timeout_s: float,
    settings: dict[str, Any],
    method: str | None = None,
    record: Path | None = None,
    credentials: Path | None = None,
    service_env: dict[str, dict[str, str]] | None = None,
    progress: Any = None,
    view: Any = None,
) -> UpResult:
    """Start the router and the services, wait for the planner to finish the run, report, stop everything.

    Without a credentials folder, fresh credentials are made in ``<data_dir>/secrets``: the router always
    requires authentication and enforces the ACL of :mod:`common.access`. ``settings["change"]`` (a
    :class:`common.changes.Change` or None) is the change ``service_env`` gave the simulator: the errors
    after the run are measured against the arm at the last sample. ``view`` (a :class:`bodyschema.view.RunView`)
    shows the run live as it goes, with the truth error this function measures.
    """
    from common import access, metrics, run_start
    from common.changes import changed_model
    from common.truth import draw_truth

    if credentials is None:
        credentials = data_dir / "secrets"
        if not (credentials / access.DICTIONARY).is_file():
            access.make_credentials(credentials)
    endpoint = f"tcp/127.0.0.1:{port}"
    compose_data = load_compose(compose)
    services = services_from_compose(compose_data, endpoint, data_dir, env_overrides, method, credentials, service_env)
    names = [s.name for s in services]
    if "planner" not in names or "estimator" not in names:
        raise ComposeError("the compose file needs planner and estimator services")
    # What the metrics measure against (the truth, for the person watching), before anything is started.
    start = run_start.draw_start(settings["robot"], int(settings["seed"]), 0)  # its x0 and q0
    run_truth = draw_truth(settings["robot"], int(settings["seed"]), 0)
    truth = run_truth.arm
    if settings.get("wear") is not None:  # the errors are against the worn arm that was rendered
        from components.simulator.arm_scene import rendered_truth

        truth = rendered_truth(settings["robot"], settings["wear"])
    change = settings.get("change")
    stack = Stack(services, data_dir / "logs")
    t0 = time.perf_counter()
    stack.start_router(endpoint, credentials, settings["prefix"])
    watcher = RunWatcher(endpoint, settings["prefix"], credentials)
    recorder = None
    if record is not None:
        from bodyschema.recording import LiveRecorder

        planner_env = stack.by_name["planner"].environment
        recorded = {
            k.removeprefix("BODYSCHEMA_").lower(): v for k, v in planner_env.items() if k.startswith("BODYSCHEMA_")
        }
        cmd = stack.by_name["planner"].command
        if "--method" in cmd:
            recorded["method"] = cmd[cmd.index("--method") + 1]
        recorded.pop("connect", None)
        if "simulator" in stack.by_name:  # the simulator's own settings (change, renderer), for its replay
            for k, v in stack.by_name["simulator"].environment.items():
                # The wear and the camera's error too: the simulator's secrets, which its replay renders again.
                secret = k.startswith(("BODYSCHEMA_CHANGE", "BODYSCHEMA_WEAR"))
                if secret or k in ("BODYSCHEMA_CAMERA_MM", "BODYSCHEMA_CAMERA_DEG", "BODYSCHEMA_RENDERER"):
                    recorded[k.removeprefix("BODYSCHEMA_").lower()] = v
        recorder = LiveRecorder(watcher.session, settings["prefix"], record, recorded)
    live_view = None
    if view is not None:
        from bodyschema.view import LiveView

        def truth_error(est: Any) -> tuple[float, float]:
            arm = changed_model(truth, change, est.seq)
            return metrics.pose_errors(arm, arm.x, est.x, run_truth.q_test)

        view.truth_error = truth_error
        live_view = LiveView(watcher.session, settings["prefix"], view)
    previous = _stop_on_signals()
    shown = 0
    samples = int(stack.by_name["planner"].environment.get("BODYSCHEMA_SAMPLES", "50"))
    try:
        stack.start_all()
        deadline = time.monotonic() + timeout_s
        while True:
            est = watcher.latest
            if progress is not None and est is not None and est.seq > shown:
                shown = est.seq
                arm = changed_model(truth, change, est.seq)
                nis = watcher.nis(est.seq, start.robot)
                progress(_progress_line(est, samples, watcher.misses, nis, start.robot, arm, run_truth))
            exited = stack.supervise()
            if "planner" in exited:
                if exited["planner"] == CONFIG_EXIT:
                    raise ComposeError(f"planner: {stack.last_log_line('planner')} (see {stack.log_dir}/planner.log)")
                if exited["planner"] != 0:
                    raise ComposeError(f"planner exited with {exited['planner']}; see {stack.log_dir}/planner.log")
                break
            for name, rc in exited.items():
                if rc == CONFIG_EXIT:
                    raise ComposeError(f"{name}: {stack.last_log_line(name)} (see {stack.log_dir}/{name}.log)")
                if rc != 0:
                    raise ComposeError(f"{name} exited with {rc}; see {stack.log_dir}/{name}.log")
            if time.monotonic() > deadline:
                raise ComposeError(f"the run did not finish within {timeout_s:.0f} s; logs in {stack.log_dir}")
            time.sleep(0.2)
        final = watcher.final_estimate()
        if final is None:
            raise ComposeError("the estimator did not answer with the final estimate")
        wall = time.perf_counter() - t0
        pos0, ori0 = metrics.pose_errors(truth, truth.x, start.x0, run_truth.q_test)  # before: the arm unchanged
        end = changed_model(truth, change, final.seq)  # after: the arm as it is at the last sample
        pos1, ori1 = metrics.pose_errors(end, end.x, final.x, run_truth.q_test)
        x_ref = watcher.refined_x(end.x.size)
        pos2, ori2 = (
            (float("nan"), float("nan")) if x_ref is None else metrics.pose_errors(end, end.x, x_ref, run_truth.q_test)
        )
        trajectory = [start.q0] + [watcher.states[k] for k in sorted(watcher.states) if k >= 1]
        movement = float(metrics.accumulated_movement_deg(np.asarray(trajectory))[-1]) if len(trajectory) > 1 else 0.0
        result = UpResult(
            final.seq,
            final.n_updates,
            final.n_rejected,
            pos0,
            ori0,
            pos1,
            ori1,
            pos2,
            ori2,
            movement,
            wall,
            watcher.iteration_ms(),
            {s.name: s.restarts for s in services},
            None if change is None else change.describe(),
            None if settings.get("wear") is None else settings["wear"].describe(),
        )
        _write_summary(data_dir, stack.by_name["planner"].environment.get("BODYSCHEMA_RUN_ID", "run"), result)
        return result
    finally:
        for sig in previous:  # a second SIGTERM must not cut the clean-up short
            signal.signal(sig, signal.SIG_IGN)
        estimate_key = watcher.keys.estimate
        for taker in (recorder, live_view):  # until each has taken in every estimate the watcher saw
            if taker is not None:
                _wait_for(lambda t=taker: t.counts[estimate_key] >= watcher.estimates_taken, 5.0)
        if recorder is not None:
            log.info("recorded %d messages to %s", recorder.close(), record)
        if live_view is not None:
            live_view.close()
            from bodyschema.view import finish

            finish(live_view.view.rec)
        watcher.close()
        stack.stop_all()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
