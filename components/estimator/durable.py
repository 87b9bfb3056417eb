"""How the estimator's files reach the disk, and a model of what a power loss leaves of them.

The estimator keeps a journal (one line per sample, appended before the sample's estimate goes out) and a
state file (replaced atomically every few samples). A killed process loses nothing: the page cache
survives it. A power loss keeps only what was fsynced, so the order of the calls below is the contract:

- a journal line is appended, and fsynced (in the background) after its estimate is published;
- before a state file is written, the journal lines it covers are fsynced;
- a state file is written to a temporary file, fsynced, renamed over the old one, and the directory is
  fsynced (else the rename itself may be lost, or the new name reach the disk before the new content).

:class:`Disk` does these on the real file system; :class:`DiskModel` follows the same calls and says, at any
moment, what a disk would hold after a power loss (only what was fsynced; unsynced appended bytes lost, or
torn part-way), which is how ``tests/test_crash_consistency.py`` checks every crash point.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

from common.runtime import atomic_write


class Disk:
    """The estimator's file operations, durable in the order the module docstring gives."""

    def __init__(self) -> None:
        self._open: dict[Path, IO[bytes]] = {}

    def append(self, path: Path, data: bytes) -> None:
        """Append ``data`` to ``path`` (kept open: one write per sample, no fsync)."""
        fh = self._open.get(path)
        if fh is None or fh.closed:
            path.parent.mkdir(parents=True, exist_ok=True)
            fh = open(path, "ab", buffering=0)  # noqa: SIM115 (kept open across appends)
            self._open[path] = fh
        fh.write(data)

    def sync(self, path: Path) -> None:
        """fsync what was appended to ``path`` so far."""
        fh = self._open.get(path)
        if fh is not None and not fh.closed:
            os.fsync(fh.fileno())

    def replace(self, path: Path, data: bytes) -> None:
        """``path`` holds ``data``, old or new whatever happens: temporary file, fsync, rename, directory fsync."""
        self.close(path)
        atomic_write(path, data, fsync=True)
        self._sync_dir(path.parent)  # else the rename itself may not survive

    def remove(self, path: Path) -> None:
        self.close(path)
        path.unlink(missing_ok=True)
        self._sync_dir(path.parent)

    def close(self, path: Path) -> None:
        fh = self._open.pop(path, None)
        if fh is not None:
            fh.close()

    @staticmethod
    def _sync_dir(directory: Path) -> None:
        fd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


@dataclass
class DiskModel(Disk):
    """A :class:`Disk` that also follows what a power loss would leave: ``durable`` per file (its content as of
        its last fsync, or its last directory-fsynced replace), ``volatile`` the rest (written, not yet synced).
        ``crash_points`` holds what a loss would leave after every call: the durable files after each call that
    made something durable, and after each append the durable files with the unsynced bytes torn half-way."""

    durable: dict[Path, bytes] = field(default_factory=dict)
    volatile: dict[Path, bytes] = field(default_factory=dict)
    crash_points: list[dict[Path, bytes]] = field(default_factory=list)

    def __post_init__(self) -> None:
        super().__init__()

    def append(self, path: Path, data: bytes) -> None:
        super().append(path, data)
        self.volatile[path] = self.volatile.get(path, self.durable.get(path, b"")) + data
        self.crash_points.append(self.torn())  # a loss now: this line (and any unsynced before it) torn

    def sync(self, path: Path) -> None:
        super().sync(path)
        if path in self.volatile:
            self.durable[path] = self.volatile[path]
            self._point()

    def replace(self, path: Path, data: bytes) -> None:
        super().replace(path, data)
        self.durable[path] = self.volatile[path] = data
        self._point()

    def remove(self, path: Path) -> None:
        super().remove(path)
        self.durable.pop(path, None)
        self.volatile.pop(path, None)
        self._point()

    def torn(self) -> dict[Path, bytes]:
        """The durable files with half of each file's unsynced bytes (a write torn by the loss)."""
        out = dict(self.durable)
        for path, data in self.volatile.items():
            base = self.durable.get(path, b"")
            if data.startswith(base) and len(data) > len(base):
                out[path] = data[: len(base) + (len(data) - len(base)) // 2]
        return out

    def _point(self) -> None:
        self.crash_points.append(dict(self.durable))
