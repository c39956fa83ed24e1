"""The run record: everything one run keeps under ``<root_dir>/<run>/``, owned here.

- :class:`RunPaths`: every file's path (config, episode and learner logs, checkpoint, replay
  snapshot, supervisord's config and the services' logs), so no other module spells a name;
- :class:`EpisodeRow` and :class:`LearnerRow`: the schema of a line of ``episodes.jsonl`` and of
  ``learner.jsonl``, the same for the local trainer and the learner service (a field a writer
  does not know is left out of its line);
- :class:`RunRecord`: the writer, one JSON line per row, flushed at once.

Readers (``tfd report``) use :class:`RunPaths` and the row field names too.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, TextIO

from common.config import Config, RunConfig, to_toml
from common.wire import EpisodeEnd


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
    replay_snapshot = _File("replay.snap")
    supervisord_conf = _File("supervisord.conf")
    logs = _File("logs")  # one <service>.log per service started by `tfd up`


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

    The learner service also writes the policy lag of the rows it trained in those updates (only
    rows whose acting weights version is known): ``lag_versions_*``, its version minus the
    row's, and ``lag_s_*``, seconds from the publication of the row's version to its training
    (rows of versions it published itself)."""

    update: int
    loss: float
    updates_per_s: float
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


def _line(row: EpisodeRow | LearnerRow) -> str:
    fields = row.as_dict() if isinstance(row, EpisodeRow) else asdict(row)
    return json.dumps({k: v for k, v in fields.items() if v is not None}) + "\n"


def _field(line: str, key: str) -> int:
    """An integer field of a JSON line; a line that cannot be read counts as past the end."""
    try:
        return int(json.loads(line)[key])
    except (ValueError, KeyError, TypeError):
        return 1 << 62


class RunRecord:
    """The writer of one run's record: writes the resolved config, appends rows."""

    def __init__(self, config: Config, fresh: bool) -> None:
        self.paths = RunPaths.of(config.run)
        self.dir = self.paths.dir
        self.dir.mkdir(parents=True, exist_ok=True)
        self.checkpoint = self.paths.checkpoint
        if fresh:
            for path in (self.paths.episodes, self.paths.learner, self.paths.checkpoint):
                path.unlink(missing_ok=True)
        write_config(self.paths, config)
        self._episodes: TextIO = open(self.paths.episodes, "a", encoding="utf-8")  # noqa: SIM115
        self._learner: TextIO = open(self.paths.learner, "a", encoding="utf-8")  # noqa: SIM115

    def trim(self, episodes: int, updates: int) -> None:
        """After a resume: drop lines written after the checkpoint, so numbering never repeats."""
        for handle, path, key, last in (
            (self._episodes, self.paths.episodes, "episode", episodes),
            (self._learner, self.paths.learner, "update", updates),
        ):
            handle.flush()
            kept = [
                line
                for line in path.read_text(encoding="utf-8").splitlines()
                if line.strip() and _field(line, key) <= last
            ]
            path.write_text("".join(line + "\n" for line in kept), encoding="utf-8")

    def episode(self, row: EpisodeRow) -> None:
        self._write(self._episodes, row)

    def learner(self, row: LearnerRow) -> None:
        self._write(self._learner, row)

    @staticmethod
    def _write(handle: TextIO, row: Any) -> None:
        handle.write(_line(row))
        handle.flush()

    def close(self) -> None:
        self._episodes.close()
        self._learner.close()


def write_config(paths: RunPaths, config: Config) -> Path:
    """Write the resolved config whole (other services may be reading it: swap, never
    truncate); returns its path."""
    paths.dir.mkdir(parents=True, exist_ok=True)
    tmp = paths.config.with_name(paths.config.name + ".tmp")
    tmp.write_text(to_toml(config))
    tmp.replace(paths.config)
    return paths.config
