"""Who may move the arm: authentication and the access-control list at the router."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from bodyschema.up import Stack
from common import access
from common.keys import Keys
from common.messages import JointState, JointTarget
from common.runtime import query_one, zenoh_config
from components.simulator import node as simulator
from tests.zenoh_util import Running, free_port, settings_for

ROOT = Path(__file__).resolve().parent.parent


def _session(port: int, user: str | None, creds: Path, password: str | None = None):  # type: ignore[no-untyped-def]
    auth = None
    if user is not None:
        auth = access.client_auth(user, password or access.read_password(creds / f"{user}.secret"))
    return zenoh.open(zenoh_config("client", [f"tcp/127.0.0.1:{port}"], [], auth))


def test_only_authenticated_sessions_connect_and_only_the_planner_moves_the_arm(tmp_path: Path) -> None:
    creds = tmp_path / "secrets"
    access.make_credentials(creds)
    assert oct((creds / "planner.secret").stat().st_mode & 0o777) == "0o600"
    port = free_port()
    stack = Stack([], tmp_path / "logs")
    stack.start_router(f"tcp/127.0.0.1:{port}", creds)
    keys = Keys()
    try:
        with pytest.raises(Exception, match="Unable to connect"):
            _session(port, None, creds)  # no credentials
        with pytest.raises(Exception, match="Unable to connect"):
            _session(port, "planner", creds, password="not-the-password")
        sim_settings = settings_for(
            simulator.DEFAULTS,
            port,
            run_id="sec",
            seed=1,
            user="simulator",
            password_file=str(creds / "simulator.secret"),
        )
        sim = Running(simulator.serve, sim_settings)
        observer = _session(port, "observer", creds)
        payload = None
        deadline = time.monotonic() + 20  # the simulator first asks (bounded) for an estimator that is not there
        while payload is None and time.monotonic() < deadline:
            payload = query_one(observer, keys.current_state, 1.0)
        assert payload is not None, "the authenticated simulator did not come up"
        start = JointState.decode(payload)
        assert start.seq == 0
        target = JointTarget("sec", 1, start.q + 0.05, np.zeros(3), time.time()).encode()
        # What reaches a subscriber past the router: a refused put never does. Each forged put is followed,
        # over the same session, by a probe on a key everyone may use; once the probe is in, the forged
        # message would have been in before it (one link, in order).
        targets: list[bytes] = []
        got: list[bytes] = []
        probes: list[str] = []
        observer.declare_subscriber(keys.target, lambda s: targets.append(s.payload.to_bytes()))
        observer.declare_subscriber(keys.joint_state, lambda s: got.append(s.payload.to_bytes()))
        observer.declare_subscriber(f"{keys.prefix}/probe/*", lambda s: probes.append(str(s.key_expr)))

        def probe(session: zenoh.Session, name: str) -> None:
            key = f"{keys.prefix}/probe/{name}"
            deadline = time.monotonic() + 10
            while key not in probes and time.monotonic() < deadline:
                session.put(key, b"")
                time.sleep(0.05)
            assert key in probes, f"the probe {name} never arrived"

        for role in ("vision", "estimator", "observer"):  # authenticated, but not the planner
            s = _session(port, role, creds)  # (the observer too: a session sees its own puts whatever the router does)
            probe(s, f"{role}-ready")  # its path through the router is up
            s.put(keys.target, target)
            probe(s, f"{role}-after")
            assert targets == [], f"{role}'s target passed the router"
            state = JointState.decode(query_one(observer, keys.current_state, 3.0))  # type: ignore[arg-type]
            assert state.seq == 0, f"{role} moved the arm"
            np.testing.assert_array_equal(state.q, start.q)
        # ... nor may anyone but the simulator publish joint states:
        planner = _session(port, "planner", creds)
        probe(planner, "planner-ready")
        planner.put(keys.joint_state, JointState("sec", 5, start.q, 1.0).encode())
        probe(planner, "planner-after")
        assert got == []
        _session(port, "planner", creds).put(keys.target, target)  # the planner may
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            state = JointState.decode(query_one(observer, keys.current_state, 3.0))  # type: ignore[arg-type]
            if state.seq == 1:
                break
            time.sleep(0.1)
        assert state.seq == 1, "the planner's target should move the arm"
        deadline = time.monotonic() + 5
        while not got and time.monotonic() < deadline:
            time.sleep(0.1)
        assert [JointState.decode(g).seq for g in got] == [1]  # the simulator's own state does arrive
        sim.stop()
        observer.close()
    finally:
        stack.stop_all()


def test_deployed_router_config_is_the_generated_one() -> None:
    committed = json.loads((ROOT / "deploy" / "router.json5").read_text())
    generated = json.loads(access.router_config_json(Keys(), "/secrets/router.dictionary", ["tcp/0.0.0.0:7447"]))
    assert committed == generated
    assert committed["access_control"]["default_permission"] == "allow"
    writers = {r["key_exprs"][0] for r in committed["access_control"]["rules"]}
    assert Keys().target in writers and Keys().joint_state in writers


def test_missing_password_file_is_one_line(tmp_path: Path) -> None:
    import subprocess
    import sys

    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "components.simulator",
            "--password-file",
            str(tmp_path / "none.secret"),
            "--connect",
            "tcp/127.0.0.1:1",
        ],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 2 and done.stderr.count("\n") == 1 and "cannot read a password" in done.stderr


def test_only_the_owner_answers_queries_holds_its_token_and_no_one_deletes(tmp_path: Path) -> None:
    """Every other user's forged queryable, token and delete, through the router configuration compose deploys."""
    creds = tmp_path / "secrets"
    access.make_credentials(creds)
    port = free_port()
    stack = Stack([], tmp_path / "logs")
    stack.start_router(f"tcp/127.0.0.1:{port}", creds)
    keys = Keys()
    sessions = {user: _session(port, user, creds) for user in access.USERS}
    # Every question from a session that declares nothing: a session's own queryable or token is visible to
    # it whatever the router allows.
    asker = _session(port, "observer", creds)
    try:
        table: dict[tuple[str, str], str] = {}
        for key, owner in ((keys.latest_estimate, "estimator"), (keys.current_state, "simulator")):
            for user, s in sessions.items():
                answer = b"genuine" if user == owner else f"forged by {user}".encode()
                s.declare_queryable(key, lambda q, key=key, answer=answer: q.reply(key, answer))
            answers: list[bytes] = []
            deadline = time.monotonic() + 20
            while b"genuine" not in answers and time.monotonic() < deadline:  # the owner's queryable is routed
                answers = [r.ok.payload.to_bytes() for r in asker.get(key, timeout=1.0) if r.ok]
            assert b"genuine" in answers
            for _ in range(20):  # every reply of 20 queries: the owner's alone
                for r in asker.get(key, timeout=1.0):
                    assert r.ok is not None and r.ok.payload.to_bytes() == b"genuine"
            for user in access.USERS:
                table[(user, key)] = "allowed" if user == owner else "refused"
        # A component's liveliness token is that component's alone.
        tokens = {user: sessions[user].liveliness().declare_token(keys.alive("estimator")) for user in access.USERS}
        seen: set[str] = set()
        deadline = time.monotonic() + 10
        while not seen and time.monotonic() < deadline:
            seen = {str(r.ok.key_expr) for r in asker.liveliness().get(keys.alive_all, timeout=1.0) if r.ok}
        assert seen == {keys.alive("estimator")}
        tokens.pop("estimator").undeclare()  # the others' tokens stay declared: none of them may stand in
        deadline = time.monotonic() + 10
        while seen and time.monotonic() < deadline:
            seen = {str(r.ok.key_expr) for r in asker.liveliness().get(keys.alive_all, timeout=1.0) if r.ok}
        assert seen == set(), "a token of another user stood in for the estimator's"
        # No one deletes: not even a key's own writer.
        deletes: list[str] = []
        sessions["observer"].declare_subscriber(keys.estimate, lambda s: deletes.append(str(s.kind)))
        writer = _session(port, "estimator", creds)
        writer.put(keys.estimate, b"x")  # the writer's put arrives (the subscriber is routed) ...
        deadline = time.monotonic() + 10
        while not deletes and time.monotonic() < deadline:
            time.sleep(0.05)
        assert deletes == ["SampleKind.PUT"]
        writer.delete(keys.estimate)
        writer.put(keys.estimate, b"y")  # ... and after the refused delete, the next put arrives, the delete never
        deadline = time.monotonic() + 10
        while len(deletes) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert deletes == ["SampleKind.PUT", "SampleKind.PUT"]
        writer.close()
        print("\nACL (user x key, declare_queryable / reply):")
        for (user, key), verdict in sorted(table.items()):
            print(f"  {user:10s} {key:32s} {verdict}")
    finally:
        for s in [*sessions.values(), asker]:
            s.close()
        stack.stop_all()
