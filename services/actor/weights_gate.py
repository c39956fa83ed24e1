"""Which weights publications an actor takes: a pure rule over versions and learners.

An actor takes weights whose version is above the one it holds, or that come from a learner
incarnation it has never taken weights from: a new learner process may number below what the
actor holds (one resumed from an older checkpoint, say), and it is the learner now. Anything
else at or below the held version is old news, ignored without a word. Refused (the caller
counts the refusal; the weights held stay): a version more than ``max_jump`` ahead of the held
one (it would make every later publication look old), and another network variant. What the
payload holds (names, shapes, dtypes, finite values) is checked when it is loaded
(:func:`common.model.load_weights`).

Example::

    gate = WeightsGate("tfdueling")
    gate.judge(held=-1, version=3, incarnation=7, variant="tfdueling")  # Verdict(take=True...)
    gate.taken(7)
    gate.judge(held=3, version=2, incarnation=7, variant="tfdueling").take  # False: old news
"""

from __future__ import annotations

from dataclasses import dataclass

from common.wire import MAX_VERSION_JUMP


@dataclass(frozen=True)
class Verdict:
    """``take`` the weights or not;
    ``refusal`` says why when they are refused rather than old news. ``learner_restarted``:
    taken at or below the held version, from a new learner."""

    take: bool
    refusal: str | None = None
    learner_restarted: bool = False


OLD_NEWS = Verdict(False)


class WeightsGate:
    """The learners an actor took weights from, and the rule above."""

    def __init__(self, variant: str, max_jump: int = MAX_VERSION_JUMP) -> None:
        self.variant, self.max_jump = variant, max_jump
        self._learners: set[int] = set()

    def judge(self, held: int, version: int, incarnation: int, variant: str) -> Verdict:
        """The verdict on weights ``version`` of learner ``incarnation`` over ``held``."""
        new_learner = incarnation not in self._learners
        if version <= held and not new_learner:
            return OLD_NEWS
        if held >= 0 and version - held > self.max_jump:
            return Verdict(False, f"version {version} jumps more than {self.max_jump} over v{held}")
        if variant != self.variant:
            why = f"variant {variant!r}, this actor runs {self.variant!r}"
            return Verdict(False, f"weights v{version}: {why}")
        return Verdict(True, learner_restarted=new_learner and version <= held)

    def taken(self, incarnation: int) -> None:
        """Weights of learner ``incarnation`` were applied."""
        self._learners.add(incarnation)
