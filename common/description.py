"""Robot descriptions as data: a URDF, the links the chain runs between, the joints held still.

A description is a small YAML file (the presets are in ``common/data/robots/``; ``--robot FILE.yaml`` reads
any other)::

    name: panda
    urdf: example-robot-data:panda_description/urdf/panda.urdf   # or a path, relative to the YAML file
    base_link: panda_link0        # the frame the calibration measures in
    tip_link: panda_hand_tcp      # the observed frame
    hold: []                      # joints on the path kept at zero (an iCub's torso)

Its kinematic model is the chain's exact standard-DH form (:func:`common.urdf_chain.dh_from_chain`) as a
:class:`common.robots.RobotModel`: the nominal parameters a robot of this description believes. The
iCub's right arm keeps its thesis presets (``thesis``, ``urdf``) so that its results stay comparable.
"""

from __future__ import annotations

from functools import cache
from pathlib import Path
from typing import Any

import yaml

from common.robots import RobotModel

PRESET_DIR = Path(__file__).with_name("data") / "robots"
ERD_PREFIX = "example-robot-data:"
KEYS = {"name", "urdf", "base_link", "tip_link", "hold"}


def preset_names() -> list[str]:
    """The descriptions shipped with bodyschema."""
    return sorted(p.stem for p in PRESET_DIR.glob("*.yaml"))


def _resolve_urdf(value: str, relative_to: Path) -> Path:
    if value.startswith(ERD_PREFIX):
        from common.urdf_dh import example_robot_data_file

        try:
            return example_robot_data_file("cmeel.prefix/share/example-robot-data/robots/" + value[len(ERD_PREFIX) :])
        except FileNotFoundError as exc:
            raise ValueError(f"URDF {value!r}: {exc}") from None
    else:
        path = Path(value) if Path(value).is_absolute() else relative_to / value
    if not path.is_file():
        raise ValueError(f"URDF {value!r} not found ({path})")
    return path


def load_description(source: str) -> dict[str, Any]:
    """A preset's name or a YAML file, read and checked; the URDF path resolved."""
    path = PRESET_DIR / f"{source}.yaml" if source in preset_names() else Path(source)
    if not path.is_file():
        raise ValueError(f"unknown robot {source!r}: not a preset ({', '.join(preset_names())}) nor a YAML file")
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise ValueError(f"cannot read the robot description {path}: {str(exc).splitlines()[0]}") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: a robot description is a mapping of {sorted(KEYS)}")
    unknown = set(data) - KEYS
    missing = {"urdf", "base_link", "tip_link"} - set(data)
    if unknown or missing:
        raise ValueError(f"{path}: " + (f"unknown keys {sorted(unknown)}" if unknown else f"missing {sorted(missing)}"))
    for key in ("urdf", "base_link", "tip_link"):
        if not isinstance(data[key], str) or not data[key]:
            raise ValueError(f"{path}: {key} must be a non-empty string")
    hold = data.get("hold") or []
    if not isinstance(hold, list) or not all(isinstance(h, str) for h in hold):
        raise ValueError(f"{path}: hold must be a list of joint names")
    return {
        "name": str(data.get("name") or path.stem),
        "urdf": _resolve_urdf(data["urdf"], path.parent),
        "base_link": data["base_link"],
        "tip_link": data["tip_link"],
        "hold": tuple(hold),
    }


@cache
def described_model(source: str) -> RobotModel:
    """The nominal DH model of a description (a preset's name or a YAML file)."""
    from common.urdf_chain import UrdfChain, dh_from_chain

    d = load_description(source)
    chain = UrdfChain(d["urdf"], d["base_link"], d["tip_link"], d["hold"])
    form = dh_from_chain(chain)
    return RobotModel(
        d["name"], form.base, chain.lower, chain.upper, joint_names=chain.joint_names, tool=form.tool, x=form.x
    )
