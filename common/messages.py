"""Every message on the wire, its encoding and its validation.

Small messages are UTF-8 JSON objects ``{"type": ..., "v": SCHEMA_VERSION, ...fields}``; camera frames are
binary: ``b"BSFR"``, a 4-byte big-endian header length, a JSON header with the metadata, then the raw
pixels. Decoding never evaluates anything: it parses JSON strictly (no NaN or Infinity), checks the type,
the schema version, that exactly the declared fields are present, and every field's type, shape, range
and finiteness. Anything else raises :class:`MessageError` with a one-line reason.
"""

from __future__ import annotations

import base64
import binascii
import json
import math
import re
import struct
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar, TypeVar

import numpy as np
from numpy.typing import NDArray

from common import dh
from common.camera import VIEWS
from common.observation import STATUSES, Observation

Array = NDArray[np.float64]
SCHEMA_VERSION = 4  # 2: JointTarget.fixation, History.qs, HandObservation alternatives; 3: Estimate status,
# process noise and detected changes, History statuses; 4: HandObservation.noise_sigmas, CameraFrame eyes
MAX_JSON_BYTES = 1 << 20
MAX_FRAME_BYTES = 32 << 20
MAX_SEQ = 10**9
_RUN_ID_RE = re.compile(r"^[A-Za-z0-9_\-.]{1,64}$")
_FRAME_MAGIC = b"BSFR"


class MessageError(ValueError):
    """A payload that is not a valid message; the text says why, on one line."""


def _short(value: Any, limit: int = 40) -> str:
    """A value as it may appear in a log line: repr, cut to ``limit`` characters, on one line."""
    text = repr(value).replace("\n", " ")
    return text if len(text) <= limit else text[: limit - 3] + "..."


@dataclass(frozen=True)
class Spec:
    """How one field is checked: ``kind`` is str, int, float, bool, array (nested lists with ``shape``) or
    f8 (base64 of little-endian float64 bytes with ``shape``: exact and cheap for large arrays)."""

    kind: str
    shape: tuple[int, ...] = ()
    lo: float = -math.inf
    hi: float = math.inf
    choices: tuple[str, ...] = ()


ANY = -1  # a dimension of any size from 1 to MAX_DIM: an arm's joints (any arm), its parameters
MAX_DIM = 64


def _fits(shape: tuple[int, ...], spec: tuple[int, ...]) -> bool:
    return len(shape) == len(spec) and all(
        (1 <= n <= MAX_DIM) if want == ANY else n == want for n, want in zip(shape, spec, strict=True)
    )


def _holds_bool(value: Any) -> bool:
    if isinstance(value, bool):
        return True
    return isinstance(value, list) and any(_holds_bool(v) for v in value)


