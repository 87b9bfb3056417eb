"""Record a run's messages to MCAP and replay one component against them.

Every payload is stored exactly as it crossed the wire, on a channel named by its key expression: the JSON
messages with ``message_encoding="json"`` and a JSON Schema (so Foxglove shows their fields), camera frames
as their raw binary payload (header + pixels) with ``message_encoding="bodyschema-frame"`` and, beside
them, as PNG images with Foxglove's ``CompressedImage`` schema on ``<frame key>/<eye>`` (Foxglove's Image
panel shows those). The run's
settings go into an MCAP metadata record, so a replay can rebuild the component that produced them.
"""

from __future__ import annotations

import collections
import json
import queue
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from common.camera import FIXED
from common.keys import Keys
from common.messages import (
    MESSAGE_TYPES,
    CameraFrame,
    Estimate,
    HandObservation,
    JointTarget,
    Message,
    MessageError,
    decode_any,
    parse_json,
)

SETTINGS_METADATA = "bodyschema.settings"
_FRAME_ENCODING = "bodyschema-frame"
# Foxglove's CompressedImage as a JSON Schema (its published schema, written out here): each camera frame is
# also recorded as PNG image(s) on ``<frame key>/<eye>``, which Foxglove's Image panel displays. Those
# channels are derived (the frame's own payload is the record); reading a recording leaves them out.
FOXGLOVE_COMPRESSED_IMAGE = {
    "title": "foxglove.CompressedImage",
    "description": "A compressed image",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "title": "time",
            "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0}},
        },
        "frame_id": {"type": "string"},
        "data": {"type": "string", "contentEncoding": "base64"},
        "format": {"type": "string"},
    },
}


def json_schema(cls: type[Message]) -> dict[str, Any]:
    """A JSON Schema for one message type, from its field specs."""
    props: dict[str, Any] = {"type": {"const": cls.__name__}, "v": {"type": "integer"}}
    for f in fields(cls):
        spec = cls.SPECS[f.name]
        if spec.kind == "array":
            item: dict[str, Any] = {"type": "number"}
            for n in reversed(spec.shape):
                item = {"type": "array", "items": item, "minItems": n, "maxItems": n}
            props[f.name] = item
        elif spec.kind == "f8":
            props[f.name] = {"type": "string", "contentEncoding": "base64", "description": f"float64 {spec.shape}"}
        elif spec.kind == "list":
            props[f.name] = {"type": "array"}
        else:
            props[f.name] = {
                "type": {"str": "string", "int": "integer", "float": "number", "bool": "boolean"}[spec.kind]
            }
    return {"title": f"bodyschema.{cls.__name__}", "type": "object", "properties": props, "required": list(props)}


