"""Weights versions never go back across learner restarts, and actors take a lower version only
from a learner incarnation they have never seen."""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Iterator

import numpy as np
import numpy.typing as npt
import pytest
import torch

from common import config as cfgmod
from common.model import QNetwork, build_network, weights_to_bytes
from common.wire import Weights, decode, encode
from services.actor.camera import Image
from services.actor.env import MultiRobotEnv
from services.actor.node import ActorNode
from services.learner.update import LOG_EVERY
from services.learner.versions import first_version


def test_a_new_run_starts_at_version_0_and_a_resumed_one_above_the_record() -> None:
    assert first_version(None, None, 5) == 0
    assert first_version(7, None, 100) == 7 + 1 + 1
    assert first_version(7, 30, 5) == 30 + 20 + 1  # 100 updates past the last line: 20 versions
    assert first_version(40, 30, 5) == 40 + 20 + 1
    assert first_version(3, 3, 1000) == 3 + 1 + 1


@pytest.mark.parametrize("every", [1, 5, 7, 100, 250])
def test_the_first_version_is_above_all_a_killed_learner_published(every: int) -> None:
    """A learner that starts at ``v0``, publishes every ``every`` updates, writes a line at start
    and every ``LOG_EVERY`` updates and checkpoints every 130, killed after each update."""
    v0 = 12
    version, logged, saved = v0, v0, v0
    for update in range(1, 1000):
        if update % every == 0:
            version += 1  # published
        if update % LOG_EVERY == 0:
            logged = version
        if update % 130 == 0:
            saved = version
        assert first_version(saved, logged, every) > version, update


def weights(version: int, incarnation: int, net: QNetwork) -> Weights:
    msg = Weights(version, 0, "tfdueling", weights_to_bytes(net), incarnation)
    return decode(encode(msg), Weights)


def holds(actor: ActorNode, net: torch.nn.Module) -> bool:
    """The actor's network has ``net``'s weights, in its own precision (a bf16 policy keeps
    them rounded to bf16, as its forward would use them)."""
    pairs = zip(net.parameters(), actor.net.parameters(), strict=True)
    return all(torch.equal(x.to(y.dtype), y) for x, y in pairs)


@pytest.fixture
def actor() -> Iterator[ActorNode]:
    node = ActorNode(cfgmod.load(preset="smoke"), 0)
    yield node
    node.close()


def test_an_actor_takes_a_lower_version_only_from_a_new_learner(
    actor: ActorNode, caplog: pytest.LogCaptureFixture
) -> None:
    a, b = build_network("tfdueling"), build_network("tfdueling")
    assert math.isnan(actor.status().weights_applied_at)
    before = time.time()
    actor.weights.on_weights(weights(50, incarnation=111, net=a))
    assert actor.counters.weights_version == 50 and holds(actor, a)
    applied = actor.status().weights_applied_at
    assert before <= applied <= time.time()  # when it applied them, on the wall clock
    assert before <= actor.status().weights_arrived_at <= applied  # given none: when offered
    actor.weights.on_weights(weights(50, incarnation=111, net=b))  # the same version again: ignored
    actor.weights.on_weights(weights(49, incarnation=111, net=b))  # older: ignored
    assert actor.counters.weights_version == 50 and holds(actor, a)
    assert actor.status().weights_applied_at == applied
    with caplog.at_level(logging.INFO, logger="tfd.actor"):
        actor.weights.on_weights(weights(3, incarnation=222, net=b))  # a new learner, numbering low
    assert actor.counters.weights_version == 3 and holds(actor, b)
    assert actor.counters.learner_restarts == 1
    assert "new learner (incarnation 222)" in caplog.text and "over v50" in caplog.text
    actor.weights.on_weights(weights(40, incarnation=111, net=a))  # the old learner, late: not new
    actor.weights.on_weights(weights(3, incarnation=222, net=a))
    assert actor.counters.weights_version == 40 and holds(actor, a)  # 40 > 3: taken
    actor.weights.on_weights(weights(7, incarnation=222, net=b))  # known, not above 40: ignored
    assert actor.counters.weights_version == 40 and actor.counters.learner_restarts == 1


class _Payload:
    def __init__(self, data: bytes) -> None:
        self._data = data

    def to_bytes(self) -> bytes:
        return self._data


class _Delivered:
    """What the weights thread reads of a Zenoh sample: its key and its payload's bytes."""

    def __init__(self, key: str, data: bytes) -> None:
        self.key_expr = key
        self.payload = _Payload(data)