def _check(name: str, spec: Spec, value: Any) -> Any:
    if spec.kind == "str":
        if not isinstance(value, str) or len(value) > 256:
            raise MessageError(f"field {name!r} must be a string of at most 256 characters")
        if spec.choices and value not in spec.choices:
            raise MessageError(f"field {name!r} must be one of {list(spec.choices)}, not {_short(value)}")
        if name == "run_id" and not _RUN_ID_RE.match(value):
            raise MessageError("field 'run_id' must be 1-64 characters of letters, digits, '.', '_' or '-'")
        return value
    if spec.kind == "bool":
        if not isinstance(value, bool):
            raise MessageError(f"field {name!r} must be true or false")
        return value
    if spec.kind == "int":
        if isinstance(value, bool) or not isinstance(value, int) or not (spec.lo <= value <= spec.hi):
            raise MessageError(f"field {name!r} must be an integer in [{spec.lo:g}, {spec.hi:g}]")
        return value
    if spec.kind == "float":
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise MessageError(f"field {name!r} must be a finite number")
        if not (spec.lo <= value <= spec.hi):
            raise MessageError(f"field {name!r} must be in [{spec.lo:g}, {spec.hi:g}]")
        return float(value)
    if spec.kind == "f8":
        # a large array as base64 of its little-endian float64 bytes: exact, and far cheaper than JSON numbers
        if not isinstance(value, str) or len(value) > 4 * MAX_JSON_BYTES // 3:
            raise MessageError(f"field {name!r} must be a base64 string of float64 values")
        try:
            raw = base64.b64decode(value, validate=True)
        except (binascii.Error, ValueError):
            raise MessageError(f"field {name!r} is not valid base64") from None
        shape = spec.shape
        if shape == (ANY, ANY):  # a square matrix of any side up to MAX_DIM (the model's parameters)
            side = math.isqrt(len(raw) // 8)
            shape = (side, side)
            if len(raw) % 8 or side * side * 8 != len(raw) or not 1 <= side <= MAX_DIM:
                raise MessageError(f"field {name!r} holds {len(raw) / 8:g} values: not a square of side 1..{MAX_DIM}")
        n = int(np.prod(shape))
        if len(raw) != 8 * n:
            raise MessageError(f"field {name!r} holds {len(raw) // 8} values, expected {n} (shape {shape})")
        value = np.frombuffer(raw, dtype="<f8").reshape(shape).astype(float)
    # arrays: nested lists of numbers with an exact shape (true and false are not numbers, though NumPy
    # would take them for 1 and 0)
    if spec.kind == "array" and _holds_bool(value):
        raise MessageError(f"field {name!r} must be a numeric array, not one holding true or false")
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise MessageError(f"field {name!r} must be a numeric array of shape {spec.shape}") from None
    if not _fits(arr.shape, spec.shape):
        want = "x".join(f"1..{MAX_DIM}" if d == ANY else str(d) for d in spec.shape)
        raise MessageError(f"field {name!r} has shape {arr.shape}, expected {want}")
    # Two reductions check everything: a NaN makes min and max NaN, an infinity makes one of them infinite.
    lo_v, hi_v = float(arr.min()), float(arr.max())
    if not (math.isfinite(lo_v) and math.isfinite(hi_v)):
        raise MessageError(f"field {name!r} holds a non-finite value")
    if lo_v < spec.lo or hi_v > spec.hi:
        raise MessageError(f"field {name!r} is out of range [{spec.lo:g}, {spec.hi:g}]")
    return arr


def _to_json(value: Any, spec: Spec | None = None) -> Any:
    if spec is not None and spec.kind == "f8":
        return base64.b64encode(np.ascontiguousarray(value, dtype="<f8").tobytes()).decode()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.floating | np.integer):
        return value.item()
    return value


def _reject_constant(token: str) -> float:
    raise MessageError(f"non-finite number {token} in payload")


M = TypeVar("M", bound="Message")


@dataclass(frozen=True)
class Message:
    """Base of the JSON messages: subclasses declare ``SPECS`` for every field."""

    SPECS: ClassVar[dict[str, Spec]] = {}

    def encode(self) -> bytes:
        body: dict[str, Any] = {"type": type(self).__name__, "v": SCHEMA_VERSION}
        for f in fields(self):
            body[f.name] = _to_json(getattr(self, f.name), self.SPECS.get(f.name))
        return json.dumps(body, separators=(",", ":"), allow_nan=False).encode()

    @classmethod
    def decode(cls: type[M], payload: bytes | bytearray | memoryview) -> M:
        data = parse_json(payload)
        if data.get("type") != cls.__name__:
            raise MessageError(f"expected a {cls.__name__} message, got type {_short(data.get('type'))}")
        _check_version(data)
        return cls._from_fields(data, exclude=("type", "v"))

    @classmethod
    def _from_fields(cls: type[M], data: dict[str, Any], exclude: tuple[str, ...] = ()) -> M:
        names = {f.name for f in fields(cls)}
        present = set(data) - set(exclude)
        if present != names:
            missing, extra = sorted(names - present), sorted(present - names)
            raise MessageError(f"{cls.__name__}: missing fields {missing}, unknown fields {extra}")
        values = {name: _check(name, cls.SPECS[name], data[name]) for name in names}
        msg = cls(**values)
        msg.validate()
        return msg

    def validate(self) -> None:
        """Cross-field checks of a subclass; raise :class:`MessageError`."""


