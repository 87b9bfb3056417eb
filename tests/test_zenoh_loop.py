"""All the shells in one test process over loopback Zenoh sessions (multicast scouting off)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import zenoh

from bodyschema.calibration import RunConfig, run_calibration
from common import metrics
from common.keys import Keys
from common.messages import Estimate, History
from common.runtime import query_one, zenoh_config
from common.truth import draw_truth
from components.estimator import node as estimator
from components.estimator.core import EKFConfig
from components.planner import node as planner
from components.planner.core import PlannerConfig
from components.simulator import node as simulator
from tests.zenoh_util import Running, free_port, open_router, settings_for, wait_alive


@pytest.fixture
def router_port():  # type: ignore[no-untyped-def]
    port = free_port()
    router = open_router(port)
    yield port
    router.close()


def _run_loop(
    port: int,
    state_dir: Path,
    samples: int,
    method: str = "al",
    evals: int = 300,
    robot: str = "thesis",
    **estimator_settings: object,
) -> Estimate:
    common = {"run_id": "t1", "samples": samples, "seed": 3, "robot": robot}
    settings = settings_for(estimator.DEFAULTS, port, state_dir=str(state_dir), **common, **estimator_settings)
    est = Running(estimator.serve, settings)
    sim = Running(simulator.serve, settings_for(simulator.DEFAULTS, port, **common))
    wait_alive(port, ("estimator", "simulator"))
    plan = Running(planner.serve, settings_for(planner.DEFAULTS, port, method=method, evals=evals, **common))
    plan.thread.join(120)
    assert plan.result == [0], "planner did not finish"
    with zenoh.open(zenoh_config("client", [f"tcp/127.0.0.1:{port}"], [])) as session:
        payload = query_one(session, Keys().latest_estimate, 3.0)
        history = History.decode(query_one(session, Keys().history, 3.0))  # type: ignore[arg-type]
    sim.stop()
    est.stop()
    assert payload is not None
    final = Estimate.decode(payload)
    assert history.seqs == list(range(1, samples + 1))
    return final


@pytest.mark.parametrize("robot", ["thesis", "ur5"])  # the iCub arm, and a six-joint arm from its URDF
def test_three_shells_finish_a_calibration_equal_to_the_in_process_loop(
    router_port: int, tmp_path: Path, robot: str
) -> None:
    final = _run_loop(router_port, tmp_path, samples=8, robot=robot)
    assert final.seq == 8 and final.n_updates == 8 and final.n_rejected == 0
    # The same cores in one process, same seed and settings: the same estimate, to the last bit of noise.
    run = RunConfig(robot=robot, samples=8, seed=3)
    rows = run_calibration(run, PlannerConfig(method="al", max_evals=300), rep=0)
    truth = draw_truth(robot, 3, 0)
    pos, ori = metrics.pose_errors(truth.arm, truth.arm.x, final.x, truth.q_test)
    assert pos == pytest.approx(rows[-1]["pos_err_mm"], rel=1e-9)
    assert ori == pytest.approx(rows[-1]["ori_err_deg"], rel=1e-9)
    assert np.isfinite(final.P).all()


def test_the_planner_plans_with_the_estimators_own_process_noise(router_port: int, tmp_path: Path) -> None:
    # The thesis filter with a Q the planner has no default for: only the Q the estimate carries makes the
    # planner's decisions, hence the run, equal to the in-process loop's.
    final = _run_loop(router_port, tmp_path, samples=6, estimator="ekf", process_var=3e-6)
    assert np.allclose(final.process_noise, 3e-6)
    config = RunConfig(samples=6, seed=3, ekf=EKFConfig(estimator="ekf", process_var=3e-6))
    rows = run_calibration(config, PlannerConfig(method="al", max_evals=300), rep=0)
    truth = draw_truth("thesis", 3, 0)
    pos, _ = metrics.pose_errors(truth.arm, truth.arm.x, final.x, truth.q_test)
    assert pos == pytest.approx(rows[-1]["pos_err_mm"], rel=1e-9)
    assert rows[-1]["movement_deg"] > 0


def test_a_simulator_that_came_up_behind_the_estimator_catches_up(router_port: int, tmp_path: Path) -> None:
    """The restart race: a simulator that started while the estimator could not tell it the last sample
    (down, or not yet holding its predecessor's last observation) refused the planner's next target for ever."""
    import time

    from common import run_start
    from common.messages import JointState, JointTarget

    common = {"run_id": "t2", "samples": 20, "seed": 3}
    est_settings = settings_for(estimator.DEFAULTS, router_port, state_dir=str(tmp_path), **common)
    keys = Keys()
    q = run_start.draw_start("thesis", 3, 0).q0.copy()
    with zenoh.open(zenoh_config("client", [f"tcp/127.0.0.1:{router_port}"], [])) as session:
        states: list[int] = []
        session.declare_subscriber(
            keys.joint_state, lambda s: states.append(JointState.decode(s.payload.to_bytes()).seq)
        )
        est = Running(estimator.serve, est_settings)
        first = Running(simulator.serve, settings_for(simulator.DEFAULTS, router_port, **common))
        wait_alive(router_port, ("estimator", "simulator"))
        for seq in (1, 2, 3):  # three samples applied by the first simulator and the estimator
            q = q + 0.01
            session.put(keys.target, JointTarget("t2", seq, q, np.zeros(3), 0.0).encode())
            deadline, latest = time.monotonic() + 20, 0
            while latest < seq and time.monotonic() < deadline:
                payload = query_one(session, keys.latest_estimate, 1.0)
                latest = Estimate.decode(payload).seq if payload is not None else 0
            assert latest == seq
        first.stop()
        est.stop()
        # The next simulator comes up while the estimator is down: it cannot re-synchronise (it stays at 0) ...
        second = Running(simulator.serve, settings_for(simulator.DEFAULTS, router_port, **common))
        wait_alive(router_port, ("simulator",))
        est = Running(estimator.serve, est_settings)  # ... then the estimator resumes at sample 3
        wait_alive(router_port, ("estimator",))
        states.clear()
        q = q + 0.01
        target = JointTarget("t2", 4, q, np.zeros(3), 0.0).encode()
        deadline = time.monotonic() + 30
        while 4 not in states and time.monotonic() < deadline:
            session.put(keys.target, target)  # as the planner re-sends a target whose estimate does not come
            time.sleep(0.5)  # the planner's re-send interval, not a wait for readiness
        second.stop()
        est.stop()
    assert 4 in states, "the simulator refused the target after the last sample the estimator applied"