class McapRecorder:
    """Writes (key, payload) pairs to an MCAP file; one channel per key, one schema per message type."""

    def __init__(self, path: Path, settings: dict[str, Any] | None = None) -> None:
        from mcap.writer import Writer

        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self.fh = path.open("wb")
        self.writer = Writer(self.fh)
        self.writer.start(profile="", library="bodyschema")
        self.schemas: dict[str, int] = {}
        self.channels: dict[tuple[str, str], int] = {}
        self.count = 0  # wire messages
        self.images = 0  # PNG images derived from the frames
        if settings:
            self.writer.add_metadata(SETTINGS_METADATA, {k: json.dumps(v) for k, v in settings.items()})

    def _channel(self, key: str, payload: bytes) -> int:
        if payload[:4] == b"BSFR":
            kind, encoding, schema = "CameraFrame", _FRAME_ENCODING, b""
        else:
            try:
                kind = str(parse_json(payload).get("type"))
            except MessageError:
                kind = "unknown"
            encoding = "json"
            cls = MESSAGE_TYPES.get(kind)
            schema = json.dumps(json_schema(cls)).encode() if cls else b""
        if kind not in self.schemas:
            self.schemas[kind] = self.writer.register_schema(
                name=f"bodyschema.{kind}", encoding="jsonschema" if schema else "", data=schema
            )
        ch = (key, kind)
        if ch not in self.channels:
            self.channels[ch] = self.writer.register_channel(
                topic=key, message_encoding=encoding, schema_id=self.schemas[kind]
            )
        return self.channels[ch]

    def write(self, key: str, payload: bytes, stamp_ns: int | None = None) -> None:
        t = time.time_ns() if stamp_ns is None else stamp_ns
        self.writer.add_message(
            self._channel(key, payload), log_time=t, data=payload, publish_time=t, sequence=self.count
        )
        self.count += 1
        if payload[:4] == b"BSFR":
            self._write_images(key, payload, t)

    def _write_images(self, key: str, payload: bytes, t: int) -> None:
        import base64

        import cv2

        try:
            frame = CameraFrame.decode(payload)
        except MessageError:
            return  # recorded as it came; there is no image to show
        if "foxglove.CompressedImage" not in self.schemas:
            data = json.dumps(FOXGLOVE_COMPRESSED_IMAGE).encode()
            self.schemas["foxglove.CompressedImage"] = self.writer.register_schema(
                name="foxglove.CompressedImage", encoding="jsonschema", data=data
            )
        sec, nsec = divmod(round(frame.stamp * 1e9), 1_000_000_000)
        for eye, _pose, pixels in frame.views():
            topic = f"{key}/{eye}"
            if (topic, "image") not in self.channels:
                self.channels[(topic, "image")] = self.writer.register_channel(
                    topic=topic, message_encoding="json", schema_id=self.schemas["foxglove.CompressedImage"]
                )
            ok, png = cv2.imencode(".png", cv2.cvtColor(pixels, cv2.COLOR_RGB2BGR))
            if not ok:
                continue
            body = {
                "timestamp": {"sec": max(sec, 0), "nsec": nsec},
                "frame_id": f"{eye}_eye",
                "data": base64.b64encode(png.tobytes()).decode(),
                "format": "png",
            }
            self.writer.add_message(
                self.channels[(topic, "image")], log_time=t, data=json.dumps(body).encode(), publish_time=t
            )
            self.images += 1

    def close(self) -> None:
        self.writer.finish()
        self.fh.close()


class Tap:
    """Subscribes to every key of a prefix and hands each (key, payload, arrival ns) to ``handle`` on a
    thread of its own, in arrival order: a slow consumer never stalls the session's callbacks."""

    def __init__(self, session: Any, prefix: str, handle: Any) -> None:
        self.handle = handle
        self.items: queue.Queue[tuple[str, bytes, int] | None] = queue.Queue()
        self.counts: collections.Counter[str] = collections.Counter()  # messages taken in, per key
        self.thread = threading.Thread(target=self._drain, daemon=True)
        self.thread.start()
        self.sub = session.declare_subscriber(Keys(prefix).everything, self._on_sample)

    def _on_sample(self, sample: Any) -> None:
        key = str(sample.key_expr)
        self.items.put((key, bytes(sample.payload.to_bytes()), time.time_ns()))
        self.counts[key] += 1

    def _drain(self) -> None:
        while (item := self.items.get()) is not None:
            self.handle(*item)

    def close(self) -> None:
        """Stop taking in; returns once everything taken in has been handled."""
        self.sub.undeclare()
        self.items.put(None)
        self.thread.join()


class LiveRecorder(Tap):
    """Records what arrives under a prefix (writes happen on the tap's thread)."""

    def __init__(self, session: Any, prefix: str, path: Path, settings: dict[str, Any] | None = None) -> None:
        self.recorder = McapRecorder(path, settings)
        super().__init__(session, prefix, self.recorder.write)

    def close(self) -> int:  # type: ignore[override]
        super().close()
        self.recorder.close()
        return self.recorder.count


@dataclass
class Recording:
    messages: list[tuple[str, bytes]]
    settings: dict[str, Any]


