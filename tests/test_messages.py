from __future__ import annotations

import json

import numpy as np
import pytest

from common.keys import Keys
from common.messages import (
    SCHEMA_VERSION,
    CameraFrame,
    Estimate,
    HandObservation,
    History,
    JointTarget,
    MessageError,
    decode_any,
)


def _obs(**kw: object) -> HandObservation:
    base = dict(
        run_id="r1",
        seq=3,
        q=np.zeros(7),
        ok=True,
        position=np.array([0.1, 0.2, 0.3]),
        rotation=np.eye(3),
        covariance=np.eye(6) * 1e-4,
        source="geometric",
        reason="",
        stamp=1.0,
    )
    base.update(kw)
    return HandObservation(**base)  # type: ignore[arg-type]


def test_round_trips() -> None:
    t = JointTarget("r1", 4, np.linspace(-1, 1, 7), np.array([-0.2, 0.1, 0.05]), 12.5)
    back = JointTarget.decode(t.encode())
    assert back.run_id == "r1" and back.seq == 4
    np.testing.assert_array_equal(back.q, t.q)
    o = HandObservation.decode(_obs().encode())
    np.testing.assert_array_equal(o.covariance, np.eye(6) * 1e-4)
    P = np.diag(np.arange(1, 29) * 1e-3)
    e = Estimate("r1", 2, np.zeros(7), np.arange(28) * 0.01, P, 2, 0, True, "", 1.0)
    np.testing.assert_array_equal(Estimate.decode(e.encode()).P, P)
    h = History("r1", [1, 2], [[0.0] * 7, [0.1] * 7], [True, False], ["", "miss: no marker"], ["accepted", "miss"])
    assert History.decode(h.encode()).reasons == ["", "miss: no marker"]
    assert isinstance(decode_any(t.encode()), JointTarget)


def test_camera_frame_is_binary_with_a_json_header() -> None:
    pixels = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    f = CameraFrame("r1", 1, np.zeros(7), np.eye(4), np.array([50.0, 50.0, 31.5, 23.5]), pixels, 2.0)
    raw = f.encode()
    assert raw[:4] == b"BSFR" and len(raw) > pixels.nbytes
    back = CameraFrame.decode(raw)
    np.testing.assert_array_equal(back.pixels, pixels)
    with pytest.raises(MessageError, match="pixel bytes"):
        CameraFrame.decode(raw[:-1])
    assert isinstance(decode_any(raw), CameraFrame)


@pytest.mark.parametrize(
    ("mutate", "reason"),
    [
        (lambda d: d.update(v=SCHEMA_VERSION + 1), "schema version"),
        (lambda d: d.update(type="JointState"), "expected a JointTarget"),
        (lambda d: d.pop("seq"), "missing fields"),
        (lambda d: d.update(extra=1), "unknown fields"),
        (lambda d: d.update(q=[]), "shape"),
        (lambda d: d.update(q=[0.0] * 65), "shape"),
        (lambda d: d.update(q=[[0.0] * 7]), "shape"),
        (lambda d: d.update(q="zeros"), "numeric array"),
        (lambda d: d.update(seq=-1), "integer"),
        (lambda d: d.update(seq=True), "integer"),
        (lambda d: d.update(run_id="bad id!"), "run_id"),
        (lambda d: d.update(q=[1e3] * 7), "out of range"),
    ],
)
def test_invalid_payloads_are_refused_with_a_reason(mutate, reason: str) -> None:  # type: ignore[no-untyped-def]
    data = json.loads(JointTarget("r1", 1, np.zeros(7), np.zeros(3), 0.0).encode())
    mutate(data)
    with pytest.raises(MessageError, match=reason):
        JointTarget.decode(json.dumps(data).encode())


