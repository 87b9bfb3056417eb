"""The truth lives in the simulator and the metrics only: what plans or estimates cannot reach it."""

from __future__ import annotations

import ast
import dataclasses
from pathlib import Path

import numpy as np
import pytest

from common import robots, run_start
from common.truth import draw_truth

ROOT = Path(__file__).resolve().parent.parent
COMPONENTS = ("simulator", "vision", "estimator", "planner")


def _imports(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names)
    return names


@pytest.mark.parametrize("component", COMPONENTS)
def test_no_component_imports_another_and_only_the_simulator_the_truth(component: str) -> None:
    bad = []
    for path in sorted((ROOT / "components" / component).glob("*.py")):
        for name in _imports(path):
            other = name.split(".")[1] if name.startswith("components.") and name.count(".") >= 1 else None
            if other is not None and other != component:
                bad.append(f"{path.name}: {name}")
            if name.startswith("common.truth") and component != "simulator":
                bad.append(f"{path.name}: {name}")
    assert not bad, bad


def test_what_the_robot_starts_with_holds_no_truth() -> None:
    start = run_start.draw_start("thesis", 3, 1)
    assert {f.name for f in dataclasses.fields(start)} == {"robot", "x0", "widths", "q0", "camera_prior"}
    assert not hasattr(start.robot, "x")  # a description: structure and a nominal belief
    assert start.camera_prior is None and not start.robot.camera
    truth = draw_truth("thesis", 3, 1).arm
    # Geometric (the thesis's protocol, where the published table is the truth): the robot's only belief
    # is its initial estimate, 46 mm / 54 deg wide around the table.
    assert np.array_equal(start.robot.nominal, start.x0)
    assert not np.allclose(start.robot.nominal, truth.x)
    with pytest.raises(TypeError):
        start.robot.fk(start.q0[None])  # type: ignore[call-arg]  # no default parameters to fall back on


def test_the_graphical_robot_knows_its_factory_model_not_the_worn_arm() -> None:
    pytest.importorskip("pinocchio")
    from common.truth import Wear
    from components.simulator.graphical import truth_model

    start = run_start.draw_start("urdf", 0, 0, setting="graphical")
    assert np.array_equal(start.robot.nominal, robots.get_model("urdf").x)
    worn = truth_model(Wear(2))
    assert np.abs(worn.x - start.robot.nominal).max() > 1e-4


def test_the_draws_are_those_of_before_the_split() -> None:
    # The start and the test poses come from one stream in the old order: results stay comparable.
    table = robots.get_model("thesis")
    rng = np.random.default_rng([5, 2, 0])
    widths = robots.initial_error_widths(table.n_joints)
    x0 = table.x + (rng.random(table.n_params) - 0.5) * widths
    q0 = table.random_joints(rng)
    q_test = table.random_joints(rng, 300)
    start, truth = run_start.draw_start("thesis", 5, 2), draw_truth("thesis", 5, 2)
    assert np.array_equal(start.x0, x0) and np.array_equal(start.q0, q0)
    assert np.array_equal(truth.q_test, q_test) and np.array_equal(truth.arm.x, table.x)


def test_the_graphical_arm_is_worn_by_default_one_wear_per_repetition() -> None:
    from bodyschema.calibration import RunConfig, repetition_wear
    from common.truth import Wear

    graphical = RunConfig(robot="urdf", setting="graphical", seed=40)
    assert repetition_wear(graphical, 0) == Wear(40) and repetition_wear(graphical, 3) == Wear(43)
    assert repetition_wear(RunConfig(robot="urdf", setting="graphical", wear_seed=7), 2) == Wear(9)
    assert repetition_wear(RunConfig(robot="urdf", setting="graphical", wear=False), 0) is None  # the thesis's case
    assert repetition_wear(RunConfig(), 0) is None  # geometric: the table is the truth


def test_the_wear_is_the_simulators_alone_and_bad_wear_is_one_line(tmp_path: Path) -> None:
    import argparse

    from common.runtime import ConfigError, load_settings
    from components.estimator import node as estimator
    from components.planner import node as planner
    from components.simulator import node as simulator

    for component in (estimator, planner):
        assert not {"wear", "wear_seed", "wear_mm", "wear_deg"} & component.ALLOWED
    config = tmp_path / "planner.yaml"
    config.write_text("wear_seed: 3\n")
    args = argparse.Namespace(config=config)
    with pytest.raises(ConfigError, match="unknown keys"):
        load_settings(args, planner.PlannerSettings)
    for text, match in (
        ("wear_mm: 50\n", "wear"),
        ("wear: perhaps\n", "setting 'wear': expected `bool`"),
        ("wear_seed: 2\n", "graphical"),
    ):
        config.write_text(text)
        with pytest.raises(ConfigError, match=match) as err:
            load_settings(argparse.Namespace(config=config), simulator.SimulatorSettings)
        assert "\n" not in str(err.value)


def test_a_robot_that_estimates_its_camera_starts_from_its_description_not_the_true_camera() -> None:
    from common.truth import Wear
    from components.simulator.arm_scene import camera_truth

    start = run_start.start_from_settings({"robot": "panda", "seed": 4, "setting": "graphical"})
    n = start.robot.n_joints * 4
    assert start.robot.camera and start.x0.size == n + 6 and not start.x0[n:].any()  # where described
    assert start.camera_prior is not None and start.covariance().shape == (n + 6, n + 6)
    assert not run_start.start_from_settings({"robot": "panda", "seed": 4, "setting": "graphical",
                                               "camera_estimate": "false"}).robot.camera  # fmt: skip
    assert not run_start.start_from_settings({"robot": "panda", "seed": 4}).robot.camera  # geometric: no camera
    with pytest.raises(ValueError, match="camera_estimate must be true or false"):
        run_start.start_from_settings({"robot": "panda", "seed": 4, "setting": "graphical", "camera_estimate": "x"})
    true, _ = camera_truth("panda", Wear(4))
    assert np.abs(true[:3, 3] - camera_truth("panda", None)[0][:3, 3]).max() > 1e-4  # the camera is off
    assert camera_truth("panda", Wear(4, camera_mm=0.0, camera_deg=0.0))[1] == pytest.approx(np.eye(4))
