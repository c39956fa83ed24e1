"""The run record: everything one run keeps under ``<root_dir>/<run>/``, owned here.

- :class:`RunPaths`: every file's path (config, episode and learner logs, checkpoint, replay
  snapshot and log, supervisord's config and the services' logs), so no other module spells a
  name;
- :class:`EpisodeRow` and :class:`LearnerRow`: the schema of a line of ``episodes.jsonl`` and of
  ``learner.jsonl``, the same for the local trainer and the learner service (a field a writer
  does not know is left out of its line);
- :class:`RunRecord`: the writer, one JSON line per row, flushed at once.

The two JSON-lines files are only ever appended to, by one writer at a time, also across
restarts: nothing is rewritten or dropped. Every line carries the ``incarnation`` of the
process that wrote it (:func:`new_incarnation`, drawn once per process), so the lines of a
learner killed after its last checkpoint stay, told apart from those of the one that resumed
(``learner.jsonl`` may then repeat an update count). Episode numbers continue from the last
line on disk (:func:`last_row`), so they never repeat. A last line cut short by a kill is
ended with a newline before anything is appended, so it stays one unreadable line, which
readers skip, and never swallows the next row.

Readers (``tfd report``) use :class:`RunPaths` and the row field names too.

Every row also goes into a TensorBoard event file in the run's folder
(:mod:`common.tensorboard`), so ``tensorboard --logdir runs`` overlays runs and seeds: per
episode, against the run's environment steps, ``train/score``, ``train/successes_last_100``
(the number of successes, ``docs/paper.md`` §6), ``train/episode_steps`` and, from the local
trainer, ``train/epsilon``; per learner line, against updates, ``learner/loss``,
``learner/mean_q``, ``learner/updates_per_s``, ``learner/replay_size`` and the policy lag,
``learner/lag_versions_p95`` and ``learner/lag_s_p95``. A fresh run removes the old event files
with the rest of the record.
"""

from __future__ import annotations

import collections
import json
import os
import secrets
from collections import deque
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from common.config import Config, RunConfig, to_toml
from common.diskspace import is_disk_full
from common.tensorboard import EventWriter
from common.wire import EpisodeEnd

HELD_LINES = 10_000  # rows of one file waiting on a full disk; more drop the oldest (counted)
SUCCESS_WINDOW = 100  # episodes of the number of successes (docs/paper.md §6)
TAIL_BYTES = 1 << 16  # of episodes.jsonl read at opening: well over SUCCESS_WINDOW lines


class _File:
    """A file (or folder) of the run, read as an attribute of :class:`RunPaths`."""

    def __init__(self, name: str) -> None:
        self.name = name

    def __get__(self, paths: RunPaths, owner: type[RunPaths]) -> Path:
        return paths.dir / self.name


@dataclass(frozen=True)
class RunPaths:
    """The files of the run in folder ``dir``."""

    dir: Path

    @classmethod
    def of(cls, run: RunConfig) -> RunPaths:
        return cls(Path(run.root_dir) / run.name)

    config = _File("config.toml")  # the resolved configuration every service starts from
    episodes = _File("episodes.jsonl")
    learner = _File("learner.jsonl")
    checkpoint = _File("checkpoint.safetensors")
    checkpoint_prev = _File("checkpoint.prev.safetensors")  # the one before, should it be damaged
    replay_snapshot = _File("replay.snap")
    replay_log = _File("replay")  # the replay's log segments (services/replay/log.py)
    replay_damaged = _File("replay-damaged")  # set aside by `tfd replay --start-empty`
    weights_version = _File("weights.version")  # the highest version ever published (ceiling)
    supervisord_conf = _File("supervisord.conf")
    supervisord_log = _File("supervisord.log")  # supervisord's own lines (the console reads them)
    supervisord_pid = _File("supervisord.pid")  # while `tfd up` runs the stack
    crash_loops = _File("crash-loops.json")  # the services in a crash loop (services.crashloop)
    logs = _File("logs")  # one <service>.log per service started by `tfd up`

    def events(self) -> list[Path]:
        """The TensorBoard event files of the run (:mod:`common.tensorboard`)."""
        return sorted(self.dir.glob("events.out.tfevents.*"))

    def actor_spool(self, actor: int) -> Path:
        """Actor ``actor``'s chunks not yet acknowledged (:mod:`services.actor.spool`)."""
        return self.dir / f"actor-{actor}.spool"


