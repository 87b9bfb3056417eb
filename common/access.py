"""Who may do what on the wire: Zenoh user/password authentication and the router's access-control list.

Each component connects as its own user (its name); tools (recorder, watcher, replay) as ``observer``.
The router admits only users of its dictionary, and its ACL lets only the planner put joint targets, only
the simulator put joint states, only the simulator and vision put observations, and only the estimator
put estimates; only the estimator answer queries on ``estimator/**`` and only the simulator on
``simulator/**``; each component alone hold its liveliness token; and no one delete. Reading, subscribing
and querying are open to every authenticated user.
Passwords live in files (one per user, mode 600) or the environment, never in the repository.
"""

from __future__ import annotations

import json
import os
import secrets
from pathlib import Path
from typing import Any

from common.keys import COMPONENTS, Keys

USERS = ("planner", "simulator", "vision", "estimator", "observer")
OBSERVER = "observer"  # the tools' user: reads everything, writes nothing that steers a run
DICTIONARY = "router.dictionary"


def role_users(robot: str | None = None) -> dict[str, str]:
    """Component -> its Zenoh user: the component's own name, or ``<component>-<robot>`` for a robot of a
    fleet (one router, many robots: each robot's components are users of their own)."""
    return {c: c if robot is None else f"{c}-{robot}" for c in COMPONENTS}


def all_users(robots: list[str] | None = None) -> tuple[str, ...]:
    """Every user of one robot (``robots`` None) or of a fleet's robots, and the observer."""
    if robots is None:
        return USERS
    return (*(u for r in robots for u in role_users(r).values()), OBSERVER)


def writers(keys: Keys, users: dict[str, str] | None = None) -> dict[str, tuple[str, ...]]:
    """Key expression -> the users allowed to put on it."""
    u = users or role_users()
    return {
        keys.target: (u["planner"],),
        keys.joint_state: (u["simulator"],),
        keys.frame: (u["simulator"],),
        keys.observation: (u["simulator"], u["vision"]),
        keys.estimate: (u["estimator"],),
    }


def answerers(keys: Keys, users: dict[str, str] | None = None) -> dict[str, tuple[str, ...]]:
    """Key expression -> the users allowed to declare queryables on it and reply: a restarted component
    re-synchronises by querying, so whoever answers steers the run."""
    u = users or role_users()
    return {f"{keys.prefix}/estimator/**": (u["estimator"],), f"{keys.prefix}/simulator/**": (u["simulator"],)}


def token_holders(keys: Keys, users: dict[str, str] | None = None) -> dict[str, tuple[str, ...]]:
    """Liveliness key -> the one user that may hold its token (a component's, by that component alone)."""
    u = users or role_users()
    return {keys.alive(c): (u[c],) for c in COMPONENTS}


def _exclusive(
    rules: list[dict[str, Any]],
    policies: list[dict[str, Any]],
    tag: str,
    messages: list[str],
    table: dict[str, tuple[str, ...]],
    everyone: tuple[str, ...],
) -> None:
    """Allow ``messages`` on each key of ``table`` (ingress at the router) for its users, deny them to the rest."""
    for i, (key, allowed) in enumerate(sorted(table.items())):
        for permission in ("allow", "deny"):
            rule_id = f"{tag}-{i}-{permission}"
            rules.append(
                {
                    "id": rule_id,
                    "messages": messages,
                    "flows": ["ingress"],
                    "permission": permission,
                    "key_exprs": [key],
                }
            )
            subjects = list(allowed) if permission == "allow" else [u for u in everyone if u not in allowed]
            policies.append({"rules": [rule_id], "subjects": subjects})


def acl_config(keys: Keys | None = None, robots: dict[str, Keys] | None = None) -> dict[str, Any]:
    """The router's ``access_control`` section: default allow; the writers above exclusive on their keys, the
    answerers on theirs (queryables and replies), each liveliness token its component's, ``delete`` no one's.
    Reading, subscribing and querying stay open to every authenticated user (the observer tools need them).

    ``robots`` (robot -> its keys) makes it a fleet's: every robot's rules at once, for its own users, so
    one robot's components are refused on every other robot's keys as any other user is."""
    fleet: dict[str | None, Keys] = {None: keys or Keys()}
    if robots is not None:
        fleet = {robot: k for robot, k in robots.items()}
    everyone = all_users(None if robots is None else list(robots))
    rules: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    subjects = [{"id": user, "usernames": [user]} for user in everyone]
    for robot, k in fleet.items():
        users = role_users(robot)
        tag = "" if robot is None else f"{robot}-"
        _exclusive(rules, policies, f"{tag}put", ["put"], writers(k, users), everyone)
        _exclusive(rules, policies, f"{tag}answer", ["declare_queryable", "reply"], answerers(k, users), everyone)
        _exclusive(rules, policies, f"{tag}token", ["liveliness_token"], token_holders(k, users), everyone)
        rules.append(
            {
                "id": f"{tag}delete-deny",
                "messages": ["delete"],
                "flows": ["ingress"],
                "permission": "deny",
                "key_exprs": [f"{k.prefix}/**"],
            }
        )
        policies.append({"rules": [f"{tag}delete-deny"], "subjects": list(everyone)})
    return {"enabled": True, "default_permission": "allow", "rules": rules, "subjects": subjects, "policies": policies}


def make_credentials(directory: Path, robots: list[str] | None = None) -> list[Path]:
    """Fresh random passwords: ``<user>.secret`` for each user (of one robot, or of a fleet's ``robots``) and
    the router's dictionary, all mode 600."""
    directory.mkdir(parents=True, exist_ok=True)
    os.chmod(directory, 0o700)
    written, lines = [], []
    for user in all_users(robots):
        password = secrets.token_urlsafe(24)
        path = directory / f"{user}.secret"
        _write_private(path, password + "\n")
        written.append(path)
        lines.append(f"{user}:{password}")
    dictionary = directory / DICTIONARY
    _write_private(dictionary, "\n".join(lines) + "\n")
    return [*written, dictionary]


def _write_private(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(text)


def read_password(path: str | Path) -> str:
    """The password in a secret file (first line), with a clear error when it cannot be read."""
    try:
        password = Path(path).read_text().splitlines()[0].strip()
    except (OSError, IndexError):
        raise ValueError(f"cannot read a password from {path}") from None
    if not password:
        raise ValueError(f"the password file {path} is empty")
    return password


def client_auth(user: str, password: str) -> dict[str, str]:
    return {"user": user, "password": password}


def router_auth(dictionary: Path) -> dict[str, str]:
    if not dictionary.is_file():
        raise ValueError(f"router dictionary {dictionary} not found (make one with: bodyschema credentials DIR)")
    # The router authenticates clients against the dictionary; its own user/password are not used by them.
    return {"user": "router", "password": secrets.token_urlsafe(16), "dictionary_file": str(dictionary)}


def router_config_json(keys: Keys, dictionary: str, listen: list[str], robots: dict[str, Keys] | None = None) -> str:
    """A zenohd configuration (JSON, which JSON5 reads) with authentication and the ACL (of one robot, or
    of a fleet's ``robots``)."""
    conf = {
        "mode": "router",
        "listen": {"endpoints": listen},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"dictionary_file": dictionary}}},
        "access_control": acl_config(keys) if robots is None else acl_config(robots=robots),
    }
    return json.dumps(conf, indent=2) + "\n"
