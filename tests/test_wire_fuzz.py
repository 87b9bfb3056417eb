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
from tests.zenoh_util import Running, free_port, open_router, settings_for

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
        time.sleep(2.0)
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
        for q in (np.full(7, 3.0), np.full(7, -3.0), far):
            session.put(keys.target, JointTarget("fz", 1, q, np.zeros(3), 1.0).encode())
        time.sleep(4.0)
        assert est.thread.is_alive() and sim.thread.is_alive()
        after = query_one(session, keys.latest_estimate, 3.0)
        state_after = query_one(session, keys.current_state, 3.0)
        assert after is not None and state_after is not None
        a, b = Estimate.decode(before), Estimate.decode(after)
        np.testing.assert_array_equal(a.x, b.x)  # the estimate is bit-identical
        np.testing.assert_array_equal(a.P, b.P)
        assert a.seq == b.seq == 0
        sa, sb = JointState.decode(state_before), JointState.decode(state_after)
        assert sa.seq == sb.seq == 0
        np.testing.assert_array_equal(sa.q, sb.q)  # the arm did not move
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
        time.sleep(2.0)
        from components.estimator.node import EstimatorService

        valid = EstimatorService({**estimator.DEFAULTS, "run_id": "fz"}, None).latest
        garbage = _invalid(Estimate, _payloads(valid, COUNT, np.random.default_rng(1)), "fz")
        for payload in garbage:
            session.put(keys.estimate, payload)
        time.sleep(3.0)
        assert plan.thread.is_alive()
        assert targets == []
        session.put(keys.estimate, valid)  # and a valid one is still planned from
        deadline = time.monotonic() + 10
        while not targets and time.monotonic() < deadline:
            time.sleep(0.1)
        assert JointTarget.decode(targets[0]).seq == 1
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
