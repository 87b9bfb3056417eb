"""Robot descriptions as data: each preset's DH form is its URDF's kinematics, the identifiable count is
what the chain's geometry allows, bad descriptions are refused in one line, and a preset calibrates."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bodyschema.calibration import RunConfig, calibrate
from common import dh, robots
from common.description import load_description, preset_names
from common.identifiability import parameter_rank
from common.urdf_chain import UrdfChain
from components.planner.core import PlannerConfig


@pytest.mark.parametrize("name", preset_names())
def test_each_presets_dh_form_is_its_urdf(name: str) -> None:
    d = load_description(name)
    chain = UrdfChain(d["urdf"], d["base_link"], d["tip_link"], d["hold"])
    model = robots.get_model(name)
    assert model.joint_names == chain.joint_names and model.n_joints == chain.n_joints
    q = model.random_joints(np.random.default_rng(5), 500)  # not the configurations the derivation checked
    ours, theirs = dh.forward_kinematics(q, model.x, model.base, model.tool), chain.fk(q)
    assert np.abs(ours - theirs).max() < 1e-9


def test_parallel_axes_leave_their_offsets_unidentifiable() -> None:
    assert parameter_rank(robots.get_model("panda")).unidentifiable == ()
    ur5 = parameter_rank(robots.get_model("ur5"))  # shoulder lift, elbow and wrist 1 are parallel
    assert (ur5.n_params, ur5.rank) == (24, 22) and ur5.unidentifiable == ("d1", "d2")


def test_a_description_file_is_read_and_bad_ones_refused(tmp_path: Path) -> None:
    urdf = load_description("panda")["urdf"]
    good = tmp_path / "arm.yaml"
    good.write_text(f"urdf: {urdf}\nbase_link: panda_link0\ntip_link: panda_link8\n")
    model = robots.get_model(str(good))
    assert model.name == "arm" and model.n_joints == 7
    bad = tmp_path / "bad.yaml"
    for text, message in (
        ("urdf: x.urdf\nbase_link: a\ntip_link: b\n", "not found"),
        ("urdf: a\nbase: b\n", "unknown keys"),
        ("- a list\n", "a mapping"),
        ("urdf: [1\n", "cannot read"),
    ):
        bad.write_text(text)
        with pytest.raises(ValueError, match=message):
            load_description(str(bad))
    for base, tip, message in (
        ("panda_link0", "nowhere", "'nowhere' is not in"),
        ("panda_link8", "panda_link0", "does not hang below"),
        ("panda_link0", "panda_leftfinger", "only revolute"),
    ):
        with pytest.raises(ValueError, match=message):
            UrdfChain(urdf, base, tip)
    with pytest.raises(ValueError, match="unknown robot model"):
        robots.get_model("no-such-arm")


def test_a_preset_calibrates_in_the_geometric_setting() -> None:
    run = calibrate(RunConfig(robot="panda", samples=40, seed=3), PlannerConfig(method="al"), 0)
    first, last = run.rows[0], run.rows[-1]
    assert first["pos_err_mm"] > 50.0 and last["pos_err_mm"] < 5.0 and last["ori_err_deg"] < 2.0
