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
    assert {f.name for f in dataclasses.fields(start)} == {"robot", "x0", "widths", "q0"}
    assert not hasattr(start.robot, "x")  # a description: structure and a nominal belief
    truth = draw_truth("thesis", 3, 1).arm
    # Geometric (the thesis's protocol, where the published table is the truth): the robot's only belief
    # is its initial estimate, 46 mm / 54 deg wide around the table.
    assert np.array_equal(start.robot.nominal, start.x0)
    assert not np.allclose(start.robot.nominal, truth.x)
    with pytest.raises(TypeError):
        start.robot.fk(start.q0[None])  # type: ignore[call-arg]  # no default parameters to fall back on


def test_the_graphical_robot_knows_its_factory_model_not_the_worn_arm() -> None:
    pytest.importorskip("pinocchio")
    from components.simulator.graphical import truth_model
    from components.simulator.scene import Wear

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
