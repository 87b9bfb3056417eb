"""Many robots through one router: each robot's calibration is the run it would be alone, and one robot's
components cannot steer another's (the fleet's ACL, enforced by the router)."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
import zenoh

from bodyschema import fleet
from bodyschema.calibration import RunConfig, run_calibration
from bodyschema.compose import GEOMETRIC, load_compose
from bodyschema.up import Stack
from common import access
from common.keys import Keys
from components.planner.core import PlannerConfig
from tests.zenoh_util import docker_compose_validates, free_port

COMPOSE = Path(__file__).resolve().parent.parent / "compose.yaml"


def _session(port: int, user: str, creds: Path) -> zenoh.Session:
    from common.runtime import zenoh_config

    auth = access.client_auth(user, access.read_password(creds / f"{user}.secret"))
    return zenoh.open(zenoh_config("client", [f"tcp/127.0.0.1:{port}"], [], auth))


def test_the_fleet_acl_keeps_each_robots_keys_to_its_own_components(tmp_path: Path) -> None:
    robots = ["icub-1", "icub-2"]
    keys = {r: Keys(f"bodyschema/{r}") for r in robots}
    acl = access.acl_config(robots=keys)
    policies = {rule: p["subjects"] for p in acl["policies"] for rule in p["rules"]}
    for rule in acl["rules"]:
        if rule["key_exprs"] == [keys["icub-2"].target]:
            allowed = "allow" if rule["permission"] == "allow" else "deny"
            assert ("planner-icub-1" in policies[rule["id"]]) == (allowed == "deny")
    creds = tmp_path / "secrets"
    access.make_credentials(creds, robots)
    port = free_port()
    stack = Stack([], tmp_path / "logs")
    stack.start_router(f"tcp/127.0.0.1:{port}", creds, robots=keys)
    try:
        observer = _session(port, "observer", creds)
        got: list[tuple[str, bytes]] = []
        observer.declare_subscriber(
            "bodyschema/*/planner/target", lambda s: got.append((str(s.key_expr), bytes(s.payload.to_bytes())))
        )
        planner_1 = _session(port, "planner-icub-1", creds)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not got:  # until the subscription is in place at the router
            planner_1.put(keys["icub-1"].target, b"ping")
            time.sleep(0.05)
        assert got, "the observer's subscription never received robot 1's own target"
        got.clear()
        # Robot 1's planner tries to move robot 2, then moves its own robot over the same link: once its own
        # target has arrived, the forged one would have arrived before it.
        planner_1.put(keys["icub-2"].target, b"forged")
        planner_1.put(keys["icub-1"].target, b"own")
        while time.monotonic() < deadline and (keys["icub-1"].target, b"own") not in got:
            time.sleep(0.02)
        assert [m for m in got if m[1] != b"ping"] == [(keys["icub-1"].target, b"own")]  # late pings aside
        _session(port, "planner-icub-2", creds).put(keys["icub-2"].target, b"robot 2's own")
        while time.monotonic() < deadline and got[-1][0] != keys["icub-2"].target:
            time.sleep(0.02)
        assert got[-1] == (keys["icub-2"].target, b"robot 2's own")
        # ... and the plain single-robot users are not the fleet's: they cannot connect at all.
        with pytest.raises(Exception, match="Unable to connect"):
            from common.runtime import zenoh_config

            zenoh.open(zenoh_config("client", [f"tcp/127.0.0.1:{port}"], [], access.client_auth("planner", "x")))
    finally:
        stack.router.close()


def test_two_robots_through_one_router_equal_the_same_runs_alone(tmp_path: Path) -> None:
    overrides = {
        "BODYSCHEMA_SAMPLES": "6",
        "BODYSCHEMA_LOG_LEVEL": "WARNING",
        "BODYSCHEMA_RUN_ID": "fleet",
        **GEOMETRIC,
    }
    result = fleet.run_fleet(COMPOSE, tmp_path, free_port(), 2, overrides, 300.0, 3, "thesis", method="al")
    assert [r.robot for r in result.robots] == ["icub-1", "icub-2"]
    for run in result.robots:
        assert run.samples == 6
        rows = run_calibration(RunConfig(samples=6, seed=run.seed), PlannerConfig(method="al"), rep=0)
        assert run.pos_mm == pytest.approx(rows[-1]["pos_err_mm"], rel=1e-9)
        assert run.ori_deg == pytest.approx(rows[-1]["ori_err_deg"], rel=1e-9)
    assert result.robots[0].x != result.robots[1].x  # two different robots (seeds), not one run twice
    assert (tmp_path / "icub-1" / "state").is_dir() and (tmp_path / "icub-2" / "state").is_dir()


def test_the_fleet_compose_file_validates_and_its_router_holds_the_fleets_acl(tmp_path: Path) -> None:
    import json

    compose, router = fleet.write_fleet_deployment(COMPOSE, 3, tmp_path / "deploy" / "fleet-3")
    data = load_compose(compose)  # up's own checks pass: only keys it implements
    assert {"router", "planner-icub-3", "estimator-icub-1"} <= set(data["services"])
    env = data["services"]["planner-icub-2"]["environment"]
    assert env["BODYSCHEMA_PREFIX"] == "bodyschema/icub-2" and env["BODYSCHEMA_USER"] == "planner-icub-2"
    assert data["services"]["estimator-icub-2"]["command"][-1] == "/data/icub-2/state"
    keys = {r: Keys(f"bodyschema/{r}") for r in fleet.robot_names(3)}
    assert json.loads(router.read_text())["access_control"] == access.acl_config(robots=keys)
    docker_compose_validates(compose)
