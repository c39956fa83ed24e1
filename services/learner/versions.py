"""Weights versions are never reused: a learner makes a version durable before it publishes it.

The run folder holds ``weights.version``, the *ceiling*: the highest version any learner of the
run may have published. Before a learner publishes a version above the ceiling it writes a new
ceiling (temporary file, fsync, rename, folder fsync) a block of :data:`CEILING_BLOCK` versions
higher, so one fsync covers that many publications; a learner that starts takes the version
above the ceiling (and above its checkpoint's and the record's), so a restart, however it
ended, never publishes a number that already named other weights. No lost ``learner.jsonl``
row can change that: the ceiling does not depend on the record.

A run started before the ceiling existed has no file: its first learner falls back to the
estimate from the checkpoint and the record (:func:`first_version`).

Example::

    ceiling = VersionCeiling(read_ceiling(paths.weights_version))
    version = ceiling.first(saved=7, logged=9)        # 10 with no file, else above it
    if (new := ceiling.to_write(version)) is not None:
        write_ceiling(paths.weights_version, new)      # before the publication
        ceiling.written(new)
"""

from __future__ import annotations

import math
import os
from pathlib import Path

from services.learner.update import LOG_EVERY

CEILING_BLOCK = 16  # versions one durable write covers


class CeilingError(ValueError):
    """A ``weights.version`` file that does not hold a version; the message names the file."""


class VersionCeiling:
    """The rule: which version a learner starts at and when the ceiling must be written first.

    ``ceiling`` is what the file holds (None: no file). Pure: no file, clock or thread."""

    def __init__(self, ceiling: int | None, block: int = CEILING_BLOCK) -> None:
        self.ceiling = ceiling
        self.block = block

    def first(self, saved: int | None, logged: int | None) -> int | None:
        """The first version of a learner that starts: one above the ceiling, the checkpoint's
        version and the record's; None when there is no ceiling (the caller estimates)."""
        if self.ceiling is None:
            return None
        return max(v for v in (self.ceiling, saved, logged) if v is not None) + 1

    def to_write(self, version: int) -> int | None:
        """The ceiling to make durable before ``version`` is published, or None when the one
        written already covers it."""
        if self.ceiling is not None and version <= self.ceiling:
            return None
        return version + self.block - 1

    def covers(self, version: int) -> bool:
        """Whether ``version`` may be published (it is at or below the durable ceiling)."""
        return self.ceiling is not None and version <= self.ceiling

    def written(self, ceiling: int) -> None:
        """The caller wrote ``ceiling`` durably."""
        self.ceiling = ceiling


def first_version(saved: int | None, logged: int | None, publish_every_updates: int) -> int:
    """The weights version a learner starts at: 0 in a new run; after a restart, one above
    every version the learners before it can have published, so versions never go back and
    the actors take the new weights at once.

    ``saved`` is the checkpoint's version, ``logged`` that of the last line of
    ``learner.jsonl``. A learner writes a line as it starts and one every ``LOG_EVERY``
    updates, and publishes once every ``publish_every_updates``, so past its last line it can
    have published at most ``ceil(LOG_EVERY / publish_every_updates)`` more versions before it
    was killed: the start is ``max(saved, logged)`` plus that plus one. Lines are flushed at
    once and the checkpoint is fsynced, so a SIGKILL loses neither; the checkpoint alone would
    not do, being up to ``checkpoint_interval_s`` old. Asking the live actors which version
    they hold would miss the actors that have gone, whose rows are still in the replay and
    measured for the policy lag; the record covers them too. Should the lines be lost as well
    (a power cut), the actors still take a lower version, since it comes from a learner
    incarnation they have never seen (:class:`~common.wire.Weights`).
    """
    known = [v for v in (saved, logged) if v is not None]
    if not known:
        return 0
    return max(known) + math.ceil(LOG_EVERY / publish_every_updates) + 1


def read_ceiling(path: Path) -> int | None:
    """The version in ``path``; None when there is no such file.

    Raises:
        CeilingError: the file holds something other than a non-negative integer.
    """
    try:
        text = path.read_text(encoding="ascii", errors="replace").strip()
    except FileNotFoundError:
        return None
    if not text.isdigit():
        raise CeilingError(f"{path}: {text[:40]!r} is not a weights version")
    return int(text)


def write_ceiling(path: Path, ceiling: int) -> None:
    """Write ``ceiling`` into ``path`` durably; nothing half-written stays behind.

    Raises:
        OSError: it could not be written (e.g. a full disk); the file holds the previous value.
    """
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "w", encoding="ascii") as f:
            f.write(f"{ceiling}\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError:
        tmp.unlink(missing_ok=True)
        raise
    fd = os.open(path.parent, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
