"""The learner's weights versions and the bytes it publishes of them.

Every ``publish_every_updates`` applied updates the weights take the next version, encoded
once in float32 (:class:`~common.wire.Weights`, safetensors bytes with the version, the update,
the variant and this process's incarnation) and put on ``weights``, and in bfloat16 on
``weights/bf16`` for the actors acting in bf16 (:class:`~common.bus.WeightsOut`, each only while
subscribed). The bfloat16 copy is made by the training loop, never by a Zenoh thread (the
network may be mid-update there), and kept for ``weights/latest`` (:meth:`Publications.reply`).

A version is made durable before any actor sees it (:meth:`Publications.reserve`,
:mod:`services.learner.versions`): one whose ceiling a full disk refuses is neither published
nor answered, and the actors keep the weights they hold. The time of every publication goes
into the :class:`~common.policy_lag.PolicyLag`, for the trained rows' lag in seconds.

Example::

    weights = Publications(learner, incarnation, version, ceiling, paths, disk, lag)
    weights.publish(weights_out)       # the current version, once durable
    weights.advance(weights_out)       # the next version, after publish_every_updates
    weights.reply("bf16")              # for weights/latest (None: not durable yet)
"""

from __future__ import annotations

import time

import torch

from common.bus import WeightsOut
from common.diskspace import is_disk_full
from common.model import weights_to_bytes
from common.policy_lag import PolicyLag
from common.run_record import RunPaths
from common.wire import Weights, encode
from services.learner.keeper import DiskReport
from services.learner.update import Learner
from services.learner.versions import VersionCeiling, write_ceiling


class Publications:
    """The current version, its float32 bytes (:attr:`latest`) and bfloat16 bytes once made
    (:attr:`latest_bf16`), and the durable ceiling."""

    def __init__(
        self,
        learner: Learner,
        incarnation: int,
        version: int,
        ceiling: VersionCeiling,
        paths: RunPaths,
        disk: DiskReport,
        lag: PolicyLag,
    ) -> None:
        self.learner, self.incarnation = learner, incarnation
        self.version, self.ceiling = version, ceiling
        self.paths, self.disk, self.lag = paths, disk, lag
        self.latest = self.encode()
        self.latest_bf16: bytes | None = None  # the same in bfloat16, once a publication made it

    def encode(self, dtype: torch.dtype = torch.float32) -> bytes:
        """The current weights and version as a :class:`~common.wire.Weights` message."""
        msg = Weights(
            self.version, self.learner.updates, self.learner.cfg.variant,
            weights_to_bytes(self.learner.online, dtype), self.incarnation,
        )  # fmt: skip
        return encode(msg)

    def make_bf16(self) -> bytes:
        """The latest weights in bfloat16, made once per version (by the training loop, never
        by a Zenoh thread: the network may be mid-update there) and kept for weights/latest."""
        if self.latest_bf16 is None:
            self.latest_bf16 = self.encode(torch.bfloat16)
        return self.latest_bf16

    def reserve(self, version: int) -> bool:
        """Make ``version`` durable before it is published (:mod:`services.learner.versions`);
        False (said in the status and the log) when the ceiling cannot be written."""
        ceiling = self.ceiling.to_write(version)
        if ceiling is None:
            return True
        try:
            write_ceiling(self.paths.weights_version, ceiling)
        except OSError as exc:
            if not is_disk_full(exc):
                raise
            self.disk.failed("weights version")
            return False
        self.ceiling.written(ceiling)
        self.disk.written("weights version")
        return True

    def publish(self, pub: WeightsOut) -> None:
        """Put the latest weights, in float32 and, for actors acting in bf16, in bfloat16,
        remembering when (for the lag in seconds); not while the version is not durable."""
        if not self.reserve(self.version):
            return
        pub.put(self.latest, self.make_bf16)
        self.lag.published(self.version, time.monotonic())

    def advance(self, pub: WeightsOut) -> None:
        """The next version of the weights, published once it is durable (until then the
        version stays)."""
        if self.reserve(self.version + 1):
            self.version += 1
            self.latest, self.latest_bf16 = self.encode(), None
            self.publish(pub)

    def reply(self, dtype: str | None) -> bytes | None:
        """What ``weights/latest`` answers an ask in ``dtype`` (any thread): the bfloat16 bytes
        for ``"bf16"`` once made, else float32; None while the version is not durable."""
        if not self.ceiling.covers(self.version):
            return None  # not durable yet (a full disk): published once it is
        bf16 = self.latest_bf16 if dtype == "bf16" else None  # read once: a Zenoh thread
        return bf16 if bf16 is not None else self.latest
