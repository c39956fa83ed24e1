"""Actor ids: claiming a free one (``tfd actor --id auto``) and checking a given one is free.

An id is taken while a claim token ``claim/actor/<id>/<nonce>`` or an ``alive/actor/<id>`` token
exists. A claimer declares its claim on the id it chose and waits :data:`CLAIM_SETTLE_S` (far
longer than a token takes to reach every session); of the claims it then sees on that id, the
smallest nonce keeps it and the others try again (the winner's token now marks it taken). The
replay's refusal of a second live process under one id (:mod:`services.replay.claims`) is the
last guard. The rule itself (:func:`choose_id`, :func:`wins`) is pure; the rest asks Zenoh.
"""

from __future__ import annotations

import logging
import time

import numpy as np
import zenoh

from common.config import Config
from common.run_record import new_incarnation
from common.wire import Keys

log = logging.getLogger("tfd.actor")
POLL_S = 0.1
ID_CHECK_S = 1.0  # how long a starting actor looks for its id's token once connected
# the longest one look for tokens waits on the router's answer: a look ends at the router's last
# reply, at once on a healthy link; a loaded router may take seconds, and a look cut short misses
# tokens (an id seen free that is not)
LOOK_S = 10.0
CLAIM_SETTLE_S = 0.5  # a claimer waits this long for rival claims of the same id


class ActorIdTakenError(RuntimeError):
    """Another live process holds this actor id (``tfd actor`` exits with status 2)."""


def choose_id(taken: set[int], max_id: int, preferred: int | None) -> int | None:
    """``preferred`` if it is free, else the lowest free id up to ``max_id``; None if none is."""
    free = [i for i in range(max_id + 1) if i not in taken]
    if not free:
        return None
    return preferred if preferred in free else free[0]


def wins(nonce: int, rivals: list[int]) -> bool:
    """Whether the claim ``nonce`` keeps its id against the claims ``rivals`` seen on it."""
    return min(rivals, default=nonce) >= nonce


def _ids(session: zenoh.Session, key: str) -> list[tuple[int, str]]:
    """The (id, rest) of the liveliness tokens matching ``key`` (``<kind>/actor/<id>/...``)."""
    out = []
    for reply in session.liveliness().get(key, timeout=LOOK_S):
        if reply.ok is not None:
            parts = str(reply.ok.key_expr).split("/")
            if len(parts) > 4 and parts[4].isdigit():
                out.append((int(parts[4]), "/".join(parts[5:])))
    return out


def claim_actor_id(
    session: zenoh.Session, config: Config, preferred: int | None
) -> tuple[int, zenoh.LivelinessToken]:
    """Claim a free actor id (the module doc): returns it and the claim token (hold it for the
    process's life).

    Raises:
        RuntimeError: no id up to ``replay.max_actor_id`` is free.
    """
    keys = Keys(config.run.name)
    nonce = new_incarnation()
    rng = np.random.default_rng(nonce)
    wait_connected(session, config.network.timeout_s)
    while True:
        taken = {i for i, _ in _ids(session, keys.claim("actor", "*", "*"))}
        taken |= {i for i, _ in _ids(session, keys.alive("actor", "*"))}
        ident = choose_id(taken, config.replay.max_actor_id, preferred)
        if ident is None:
            raise RuntimeError(f"no free actor id up to replay.max_actor_id in run {keys.run!r}")
        token = session.liveliness().declare_token(keys.claim("actor", ident, nonce))
        time.sleep(CLAIM_SETTLE_S)
        rivals = [int(n) for _, n in _ids(session, keys.claim("actor", ident, "*")) if n.isdigit()]
        if wins(nonce, rivals):
            return ident, token
        del token  # a dropped token is undeclared
        log.info("actor id %d claimed by another process at once: trying another", ident)
        time.sleep(float(rng.uniform(0, CLAIM_SETTLE_S / 2)))


def check_id_free(session: zenoh.Session, keys: Keys, ident: int, timeout_s: float) -> None:
    """Raise :class:`ActorIdTakenError` if another process holds ``ident``'s liveliness token.

    Tokens reach a session a few milliseconds after it connects, so this waits for a
    connection (at most ``timeout_s``), then looks for :data:`ID_CHECK_S`. With no router or
    peer to ask, it says so and lets the actor start: the replay still refuses a second live
    process under one id.
    """
    key = keys.alive("actor", ident)
    if not wait_connected(session, timeout_s):
        log.warning("no router or peer: actor id %d not checked", ident)
        return
    deadline = time.monotonic() + ID_CHECK_S
    while time.monotonic() < deadline:
        if any(r.ok is not None for r in session.liveliness().get(key, timeout=LOOK_S)):
            raise ActorIdTakenError(
                f"actor id {ident} is already alive in run {keys.run!r} "
                f"(another process holds {key}): give this actor another --id"
            )
        time.sleep(POLL_S / 2)


def wait_connected(session: zenoh.Session, timeout_s: float) -> bool:
    """Until the session has a router or a peer (at most ``timeout_s``); whether it has."""
    info = session.info
    deadline = time.monotonic() + timeout_s
    while not (list(info.routers_zid()) or list(info.peers_zid())):
        if time.monotonic() >= deadline:
            return False
        time.sleep(POLL_S)
    return True