@dataclass(frozen=True)
class EpisodeRow:
    """One finished episode: the actor's :class:`~common.wire.EpisodeEnd` numbered in the run.
    ``episode`` counts the run's episodes from 1 in the order they were recorded (the actor's own
    count is written as ``actor_episode``); ``time`` is seconds of training; ``epsilon`` is
    known to the local trainer only."""

    episode: int
    end: EpisodeEnd
    time: float
    epsilon: float | None = None

    def as_dict(self) -> dict[str, Any]:
        e = self.end
        row: dict[str, Any] = {
            "episode": self.episode, "actor": e.actor, "actor_episode": e.episode,
            "robots": e.robots, "score": round(e.score, 4), "success": e.success,
            "collisions": e.collisions, "steps": e.steps, "global_step": e.global_step,
            "time": round(self.time, 2),
        }  # fmt: skip
        if self.epsilon is not None:
            row["epsilon"] = round(self.epsilon, 4)
        return row


@dataclass(frozen=True)
class LearnerRow:
    """The mean of the last updates' figures, every so many updates.

    The learner service also writes a line as it starts, before its first publication: its
    update count and first ``weights_version``, without ``loss`` and ``updates_per_s``, so even
    a learner killed before its first window leaves its versions on record. It also writes the
    policy lag of the rows it trained in those updates (only rows whose acting weights version
    is known): ``lag_versions_*``, its version minus the row's, and ``lag_s_*``, seconds from
    the publication of the row's version to its training (rows of versions it published
    itself). ``skipped_updates`` (updates with a non-finite loss or gradient, not applied) and
    ``bad_samples`` (sample replies the learner service skipped) count from the start of the
    writing process (its ``incarnation``); lines written before they existed lack them."""

    update: int
    loss: float | None = None  # None only in the learner service's starting line
    updates_per_s: float | None = None  # over the updates since the line before
    mean_q: float | None = None
    global_step: int | None = None  # the local trainer's env steps
    weights_version: int | None = None  # the learner service's
    time: float | None = None
    lag_versions_mean: float | None = None
    lag_versions_p50: float | None = None
    lag_versions_p95: float | None = None
    lag_s_mean: float | None = None
    lag_s_p50: float | None = None
    lag_s_p95: float | None = None
    skipped_updates: int | None = None
    bad_samples: int | None = None  # the learner service's
    replay_size: int | None = None  # transitions stored (the learner service: as last published)


def new_incarnation() -> int:
    """A random 63-bit id for a writing process, drawn once at its start: its lines in the
    record and, for the learner service, its weights messages carry it."""
    return secrets.randbits(63)


def _line(row: EpisodeRow | LearnerRow, incarnation: int) -> str:
    fields = row.as_dict() if isinstance(row, EpisodeRow) else asdict(row)
    fields["incarnation"] = incarnation
    return json.dumps({k: v for k, v in fields.items() if v is not None}) + "\n"


def _row(line: bytes, key: str) -> dict[str, Any] | None:
    try:
        row = json.loads(line)
    except (ValueError, RecursionError):
        return None
    value = row.get(key) if isinstance(row, dict) else None
    return row if isinstance(value, int) and not isinstance(value, bool) else None


def last_row(path: Path, key: str) -> dict[str, Any] | None:
    """The last line of a JSON-lines file that is an object with an integer ``key``, or None.
    Lines that are not (a line cut short by a kill is not JSON) are passed over; only the
    file's tail is read unless it holds no such line."""
    try:
        f = open(path, "rb")  # noqa: SIM115 - closed below
    except FileNotFoundError:
        return None
    with f:
        end = f.seek(0, os.SEEK_END)
        block = 1 << 16
        while True:
            start = max(0, end - block)
            f.seek(start)
            lines = f.read(end - start).split(b"\n")
            whole = lines[1:] if start > 0 else lines  # a first line cut here is read again
            for line in reversed(whole):
                row = _row(line, key)
                if row is not None:
                    return row
            if start == 0:
                return None
            block *= 4


