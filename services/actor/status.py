"""What an actor reports: its :class:`~common.wire.ActorStatus` while it runs (``tfd status``,
the viewer, the tests) and the figures it prints as JSON at its end.

Both are read from the counters its parts keep (the rollouts' steps and times, the outbox's
deliveries, the weights it holds: :class:`ActorCounters`), so the two never disagree.
Steps per second count the stepping only (from the first episodes, not from the start).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

from common.diskspace import free_bytes
from common.wire import ActorStatus
from services.actor.delivery import Delivery
from services.actor.outbox import OutboxCounters
from services.actor.stepping import Stepping


@dataclass
class ActorCounters:
    """What the actor counts besides stepping (the rollout) and sending (the outbox)."""

    weights_version: int = -1
    weights_applied_at: float = math.nan  # time.time() when it was applied
    weights_arrived_at: float = math.nan  # time.time() when that publication reached this actor
    learner_restarts: int = 0  # weights taken below the version held, from a new learner
    stepping_s: float = 0.0


@dataclass(frozen=True)
class Report:
    """One actor's sources of figures: ``delivery`` once the first session opened it."""

    actor: int
    incarnation: int
    counters: ActorCounters
    stepping: Stepping
    run_dir: Path  # whose disk's free bytes it reports

    def status(
        self, delivery: Delivery | None, elapsed_s: float, rejected: dict[str, int],
        sessions_reopened: int,
    ) -> ActorStatus:  # fmt: skip
        """The status now, ``elapsed_s`` after the stepping began."""
        c, r, stepping = self.counters, self.stepping.rollout.counters, self.stepping
        outbox = delivery.outbox if delivery is not None else None
        o = outbox.totals() if outbox is not None else OutboxCounters()
        return ActorStatus(
            actor=self.actor, env_steps=r.env_steps, episodes=r.episodes,
            weights_version=c.weights_version, steps_per_s=r.env_steps / max(elapsed_s, 1e-9),
            chunks_sent=o.chunks_sent, buffered=len(outbox or ()), resends=o.resends,
            state=outbox.state if outbox is not None else "ok",
            waited_s=o.waited_s, throttled_s=o.throttled_s, outage_s=o.outage_s,
            dropped=o.dropped, duplicates=o.duplicates, refused=o.refused, stale=o.stale,
            policy_ms_per_step=1e3 * r.policy_s / max(r.env_steps, 1),
            env_ms_per_step=1e3 * r.env_s / max(r.env_steps, 1), rejected=rejected,
            precision=f"{stepping.precision.describe()}; forward {stepping.compiled.describe()}",
            weights_applied_at=c.weights_applied_at,
            sessions_reopened=sessions_reopened,
            weights_arrived_at=c.weights_arrived_at,
            disk_full=delivery.spool.disk.full if delivery is not None else "",
            free_bytes=free_bytes(self.run_dir),
            last_delivered_s=(outbox.clock() if outbox is not None else math.nan)
            - o.last_ack_at,
            incarnation=self.incarnation,
        )  # fmt: skip

    def figures(self, delivery: Delivery, sessions_reopened: int) -> dict[str, object]:
        """The final counters (the rollouts', the outbox's and the actor's)."""
        stepping = self.stepping
        return {
            **asdict(stepping.rollout.counters),
            **asdict(delivery.outbox.counters),
            **asdict(self.counters),
            "sessions_reopened": sessions_reopened,
            "overlap": stepping.rollout.overlap,  # the simulators stepped while the policy ran
            "compiled": stepping.compiled.precision == "compiled",  # the policy's forward
        }
