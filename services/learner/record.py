"""The run record of DESIGN: ``runs/<run>/config.toml``, ``episodes.jsonl``, ``learner.jsonl``
and the checkpoint, written by the local trainer and by the learner service."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, TextIO

from common.config import Config, to_toml
from services.learner import checkpoint


def _field(line: str, key: str) -> int:
    """An integer field of a JSON line; a line that cannot be read counts as past the end."""
    try:
        return int(json.loads(line)[key])
    except (ValueError, KeyError, TypeError):
        return 1 << 62


class RunRecord:
    """The files of one run; appends JSON lines and flushes each one."""

    def __init__(self, config: Config, fresh: bool) -> None:
        self.dir = Path(config.run.root_dir) / config.run.name
        self.dir.mkdir(parents=True, exist_ok=True)
        self.checkpoint = self.dir / checkpoint.FILENAME
        if fresh:
            for name in ("episodes.jsonl", "learner.jsonl", checkpoint.FILENAME):
                (self.dir / name).unlink(missing_ok=True)
        tmp = self.dir / "config.toml.tmp"  # other services may be reading it: swap it whole
        tmp.write_text(to_toml(config))
        tmp.replace(self.dir / "config.toml")
        self._episodes: TextIO = open(self.dir / "episodes.jsonl", "a", encoding="utf-8")  # noqa: SIM115
        self._learner: TextIO = open(self.dir / "learner.jsonl", "a", encoding="utf-8")  # noqa: SIM115

    def trim(self, episodes: int, updates: int) -> None:
        """After a resume: drop lines written after the checkpoint, so numbering never repeats."""
        for handle, name, key, last in (
            (self._episodes, "episodes.jsonl", "episode", episodes),
            (self._learner, "learner.jsonl", "update", updates),
        ):
            handle.flush()
            path = self.dir / name
            kept = [
                line
                for line in path.read_text(encoding="utf-8").splitlines()
                if line.strip() and _field(line, key) <= last
            ]
            path.write_text("".join(line + "\n" for line in kept), encoding="utf-8")

    def episode(self, row: dict[str, Any]) -> None:
        self._episodes.write(json.dumps(row) + "\n")
        self._episodes.flush()

    def learner(self, row: dict[str, Any]) -> None:
        self._learner.write(json.dumps(row) + "\n")
        self._learner.flush()

    def close(self) -> None:
        self._episodes.close()
        self._learner.close()
