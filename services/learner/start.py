"""Where a run's learner starts: restored from the newest checkpoint of the run's folder that
verifies, else the one before (:func:`~services.learner.checkpoint.resume`), its episodes
counted on from the record, and for the learner service its first weights version.

The learner service and the local trainer resume the same way (:func:`resume_run`), each
saying in its own way (its log, its output) why it passed over a checkpoint. The service then
numbers its weights above every version ever published (:func:`first_weights_version`): one
above the run's ``weights.version`` ceiling (:mod:`services.learner.versions`), or, in a run
from before the ceiling, the estimate from the checkpoint and ``learner.jsonl``
(:func:`~services.learner.versions.first_version`).

Example::

    start = resume_run(learner, record, say=print)
    ceiling, version = first_weights_version(learner, record, start, publish_every_updates)
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.run_record import RunRecord
from services.learner import checkpoint
from services.learner.update import Learner
from services.learner.versions import CeilingError, VersionCeiling, first_version, read_ceiling

log = logging.getLogger("tfd.learner")


@dataclass(frozen=True)
class RunStart:
    """What :func:`resume_run` found: the checkpoint restored (None: none to resume), its
    counters (empty without one), and the episodes recorded so far (the checkpoint's or the
    record's, whichever is further on)."""

    path: Path | None
    counters: dict[str, Any]
    episodes: int


def resume_run(learner: Learner, record: RunRecord, say: Callable[[str], None]) -> RunStart:
    """Restore ``learner`` from the run's checkpoint, else the one before; ``say`` is told why
    each newer file was passed over.

    Raises:
        CheckpointError: checkpoints exist but none can be used (the message says why).
    """
    paths = record.paths
    resumed = checkpoint.resume([paths.checkpoint, paths.checkpoint_prev], learner)
    if resumed is None:
        return RunStart(None, {}, record.last_episode)
    for reason in resumed.skipped:
        say(f"checkpoint not used: {reason}")
    episodes = max(int(resumed.counters.get("episodes", 0)), record.last_episode)
    return RunStart(resumed.path, resumed.counters, episodes)


def first_weights_version(
    learner: Learner, record: RunRecord, start: RunStart, publish_every_updates: int
) -> tuple[VersionCeiling, int]:
    """The run's version ceiling as read (an unreadable file is logged and numbered past) and
    the first weights version of a learner service started at ``start``."""
    saved: int | None = None
    if start.path is not None:
        every = publish_every_updates
        saved = int(start.counters.get("weights_version", learner.updates // every))
    logged = (record.last_learner or {}).get("weights_version")
    logged = logged if isinstance(logged, int) else None
    ceiling = VersionCeiling(None)
    try:
        ceiling = VersionCeiling(read_ceiling(record.paths.weights_version))
    except CeilingError as exc:
        log.warning("%s: numbering from the checkpoint and the record instead", exc)
    version = ceiling.first(saved, logged)
    if version is None:  # a run from before the ceiling, or a new one
        version = first_version(saved, logged, publish_every_updates)
    return ceiling, version