def read_recording(path: Path) -> Recording:
    """Every message (key, payload) in log order, and the recorded settings."""
    from mcap.reader import make_reader

    try:
        with path.open("rb") as fh:
            reader = make_reader(fh)
            settings: dict[str, Any] = {}
            for meta in reader.iter_metadata():
                if meta.name == SETTINGS_METADATA:
                    settings = {k: json.loads(v) for k, v in meta.metadata.items()}
            fh.seek(0)
            reader = make_reader(fh)
            messages = [
                (ch.topic, bytes(msg.data))
                for schema, ch, msg in reader.iter_messages(log_time_order=True)
                if schema is None or not schema.name.startswith("foxglove.")  # derived images
            ]
    except OSError as exc:
        raise ValueError(f"cannot read {path}: {exc.strerror}") from None
    except Exception as exc:  # the mcap package raises its own types for a truncated or foreign file
        raise ValueError(f"{path} is not a readable MCAP file: {exc}") from None
    return Recording(messages, settings)


def inferred_settings(rec: Recording) -> dict[str, Any]:
    """What the messages themselves tell of the run (for a recording made by ``record``, which knows no
    settings): its run id, its length, and the setting, robot and eyes if it holds camera frames. The
    seed and the planner's settings are not on the wire: give them to ``replay --set``."""
    out: dict[str, Any] = {}
    seqs = []
    for _, payload in rec.messages:
        try:
            msg = decode_any(payload)
        except MessageError:
            continue
        out.setdefault("run_id", msg.run_id)  # type: ignore[union-attr]
        seqs.append(int(msg.seq))  # type: ignore[union-attr]
        if isinstance(msg, CameraFrame) and msg.eye == FIXED:  # which arm it shows is not on the wire
            out.setdefault("setting", "graphical")
        elif isinstance(msg, CameraFrame):
            out.setdefault("setting", "graphical")
            out.setdefault("robot", "urdf")
            out.setdefault("eyes", msg.eye)
    if seqs:
        out["samples"] = max(seqs)
    return out


def replay_settings(rec: Recording, overrides: dict[str, Any]) -> dict[str, Any]:
    """The settings a replay runs with: what the messages tell (:func:`inferred_settings`), the recorded
    settings over them, the user's ``overrides`` over all. A graphical recording of ``up`` without a
    renderer was drawn by SAPIEN's pipeline: before the lit default (session 13) ``up`` recorded the
    renderer only when it was not the default, which was SAPIEN's; it records it always now."""
    inferred = inferred_settings(rec)
    legacy: dict[str, Any] = {}
    if rec.settings and "renderer" not in rec.settings and {**inferred, **rec.settings}.get("setting") == "graphical":
        legacy["renderer"] = "sapien"
    return {**inferred, **legacy, **rec.settings, **overrides}


def _by_key(rec: Recording, key: str) -> Iterator[bytes]:
    return (payload for k, payload in rec.messages if k == key)


@dataclass
class ReplayReport:
    component: str
    inputs: int
    outputs: int
    compared: int
    max_abs_diff: float
    missing: list[int]

    @property
    def empty(self) -> bool:
        """Nothing for this component in the recording (e.g. vision in the geometric setting)."""
        return self.inputs == 0 and self.compared == 0 and not self.missing

    def ok(self, tol: float) -> bool:
        return self.empty or (self.compared > 0 and not self.missing and self.max_abs_diff <= tol)


