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
DICTIONARY = "router.dictionary"


def writers(keys: Keys) -> dict[str, tuple[str, ...]]:
    """Key expression -> the users allowed to put on it."""
    return {
        keys.target: ("planner",),
        keys.joint_state: ("simulator",),
        keys.frame: ("simulator",),
        keys.observation: ("simulator", "vision"),
        keys.estimate: ("estimator",),
    }


def answerers(keys: Keys) -> dict[str, tuple[str, ...]]:
    """Key expression -> the users allowed to declare queryables on it and reply: a restarted component
    re-synchronises by querying, so whoever answers steers the run."""
    return {f"{keys.prefix}/estimator/**": ("estimator",), f"{keys.prefix}/simulator/**": ("simulator",)}


def token_holders(keys: Keys) -> dict[str, tuple[str, ...]]:
    """Liveliness key -> the one user that may hold its token (a component's, by that component alone)."""
    return {keys.alive(c): (c,) for c in COMPONENTS}


def _exclusive(
    rules: list[dict[str, Any]],
    policies: list[dict[str, Any]],
    tag: str,
    messages: list[str],
    table: dict[str, tuple[str, ...]],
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
            subjects = list(allowed) if permission == "allow" else [u for u in USERS if u not in allowed]
            policies.append({"rules": [rule_id], "subjects": subjects})


def acl_config(keys: Keys) -> dict[str, Any]:
    """The router's ``access_control`` section: default allow; the writers above exclusive on their keys, the
    answerers on theirs (queryables and replies), each liveliness token its component's, ``delete`` no one's.
    Reading, subscribing and querying stay open to every authenticated user (the observer tools need them)."""
    rules: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    subjects = [{"id": user, "usernames": [user]} for user in USERS]
    _exclusive(rules, policies, "put", ["put"], writers(keys))
    _exclusive(rules, policies, "answer", ["declare_queryable", "reply"], answerers(keys))
    _exclusive(rules, policies, "token", ["liveliness_token"], token_holders(keys))
    rules.append(
        {
            "id": "delete-deny",
            "messages": ["delete"],
            "flows": ["ingress"],
            "permission": "deny",
            "key_exprs": [f"{keys.prefix}/**"],
        }
    )
    policies.append({"rules": ["delete-deny"], "subjects": list(USERS)})
    return {"enabled": True, "default_permission": "allow", "rules": rules, "subjects": subjects, "policies": policies}


def make_credentials(directory: Path) -> list[Path]:
    """Fresh random passwords: ``<user>.secret`` for each user and the router's dictionary, all mode 600."""
    directory.mkdir(parents=True, exist_ok=True)
    os.chmod(directory, 0o700)
    written, lines = [], []
    for user in USERS:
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


def router_config_json(keys: Keys, dictionary: str, listen: list[str]) -> str:
    """A zenohd configuration (JSON, which JSON5 reads) with authentication and the ACL."""
    conf = {
        "mode": "router",
        "listen": {"endpoints": listen},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"dictionary_file": dictionary}}},
        "access_control": acl_config(keys),
    }
    return json.dumps(conf, indent=2) + "\n"