def test_garbage_nan_and_huge_payloads() -> None:
    for payload in (b"", b"\xff\xfe", b"[1,2]", b'{"type":"JointTarget","v":1,"q":[NaN]}', b"x" * (2 << 20)):
        with pytest.raises(MessageError):
            JointTarget.decode(payload)
    with pytest.raises(MessageError, match="rotation"):
        HandObservation.decode(_obs(rotation=np.eye(3) * 0.5).encode())
    with pytest.raises(MessageError, match="positive definite"):
        HandObservation.decode(_obs(covariance=-np.eye(6)).encode())
    # A miss carries no pose: its placeholder values are not checked as one.
    miss = HandObservation.decode(_obs(ok=False, covariance=np.zeros((6, 6)), reason="occluded").encode())
    assert not miss.ok


def test_keys_are_rooted_at_the_prefix() -> None:
    k = Keys("lab/robot-2")
    assert k.target == "lab/robot-2/planner/target"
    assert k.alive("estimator") == "lab/robot-2/alive/estimator"
    with pytest.raises(ValueError):
        Keys("bad prefix/**")
    with pytest.raises(ValueError):
        k.alive("camera")


def test_hand_observation_alternative_round_trips_and_is_validated() -> None:
    from common.rotations import so3_exp

    alt = so3_exp(np.array([0.1, 0.2, 0.3]))
    obs = HandObservation(
        "r1", 2, np.zeros(7), True, np.ones(3) * 0.1, np.eye(3), np.eye(6) * 1e-4, "vision", "", 1.0,
        True, np.array([0.1, 0.2, 0.3]), alt,
    )  # fmt: skip
    back = HandObservation.decode(obs.encode())
    assert back.has_alternative and np.array_equal(back.alt_rotation, alt)
    data = json.loads(obs.encode())
    data["alt_rotation"] = (2 * np.eye(3)).tolist()
    data["alt_rotation"][0][0] = 1.0
    with pytest.raises(MessageError):
        HandObservation.decode(json.dumps(data).encode())


def test_a_declared_noise_model_round_trips_and_is_validated() -> None:
    obs = _obs(noise_sigmas=np.array([0.002, 0.08, 0.087]))
    back = HandObservation.decode(obs.encode())
    assert back.declared_noise == (0.002, 0.08, 0.087)
    assert _obs().declared_noise is None  # zeros: the covariance stands as given
    data = json.loads(obs.encode())
    data["noise_sigmas"] = [0.002, 0.0, 0.087]
    with pytest.raises(MessageError, match="noise_sigmas"):
        HandObservation.decode(json.dumps(data).encode())


def test_any_arm_travels_and_its_sizes_must_fit_together() -> None:
    # a six-joint arm (a UR5): 24 DH parameters
    e = Estimate("r1", 2, np.zeros(6), np.arange(24) * 0.01, np.eye(24) * 1e-3, 2, 0, True, "", 1.0, np.zeros(24))
    back = Estimate.decode(e.encode())
    assert back.x.shape == (24,) and back.P.shape == (24, 24)
    for bad in (
        Estimate("r1", 2, np.zeros(7), np.arange(24) * 0.01, np.eye(24), 2, 0, True, "", 1.0, np.zeros(24)),
        Estimate("r1", 2, np.zeros(6), np.arange(24) * 0.01, np.eye(20), 2, 0, True, "", 1.0, np.zeros(24)),
        Estimate("r1", 2, np.zeros(6), np.arange(24) * 0.01, np.eye(24), 2, 0, True, "", 1.0, np.zeros(28)),
    ):
        with pytest.raises(MessageError, match="do not fit together"):
            Estimate.decode(bad.encode())
    d = json.loads(e.encode())
    d["P"] = d["P"][:-4]  # 575.5 values: not a square
    with pytest.raises(MessageError):
        Estimate.decode(json.dumps(d).encode())
    h = History("r1", [1, 2], [[0.0] * 6, [0.1] * 7], [True, True], ["", ""], ["accepted", "accepted"])
    with pytest.raises(MessageError, match="different lengths"):
        History.decode(h.encode())


def test_true_and_false_are_not_joint_angles() -> None:
    d = json.loads(JointTarget("r1", 4, np.zeros(7), np.zeros(3), 1.0).encode())
    for q in ([False] * 7, [0.0] * 6 + [True], [False]):
        d["q"] = q
        with pytest.raises(MessageError, match="true or false"):
            JointTarget.decode(json.dumps(d).encode())
