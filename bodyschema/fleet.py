"""Many robots through one router (issue 13): ``bodyschema up --robots N``.

Robot ``r`` (``icub-1`` ... ``icub-N``) runs the compose file's four services under its own key prefix
``bodyschema/<r>``, with its own users (``planner-<r>``, ...; :func:`common.access.role_users`), state
folder and seed (the base seed + its index), so each calibration is the run it would be alone; one router
enforces every robot's ACL at once (robot A's planner cannot move robot B: only B's planner may put B's
targets). The ``up`` process hosts the router and one observer session per robot; its CPU time over the
run is what the router costs (an upper bound: the observers are in it too).
"""

from __future__ import annotations

import resource
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from bodyschema.compose import ComposeError, Service, load_compose, services_from_compose
from bodyschema.up import Stack, _stop_on_signals
from bodyschema.watcher import RunWatcher


def robot_names(n: int) -> list[str]:
    """The robots of a fleet of ``n``."""
    if not 1 <= n <= 64:
        raise ValueError(f"--robots must be in 1..64, not {n}")
    return [f"icub-{i + 1}" for i in range(n)]


@dataclass(frozen=True)
class RobotRun:
    robot: str
    seed: int
    samples: int
    n_updates: int
    n_rejected: int
    pos_mm: float
    ori_deg: float
    iteration_ms: float
    x: tuple[float, ...]


@dataclass(frozen=True)
class FleetResult:
    robots: list[RobotRun]
    wall_s: float
    up_cpu_s: float  # the router and the observers (the up process)
    components_cpu_s: float  # every component process, all robots


def fleet_services(
    data: dict[str, Any],
    endpoint: str,
    data_dir: Path,
    overrides: dict[str, str],
    robots: list[str],
    seed: int,
    credentials: Path,
    method: str | None = None,
    service_env: dict[str, dict[str, str]] | None = None,
) -> list[Service]:
    """Every robot's services (named ``<service>@<robot>``), each with its prefix, users, seed and folder."""
    from common import access

    run_id = overrides.get("BODYSCHEMA_RUN_ID", "fleet")
    out: list[Service] = []
    for i, robot in enumerate(robots):
        env = {
            **overrides,
            "BODYSCHEMA_PREFIX": f"bodyschema/{robot}",
            "BODYSCHEMA_SEED": str(seed + i),
            "BODYSCHEMA_RUN_ID": f"{run_id}-{robot}",
        }
        users = access.role_users(robot)
        for svc in services_from_compose(data, endpoint, data_dir / robot, env, method, credentials, service_env):
            user = users[svc.name]
            environment = {
                **svc.environment,
                "BODYSCHEMA_USER": user,
                "BODYSCHEMA_PASSWORD_FILE": str(credentials / f"{user}.secret"),
            }
            deps = [f"{d}@{robot}" for d in svc.depends_on]
            out.append(replace(svc, name=f"{svc.name}@{robot}", environment=environment, depends_on=deps))
    return out


def run_fleet(
    compose: Path,
    data_dir: Path,
    port: int,
    n_robots: int,
    overrides: dict[str, str],
    timeout_s: float,
    seed: int,
    robot_model: str,
    method: str | None = None,
    service_env: dict[str, dict[str, str]] | None = None,
    progress: Any = None,
    rendered: Any = None,
) -> FleetResult:
    """Run ``n_robots`` calibrations through one router until every planner is done; each robot's result.
    ``rendered``: the arm a robot's simulator renders, from its seed (a worn arm, its camera off; the
    metrics measure against it), where it is not the published table."""
    import numpy as np

    from common import access, metrics
    from common.keys import Keys
    from common.truth import draw_truth

    robots = robot_names(n_robots)
    credentials = data_dir / "secrets"
    access.make_credentials(credentials, robots)  # fresh: the fleet's users
    endpoint = f"tcp/127.0.0.1:{port}"
    services = fleet_services(
        load_compose(compose), endpoint, data_dir, overrides, robots, seed, credentials, method, service_env
    )
    if not all(f"{c}@{r}" in {s.name for s in services} for r in robots for c in ("planner", "estimator")):
        raise ComposeError("the compose file needs planner and estimator services")
    # What the metrics measure against, before anything starts (a description that does not render fails here).
    truths = {i: draw_truth(robot_model, seed + i, 0, arm=None if rendered is None else rendered(seed + i))
              for i in range(len(robots))}  # fmt: skip
    stack = Stack(services, data_dir / "logs")
    children0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu0, t0 = time.process_time(), time.perf_counter()
    stack.start_router(endpoint, credentials, robots={r: Keys(f"bodyschema/{r}") for r in robots})
    watchers = {r: RunWatcher(endpoint, f"bodyschema/{r}", credentials) for r in robots}
    previous = _stop_on_signals()
    try:
        stack.start_all()
        deadline = time.monotonic() + timeout_s
        done: set[str] = set()
        while len(done) < len(robots):
            for name, rc in stack.supervise().items():
                if rc != 0:
                    raise ComposeError(f"{name} exited with {rc}; see {stack.log_dir}/{name}.log")
                if name.startswith("planner@") and name not in done:
                    done.add(name)
                    if progress is not None:
                        progress(f"  {name.split('@')[1]} done ({len(done)}/{len(robots)})")
            if time.monotonic() > deadline:
                raise ComposeError(f"the fleet did not finish within {timeout_s:.0f} s; logs in {stack.log_dir}")
            time.sleep(0.2)
        wall = time.perf_counter() - t0
        runs = []
        for i, robot in enumerate(robots):
            final = watchers[robot].final_estimate()
            if final is None:
                raise ComposeError(f"the estimator of {robot} did not answer with the final estimate")
            truth = truths[i]
            pos, ori = metrics.pose_errors(truth.arm, truth.arm.x, final.x, truth.q_test)
            runs.append(
                RobotRun(
                    robot,
                    seed + i,
                    final.seq,
                    final.n_updates,
                    final.n_rejected,
                    pos,
                    ori,
                    watchers[robot].iteration_ms(),
                    tuple(float(v) for v in np.asarray(final.x)),
                )
            )
        up_cpu = time.process_time() - cpu0
    finally:
        import signal

        for sig in previous:
            signal.signal(sig, signal.SIG_IGN)
        for watcher in watchers.values():
            watcher.close()
        stack.stop_all()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    components_cpu = (children.ru_utime + children.ru_stime) - (children0.ru_utime + children0.ru_stime)
    return FleetResult(runs, wall, up_cpu, components_cpu)


