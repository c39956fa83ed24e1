"""One robot's step as every consumer of experience sees it.

The actor's chunker, the local trainer's store and the evaluator all take the same record, so
the seven values of a transition are written once. Frames arrive compressed (``common.codec``),
once each: the record carries the observation *after* the step, the one before it being the
previous record's (or the episode's first observation).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class RobotStep:
    """Robot ``robot``'s step: the action taken, its reward, how the episode ended (``terminal``:
    no bootstrap; ``truncated``: the step limit, ``s'`` still bootstraps) and the compressed
    frames observed after it."""

    robot: int
    top: bytes
    fpv: bytes
    action: int
    reward: float
    terminal: bool = False
    truncated: bool = False

    @property
    def ends_episode(self) -> bool:
        return self.terminal or self.truncated
