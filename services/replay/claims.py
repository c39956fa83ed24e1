"""Which actor process holds each actor id, so that two live processes never stream under one.

Every chunk names its ``sender``: the incarnation (a random id drawn at start) of the actor
process sending it, which is the chunk's own incarnation, or a successor's when it resends what
its predecessor left undelivered (so a restarted actor is one sender, whatever it sends). The
first sender to insert under an actor id holds the id; another sender is refused while the holder
is live, and takes the id over once it is not.

**Live** means both: the id's liveliness token (``alive/actor/<id>``) is held, and the holder has
sent an insert (stored, duplicate or throttled) within ``live_s``, which the replay sets to
``2 x network.timeout_s``; a streaming actor sends every few seconds, a chunk or a resend. The
token makes a clean restart quick: a released token ends the claim at once, so a restarted actor
streams as soon as its predecessor is gone. The time bound is there because Zenoh reports a token
key released only once every process declaring it has let go, so a token can stay held by
someone else after its holder stopped. A sender whose id has no token (hand-made inserts, tests)
never holds it against another. Pure: the caller passes the time.

Example::

    claims = ActorClaims(live_s=20.0)
    claims.token(3, held=True)          # alive/actor/3 declared
    claims.claim(3, sender=a, now=0.0)  # None: a holds actor id 3
    claims.claim(3, sender=b, now=1.0)  # a: refused, a is live
"""

from __future__ import annotations


class ActorClaims:
    """The holder of each actor id and the ids whose liveliness token is held."""

    def __init__(self, live_s: float) -> None:
        self.live_s = live_s
        self._tokens: set[int] = set()  # actor ids whose liveliness token is held
        self._holders: dict[int, tuple[int, float]] = {}  # actor id: (sender, last insert)

    def token(self, actor: int, held: bool) -> None:
        """The id's liveliness token was declared (``held``) or released (the claim ends)."""
        if held:
            self._tokens.add(actor)
        else:
            self._tokens.discard(actor)
            self._holders.pop(actor, None)

    def claim(self, actor: int, sender: int, now: float) -> int | None:
        """An insert from ``sender`` under ``actor`` at ``now``: ``None`` when it may go on (the
        sender holds the id from now on), else the live holder's incarnation (refuse it)."""
        holder = self._holders.get(actor)
        if (
            holder is not None
            and holder[0] != sender
            and actor in self._tokens
            and now - holder[1] <= self.live_s
        ):
            return holder[0]
        self._holders[actor] = (sender, now)
        return None
