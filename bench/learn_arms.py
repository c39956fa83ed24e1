"""The arms of ``tfd bench learn --ablation``: each a name, what it is, and the ``--set`` items
that make it from the user's preset.

:data:`ARMS` start from smoke as it was before random shifts, soft targets, higher replay
ratios and resets were added (:data:`BEFORE`); every knob an arm depends on is named, so the arms
hold whatever the preset's defaults become. ``state-mlp`` is the state-based floor
(:mod:`bench.learn_state`), the anchor of the pixel agents. :data:`EARLIER` are the arms of the
ablation before (docs/reproducing.md keeps its table), from smoke as it was then; they run by
name (``--arms``).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Arm:
    """One configuration: ``sets`` on top of the user's preset (each arm names every knob it
    depends on, so it holds whatever the preset's defaults become); ``state``: the state-based
    floor (:mod:`bench.learn_state`) instead of the pixel agent."""

    name: str
    what: str
    sets: tuple[str, ...]
    state: bool = False


# smoke before issue 34: uniform replay, 3-step returns, one update per env step, a hard target
# copy every 1,000 updates, no augmentation, no resets
BEFORE = (
    "replay.sampler=uniform", "learner.n_step=3", "learner.updates_per_env_step=1.0",
    "exploration.epsilon_decay_steps=20000", "learner.augment=off", "learner.target_tau=0.0",
    "learner.reset_every_updates=0",
)  # fmt: skip
SHIFT = (*BEFORE, "learner.augment=shift", "learner.augment_pad_px=4")
RATIO = "learner.updates_per_env_step"
RESETS = ("learner.reset_every_updates=2000", "learner.reset_shrink=0.8")
ARMS = (
    Arm("smoke-n3", "smoke before: uniform, n = 3, 1 update per env step, hard target", BEFORE),
    Arm("shift", "+ random shifts of 4 px", SHIFT),
    Arm("tau", "+ soft target, tau = 0.005", (*BEFORE, "learner.target_tau=0.005")),
    Arm("shift-tau", "+ shifts and soft target", (*SHIFT, "learner.target_tau=0.005")),
    Arm("shift-rr2", "+ shifts, 2 updates per env step", (*SHIFT, f"{RATIO}=2.0")),
    Arm("shift-rr4", "+ shifts, 4 updates per env step", (*SHIFT, f"{RATIO}=4.0")),
    Arm(
        "shift-rr4-reset", "+ shifts, 4 updates per env step, shrink-and-perturb every 2,000",
        (*SHIFT, f"{RATIO}=4.0", *RESETS),
    ),
    Arm("state-mlp", "the floor: true state into a small MLP, the same DQN", BEFORE, state=True),
)  # fmt: skip
# The ablation before issue 34 (docs/reproducing.md keeps its table): from smoke as it was then
# (uniform, n = 1, 0.5 updates per env step, epsilon over 20,000 steps); by name only.
OLD = (
    "replay.sampler=uniform", "learner.n_step=1", "learner.updates_per_env_step=0.5",
    "exploration.epsilon_decay_steps=20000", "learner.augment=off", "learner.target_tau=0.0",
    "learner.reset_every_updates=0",
)  # fmt: skip
PRIO_N3 = (*OLD, "replay.sampler=prioritized", "learner.n_step=3")
EARLIER = (
    Arm("uniform-n1", "the paper: uniform replay, one-step returns", OLD),
    Arm("uniform-n3", "uniform replay, 3-step returns", (*OLD, "learner.n_step=3")),
    Arm("prioritized-n1", "prioritised replay, one-step returns",
        (*OLD, "replay.sampler=prioritized")),
    Arm("prioritized-n3", "prioritised replay, 3-step returns", PRIO_N3),
    Arm("prioritized-n3-eps5k", "prioritised, n = 3, epsilon annealed over 5,000 steps",
        (*PRIO_N3, "exploration.epsilon_decay_steps=5000")),
    Arm("uniform-n3-eps5k", "uniform, n = 3, epsilon annealed over 5,000 steps",
        (*OLD, "learner.n_step=3", "exploration.epsilon_decay_steps=5000")),
    Arm("uniform-n3-upd1", "uniform, n = 3, one update per env step",
        (*OLD, "learner.n_step=3", "learner.updates_per_env_step=1.0")),
)  # fmt: skip
