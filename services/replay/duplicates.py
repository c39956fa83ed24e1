"""The replay's duplicate filter: which chunks of each actor incarnation are stored, exactly.

A chunk is named by ``(actor, incarnation, seq)`` (:class:`~common.wire.Chunk`): the incarnation
is a random id an actor process draws at start and ``seq`` counts its chunks from 0, so no clock
is trusted and two processes never share a name. Pure: no sockets, threads or clocks.

Per incarnation the filter keeps ``high`` (one past the highest seq stored), a ``floor`` (at
least ``high - WINDOW_SEQS``) and the seqs in ``[floor, high)`` that were *not* stored
(``missing``: the gaps chunks dropped in an outage leave). Within the window it is exact: a seq is
stored if and only if ``floor <= seq < high`` and it is not missing. It holds the gaps, not every
seq, so an incarnation costs a few integers. A seq below ``floor`` cannot be told apart: the
verdict is ``"stale"`` and the replay refuses the chunk rather than guess.

Why a fixed window of 65,536 seqs is safe: an actor sends its oldest unacknowledged chunk first,
one at a time, and holds at most ``actor.max_inflight_chunks + actor.outage_buffer_chunks``
unacknowledged (4 + 256 by default). Once the replay has stored seq ``s`` it sees a lower one
only as a late copy of an earlier attempt, never more than that many below. The window is 256
times the default buffer and 4 times the largest buffer (16,384 chunks) it is meant for; fixed,
so the store needs no actor configuration and a saved filter means the same under any.

Memory across incarnations: per actor id the filter keeps the ``INCARNATIONS_KEPT`` (8) most
recently used incarnations and forgets the oldest beyond them. Only an actor's own chunks and
those its predecessor left undelivered are ever resent, so a forgotten incarnation has nothing
left in flight (a chunk of one would count as new). Each kept incarnation holds at most
``WINDOW_SEQS`` gaps, and normally none.
"""

from __future__ import annotations

from bisect import bisect_left
from dataclasses import dataclass, field
from typing import Literal

WINDOW_SEQS = 65_536
INCARNATIONS_KEPT = 8
Verdict = Literal["new", "duplicate", "stale"]
SeenRow = tuple[int, int, int, int, list[int]]  # actor, incarnation, floor, high, missing


class StaleChunkError(ValueError):
    """A chunk below its incarnation's window: whether it is stored cannot be told."""


@dataclass
class _Window:
    floor: int = 0
    high: int = 0  # one past the highest seq stored
    missing: list[int] = field(default_factory=list)  # sorted, in [floor, high), never stored

    def _gap(self, seq: int) -> int | None:
        """Index of ``seq`` in ``missing``, or None."""
        i = bisect_left(self.missing, seq)
        return i if i < len(self.missing) and self.missing[i] == seq else None

    def verdict(self, seq: int) -> Verdict:
        if seq >= self.high:
            return "new"
        if seq < self.floor:
            return "stale"
        return "duplicate" if self._gap(seq) is None else "new"

    def add(self, seq: int) -> None:
        """``seq`` is stored (its verdict was "new")."""
        if seq < self.high:  # a gap filled late
            i = self._gap(seq)
            if i is not None:
                del self.missing[i]
            return
        self.missing.extend(range(max(self.high, seq + 1 - WINDOW_SEQS), seq))
        self.high = seq + 1
        if self.high - self.floor > WINDOW_SEQS:
            self.floor = self.high - WINDOW_SEQS
            del self.missing[: bisect_left(self.missing, self.floor)]


class DuplicateFilter:
    """Stored ``(actor, incarnation, seq)`` names, exact within each incarnation's window.

    Example::

        seen = DuplicateFilter()
        seen.verdict(3, incarnation, 0)  # "new"
        seen.add(3, incarnation, 0)      # once stored
        seen.verdict(3, incarnation, 0)  # "duplicate"
    """

    def __init__(self, rows: list[SeenRow] | None = None) -> None:
        # per actor id, its incarnations least recently used first
        self._actors: dict[int, dict[int, _Window]] = {}
        for actor, incarnation, floor, high, missing in rows or []:
            window = _Window(floor, high, sorted(m for m in missing if floor <= m < high))
            self._actors.setdefault(actor, {})[incarnation] = window

    def verdict(self, actor: int, incarnation: int, seq: int) -> Verdict:
        """``"new"`` (never stored), ``"duplicate"`` (stored) or ``"stale"`` (below the window)."""
        window = self._actors.get(actor, {}).get(incarnation)
        return "new" if window is None else window.verdict(seq)

    def add(self, actor: int, incarnation: int, seq: int) -> list[int]:
        """Record a stored seq; returns the incarnations of ``actor`` forgotten to make room."""
        kept = self._actors.setdefault(actor, {})
        window = kept.pop(incarnation, None)
        if window is None:
            window = _Window()
        window.add(seq)
        kept[incarnation] = window  # the most recently used last
        forgotten = list(kept)[: max(len(kept) - INCARNATIONS_KEPT, 0)]
        for gone in forgotten:
            del kept[gone]
        return forgotten

    def rows(self) -> list[SeenRow]:
        """The filter as plain rows (the store's state); ``DuplicateFilter(rows)`` rebuilds it."""
        return [
            (actor, incarnation, w.floor, w.high, list(w.missing))
            for actor, kept in self._actors.items()
            for incarnation, w in kept.items()
        ]
