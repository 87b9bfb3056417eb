"""Malformed payloads over Zenoh to live components: they stay up and their state does not change."""

from __future__ import annotations

import json
import os
import time

import numpy as np
import zenoh

from common.keys import Keys
from common.messages import Estimate, HandObservation, JointState, JointTarget, MessageError
from common.runtime import query_one, zenoh_config
from components.estimator import node as estimator
from components.planner import node as planner
from components.simulator import node as simulator
from tests.zenoh_util import Running, free_port, open_router, settings_for, wait_alive

COUNT = 12_000 if os.environ.get("BODYSCHEMA_LONG") else 1_500  # >= 10 000 malformed after filtering


def _payloads(valid: bytes, n: int, rng: np.random.Generator) -> list[bytes]:
    """Random bytes, truncations, byte flips, and field-level mutations of a valid message."""
    data = json.loads(valid)
    out: list[bytes] = []
    bad_values: list[object] = [
        None,
        True,
        -1,
        1e308,
        "x",
        [],
        {},
        [float("nan")] * 7,
        [1e9] * 7,
        [[0.0] * 7] * 7,
        "ünïcode",
        2**70,
        [0.0] * 6,
        [0.0] * 8,
    ]
    for i in range(n):
        kind = i % 6
        if kind == 0:
            out.append(rng.bytes(int(rng.integers(0, 300))))
        elif kind == 1:
            out.append(valid[: int(rng.integers(0, len(valid)))])
        elif kind == 2:
            b = bytearray(valid)
            b[int(rng.integers(0, len(b)))] = int(rng.integers(0, 256))
            out.append(bytes(b))
        elif kind == 3:
            d = dict(data)
            d[str(rng.choice(sorted(d)))] = bad_values[int(rng.integers(0, len(bad_values)))]
            out.append(json.dumps(d, allow_nan=True).encode())
        elif kind == 4:
            d = dict(data)
            d["run_id"] = "someone-else"
            out.append(json.dumps(d).encode())
        else:
            d = dict(data)
            d["v"] = int(rng.integers(2, 9))
            out.append(json.dumps(d).encode())
    return out


def _invalid(cls: type, payloads: list[bytes], run_id: str) -> list[bytes]:
    """Only what the decoder refuses or what names another run: the garbage, not valid commands."""
    out = []
    for p in payloads:
        try:
            msg = cls.decode(p)
        except MessageError:
            out.append(p)
            continue
        if msg.run_id != run_id:
            out.append(p)
    return out


def test_malformed_payloads_change_no_state(tmp_path) -> None:  # type: ignore[no-untyped-def]
    port = free_port()
    router = open_router(port)
    common = {"run_id": "fz", "samples": 3, "seed": 1}
    keys = Keys()
    est = Running(estimator.serve, settings_for(estimator.DEFAULTS, port, state_dir=str(tmp_path), **common))
    sim = Running(simulator.serve, settings_for(simulator.DEFAULTS, port, **common))
    session = zenoh.open(zenoh_config("client", [f"tcp/127.0.0.1:{port}"], []))
    try:
        wait_alive(port, ("estimator", "simulator"))
        before = query_one(session, keys.latest_estimate, 3.0)
        state_before = query_one(session, keys.current_state, 3.0)
        assert before is not None and state_before is not None
        rng = np.random.default_rng(0)
        q0 = JointState.decode(state_before).q
        valid_target = JointTarget("fz", 1, q0, np.zeros(3), 1.0).encode()
        valid_obs = HandObservation(
            "fz", 1, q0, True, np.zeros(3), np.eye(3), np.eye(6) * 1e-4, "geometric", "", 1.0
        ).encode()
        sent = {}
        for key, cls, valid in (
            (keys.observation, HandObservation, valid_obs),
            (keys.target, JointTarget, valid_target),
        ):
            garbage = _invalid(cls, _payloads(valid, COUNT, rng), "fz")
            sent[key] = len(garbage)
            for payload in garbage:
                session.put(key, payload)
        # Valid targets that the arm must refuse: outside the joint limits, or a jump beyond one step.
        far = q0.copy()
        far[0] = -6.0
        for q in (np.full(7, 3.0), np.full(7, -3.0), far):  # blocking too (see below): they must arrive
            target = JointTarget("fz", 1, q, np.zeros(3), 1.0).encode()
            session.put(keys.target, target, congestion_control=zenoh.CongestionControl.BLOCK)
        # Then one valid target, after all of it on the same keys: the components take their inboxes in
        # order, so once its estimate is out, every payload before it has been judged. The arm moved once,
        # and the estimate is exactly that of a fresh estimator given the one observation that came of it.
        # Sent blocking: Zenoh drops puts on a congested link by default, and after the burst it was (1 CI
        # run in ~10 here never got its estimate).
        session.put(keys.target, valid_target, congestion_control=zenoh.CongestionControl.BLOCK)
        after, deadline = None, time.monotonic() + 30
        while time.monotonic() < deadline:
            after = query_one(session, keys.latest_estimate, 1.0)
            if after is not None and Estimate.decode(after).seq == 1:
                break
        assert est.thread.is_alive() and sim.thread.is_alive()
        assert after is not None and Estimate.decode(after).seq == 1
        state_after = query_one(session, keys.current_state, 3.0)
        assert state_after is not None
        sb = JointState.decode(state_after)
        assert sb.seq == 1 and np.array_equal(sb.q, q0)
        from components.estimator.node import EstimatorService

        # The observation the simulator made of that target, made again by its own service (deterministic).
        outputs, _ = simulator.SimulatorService(settings_for(simulator.DEFAULTS, port, **common)).handle(
            JointTarget.decode(valid_target)
        )
        assert outputs is not None
        observed = [HandObservation.decode(outputs[1])]
        fresh = EstimatorService({**estimator.DEFAULTS, **common}, None)
        fresh.handle(observed[0])
        a, b = Estimate.decode(fresh.latest), Estimate.decode(after)
        np.testing.assert_array_equal(a.x, b.x)  # bit-identical: the garbage changed nothing
        np.testing.assert_array_equal(a.P, b.P)
        assert Estimate.decode(before).seq == 0 and (a.n_updates, a.n_rejected) == (b.n_updates, b.n_rejected)
        assert min(sent.values()) > 0.8 * COUNT
    finally:
        sim.stop()
        est.stop()
        session.close()
        router.close()