def parse_json(payload: bytes | bytearray | memoryview) -> dict[str, Any]:
    raw = bytes(payload)
    if len(raw) > MAX_JSON_BYTES:
        raise MessageError(f"payload of {len(raw)} bytes exceeds the {MAX_JSON_BYTES}-byte limit")
    try:
        data = json.loads(raw.decode("utf-8"), parse_constant=_reject_constant)
    except MessageError:
        raise
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise MessageError(f"payload is not JSON: {type(exc).__name__}") from None
    if not isinstance(data, dict):
        raise MessageError("payload is not a JSON object")
    return data


def _check_version(data: dict[str, Any]) -> None:
    v = data.get("v")
    if v != SCHEMA_VERSION or isinstance(v, bool):
        raise MessageError(f"unsupported schema version {_short(v)} (this build speaks {SCHEMA_VERSION})")


_SEQ = Spec("int", lo=0, hi=MAX_SEQ)
_STAMP = Spec("float", lo=0.0, hi=1e12)
_RUN = Spec("str")
_Q = Spec("array", (ANY,), -2 * math.pi, 2 * math.pi)  # one arm's joints (the receiver checks how many)


@dataclass(frozen=True, eq=False)
class JointTarget(Message):
    """Planner -> simulator: move the arm to ``q`` (rad) for sample ``seq`` of run ``run_id``.

    ``fixation`` (root frame, m) is where the eye should look for the hand (graphical setting).
    """

    run_id: str
    seq: int
    q: Array
    fixation: Array
    stamp: float
    SPECS: ClassVar[dict[str, Spec]] = {
        "run_id": _RUN,
        "seq": _SEQ,
        "q": _Q,
        "fixation": Spec("array", (3,), -10.0, 10.0),
        "stamp": _STAMP,
    }


@dataclass(frozen=True, eq=False)
class JointState(Message):
    """Simulator -> anyone: the arm is at ``q`` after sample ``seq`` (0: the initial pose)."""

    run_id: str
    seq: int
    q: Array
    stamp: float
    SPECS: ClassVar[dict[str, Spec]] = {"run_id": _RUN, "seq": _SEQ, "q": _Q, "stamp": _STAMP}


@dataclass(frozen=True, eq=False)
class HandObservation(Message):
    """A hand pose in the root frame with its 6-D residual covariance, or a miss (``ok`` false).

    ``has_alternative``: the image also allows ``alt_position`` / ``alt_rotation`` (a single marker's
    IPPE ambiguity); the estimator keeps whichever its prediction explains better. ``noise_sigmas``: Table
    4.3's standard deviations when ``covariance`` is that model's at the measured rotation (the geometric
    sensor; the estimator re-evaluates it at its predicted angle), zeros when it stands as given.
    """

    run_id: str
    seq: int
    q: Array
    ok: bool
    position: Array
    rotation: Array
    covariance: Array
    source: str
    reason: str
    stamp: float
    has_alternative: bool = False
    alt_position: Array = field(default_factory=lambda: np.zeros(3))
    alt_rotation: Array = field(default_factory=lambda: np.eye(3))
    noise_sigmas: Array = field(default_factory=lambda: np.zeros(3))
    SPECS: ClassVar[dict[str, Spec]] = {
        "run_id": _RUN,
        "seq": _SEQ,
        "q": _Q,
        "ok": Spec("bool"),
        "position": Spec("array", (3,), -100.0, 100.0),
        "rotation": Spec("array", (3, 3), -1.0 - 1e-6, 1.0 + 1e-6),
        "covariance": Spec("array", (6, 6), -1e6, 1e6),
        "source": Spec("str", choices=("geometric", "vision")),
        "reason": Spec("str"),
        "stamp": _STAMP,
        "has_alternative": Spec("bool"),
        "alt_position": Spec("array", (3,), -100.0, 100.0),
        "alt_rotation": Spec("array", (3, 3), -1.0 - 1e-6, 1.0 + 1e-6),
        "noise_sigmas": Spec("array", (3,), 0.0, 10.0),
    }

    @classmethod
    def of(cls, run_id: str, seq: int, q: Array, obs: Observation, source: str, stamp: float) -> HandObservation:
        """The message of an observation (its first IPPE alternative and its declared noise model too)."""
        alt = obs.alternatives[0] if obs.alternatives else None
        return cls(
            run_id, seq, q, True, obs.position, obs.rotation, obs.covariance, source, "", stamp,
            alt is not None,
            alt[0] if alt is not None else np.zeros(3),
            alt[1] if alt is not None else np.eye(3),
            np.array(obs.noise_sigmas or (0.0, 0.0, 0.0)),
        )  # fmt: skip

    @property
    def declared_noise(self) -> tuple[float, float, float] | None:
        """The observation's :attr:`common.observation.Observation.noise_sigmas`."""
        if not np.any(self.noise_sigmas):
            return None
        sp, sa, sb = (float(v) for v in self.noise_sigmas)
        return (sp, sa, sb)

    def validate(self) -> None:
        if self.seq < 1:
            raise MessageError("HandObservation: seq must be >= 1")
        if np.any(self.noise_sigmas) and not np.all(self.noise_sigmas > 0):
            raise MessageError("HandObservation: noise_sigmas must be all zero or all positive")
        if self.ok:
            for rot in (self.rotation, self.alt_rotation) if self.has_alternative else (self.rotation,):
                if np.abs(rot.T @ rot - np.eye(3)).max() > 1e-6 or np.linalg.det(rot) < 0:
                    raise MessageError("HandObservation: rotation is not a rotation matrix")
            cov = self.covariance
            if np.abs(cov - cov.T).max() > 1e-9 * max(1.0, np.abs(cov).max()):
                raise MessageError("HandObservation: covariance is not symmetric")
            try:  # a Cholesky factor exists exactly when the matrix is positive definite (cheaper than eigvalsh)
                np.linalg.cholesky(0.5 * (cov + cov.T))
            except np.linalg.LinAlgError:
                raise MessageError("HandObservation: covariance is not positive definite") from None


