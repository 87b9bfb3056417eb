"""What every Zenoh shell shares: configuration from file + flags, logging, the session, shutdown.

A component is a small event loop (as a dora-rs node): Zenoh callbacks only put decoded work on a queue;
the loop takes it off, calls the pure core, and publishes. SIGINT / SIGTERM set a flag the loop checks,
so a component always stops between two messages and never in the middle of a state update.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from common.camera import EYES
from common.keys import Keys
from common.settings import NULLS, CommonSettings
from common.settings import defaults as settings_defaults
from common.settings import keys as settings_keys
from common.settings import typed as typed_settings

log = logging.getLogger("bodyschema")


class ConfigError(Exception):
    """Bad configuration: printed as one line, exit status 2, before anything moves."""


# A change of the true arm (common.changes) and the wear of the rendered arm (common.truth.run_wear) are the
# simulator's business alone: their keys are in its settings schema only (common.settings).
CHANGE_KEYS = {"change", "change_at", "change_seed", "change_magnitude"}
WEAR_KEYS = {"wear", "wear_seed", "wear_mm", "wear_deg", "camera_mm", "camera_deg"}


def _robot_name(name: str) -> str:
    """--robot: a model's alias as its model (common.robots.ALIASES); imported here only when given."""
    from common.robots import canonical_robot

    return canonical_robot(name)


def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags every component takes; a ``--config`` file supplies defaults for them."""
    parser.add_argument("--config", type=Path, default=None, help="YAML or JSON file with these settings")
    parser.add_argument("--connect", action="append", default=None, help="Zenoh endpoint to connect to")
    parser.add_argument("--listen", action="append", default=None, help="Zenoh endpoint to listen on")
    parser.add_argument("--mode", choices=("peer", "client", "router"), default=None)
    parser.add_argument("--prefix", default=None, help="key-expression prefix (default bodyschema/icub)")
    parser.add_argument(
        "--robot",
        type=_robot_name,
        default=None,
        help="robot model: thesis, urdf, a preset (bodyschema robots) or a description YAML",
    )
    parser.add_argument(
        "--setting", choices=("geometric", "graphical"), default=None, help="geometric noise or rendered + vision"
    )
    parser.add_argument("--eyes", choices=EYES, default=None, help="graphical: which eyes see (default right)")
    parser.add_argument("--seed", type=int, default=None)
    parser.add_argument("--run-id", default=None)
    parser.add_argument("--samples", type=int, default=None)
    parser.add_argument("--log-level", default=None, choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    parser.add_argument("--user", default=None, help="Zenoh user name (default: the component's name)")
    parser.add_argument(
        "--password-file", default=None, help="file holding the Zenoh password (or BODYSCHEMA_PASSWORD)"
    )


def load_settings(
    args: argparse.Namespace, schema: type[CommonSettings], env_prefix: str = "BODYSCHEMA_"
) -> dict[str, Any]:
    """Merge defaults < config file < environment (``BODYSCHEMA_<KEY>``) < flags, refusing unknown keys, and
    convert them to the component's typed schema (:mod:`common.settings`): one parse for every source."""
    allowed = settings_keys(schema)
    defaults = settings_defaults(schema)
    settings = dict(defaults)
    if args.config is not None:
        try:
            text = args.config.read_text()
        except OSError as exc:
            raise ConfigError(f"cannot read config file {args.config}: {exc.strerror}") from None
        try:
            data = yaml.safe_load(text) if args.config.suffix in (".yaml", ".yml") else json.loads(text)
        except (yaml.YAMLError, json.JSONDecodeError) as exc:
            raise ConfigError(f"config file {args.config} is not valid: {str(exc).splitlines()[0]}") from None
        if data is None:
            data = {}
        if not isinstance(data, dict):
            raise ConfigError(f"config file {args.config} must hold a mapping of settings")
        unknown = sorted(set(data) - allowed)
        if unknown:
            raise ConfigError(f"config file {args.config}: unknown keys {unknown}; allowed: {sorted(allowed)}")
        settings.update(data)
    optional = {key for key, value in defaults.items() if value is None}
    for key in allowed:
        env = os.environ.get(env_prefix + key.upper())
        if env is None:
            continue
        if key in ("connect", "listen"):
            settings[key] = [e for e in env.split(",") if e]
        elif key in optional and env.strip().lower() in NULLS:
            settings[key] = None
        else:
            settings[key] = env
    for key, value in vars(args).items():
        if key != "config" and value is not None and key in allowed:
            settings[key] = value
    for key in ("connect", "listen"):
        if isinstance(settings.get(key), str):
            settings[key] = [settings[key]]
    try:
        settings = typed_settings(settings, schema)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    if CHANGE_KEYS & allowed:
        _check_change(settings)
    for key in ("connect", "listen"):
        if not all("/" in v for v in settings[key]):
            raise ConfigError(f"setting {key!r} must be a list of Zenoh endpoints like tcp/127.0.0.1:7447")
    setting = settings["setting"]
    if WEAR_KEYS & allowed:
        _check_wear(settings, setting)
    if setting == "graphical" and settings.get("robot") != "urdf":
        from common.description import has_fixed_camera

        try:
            fixed = has_fixed_camera(str(settings.get("robot")))
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        if not fixed:
            raise ConfigError(
                "the graphical setting's arm is the rendered URDF (robot urdf) or a description with a camera"
            )
    try:
        Keys(str(settings.get("prefix", "bodyschema/icub")))
        if "robot" in settings:
            from common import robots

            robots.get_model(str(settings["robot"]))  # an unknown name or a missing model file: stop here
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    return settings