def test_garbage_estimates_make_the_planner_send_nothing() -> None:
    port = free_port()
    router = open_router(port)
    keys = Keys()
    session = zenoh.open(zenoh_config("client", [f"tcp/127.0.0.1:{port}"], []))
    # Stand in for the simulator and estimator being up, so the planner starts listening at once.
    tokens = [session.liveliness().declare_token(keys.alive(c)) for c in ("simulator", "estimator")]
    targets: list[bytes] = []
    session.declare_subscriber(keys.target, lambda s: targets.append(s.payload.to_bytes()))
    plan = Running(
        planner.serve,
        settings_for(
            planner.DEFAULTS, port, run_id="fz", samples=3, method="random", retry_s=1000.0, exit_when_done=False
        ),
    )
    try:
        wait_alive(port, ("planner",))  # its subscriber is declared before its token
        from components.estimator.node import EstimatorService

        valid = EstimatorService({**estimator.DEFAULTS, "run_id": "fz"}, None).latest
        garbage = _invalid(Estimate, _payloads(valid, COUNT, np.random.default_rng(1)), "fz")
        for payload in garbage:
            session.put(keys.estimate, payload)
        # After the garbage, on the same key: a valid one is still planned from. Sent blocking: Zenoh drops puts
        # on a congested link by default, and 1500 puts in a burst congest it (the planner never saw it then).
        session.put(keys.estimate, valid, congestion_control=zenoh.CongestionControl.BLOCK)
        deadline = time.monotonic() + 20
        while not targets and time.monotonic() < deadline:
            time.sleep(0.1)
        assert plan.thread.is_alive()
        # The planner takes its inbox in order: a target from any garbage would have come before this one.
        assert len(targets) == 1 and JointTarget.decode(targets[0]).seq == 1
    finally:
        plan.stop()
        for t in tokens:
            t.undeclare()
        session.close()
        router.close()


def test_a_query_skips_garbage_replies_for_a_valid_one() -> None:
    """What the watcher of ``up`` and the tools use: a garbage answer is a warning line, not the end."""
    from common.runtime import query_valid

    port = free_port()
    router = open_router(port)
    try:
        endpoint = [f"tcp/127.0.0.1:{port}"]
        bad, good, asker = (zenoh.open(zenoh_config("client", endpoint, [])) for _ in range(3))
        key = "test/fuzz/latest"
        valid = Estimate("r", 3, np.zeros(7), np.zeros(28), np.eye(28), 3, 0, True, "", 1.0).encode()
        bad.declare_queryable(key, lambda q: q.reply(key, b'{"type": "Estimate", "v": 4}'))
        deadline = time.monotonic() + 20
        while query_one(asker, key, 1.0) is None and time.monotonic() < deadline:
            pass  # until the garbage answer is routed
        assert query_one(asker, key, 1.0) is not None
        assert query_valid(asker, key, 1.0, Estimate.decode) is None  # garbage alone: no answer, no crash
        good.declare_queryable(key, lambda q: q.reply(key, valid))
        got = None
        while got is None and time.monotonic() < deadline + 20:
            got = query_valid(asker, key, 1.0, Estimate.decode)
        assert got is not None and got.seq == 3
        for s in (bad, good, asker):
            s.close()
    finally:
        router.close()