def replay(rec: Recording, component: str, settings: dict[str, Any], publish: Any = None) -> ReplayReport:
    """Run ``component``'s service on the recorded inputs; compare its outputs with the recorded ones."""
    keys = Keys(settings["prefix"])

    def first_by_seq(payloads: Iterator[bytes], cls: Any) -> dict[int, Any]:
        out: dict[int, Any] = {}
        for p in payloads:
            try:
                msg = cls.decode(p)
            except MessageError:
                continue
            out.setdefault(msg.seq, msg)
        return out

    produced: dict[int, Any] = {}
    n_in = 0
    if component == "estimator":
        from components.estimator.node import EstimatorService

        est_svc = EstimatorService(settings, None)
        produced[0] = Estimate.decode(est_svc.latest)  # the initial estimate, published at start-up
        for p in _by_key(rec, keys.observation):
            n_in += 1
            out, _ = est_svc.handle(HandObservation.decode(p))
            if out is not None:
                msg = Estimate.decode(out)
                produced.setdefault(msg.seq, msg)
                if publish:
                    publish(keys.estimate, out)
        recorded = first_by_seq(_by_key(rec, keys.estimate), Estimate)
        sizes = {r.x.size for r in recorded.values()} - {est_svc.ekf.x.size}
        if sizes:
            raise ValueError(
                f"the recording's estimates hold {sorted(sizes)[0]} parameters, this estimator {est_svc.ekf.x.size}: "
                "replay it with the run's settings (camera_estimate: a fixed camera's pose is six more)"
            )
        diff = [
            max(np.abs(produced[s].x - r.x).max(), np.abs(produced[s].P - r.P).max())
            for s, r in recorded.items()
            if s in produced
        ]
    elif component == "planner":
        from components.planner.node import PlannerService

        plan_svc = PlannerService(settings)
        estimates = first_by_seq(_by_key(rec, keys.estimate), Estimate)
        sizes = {e.x.size for e in estimates.values()} - {plan_svc.model.n_params}
        if sizes:
            raise ValueError(
                f"the recording's estimates hold {sorted(sizes)[0]} parameters, this planner's robot "
                f"{plan_svc.model.n_params}: replay it with the run's settings (camera_estimate: six more)"
            )
        for est in estimates.values():
            n_in += 1
            plan_svc.learn(est)  # the occlusion model (graphical setting) learns from every estimate in turn
            target = plan_svc.decide(est)
            if target is not None:
                produced.setdefault(target.seq, target)
                if publish:
                    publish(keys.target, target.encode())
        recorded = first_by_seq(_by_key(rec, keys.target), JointTarget)
        diff = [np.abs(produced[s].q - r.q).max() for s, r in recorded.items() if s in produced]
    elif component == "simulator":
        from components.simulator.node import SimulatorService

        sim_svc = SimulatorService(settings)
        graphical = sim_svc.graphical is not None
        out_key = keys.frame if graphical else keys.observation
        out_cls: Any = CameraFrame if graphical else HandObservation
        for p in _by_key(rec, keys.target):
            n_in += 1
            outs, _ = sim_svc.handle(JointTarget.decode(p))
            if outs is not None:
                sim_out = out_cls.decode(outs[1])
                produced.setdefault(sim_out.seq, sim_out)
                if publish:
                    publish(keys.joint_state, outs[0])
                    publish(out_key, outs[1])
        recorded = first_by_seq(_by_key(rec, out_key), out_cls)
        if graphical:  # every eye's camera pose, and the pixels as a fraction of full scale
            diff = [
                max(
                    max(np.abs(pose_a - pose_b).max(), np.abs(pix_a.astype(int) - pix_b.astype(int)).max() / 255.0)
                    for (_, pose_a, pix_a), (_, pose_b, pix_b) in zip(produced[s].views(), r.views(), strict=True)
                )
                if len(produced[s].views()) == len(r.views())
                else 1.0
                for s, r in recorded.items()
                if s in produced
            ]
        else:
            diff = [
                max(np.abs(produced[s].position - r.position).max(), np.abs(produced[s].rotation - r.rotation).max())
                for s, r in recorded.items()
                if s in produced
            ]
    elif component == "vision":
        from components.vision.node import VisionService

        vis_svc = VisionService(settings)
        for p in _by_key(rec, keys.frame):
            n_in += 1
            out, _ = vis_svc.handle(CameraFrame.decode(p))
            if out is not None:
                vis_obs = HandObservation.decode(out)
                produced.setdefault(vis_obs.seq, vis_obs)
                if publish:
                    publish(keys.observation, out)
        recorded = first_by_seq(_by_key(rec, keys.observation), HandObservation) if n_in else {}
        diff = [np.abs(produced[s].position - r.position).max() for s, r in recorded.items() if s in produced]
    else:
        raise ValueError(f"unknown component {component!r}")
    missing = sorted(set(recorded) - set(produced))
    return ReplayReport(component, n_in, len(produced), len(diff), float(max(diff, default=0.0)), missing)
