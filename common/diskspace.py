"""A full disk is a state, not a crash: what a service could not write, and when to say so.

Every writer of a service (the replay's log and snapshot, an actor's spool, the learner's
checkpoint, weights ceiling and run record, the config files) catches a write that fails for
want of space (:func:`is_disk_full`), leaves nothing half-written behind, and reports it to the
service's :class:`DiskState` under a name (``"log"``, ``"snapshot"``, ...). The service keeps
running; its status says ``disk_full`` (the names, comma-separated, ``""`` when all is written)
and ``free_bytes``, and its log says it once at the first failure, then once a minute, and once
more when the write succeeds again (:meth:`DiskState.written`): the service retries by itself,
so space that comes back is used without a restart.

Example::

    disk = DiskState(log_every_s=60)
    line = disk.failed(now, "snapshot", free=4096)     # a line to log, or None
    ...
    line = disk.written(now, "snapshot")               # "space again for snapshot ..." once
"""

from __future__ import annotations

import errno
import logging
import shutil
import threading
from pathlib import Path

LOG_EVERY_S = 60.0
FULL_ERRNOS = (errno.ENOSPC, errno.EDQUOT)


def is_disk_full(exc: BaseException) -> bool:
    """Whether ``exc`` is a write refused for want of space (or of quota)."""
    return isinstance(exc, OSError) and exc.errno in FULL_ERRNOS


def free_bytes(path: Path) -> int:
    """Bytes free to this user on the file system of ``path`` (or of its nearest existing
    parent); -1 when it cannot be told."""
    for candidate in (path, *path.parents):
        try:
            return shutil.disk_usage(candidate).free
        except OSError:
            continue
    return -1


class DiskState:
    """The writes a service could not make, by name, and the rate it says so at. Thread-safe
    (the replay's snapshot thread and insert worker report to one); the clock is passed in."""

    def __init__(self, log_every_s: float = LOG_EVERY_S) -> None:
        self.log_every_s = log_every_s
        self._lock = threading.Lock()
        self._failing: dict[str, float] = {}  # name -> when its failure was last logged
        self.free = -1  # bytes free at the last failure

    def failed(self, now: float, what: str, free: int) -> str | None:
        """``what`` could not be written; returns the line to log (the first failure, then at
        most one a :attr:`log_every_s`), else None."""
        with self._lock:
            self.free = free
            last = self._failing.get(what)
            if last is not None and now - last < self.log_every_s:
                return None
            self._failing[what] = now
            again = "still " if last is not None else ""
        return f"disk full: {again}cannot write the {what} ({free} bytes free); retrying"

    def written(self, now: float, what: str) -> str | None:
        """``what`` was written; returns the line to log when it had been failing, else None."""
        with self._lock:
            if self._failing.pop(what, None) is None:
                return None
        return f"disk space again: the {what} is written"

    def say_failed(self, log: logging.Logger, now: float, what: str, folder: Path) -> None:
        """:meth:`failed`, with the bytes free on ``folder``'s disk, logged as an ERROR."""
        line = self.failed(now, what, free_bytes(folder))
        if line is not None:
            log.error("%s", line)

    def say_written(self, log: logging.Logger, now: float, what: str) -> None:
        """:meth:`written`, logged when it ends a failure."""
        line = self.written(now, what)
        if line is not None:
            log.info("%s", line)

    @property
    def full(self) -> str:
        """What cannot be written now, comma-separated; ``""`` when everything is."""
        with self._lock:
            return ",".join(sorted(self._failing))