def parse_flag(value: Any) -> bool:
    """A boolean setting from YAML (bool) or the environment or a flag (text): "false" is false."""
    if isinstance(value, bool):
        return value
    text = str(value).strip().lower()
    if text in ("1", "true", "yes", "on"):
        return True
    if text in ("0", "false", "no", "off"):
        return False
    raise ValueError(f"expected true or false, not {text[:40]!r}")


def _check_wear(settings: dict[str, Any], setting: str) -> None:
    """The wear settings, checked and typed in place (one-line ConfigError on garbage)."""
    from common.truth import Wear

    try:
        settings["wear"] = parse_flag(settings.get("wear", True))
        Wear(
            0,
            float(settings.get("wear_mm", 2.0)),
            float(settings.get("wear_deg", 1.0)),
            float(settings.get("camera_mm", 5.0)),
            float(settings.get("camera_deg", 1.0)),
        )
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"wear settings: {exc}") from None
    if settings.get("wear_seed") is not None and setting != "graphical":
        raise ConfigError("wear_seed needs the graphical setting (it changes the rendered arm)")


def _check_change(settings: dict[str, Any]) -> None:
    """The change settings, checked and typed in place (one-line ConfigError on garbage)."""
    from common.changes import change_from_settings, change_settings

    try:
        change = change_from_settings(settings)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    samples = settings.get("samples")
    if change is not None and isinstance(samples, int) and change.at > samples:
        raise ConfigError(f"the change at sample {change.at} is beyond the run's {samples} samples")
    settings.update(dict.fromkeys(CHANGE_KEYS), **change_settings(change))


def setup_logging(level: str, component: str) -> None:
    logging.basicConfig(
        level=getattr(logging, level, logging.INFO),
        format=f"%(asctime)s {component} %(levelname)s %(message)s",
        stream=sys.stderr,
    )


def zenoh_config(
    mode: str,
    connect: Sequence[str],
    listen: Sequence[str],
    auth: dict[str, str] | None = None,
    acl: dict[str, Any] | None = None,
) -> Any:
    """A Zenoh config: no multicast scouting, explicit endpoints, optional user/password and ACL."""
    import zenoh

    conf = zenoh.Config()
    if auth is not None:
        conf.insert_json5("transport/auth/usrpwd", json.dumps(auth))
    if acl is not None:
        conf.insert_json5("access_control", json.dumps(acl))
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
        # Keep trying the router instead of giving up: a component may start before it.
        conf.insert_json5("connect/timeout_ms", "-1" if mode == "peer" else "0")
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    return conf


def session_auth(settings: dict[str, Any], component: str) -> dict[str, str] | None:
    """User and password of a component: ``password_file`` or BODYSCHEMA_PASSWORD; None when neither is set."""
    from common.access import client_auth, read_password

    password = os.environ.get("BODYSCHEMA_PASSWORD")
    if settings.get("password_file"):
        try:
            password = read_password(settings["password_file"])
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
    if password is None:
        return None
    return client_auth(str(settings.get("user") or component), password)


def open_session(settings: dict[str, Any], component: str = "observer") -> Any:
    """Open the Zenoh session; an unreachable router or refused credentials are a :class:`ConfigError`."""
    import zenoh

    mode = settings.get("mode", "client")
    auth = session_auth(settings, component)
    try:
        return zenoh.open(zenoh_config(mode, settings.get("connect", []), settings.get("listen", []), auth))
    except Exception as exc:  # zenoh raises its own ZError; the reason is its first line
        where = ",".join(settings.get("connect", [])) or "(no endpoint)"
        raise ConfigError(f"cannot open a Zenoh session ({mode} -> {where}): {str(exc).splitlines()[0]}") from None


@dataclass
class Shutdown:
    """Set by SIGINT / SIGTERM; the event loop checks it between messages."""

    event: threading.Event = field(default_factory=threading.Event)

    def install(self) -> None:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, lambda *_: self.event.set())

    @property
    def requested(self) -> bool:
        return self.event.is_set()


class Inbox:
    """The queue between Zenoh callbacks and the event loop: ``(key, payload bytes)`` items."""

    def __init__(self, maxsize: int = 10_000) -> None:
        self.q: queue.Queue[tuple[str, bytes]] = queue.Queue(maxsize)

    def callback(self, kind: str) -> Callable[[Any], None]:
        def on_sample(sample: Any) -> None:
            try:
                self.q.put_nowait((kind, sample.payload.to_bytes()))
            except queue.Full:
                log.warning("inbox full: dropped one %s message", kind)

        return on_sample

    def get(self, timeout: float) -> tuple[str, bytes] | None:
        try:
            return self.q.get(timeout=timeout)
        except queue.Empty:
            return None