@dataclass(frozen=True, eq=False)
class Estimate(Message):
    """Estimator -> planner: the state after sample ``seq`` (the joints ``q`` it was taken at)."""

    run_id: str
    seq: int
    q: Array
    x: Array
    P: Array
    n_updates: int
    n_rejected: int
    last_accepted: bool
    last_reason: str
    stamp: float
    # What the planner must add to P to plan from the covariance the next update starts from (the
    # estimator's own process noise, diagonal), the last sample's status, and the latest detected change:
    # the sample that detected it, the first sample it explains, the re-opened parameter group.
    process_noise: Array = field(default_factory=lambda: np.zeros(28))
    last_status: str = "initial"
    n_changes: int = 0
    change_seq: int = 0
    change_onset: int = 0
    change_group: str = ""
    SPECS: ClassVar[dict[str, Spec]] = {
        "run_id": _RUN,
        "seq": _SEQ,
        "q": _Q,
        "x": Spec("array", (ANY,), -100.0, 100.0),
        "P": Spec("f8", (ANY, ANY), -1e6, 1e6),
        "n_updates": _SEQ,
        "n_rejected": _SEQ,
        "last_accepted": Spec("bool"),
        "last_reason": Spec("str"),
        "stamp": _STAMP,
        "process_noise": Spec("array", (ANY,), 0.0, 1e-2),
        "last_status": Spec("str", choices=STATUSES),
        "n_changes": _SEQ,
        "change_seq": _SEQ,
        "change_onset": _SEQ,
        "change_group": Spec("str"),
    }

    def validate(self) -> None:
        n = self.x.size
        sizes = (dh.state_size(self.q.size), dh.state_size(self.q.size, camera=True))
        if n not in sizes or self.P.shape != (n, n) or self.process_noise.shape != (n,):
            raise MessageError(
                f"Estimate: {self.q.size} joints, {n} parameters, P {self.P.shape} and process noise "
                f"{self.process_noise.shape} do not fit together ({dh.PARAMS_PER_LINK} DH parameters per joint, "
                f"{dh.CAMERA_PARAMS} more for a camera's pose)"
            )
        if np.abs(self.P - self.P.T).max() > 1e-9 * max(1.0, np.abs(self.P).max()):
            raise MessageError("Estimate: P is not symmetric")
        if self.n_updates + self.n_rejected > self.seq:
            raise MessageError("Estimate: more updates than samples")
        if self.last_accepted != (self.last_status in ("accepted", "initial")):
            raise MessageError("Estimate: last_accepted and last_status disagree")
        if self.change_onset > self.change_seq or self.change_seq > self.seq or self.n_changes > self.seq:
            raise MessageError("Estimate: the change is not inside the run so far")
        if (self.n_changes == 0) != (self.change_seq == 0):
            raise MessageError("Estimate: a change sample without changes, or changes without one")


