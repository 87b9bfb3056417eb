"""Numerics and malformed input (first parts of issue 6): fast versions; BODYSCHEMA_LONG=1 for the big counts."""

from __future__ import annotations

import contextlib
import json
import os

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from common import robots
from common.messages import MESSAGE_TYPES, CameraFrame, HandObservation, JointTarget, MessageError, decode_any
from common.noise import GeometricNoise
from common.priors import initial_covariance
from components.estimator.core import EKF
from components.simulator.core import GeometricSimulator

LONG = bool(os.environ.get("BODYSCHEMA_LONG"))


def test_covariance_stays_spd_over_many_updates_including_singular_poses() -> None:
    model = robots.get_model("thesis")
    rng = np.random.default_rng(0)
    widths = robots.initial_error_widths(7)
    ekf = EKF(model, model.x + (rng.random(28) - 0.5) * widths, initial_covariance(widths))
    sim = GeometricSimulator(model, GeometricNoise(), rng)
    n = 10_000 if LONG else 2_000
    corners = np.array(
        [
            [lo if b else hi for lo, hi, b in zip(model.lower, model.upper, bits, strict=True)]
            for bits in rng.integers(0, 2, (64, 7))
        ]
    )
    for k in range(n):
        # every 4th pose at a corner of the joint box (joint limits: the arm stretched or folded)
        q = corners[k % 64] if k % 4 == 0 else model.random_joints(rng)
        q = q.copy()
        if k % 8 == 0:
            q[[1, 3]] = model.lower[[1, 3]]  # shoulder roll and elbow at their limits: near-singular arm
        ekf.step(q, sim.observe(q))
        if k % 500 == 0 or k == n - 1:
            assert np.all(np.isfinite(ekf.x)) and np.all(np.isfinite(ekf.P))
            np.testing.assert_array_equal(ekf.P, ekf.P.T)
            assert np.linalg.eigvalsh(ekf.P).min() > 0
    assert ekf.n_updates + ekf.n_rejected == n


valid = JointTarget("r1", 1, np.zeros(7), np.zeros(3), 1.0).encode()


@settings(max_examples=3000 if LONG else 400, deadline=None)
@given(st.binary(max_size=2048))
def test_random_bytes_never_crash_a_decoder(payload: bytes) -> None:
    for cls in (*MESSAGE_TYPES.values(), CameraFrame):
        with contextlib.suppress(MessageError):
            cls.decode(payload)
    with contextlib.suppress(MessageError):
        decode_any(payload)


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=20),
    lambda children: st.lists(children, max_size=8) | st.dictionaries(st.text(max_size=8), children, max_size=5),
    max_leaves=30,
)


@settings(max_examples=2000 if LONG else 300, deadline=None)
@given(st.sampled_from(sorted(JointTarget.SPECS)), json_values, st.integers(0, 3))
def test_mutated_fields_are_refused_or_valid(field: str, value: object, mode: int) -> None:
    data = json.loads(valid)
    if mode == 0:
        data[field] = value
    elif mode == 1:
        data.pop(field)
    elif mode == 2:
        data["v"] = value
    else:
        data = value
    try:
        msg = JointTarget.decode(json.dumps(data).encode())
    except MessageError:
        return
    # if it decodes, it is a valid message: one arm's joints (how many is the receiver's check), finite, in range
    assert msg.q.ndim == 1 and 1 <= msg.q.size <= 64 and np.all(np.abs(msg.q) <= 2 * np.pi)


@settings(max_examples=300, deadline=None)
@given(st.integers(0, len(valid) - 1), st.integers(0, 255))
def test_corrupted_bytes_of_a_valid_payload(position: int, byte: int) -> None:
    payload = bytearray(valid)
    payload[position] = byte
    with contextlib.suppress(MessageError):
        JointTarget.decode(bytes(payload))
    with contextlib.suppress(MessageError):
        HandObservation.decode(bytes(payload[: position + 1]))  # truncations
