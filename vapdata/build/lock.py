"""One build per shard directory at a time: a lock file holding the builder's pid, host
and start time.

A whole build takes ``build.lock``; a ``--part i/n`` build takes its own part lock, so
the parts of a cluster array job still run side by side, but never beside a whole build.
A second build fails at once naming the holder (or waits with ``wait=True``); a lock
left by a dead process of this host is taken over with a warning. Locks on other hosts
cannot be probed and are only ever released by their holder (or by deleting the file).
"""

from __future__ import annotations

import json
import logging
import os
import random
import socket
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from vapdata.errors import UsageError
from vapdata.index import part_tag

log = logging.getLogger(__name__)

WHOLE_LOCK = "build.lock"
POLL_S = 1.0


class BuildLockedError(UsageError, RuntimeError):
    """Another build holds the shard directory (the message names it and the fix)."""


@dataclass(frozen=True)
class LockHolder:
    """Who holds a lock file: process id, host name, start time, command line."""

    pid: int
    host: str
    started: str
    command: str = ""

    @classmethod
    def this_process(cls, command: str) -> LockHolder:
        return cls(os.getpid(), socket.gethostname(), time.strftime("%Y-%m-%dT%H:%M:%S"), command)

    def alive(self) -> bool:
        """False only when the holder is known to be gone (a dead pid on this host)."""
        if self.host != socket.gethostname():
            return True
        try:
            os.kill(self.pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:
            return True
        return True

    def describe(self) -> str:
        return f"pid {self.pid} on {self.host} since {self.started}" + (
            f" ({self.command})" if self.command else ""
        )


def lock_name(part: int = 1, n_parts: int = 1) -> str:
    """``build.lock`` for a whole build, ``build.part-PPP-of-NNN.lock`` for a part."""
    return WHOLE_LOCK if n_parts == 1 else f"build.{part_tag(part, n_parts)}.lock"


def read_holder(path: Path) -> LockHolder | None:
    """The holder recorded in a lock file (None if it vanished or is unreadable)."""
    try:
        return LockHolder(**json.loads(path.read_text()))
    except FileNotFoundError:
        return None
    except (ValueError, TypeError):
        return LockHolder(-1, "?", "?", f"unreadable lock file {path.name}")


def live_locks(out_dir: Path) -> list[tuple[Path, LockHolder]]:
    """The lock files of ``out_dir`` whose holder may still be running."""
    found = []
    for path in sorted(Path(out_dir).glob("build*.lock")):
        holder = read_holder(path)
        if holder is not None and holder.alive():
            found.append((path, holder))
    return found


class BuildLock:
    """Context manager holding the lock of one build (whole or ``--part``) of ``out_dir``."""

    def __init__(self, out_dir: str | os.PathLike, part: tuple[int, int] = (1, 1), command: str = "",
                 wait: bool = False) -> None:
        self.out_dir = Path(out_dir)
        self.path = self.out_dir / lock_name(*part)
        self.whole = part[1] == 1
        self.holder = LockHolder.this_process(command)
        self.wait = wait
        self.took_over: LockHolder | None = None

    def __enter__(self) -> BuildLock:
        while True:
            conflict = self._try_acquire()
            if conflict is None:
                return self
            if not self.wait:
                raise BuildLockedError(
                    f"{conflict[0]}: another build of {self.out_dir} is running ({conflict[1].describe()}); "
                    "wait for it, pass --wait, or delete the lock file if that process is gone"
                )
            log.info("waiting for the build of %s (%s)", self.out_dir, conflict[1].describe())
            time.sleep(POLL_S * (0.5 + random.random()))  # jitter: two waiters do not collide forever

    def __exit__(self, *exc_info: object) -> None:
        if read_holder(self.path) == self.holder:
            self.path.unlink(missing_ok=True)

    def _try_acquire(self) -> tuple[Path, LockHolder] | None:
        """Take the lock file, then check for conflicting locks; the conflict if any."""
        self.out_dir.mkdir(parents=True, exist_ok=True)
        while not self._create():
            holder = read_holder(self.path)
            if holder is None:
                continue  # released meanwhile: try again
            if holder.alive():
                return self.path, holder
            log.warning("%s: taking over the lock of a build that is gone (%s)", self.path, holder.describe())
            self.took_over = holder
            self.path.unlink(missing_ok=True)
        others = [(p, h) for p, h in live_locks(self.out_dir)
                  if p != self.path and (self.whole or p.name == WHOLE_LOCK)]
        if others:
            self.path.unlink(missing_ok=True)
            return others[0]
        return None

    def _create(self) -> bool:
        """Create the lock file with our holder record, atomically (a complete file or
        none: written aside, then hard-linked into place); False if it exists."""
        tmp = self.path.with_name(f".{self.path.name}.{self.holder.pid}.tmp")
        tmp.write_text(json.dumps(asdict(self.holder)))
        try:
            os.link(tmp, self.path)
        except FileExistsError:
            return False
        finally:
            tmp.unlink(missing_ok=True)
        return True