@dataclass(frozen=True, eq=False)
class History(Message):
    """The run's samples as the estimator applied them: per sample seq, joints, accepted, reason, status."""

    run_id: str
    seqs: list[int]
    qs: list[list[float]]
    accepted: list[bool]
    reasons: list[str]
    statuses: list[str] = field(default_factory=list)
    SPECS: ClassVar[dict[str, Spec]] = {
        "run_id": _RUN,
        "seqs": Spec("list"),
        "qs": Spec("list"),
        "accepted": Spec("list"),
        "reasons": Spec("list"),
        "statuses": Spec("list"),
    }

    @classmethod
    def decode(cls, payload: bytes | bytearray | memoryview) -> History:
        data = parse_json(payload)
        if data.get("type") != cls.__name__:
            raise MessageError(f"expected a History message, got type {_short(data.get('type'))}")
        _check_version(data)
        if set(data) != {"type", "v", "run_id", "seqs", "qs", "accepted", "reasons", "statuses"}:
            raise MessageError("History: wrong fields")
        run_id = _check("run_id", _RUN, data["run_id"])
        seqs, qs, acc, reasons, statuses = (data[k] for k in ("seqs", "qs", "accepted", "reasons", "statuses"))
        if not all(isinstance(v, list) for v in (seqs, qs, acc, reasons, statuses)):
            raise MessageError("History: seqs, qs, accepted, reasons and statuses must be lists")
        if not (len(seqs) == len(qs) == len(acc) == len(reasons) == len(statuses)) or len(seqs) > 100_000:
            raise MessageError("History: lists of different lengths or too long")
        status_spec = Spec("str", choices=STATUSES)
        joints = [_check("qs", _Q, q).tolist() for q in qs]
        if len({len(q) for q in joints}) > 1:
            raise MessageError("History: joint vectors of different lengths (one arm has one number of joints)")
        return cls(
            run_id,
            [_check("seqs", _SEQ, s) for s in seqs],
            joints,
            [_check("accepted", Spec("bool"), a) for a in acc],
            [_check("reasons", Spec("str"), r) for r in reasons],
            [_check("statuses", status_spec, v) for v in statuses],
        )


