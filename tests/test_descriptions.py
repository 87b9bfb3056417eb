"""Robot descriptions as data: each preset's DH form is its URDF's kinematics, the identifiable count is
what the chain's geometry allows, bad descriptions are refused in one line, and a preset calibrates."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import yaml

from bodyschema.calibration import RunConfig, calibrate
from common import dh, robots
from common.description import PRESET_DIR, load_description, preset_names
from common.identifiability import parameter_rank
from common.urdf_chain import ChainSpec, UrdfChain
from components.planner.core import PlannerConfig


@pytest.mark.parametrize("name", preset_names())
def test_each_presets_dh_form_is_its_urdf(name: str) -> None:
    d = load_description(name)
    chain = ChainSpec.of(d).chain(d["urdf"])
    model = robots.get_model(name)
    assert model.joint_names == chain.joint_names and model.n_joints == chain.n_joints
    q = model.random_joints(np.random.default_rng(5), 500)  # not the configurations the derivation checked
    ours, theirs = dh.forward_kinematics(q, model.x, model.base, model.tool, model.kinds), chain.fk(q)
    assert np.abs(ours - theirs).max() < 1e-9
    # The same transform in the standard form: a parallel-axis link's d and beta are both 0 at the nominal.
    assert np.abs(dh.forward_kinematics(q, model.x, model.base, model.tool) - theirs).max() < 1e-9


def test_the_left_hands_observed_frame_is_the_right_hands_mirror_image() -> None:
    # The description's tool turns the left hand frame back by Rx(180): what the left arm observes is then the
    # mirror image (through the root's y = 0 plane) of what the right arm observes at the same joints, so the
    # thesis's root-frame noise (Table 4.3) means the same on both arms; its markers stay where they were
    # given on the tip link (the tool moves the frame, not the hand).
    d = load_description("icub-left")
    left = ChainSpec.of(d).chain(d["urdf"])
    bare = UrdfChain(d["urdf"], d["base_link"], d["tip_link"], d["hold"])
    right = UrdfChain(d["urdf"], "root_link", "r_hand_dh_frame", d["hold"])
    q = np.random.default_rng(11).uniform(
        np.maximum(left.lower, right.lower), np.minimum(left.upper, right.upper), (40, 7)
    )
    m = np.diag([1.0, -1.0, 1.0])
    t_left, t_right, t_bare = left.fk(q), right.fk(q), bare.fk(q)
    assert np.abs(t_left[:, :3, :3] - m @ t_right[:, :3, :3] @ m).max() < 1e-4  # the URDF's meshes: 5e-6
    assert np.abs(t_left[:, :3, 3] - t_right[:, :3, 3] @ m).max() < 1e-5
    assert np.abs(t_bare[:, :3, :3] - m @ t_right[:, :3, :3] @ m).max() > 1.0  # without the tool: turned
    raw = yaml.safe_load((PRESET_DIR / "icub-left.yaml").read_text())["markers"]["poses"]
    for mid, t in d["markers"].markers.items():
        on_tip = d["tool"] @ t
        np.testing.assert_allclose(on_tip[:3, 3], raw[mid]["position"], atol=1e-12)
        np.testing.assert_allclose(on_tip[:3, 2], raw[mid]["normal"], atol=1e-12)
        placed_bare, placed = t_bare[0] @ on_tip, t_left[0] @ t
        np.testing.assert_allclose(placed, placed_bare, atol=1e-12)


def test_a_description_tool_is_checked(tmp_path: Path) -> None:
    urdf = load_description("panda")["urdf"]
    bad = tmp_path / "arm.yaml"
    head = f"urdf: {urdf}\nbase_link: panda_link0\ntip_link: panda_link8\n"
    for tool, message in (
        ("[1, 2]", "tool must be a mapping"),
        ("{xyz: [0, 0]}", "tool xyz must be 3 finite numbers"),
        ("{rpy: [0, 0, .nan]}", "tool rpy must be 3 finite numbers"),
        ("{xyz: [0, 0, 9]}", "within 2 m"),
        ("{offset: 1}", "tool must be a mapping"),
    ):
        bad.write_text(head + f"tool: {tool}\n")
        with pytest.raises(ValueError, match=message):
            load_description(str(bad))
    bad.write_text(head + "tool: {xyz: [0, 0, 0.1]}\n")
    moved = UrdfChain(urdf, "panda_link0", "panda_link8", (), load_description(str(bad))["tool"])
    q = np.zeros((1, 7))
    np.testing.assert_allclose(
        moved.fk(q)[0][:3, 3], (UrdfChain(urdf, "panda_link0", "panda_link8").fk(q)[0] @ [0, 0, 0.1, 1])[:3]
    )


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


def test_icub_right_names_the_icub_urdf_arm_on_every_command_line() -> None:
    from bodyschema.cli import build_parser
    from bodyschema.commands.calibrate import _configs
    from components.planner.node import build_parser as planner_parser

    assert robots.canonical_robot("icub-right") == "urdf" and robots.canonical_robot("panda") == "panda"
    alias, model = robots.get_model("icub-right"), robots.get_model("urdf")
    assert alias.name == "urdf" and np.array_equal(alias.x, model.x) and np.array_equal(alias.base, model.base)
    args = build_parser().parse_args(["calibrate", "--robot", "icub-right", "--setting", "graphical"])
    run, _ = _configs(args, "al")
    assert run.robot == "urdf"
    for command in (["up", "--robot", "icub-right"], ["view", "--robot", "icub-right", "--save", "x.rrd"]):
        assert build_parser().parse_args(command).robot == "urdf"
    assert planner_parser().parse_args(["--robot", "icub-right"]).robot == "urdf"
