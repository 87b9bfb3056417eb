"""Helpers for tests that run components over a real Zenoh session on loopback."""

from __future__ import annotations

import socket
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh

from common.runtime import Shutdown, zenoh_config


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def open_router(port: int) -> Any:
    """A zenoh-python session in router mode: stands in for zenohd on loopback."""
    return zenoh.open(zenoh_config("router", [], [f"tcp/127.0.0.1:{port}"]))


def settings_for(component_defaults: dict[str, Any], port: int, **overrides: Any) -> dict[str, Any]:
    settings = dict(component_defaults)
    settings.update(mode="client", connect=[f"tcp/127.0.0.1:{port}"], listen=[], log_level="WARNING")
    settings.update(overrides)
    return settings


class Running:
    """A component's ``serve`` in a thread, with its own shutdown flag."""

    def __init__(self, serve: Callable[[dict[str, Any], Shutdown], int], settings: dict[str, Any]) -> None:
        self.shutdown = Shutdown()
        self.result: list[int] = []
        self.thread = threading.Thread(target=lambda: self.result.append(serve(settings, self.shutdown)), daemon=True)
        self.thread.start()

    def stop(self, timeout: float = 10.0) -> None:
        self.shutdown.event.set()
        self.thread.join(timeout)


def wait_alive(port: int, components: tuple[str, ...], timeout: float = 30.0, prefix: str = "bodyschema/icub") -> None:
    """Wait until every one of ``components`` holds its liveliness token (it has declared its subscribers
    and queryables), or fail at the deadline: an observable condition instead of a fixed sleep."""
    import time

    from common.keys import Keys

    keys = Keys(prefix)
    wanted = {keys.alive(c) for c in components}
    deadline = time.monotonic() + timeout
    with zenoh.open(zenoh_config("client", [f"tcp/127.0.0.1:{port}"], [])) as session:
        while time.monotonic() < deadline:
            seen = set()
            for reply in session.liveliness().get(keys.alive_all, timeout=1.0):
                if reply.ok is not None:
                    seen.add(str(reply.ok.key_expr))
            if wanted <= seen:
                return
            time.sleep(0.05)  # poll interval, not a wait for readiness
    raise AssertionError(f"not alive within {timeout:.0f} s: {sorted(wanted)}")


def docker_compose_validates(path: Path) -> None:
    """``docker-compose -f path config -q`` succeeds (skipped without docker-compose, failed in CI)."""
    import os
    import shutil
    import subprocess

    import pytest

    exe = shutil.which("docker-compose")
    if exe is None:
        if os.environ.get("CI"):
            pytest.fail("docker-compose is missing: scripts/setup.sh installs it")
        pytest.skip("docker-compose not installed (scripts/setup.sh installs it)")
    done = subprocess.run([exe, "-f", str(path), "config", "-q"], capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stderr
