"""Which weights an actor takes (services/actor/weights_gate.py), by value."""

from __future__ import annotations

from services.actor.weights_gate import OLD_NEWS, WeightsGate


def test_a_higher_version_is_taken_and_the_same_learners_older_is_old_news() -> None:
    gate = WeightsGate("tfdueling", max_jump=100)
    first = gate.judge(held=-1, version=3, incarnation=7, variant="tfdueling")
    assert first.take and not first.learner_restarted
    gate.taken(7)
    assert gate.judge(held=3, version=3, incarnation=7, variant="tfdueling") == OLD_NEWS
    assert gate.judge(held=3, version=2, incarnation=7, variant="tfdueling") == OLD_NEWS
    assert gate.judge(held=3, version=4, incarnation=7, variant="tfdueling").take


def test_a_new_learner_is_taken_below_the_held_version_once() -> None:
    gate = WeightsGate("tfdueling", max_jump=100)
    gate.taken(7)
    verdict = gate.judge(held=9, version=2, incarnation=8, variant="tfdueling")
    assert verdict.take and verdict.learner_restarted
    gate.taken(8)
    assert gate.judge(held=2, version=1, incarnation=8, variant="tfdueling") == OLD_NEWS


def test_a_jump_past_the_bound_and_another_variant_are_refused_with_why() -> None:
    gate = WeightsGate("tfdueling", max_jump=100)
    jump = gate.judge(held=5, version=106, incarnation=7, variant="tfdueling")
    assert not jump.take and jump.refusal == "version 106 jumps more than 100 over v5"
    assert gate.judge(held=5, version=105, incarnation=7, variant="tfdueling").take
    other = gate.judge(held=5, version=6, incarnation=7, variant="tfdqn")
    assert not other.take and other.refusal is not None and "'tfdqn'" in other.refusal
    assert gate.judge(held=-1, version=10**9, incarnation=7, variant="tfdueling").take
