"""Robot descriptions as data: each preset's DH form is its URDF's kinematics, the identifiable count is
what the chain's geometry allows, bad descriptions are refused in one line, and a preset calibrates."""

from __future__ import annotations

import dataclasses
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
    ours, theirs = dh.forward_kinematics(q, model.x, model.base, model.tool, model.kinds), chain.fk(q)
    assert np.abs(ours - theirs).max() < 1e-9
    # The same transform in the standard form: a parallel-axis link's d and beta are both 0 at the nominal.
    assert np.abs(dh.forward_kinematics(q, model.x, model.base, model.tool) - theirs).max() < 1e-9


def test_parallel_axes_take_hayatis_form_and_every_parameter_is_identifiable() -> None:
    assert parameter_rank(robots.get_model("panda")).unidentifiable == ()
    ur5 = robots.get_model("ur5")  # shoulder lift, elbow and wrist 1 are parallel
    assert list(ur5.kinds) == [dh.STANDARD, dh.HAYATI, dh.HAYATI, dh.STANDARD, dh.STANDARD, dh.STANDARD]
    rank = parameter_rank(ur5)
    assert (rank.n_params, rank.rank) == (24, 24) and rank.unidentifiable == ()
    # In the standard form only the d's sum moves the chain there: two of them are not identifiable.
    standard = parameter_rank(dataclasses.replace(ur5, kinds=None))
    assert standard.rank == 22 and standard.unidentifiable == ("d1", "d2")


def test_a_worn_parallel_axis_is_a_small_hayati_beta_not_a_far_common_normal() -> None:
    from common.truth import Wear
    from components.simulator.arm_scene import described_truth

    for name in ("ur5", "so-arm"):
        nominal, worn = robots.get_model(name), described_truth(name, Wear(1))
        assert worn.camera and worn.x.size == nominal.n_params + 6  # seen through the camera: its error last
        assert np.abs(worn.x[: nominal.n_params] - nominal.x).max() < 0.05  # the wear is 2 mm / 1 deg an origin
        np.testing.assert_array_equal(worn.kinds, nominal.kinds)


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


def test_the_ur5s_dh_form_has_its_published_lengths() -> None:
    # Universal Robots' DH table of the UR5: a2 = -0.425, a3 = -0.39225, d4 = 0.10915, d5 = 0.09465,
    # d6 = 0.0823 (d1 = 0.089159 is where frame 0 sits on the first axis: the base transform holds it).
    table = robots.state_to_table(robots.get_model("ur5").x)
    np.testing.assert_allclose(np.abs(table[:, 0]), [0.0, 425.0, 392.25, 0.0, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(np.abs(table[:, 1]), [0.0, 0.0, 0.0, 109.15, 94.65, 82.3], atol=1e-6)
    np.testing.assert_allclose(np.abs(table[:, 2]), [90.0, 0.0, 0.0, 90.0, 90.0, 0.0], atol=1e-6)
    assert robots.get_model("ur5").base[2, 3] == pytest.approx(0.089159, abs=1e-9)


def test_the_robots_command_names_each_presets_hayati_links(capsys: pytest.CaptureFixture[str]) -> None:
    from bodyschema.cli import main

    assert main(["robots", "ur5"]) == 0
    out = capsys.readouterr().out
    assert "| ur5 | 6 | 24 | 1, 2 | 24 | - |" in out
    # With its camera's pose: two of its six fold into link 0 (a turn about its axis, a shift along it).
    assert "| ur5 + camera | 6 | 30 | 1, 2 | 28 |" in out
