"""The run's env steps as one actor sees them, and the epsilon it acts with there.

The replay counts every actor's transitions; its stats (``ReplayStatus``) arrive now and then.
Between two, this actor's own steps are added to the replay's last count, so epsilon never lags
behind what the actor itself has done. Pure: the caller hands it the replay's count and its own.

Example::

    steps = RunSteps(config.exploration, robots=2, actor=0, actors=4)
    steps.on_replay_inserted(2_000, env_steps=300)  # 2,000 transitions = 1,000 env steps
    steps.global_step(env_steps=310)                # 1,010
    steps.epsilon(env_steps=310)                    # common.exploration.epsilon at 1,010
"""

from __future__ import annotations

from common.config import ExplorationConfig
from common.exploration import epsilon


class RunSteps:
    """The global step (the module doc) of actor ``actor`` of ``actors``, whose simulators hold
    ``robots`` robots each (one transition per robot and env step)."""

    def __init__(self, exploration: ExplorationConfig, robots: int, actor: int, actors: int):
        self.exploration, self.robots = exploration, robots
        self.actor, self.actors = actor, actors
        self.replay_steps = 0  # the replay's count of env steps at its last stats...
        self.steps_then = 0  # ... and this actor's env steps when they arrived

    def on_replay_inserted(self, inserted: int, env_steps: int) -> None:
        """The replay's stats say it holds ``inserted`` transitions of the run; this actor had
        made ``env_steps`` env steps then."""
        self.replay_steps = inserted // self.robots
        self.steps_then = env_steps

    def global_step(self, env_steps: int) -> int:
        """The run's env steps, this actor having made ``env_steps``."""
        return self.replay_steps + env_steps - self.steps_then

    def epsilon(self, env_steps: int) -> float:
        """This actor's epsilon at :meth:`global_step`."""
        return epsilon(self.exploration, self.global_step(env_steps), self.actor, self.actors)