def fleet_compose(base: dict[str, Any], robots: list[str], secrets_dir: str = "../../secrets") -> dict[str, Any]:
    """A compose file running ``robots`` through one router: the base file's services once per robot
    (``<service>-<robot>``: its prefix, users and their secrets, seed, run id, state folder), the router
    with the fleet's ACL (``router.json5`` beside the file, :func:`common.access.router_config_json`)."""
    import copy

    from common import access

    services: dict[str, Any] = {}
    secrets: dict[str, Any] = {}
    for name, spec in base["services"].items():
        if name == "router":
            router = copy.deepcopy(spec)
            router["volumes"] = [
                "./router.json5:/config/router.json5:ro",
                f"{secrets_dir}/router.dictionary:/secrets/router.dictionary:ro",
            ]
            services["router"] = router
    seed = int(str(base["services"]["planner"].get("environment", {}).get("BODYSCHEMA_SEED", "0")))
    for i, robot in enumerate(robots):
        users = access.role_users(robot)
        for name, spec in base["services"].items():
            if name == "router":
                continue
            svc = copy.deepcopy(spec)
            user = users[name]
            env = dict(svc.get("environment") or {})
            env.update(
                BODYSCHEMA_PREFIX=f"bodyschema/{robot}",
                BODYSCHEMA_USER=user,
                BODYSCHEMA_PASSWORD_FILE=f"/run/secrets/{user}",
                BODYSCHEMA_SEED=str(seed + i),
                BODYSCHEMA_RUN_ID=f"{env.get('BODYSCHEMA_RUN_ID', 'run-0')}-{robot}",
            )
            svc["environment"] = env
            svc["secrets"] = [user]
            svc["command"] = [c.replace("/data/", f"/data/{robot}/") for c in svc["command"]]
            deps = svc.get("depends_on") or []
            svc["depends_on"] = [d if d == "router" else f"{d}-{robot}" for d in deps]
            services[f"{name}-{robot}"] = svc
            secrets[user] = {"file": f"{secrets_dir}/{user}.secret"}
    return {"services": services, "volumes": copy.deepcopy(base.get("volumes", {})), "secrets": secrets}


def write_fleet_deployment(base_compose: Path, n_robots: int, out_dir: Path) -> list[Path]:
    """``<out_dir>/compose.yaml`` and ``<out_dir>/router.json5`` for a fleet of ``n_robots``."""
    import yaml

    from common import access
    from common.keys import Keys
    from common.runtime import write_text_atomic

    robots = robot_names(n_robots)
    out_dir.mkdir(parents=True, exist_ok=True)
    compose = out_dir / "compose.yaml"
    header = (
        f"# {n_robots} robots through one router, generated by `bodyschema fleet-compose {n_robots}` from "
        f"{base_compose.name}.\n# Credentials: `bodyschema credentials secrets --robots {n_robots}`; "
        "locally, `bodyschema up --robots N` runs the same.\n"
    )
    text = header + yaml.safe_dump(fleet_compose(load_compose(base_compose), robots), sort_keys=False)
    write_text_atomic(compose, text)
    router = out_dir / "router.json5"
    fleet_keys = {r: Keys(f"bodyschema/{r}") for r in robots}
    config = access.router_config_json(Keys(), "/secrets/router.dictionary", ["tcp/0.0.0.0:7447"], fleet_keys)
    write_text_atomic(router, config)
    return [compose, router]
