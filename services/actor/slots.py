"""``tfd actor --id auto``: the id a process claims, and the slot that remembers it.

A slot (``--slot K``, one per place a supervisor starts actors) keeps the id it last held in
``actor-slot-K.id`` in the run's directory, so a restarted actor reclaims that id when it is
free, and with it the chunks its spool still holds. The claim itself
(:func:`~services.actor.claim.claim_actor_id`) is a liveliness token held on a session of its
own for as long as the process runs.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator

import zenoh

from common.bus import session_config
from common.config import Config
from common.run_record import RunPaths
from services.actor.claim import claim_actor_id

log = logging.getLogger("tfd.actor")


@contextlib.contextmanager
def claimed_id(config: Config, slot: int | None) -> Iterator[int]:
    """An id claimed for this process (the one ``slot`` had, when free), held until the
    ``with`` block ends."""
    slot_file = RunPaths.of(config.run).dir / f"actor-slot-{slot}.id" if slot is not None else None
    preferred = None
    if slot_file is not None and slot_file.is_file() and slot_file.read_text().strip().isdigit():
        preferred = int(slot_file.read_text())
    with zenoh.open(session_config(config.network, "actor")) as session:
        ident, token = claim_actor_id(session, config, preferred)
        log.info("claimed actor id %d", ident)
        if slot_file is not None:
            slot_file.parent.mkdir(parents=True, exist_ok=True)
            slot_file.write_text(f"{ident}\n")
        try:
            yield ident
        finally:
            del token  # the claim goes with the process's stop