def serve_inbox(
    shutdown: Shutdown,
    inbox: Inbox,
    decode: Callable[[bytes], Any],
    handle: Callable[[Any], tuple[Any, str]],
    publish: Callable[[Any], None],
    rejected: RateLimitedLog,
) -> None:
    """The event loop of a shell: decode each payload, hand it to the core, publish what comes back.

    A payload that does not decode, and a message the core refuses, cost one rate-limited log line each.
    """
    from common.messages import MessageError

    while not shutdown.requested:
        item = inbox.get(timeout=0.2)
        if item is None:
            continue
        try:
            msg = decode(item[1])
        except MessageError as exc:
            rejected.warning(str(exc))
            continue
        out, refusal = handle(msg)
        if refusal:
            rejected.warning(refusal)
        if out is not None:
            publish(out)


class RateLimitedLog:
    """One log line per kind of reason at most every ``period`` seconds, with a count of those held back.

    The kind is the reason's first three words ("field 'q' has", "expected a Estimate", ...), so a flood
    of garbage produces a handful of lines, not one per payload.
    """

    def __init__(self, logger: logging.Logger, period: float = 5.0) -> None:
        self.logger, self.period = logger, period
        self.last: dict[str, float] = {}
        self.held: dict[str, int] = {}

    def warning(self, reason: str, *detail: object) -> None:
        now = time.monotonic()
        key = " ".join(reason.split()[:3])
        if now - self.last.get(key, -1e9) >= self.period:
            held = self.held.pop(key, 0)
            suffix = f" (+{held} similar)" if held else ""
            self.logger.warning("rejected: %s%s", reason, suffix, *detail)
            self.last[key] = now
        else:
            self.held[key] = self.held.get(key, 0) + 1


def atomic_write(path: Path, data: bytes, fsync: bool = True) -> None:
    """Write ``data`` to ``path`` so a kill at any moment leaves the old file or the new one, never a torn one.

    ``fsync`` makes the new content reach the disk before the rename (the rename alone survives a killed
    process); to survive a power loss the directory must be fsynced after it too
    (:class:`components.estimator.durable.Disk` does).
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        if fsync:
            os.fsync(fh.fileno())
    os.replace(tmp, path)


def write_text_atomic(path: Path, text: str) -> None:
    """A result file, written so that a kill leaves the old one or the new one, never a torn one."""
    atomic_write(path, text.encode(), fsync=False)


def query_one(session: Any, key: str, timeout: float) -> bytes | None:
    """First OK reply payload of a query, or None when nobody answered in ``timeout`` seconds."""
    payload: bytes | None = query_valid(session, key, timeout, bytes)
    return payload


def query_valid(session: Any, key: str, timeout: float, decode: Callable[[bytes], Any]) -> Any:
    """The first reply of a query that ``decode`` accepts, or None: a reply it refuses (``ValueError``, which
    :class:`common.messages.MessageError` is) is one warning line, and the next reply is tried."""
    try:
        for reply in session.get(key, timeout=timeout):  # lazily: the first good reply returns at once
            if reply.ok is None:
                continue
            try:
                return decode(bytes(reply.ok.payload.to_bytes()))
            except (ValueError, KeyError, TypeError) as exc:
                why = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
                log.warning("ignoring a reply on %s: %s", key, why)
    except Exception as exc:  # a closed session or a routing error: treat as no answer
        log.debug("query %s failed: %s", key, exc)
    return None


def retry(fn: Callable[[], Any], attempts: int, wait: float, shutdown: Shutdown) -> Any:
    """Call ``fn`` until it returns non-None, at most ``attempts`` times, ``wait`` seconds apart."""
    for _ in range(attempts):
        out = fn()
        if out is not None or shutdown.requested:
            return out
        shutdown.event.wait(wait)
    return None


def alive_components(session: Any, key: str, timeout: float = 1.0) -> set[str]:
    """Keys of the liveliness tokens alive under ``key`` right now."""
    try:
        return {str(r.ok.key_expr) for r in session.liveliness().get(key, timeout=timeout) if r.ok is not None}
    except Exception as exc:
        log.debug("liveliness query failed: %s", exc)
        return set()


@contextmanager
def liveliness(session: Any, key: str) -> Iterator[None]:
    token = session.liveliness().declare_token(key)
    try:
        yield
    finally:
        with suppress(Exception):  # already gone with the session
            token.undeclare()


def component_main(
    argv: Sequence[str] | None,
    component: str,
    parser: argparse.ArgumentParser,
    schema: type[CommonSettings],
    serve: Callable[[dict[str, Any], Shutdown], int],
) -> int:
    """Parse flags, merge the settings, set up logging and signals, serve; a ConfigError is one line, exit 2."""
    try:
        settings = load_settings(parser.parse_args(argv), schema)
        setup_logging(settings["log_level"], component)
        shutdown = Shutdown()
        shutdown.install()
        return serve(settings, shutdown)
    except ConfigError as exc:
        print(f"{component}: error: {exc}", file=sys.stderr)
        return 2
