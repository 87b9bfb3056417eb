"""compose.yaml read as local processes: the services' commands, environments, dependencies, restarts.

``bodyschema up`` runs them (:mod:`bodyschema.up`); this module only reads and checks the file, and refuses
what it cannot honour (one line each).
"""

from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

# compose.yaml runs the rendered system; these overrides make a run of it the fast geometric one.
GEOMETRIC = {"BODYSCHEMA_SETTING": "geometric", "BODYSCHEMA_ROBOT": "thesis"}
VOLUME_ROOT = "/data"
SECRETS_ROOT = "/run/secrets/"


class ComposeError(Exception):
    """A compose file this runner cannot use (one line)."""


@dataclass
class Service:
    """One compose service as a local process."""

    name: str
    command: list[str]
    environment: dict[str, str]
    depends_on: list[str]
    restart: str
    process: subprocess.Popen[bytes] | None = None
    restarts: int = 0
    log_path: Path | None = None


def load_compose(path: Path) -> dict[str, Any]:
    try:
        data = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise ComposeError(f"cannot read {path}: {exc.strerror}") from None
    except yaml.YAMLError as exc:
        raise ComposeError(f"{path} is not valid YAML: {str(exc).splitlines()[0]}") from None
    if not isinstance(data, dict) or not isinstance(data.get("services"), dict):
        raise ComposeError(f"{path} has no 'services' mapping")
    check_compose(data, path)
    return data


# What `up` implements of the Compose format: every other key is refused by name, not silently ignored.
# ``image`` and ``build`` are the container engine's (up runs this checkout); the router service is stood
# in for by up's own router session (its ``ports`` by ``--port``, its config by common.access).
TOP_KEYS = {"services", "volumes", "secrets", "name"}
SERVICE_KEYS = {"command", "environment", "depends_on", "restart", "image", "build", "volumes", "secrets"}
ROUTER_KEYS = {"image", "command", "volumes", "ports", "restart"}
RESTART_POLICIES = ("no", "always", "on-failure", "unless-stopped")


def check_compose(data: dict[str, Any], path: Path) -> None:
    """Refuse what ``up`` would otherwise ignore: unknown keys, restart policies, volumes other than /data."""
    unknown = sorted(k for k in data if k not in TOP_KEYS and not str(k).startswith("x-"))
    if unknown:
        raise ComposeError(f"{path}: up does not implement the top-level keys {unknown}")
    for name, spec in data["services"].items():
        if not isinstance(spec, dict):
            raise ComposeError(f"{path}: service {name!r} must be a mapping")
        known = ROUTER_KEYS if name == "router" else SERVICE_KEYS
        unknown = sorted(set(spec) - known)
        if unknown:
            raise ComposeError(f"{path}: service {name!r}: up does not implement {unknown}; it knows {sorted(known)}")
        restart = str(spec.get("restart", "no"))
        if restart not in RESTART_POLICIES:
            raise ComposeError(f"{path}: service {name!r}: restart {restart!r} is not one of {RESTART_POLICIES}")
        if name == "router":
            continue
        for volume in spec.get("volumes") or []:
            target = str(volume).split(":")[1] if str(volume).count(":") >= 1 else str(volume)
            if target != VOLUME_ROOT:
                raise ComposeError(f"{path}: service {name!r}: up mounts only the {VOLUME_ROOT} volume, not {volume!r}")


def _as_env(value: Any) -> dict[str, str]:
    if value is None:
        return {}
    if isinstance(value, list):
        return dict(item.split("=", 1) for item in value)
    if isinstance(value, dict):
        return {str(k): "" if v is None else str(v) for k, v in value.items()}
    raise ComposeError("service environment must be a mapping or a list")


def _as_deps(value: Any) -> list[str]:
    if value is None:
        return []
    if isinstance(value, dict):
        return list(value)
    if isinstance(value, list):
        return [str(v) for v in value]
    raise ComposeError("depends_on must be a list or a mapping")


def services_from_compose(
    data: dict[str, Any],
    endpoint: str,
    data_dir: Path,
    env_overrides: dict[str, str],
    method: str | None = None,
    credentials: Path | None = None,
    service_env: dict[str, dict[str, str]] | None = None,
) -> list[Service]:
    """The non-router services in dependency order, rewritten for local processes.

    Docker secrets (``/run/secrets/<name>``) become ``<credentials>/<name>.secret``. ``service_env`` adds
    variables to one service's environment only (the simulator's change of the arm).
    """
    out: dict[str, Service] = {}
    for name, spec in data["services"].items():
        if name == "router":
            continue
        if not isinstance(spec, dict) or not isinstance(spec.get("command"), list):
            raise ComposeError(f"service {name!r} needs a command list")
        command = [str(c) for c in spec["command"]]
        if command and command[0] in ("python", "python3"):
            command[0] = sys.executable
        command = [str(data_dir) + c[len(VOLUME_ROOT) :] if c.startswith(VOLUME_ROOT) else c for c in command]
        env = _as_env(spec.get("environment"))
        if "BODYSCHEMA_CONNECT" in env:
            env["BODYSCHEMA_CONNECT"] = endpoint  # the router service's address, here on loopback
        env.update(env_overrides)
        env.update((service_env or {}).get(name, {}))
        if credentials is not None:
            env = {
                k: str(credentials / (v[len(SECRETS_ROOT) :] + ".secret")) if v.startswith(SECRETS_ROOT) else v
                for k, v in env.items()
            }
        else:  # no credentials: an open router (tests of other things), so no password files either
            env = {k: v for k, v in env.items() if not v.startswith(SECRETS_ROOT)}
        if method and "--method" in command:
            command[command.index("--method") + 1] = method
        deps = [d for d in _as_deps(spec.get("depends_on")) if d != "router"]
        out[name] = Service(name, command, env, deps, str(spec.get("restart", "no")))
    ordered: list[Service] = []
    seen: set[str] = set()

    def visit(name: str, stack: tuple[str, ...]) -> None:
        if name in seen:
            return
        if name in stack:
            raise ComposeError(f"dependency cycle through {name!r}")
        if name not in out:
            raise ComposeError(f"unknown service {name!r} in depends_on")
        for dep in out[name].depends_on:
            visit(dep, (*stack, name))
        seen.add(name)
        ordered.append(out[name])

    for name in out:
        visit(name, ())
    return ordered