class _Lines:
    """One JSON-lines file of the record, appended to with one unbuffered write per line.

    A last line cut short (by a kill, or by a write a full disk refused halfway) is ended with a
    newline before the next line, so it stays one unreadable line, which readers skip, and
    never swallows the next row. A line the disk has no space for waits, in order, to be
    written before the next one (or at :meth:`flush`); past :data:`HELD_LINES` waiting the
    oldest is dropped (counted in :attr:`lost`)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND | os.O_CLOEXEC, 0o644)
        self._cut = False
        self._held: collections.deque[str] = collections.deque()
        self.lost = 0
        size = os.fstat(self._fd).st_size
        if size > 0:
            with open(path, "rb") as f:
                f.seek(size - 1)
                self._cut = f.read(1) != b"\n"

    def write(self, line: str) -> bool:
        """Append ``line`` (ending in a newline) after the lines still waiting; False when the
        disk is full (the line waits).

        Raises:
            OSError: the write failed for another reason than a full disk.
        """
        self._held.append(line)
        if len(self._held) > HELD_LINES:
            self._held.popleft()
            self.lost += 1
        return self.flush()

    def flush(self) -> bool:
        """Write the lines waiting; False while the disk refuses them."""
        while self._held:
            data = (("\n" if self._cut else "") + self._held[0]).encode()
            try:
                written = os.write(self._fd, data)
            except OSError as exc:
                if not is_disk_full(exc):
                    raise
                written = -1
            if written != len(data):
                self._cut = self._cut or written > 0
                return False
            self._cut = False
            self._held.popleft()
        return True

    def close(self) -> None:
        self.flush()
        os.close(self._fd)


class RunRecord:
    """The writer of one run's record: writes the resolved config, appends rows, each with
    ``incarnation``.

    At opening it reads where the files ended: :attr:`last_episode`, the ``episode`` of the last
    readable line of ``episodes.jsonl`` (0 when none), from which the writer numbers on, and
    :attr:`last_learner`, the last readable line of ``learner.jsonl`` (None when none). A row
    a full disk refuses is not written and :meth:`episode` or :meth:`learner` returns False
    (the caller says so in its status): it waits to be written (:meth:`flush`); nothing
    stops."""

    def __init__(self, config: Config, fresh: bool, incarnation: int) -> None:
        self.paths = RunPaths.of(config.run)
        self.dir = self.paths.dir
        self.dir.mkdir(parents=True, exist_ok=True)
        self.checkpoint = self.paths.checkpoint
        self.incarnation = incarnation
        if fresh:
            p = self.paths
            for path in (p.episodes, p.learner, p.checkpoint, p.checkpoint_prev, *p.events()):
                path.unlink(missing_ok=True)
        self.config_written = True  # False: a full disk kept config.toml from being rewritten
        try:
            write_config(self.paths, config)
        except OSError as exc:
            if not is_disk_full(exc):
                raise
            self.config_written = False
        last = last_row(self.paths.episodes, "episode")
        self.last_episode = int(last["episode"]) if last is not None else 0
        self.last_learner = last_row(self.paths.learner, "update")
        self._recent = deque(recent_successes(self.paths.episodes), maxlen=SUCCESS_WINDOW)
        self._episodes = _Lines(self.paths.episodes)
        self._learner = _Lines(self.paths.learner)
        self._events = EventWriter(self.dir)

    def episode(self, row: EpisodeRow) -> bool:
        written = self._episodes.write(_line(row, self.incarnation))
        e = row.end
        self._recent.append(e.success)
        self._events.scalars(
            e.global_step,
            {
                "train/score": e.score, "train/successes_last_100": sum(self._recent),
                "train/episode_steps": e.steps, "train/epsilon": row.epsilon,
            },
        )  # fmt: skip
        return written

    def learner(self, row: LearnerRow) -> bool:
        written = self._learner.write(_line(row, self.incarnation))
        self._events.scalars(
            row.update,
            {
                "learner/loss": row.loss, "learner/mean_q": row.mean_q,
                "learner/updates_per_s": row.updates_per_s, "learner/replay_size": row.replay_size,
                "learner/lag_versions_p95": row.lag_versions_p95,
                "learner/lag_s_p95": row.lag_s_p95,
            },
        )  # fmt: skip
        return written

    def flush(self) -> bool:
        """Write the rows a full disk held back; False while it still refuses them."""
        return self._episodes.flush() and self._learner.flush()

    @property
    def lost(self) -> int:
        """Rows dropped since this writer opened: more than :data:`HELD_LINES` waited on a full
        disk."""
        return self._episodes.lost + self._learner.lost

    def close(self) -> None:
        self._episodes.close()
        self._learner.close()
        self._events.close()


def recent_successes(episodes: Path) -> list[bool]:
    """The ``success`` of the last :data:`SUCCESS_WINDOW` readable lines of ``episodes``, so a
    resumed run's ``train/successes_last_100`` goes on from where it was."""
    try:
        with open(episodes, "rb") as f:
            f.seek(max(0, f.seek(0, os.SEEK_END) - TAIL_BYTES))
            lines = f.read().split(b"\n")
    except FileNotFoundError:
        return []
    rows = (_row(line, "episode") for line in lines)
    return [bool(r.get("success")) for r in rows if r is not None][-SUCCESS_WINDOW:]


def write_config(paths: RunPaths, config: Config) -> Path:
    """Write the resolved config whole (other services may be reading it: swap, never
    truncate); returns its path. A write that fails leaves no temporary file behind.

    Raises:
        OSError: it could not be written (e.g. a full disk); the previous file is kept.
    """
    paths.dir.mkdir(parents=True, exist_ok=True)
    tmp = paths.config.with_name(paths.config.name + ".tmp")
    try:
        tmp.write_text(to_toml(config))
        tmp.replace(paths.config)
    except OSError:
        tmp.unlink(missing_ok=True)
        raise
    return paths.config