@dataclass(frozen=True, eq=False)
class CameraFrame:
    """Simulator -> vision: an RGB image with the camera pose (root frame) and pinhole intrinsics.

    ``eye`` says which eye took it; ``both``: ``pixels`` / ``camera_pose`` are the right eye's and
    ``left_pixels`` / ``left_pose`` the left eye's, taken at the same instant (the body after the header
    holds the right image, then the left).
    """

    run_id: str
    seq: int
    q: Array
    camera_pose: Array  # (4, 4) camera -> root, OpenCV camera axes (x right, y down, z forward)
    intrinsics: Array  # fx, fy, cx, cy in pixels
    pixels: NDArray[np.uint8]  # (height, width, 3)
    stamp: float
    eye: str = "right"
    left_pose: Array = field(default_factory=lambda: np.eye(4))
    left_pixels: NDArray[np.uint8] | None = None

    def __post_init__(self) -> None:
        if (self.eye == "both") != (self.left_pixels is not None):
            raise MessageError("CameraFrame: a left image exactly when both eyes took the frame")
        if self.left_pixels is not None and self.left_pixels.shape != self.pixels.shape:
            raise MessageError("CameraFrame: the two eyes' images differ in size")

    def views(self) -> list[tuple[str, Array, NDArray[np.uint8]]]:
        """``(eye, camera pose, pixels)`` of each image, the right first."""
        if self.left_pixels is None:
            return [(self.eye, self.camera_pose, self.pixels)]
        return [("right", self.camera_pose, self.pixels), ("left", self.left_pose, self.left_pixels)]

    _HEADER: ClassVar[dict[str, Spec]] = {
        "run_id": _RUN,
        "seq": _SEQ,
        "q": _Q,
        "camera_pose": Spec("array", (4, 4), -100.0, 100.0),
        "intrinsics": Spec("array", (4,), 0.0, 1e5),
        "width": Spec("int", lo=1, hi=8192),
        "height": Spec("int", lo=1, hi=8192),
        "encoding": Spec("str", choices=("rgb8",)),
        "stamp": _STAMP,
        "eye": Spec("str", choices=VIEWS),
        "left_pose": Spec("array", (4, 4), -100.0, 100.0),
    }

    def encode(self) -> bytes:
        h, w = self.pixels.shape[:2]
        header = {
            "type": "CameraFrame",
            "v": SCHEMA_VERSION,
            "run_id": self.run_id,
            "seq": self.seq,
            "q": self.q.tolist(),
            "camera_pose": self.camera_pose.tolist(),
            "intrinsics": self.intrinsics.tolist(),
            "width": w,
            "height": h,
            "encoding": "rgb8",
            "stamp": self.stamp,
            "eye": self.eye,
            "left_pose": self.left_pose.tolist(),
        }
        head = json.dumps(header, separators=(",", ":"), allow_nan=False).encode()
        body = np.ascontiguousarray(self.pixels).tobytes()
        if self.left_pixels is not None:
            body += np.ascontiguousarray(self.left_pixels).tobytes()
        return _FRAME_MAGIC + struct.pack(">I", len(head)) + head + body

    @classmethod
    def decode(cls, payload: bytes | bytearray | memoryview) -> CameraFrame:
        raw = memoryview(payload).cast("B")
        if len(raw) > MAX_FRAME_BYTES:
            raise MessageError(f"frame of {len(raw)} bytes exceeds the {MAX_FRAME_BYTES}-byte limit")
        if len(raw) < 8 or bytes(raw[:4]) != _FRAME_MAGIC:
            raise MessageError("not a camera frame (bad magic)")
        (n_head,) = struct.unpack(">I", raw[4:8])
        if n_head > 65536 or 8 + n_head > len(raw):
            raise MessageError("camera frame header length is out of range")
        data = parse_json(raw[8 : 8 + n_head])
        if data.get("type") != "CameraFrame":
            raise MessageError(f"expected a CameraFrame, got type {_short(data.get('type'))}")
        _check_version(data)
        if set(data) - {"type", "v"} != set(cls._HEADER):
            raise MessageError("CameraFrame: wrong header fields")
        v = {k: _check(k, s, data[k]) for k, s in cls._HEADER.items()}
        shape = (v["height"], v["width"], 3)
        n_pix = v["width"] * v["height"] * 3
        n_views = 2 if v["eye"] == "both" else 1
        body = raw[8 + n_head :]
        if len(body) != n_views * n_pix:
            raise MessageError(f"CameraFrame: {len(body)} pixel bytes, expected {n_views * n_pix}")
        pixels = np.frombuffer(body[:n_pix], dtype=np.uint8).reshape(shape).copy()
        left = np.frombuffer(body[n_pix:], dtype=np.uint8).reshape(shape).copy() if n_views == 2 else None
        return cls(
            v["run_id"], v["seq"], v["q"], v["camera_pose"], v["intrinsics"], pixels, v["stamp"],
            v["eye"], v["left_pose"], left,
        )  # fmt: skip


MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.__name__: cls for cls in (JointTarget, JointState, HandObservation, Estimate, History)
}


def decode_any(payload: bytes | bytearray | memoryview) -> Message | CameraFrame:
    """Decode a payload of any bodyschema type (what a recorder or replayer sees)."""
    raw = bytes(payload)
    if raw[:4] == _FRAME_MAGIC:
        return CameraFrame.decode(raw)
    kind = parse_json(raw).get("type")
    if not isinstance(kind, str) or kind not in MESSAGE_TYPES:
        raise MessageError(f"unknown message type {_short(kind)}")
    return MESSAGE_TYPES[kind].decode(raw)
