"""The learner's mini-batches from the replay: sample queries kept in flight by a
:class:`~common.bus.Prefetcher` (decompression on its threads, so the training loop only takes
ready batches), each asked with the learner's current weights version (the replay measures the
lag of what it hands out against it).

A sample reply that fails to decode or holds a frame that does not decompress is skipped and
counted (``bad_samples`` in the status and ``learner.jsonl``), logged rate-limited: nothing the
replay sends ends the learner.

Example::

    sampling = Sampling(log, keys)
    prefetch = sampling.prefetcher(replay, config, lambda: weights.version)
    batch = prefetch.next(timeout_s=0.5)
"""

from __future__ import annotations

import logging
from collections.abc import Callable

from common.bus import Prefetcher, ReplayClient
from common.config import Config
from common.service import Rejections
from common.wire import Keys, Sample


class Sampling:
    """The skipped sample replies of the learner's whole life, by key, and the prefetcher of
    each session."""

    def __init__(self, log: logging.Logger, keys: Keys) -> None:
        self.keys = keys
        self._bad = Rejections(log, keys.prefix)

    @property
    def bad_samples(self) -> int:
        """Sample replies skipped since this process started."""
        return sum(self._bad.counts().values())

    def on_bad(self, key: str, exc: Exception) -> None:
        """A sample reply skipped (on the prefetch or a Zenoh thread): counted, logged
        rate-limited."""
        self._bad.count(key, exc)

    def prefetcher(
        self, replay: ReplayClient, config: Config, version: Callable[[], int]
    ) -> Prefetcher:
        """A prefetcher of ``config.learner``'s batches through ``replay`` (its threads start
        at once), each sample asked at ``version()``."""
        lc = config.learner

        def fetch(rows: int) -> Sample:
            return replay.sample(rows, weights_version=version())

        return Prefetcher(
            fetch,
            lc.batch_size, lc.gamma, config.world.image_px, config.replay.codec,
            lc.prefetch_depth, lc.batches_per_request,
            on_bad=lambda exc: self.on_bad(self.keys.sample, exc),
            nice=lc.prefetch_nice,
        )  # fmt: skip
