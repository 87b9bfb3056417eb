"""Every component's settings as a typed schema (msgspec), so that a value is parsed one way wherever it
comes from: a YAML or JSON config file, the environment (``BODYSCHEMA_<KEY>``, always text) or a flag.

``"false"``, ``"0"`` and ``false`` are the same boolean; ``"3"`` and ``3`` the same integer; an unknown key, a
value of the wrong type or out of its range is a one-line error naming the setting (see
:func:`common.runtime.load_settings`, which merges the sources and converts them with :func:`typed`).
The change and the wear of the true arm are the simulator's alone: they are fields of its schema only,
so a config file handing them to the estimator or the planner is refused by name.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

import msgspec

from common.camera import DEFAULT_RENDERER

Positive = Annotated[float, msgspec.Meta(gt=0)]
NonNegative = Annotated[float, msgspec.Meta(ge=0)]
Count = Annotated[int, msgspec.Meta(ge=1)]


class CommonSettings(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """What every component takes."""

    mode: Literal["peer", "client", "router"] = "client"
    connect: list[str] = msgspec.field(default_factory=list)
    listen: list[str] = msgspec.field(default_factory=list)
    prefix: str = "bodyschema/icub"
    robot: str = "thesis"
    setting: Literal["geometric", "graphical"] = "geometric"
    seed: Annotated[int, msgspec.Meta(ge=0)] = 0
    run_id: str = "run-0"
    samples: Count = 50
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
    user: str | None = None
    password_file: str | None = None
    eyes: Literal["right", "left", "both"] = "right"  # graphical: which eyes take the picture
    # graphical, an arm with a camera beside it: the state holds the camera's pose error (common.dh)
    camera_estimate: bool = True


class EstimatorSettings(CommonSettings, kw_only=True):
    state_dir: str = "state"
    estimator: Literal["smoother", "ekf"] = "smoother"
    process_var: NonNegative = 1e-7
    ekf_iterations: Count = 5
    residual: Literal["so3", "angle_axis"] = "so3"
    prior: Literal["diagonal", "thesis"] = "diagonal"
    gate_probability: Annotated[float, msgspec.Meta(gt=0, lt=1)] = 0.999
    reanchor_after: Count = 3
    state_every: Count = 10


class PlannerSettings(CommonSettings, kw_only=True):
    method: Literal["random", "al", "ucsal", "ccsal"] = "ucsal"
    gamma: NonNegative | None = None
    delta: Annotated[float, msgspec.Meta(gt=0, le=1)] | None = None
    evals: Annotated[int, msgspec.Meta(ge=10, le=1_000_000)] = 2000
    criterion: Literal["scaled", "trace"] = "scaled"
    penalty_a: NonNegative = 0.0
    penalty_b: NonNegative = 10.0
    prior: Literal["diagonal", "thesis"] = "diagonal"
    retry_s: Positive = 3.0
    exit_when_done: bool = True
    occlusion: bool = True
    occlusion_length: Positive = 0.2
    visibility: Literal["detection", "body", "geometry"] = "detection"
    noise_use: Literal["full", "naive-ekf", "naive-al"] = "full"
    visibility_use: Literal["expected", "weighted"] = "weighted"  # components.planner.core.PlannerConfig
    min_seen: Annotated[float, msgspec.Meta(ge=0, lt=1)] = 0.8  # components.planner.core.PlannerConfig


class SimulatorSettings(CommonSettings, kw_only=True):
    renderer: Literal["lit", "sapien"] = DEFAULT_RENDERER  # graphical: common.camera.RENDERERS (a test holds them)
    # The largest joint move the simulator takes in one sample; unset, any target inside the joint limits
    # (set it to refuse larger jumps).
    max_step_deg: Positive | None = None
    # A change of the true arm (common.changes), checked further by common.changes.change_from_settings.
    change: str | None = None
    change_at: int | None = None
    change_seed: int | None = None
    change_magnitude: float | None = None
    # The wear of the rendered arm (common.truth.run_wear): worn unless off, seeded by wear_seed (else seed).
    wear: bool = True
    wear_seed: Annotated[int, msgspec.Meta(ge=0)] | None = None
    wear_mm: NonNegative = 2.0
    wear_deg: NonNegative = 1.0
    # ... and where a camera beside the arm really is against its description (common.truth.Wear)
    camera_mm: NonNegative = 5.0
    camera_deg: NonNegative = 1.0


class VisionSettings(CommonSettings, kw_only=True):
    pass


NULLS = ("", "none", "null")  # what the environment says for "not set" (an optional setting's None)


def defaults(schema: type[CommonSettings]) -> dict[str, Any]:
    """The schema's defaults as a settings mapping."""
    return msgspec.structs.asdict(schema())


def keys(schema: type[CommonSettings]) -> set[str]:
    """The settings a schema takes."""
    return set(schema.__struct_fields__)


def typed(values: dict[str, Any], schema: type[CommonSettings]) -> dict[str, Any]:
    """``values`` converted to the schema's types (text parsed as numbers and booleans), as a mapping;
    a ``ValueError`` naming the setting on anything it cannot take."""
    try:
        return msgspec.structs.asdict(msgspec.convert(values, schema, strict=False))
    except msgspec.ValidationError as exc:
        text = str(exc)
        if " - at `$." in text:
            what, where = text.split(" - at `$.", 1)
            raise ValueError(f"setting {where.rstrip('`').split('[')[0]!r}: {what[0].lower()}{what[1:]}") from None
        raise ValueError(f"settings: {text[0].lower()}{text[1:]}") from None