def test_a_publication_arriving_mid_step_holds_the_step_loop_before_its_next_render(
    actor: ActorNode, monkeypatch: pytest.MonkeyPatch
) -> None:
    """From the moment a publication arrives (the subscriber's put), the step loop renders no
    more until the weights thread has applied it: a step under way stops before its next
    camera render (PyBullet would keep the GIL from the load for each), then goes on."""
    net = build_network("tfdueling")
    data = encode(Weights(9, 0, "tfdueling", weights_to_bytes(net), 1))
    inbox = actor.weights.inbox  # ActorNode.serve's subscriber puts into it
    env = actor.envs[0]
    assert isinstance(env, MultiRobotEnv)  # smoke: one simulator, in the actor's process
    world_step, render = env.world.step, env.fpv_camera.render
    renders: list[float] = []

    def arrives_after_the_move(actions: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
        moved = world_step(actions)
        inbox.put(_Delivered("tfd/test/weights", data))  # type: ignore[arg-type]
        return moved

    def counted(client: int, x: float, y: float, heading: float) -> Image:
        renders.append(time.monotonic())
        return render(client, x, y, heading)

    actor.rollout.begin()
    monkeypatch.setattr(env.world, "step", arrives_after_the_move)
    monkeypatch.setattr(env.fpv_camera, "render", counted)
    stepped = threading.Event()

    def step() -> None:
        actor.rollout.step(1.0)
        stepped.set()

    stepper = threading.Thread(target=step)
    stepper.start()
    assert not stepped.wait(0.3) and renders == [], "a render ran before the weights were taken"
    with actor.weights.thread():
        assert stepped.wait(10), "the step loop never went on after the load"
    stepper.join()
    assert actor.counters.weights_version == 9 and holds(actor, net) and renders


def test_the_step_loop_gives_way_to_a_publication_being_applied(
    actor: ActorNode, monkeypatch: pytest.MonkeyPatch
) -> None:
    """While the weights thread applies a publication, the step loop's next simulator step
    waits for it (PyBullet would keep the GIL from the load); once applied, the step runs."""
    net = build_network("tfdueling")
    data = encode(Weights(7, 0, "tfdueling", weights_to_bytes(net), 1))
    inside, release = threading.Event(), threading.Event()
    take = actor.weights.take

    def held_take(
        received_on: object, payload: bytes, key: str = "weights", arrived_at: float | None = None
    ) -> bool:
        inside.set()
        release.wait(10)
        return take(received_on, payload, key, arrived_at)

    monkeypatch.setattr(actor.weights, "take", held_take)
    actor.rollout.begin()
    inbox = actor.weights.inbox
    stepped = threading.Event()
    with actor.weights.thread():
        put_at = time.time()
        inbox.put(_Delivered("tfd/test/weights", data))  # type: ignore[arg-type]
        assert inside.wait(10), "the weights thread never took the publication"

        def step() -> None:
            actor.rollout.step(1.0)
            stepped.set()

        stepper = threading.Thread(target=step)
        stepper.start()
        assert not stepped.wait(0.3), "the step ran while a publication was being applied"
        steps = actor.rollout.counters.env_steps
        release.set()
        assert stepped.wait(10), "the step loop never went on after the load"
        stepper.join()
    assert actor.counters.weights_version == 7 and holds(actor, net)
    assert actor.rollout.counters.env_steps == steps + 1
    # arrived when the subscriber put it, not when the (held) load began
    status = actor.status()
    assert put_at <= status.weights_arrived_at < put_at + 0.25
    assert status.weights_applied_at - status.weights_arrived_at >= 0.3


def test_the_weights_thread_first_rehearses_a_load_into_both_copies_changing_nothing(
    actor: ActorNode,
) -> None:
    """Before it takes a publication, the weights thread decodes the policy's own weights and
    loads them into each copy (a thread's first decode and loads are the slow ones): both
    copies then hold the weights the policy acts with, the same copy acts, and no version,
    time or refusal is counted."""
    acting = actor.net
    before = [p.detach().clone() for p in acting.parameters()]
    spare = next(n for n in actor.weights.nets.copies if n is not acting)
    with torch.no_grad():
        for p in spare.parameters():
            p.zero_()  # the spare holds other values until a load fills it
    actor.weights.rehearse()  # what the weights thread does first
    assert actor.net is acting
    for net in (acting, spare):
        assert all(torch.equal(x, y) for x, y in zip(before, net.parameters(), strict=True))
    assert actor.counters.weights_version == -1 and math.isnan(actor.status().weights_applied_at)
    assert actor.rejected.counts() == {}
