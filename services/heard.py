"""When each service of a run was last heard from, and what its silence means: the rule behind
the ``heard`` column of ``tfd status --watch`` and the "not well" line of ``tfd up``.

A service is heard when it answers a status ask. Its liveliness token says only that Zenoh
still holds its session: a process that stops or is killed takes its token with it at once,
but a host cut off from the router keeps its tokens listed until the link's lease passes
without a keep-alive (Zenoh's ``transport/link/tx/lease``, 10 s by default). So a token alone
does not tell a live service from one out of reach; the time since its last answer does:

- ``up``: it answered the last ask;
- ``not answering``: it holds its token but has not answered for less than the lease (a busy
  service, or the first seconds of a cut);
- ``unreachable``: it has not answered for the lease or longer, whether its token is still
  listed or went away after that silence (a cut-off host, or one whose process hangs);
- ``gone``: its token went away while it was still being heard (a process that stopped or
  died: supervisord's own line says which).

Pure: the clock is an argument. Example::

    h = Hearing(lease_s=10.0)
    h.on_status(0.0, alive={"actor/0"}, answered={"actor/0"})
    h.on_status(4.0, alive={"actor/0"}, answered=set())
    h.rows(4.0)["actor/0"]    # Row(state='not answering', heard_s=4.0)
    h.on_status(11.0, alive={"actor/0"}, answered=set())
    h.rows(11.0)["actor/0"]   # Row(state='unreachable', heard_s=11.0)
"""

from __future__ import annotations

from dataclasses import dataclass, field

DEFAULT_LEASE_S = 10.0  # Zenoh's own default link lease
FORGET_S = 60.0  # a service gone this long is no longer named as trouble (a host that left)


@dataclass(frozen=True)
class Row:
    state: str  # "up", "not answering", "unreachable" or "gone"
    heard_s: float  # seconds since its last answer

    def text(self) -> str:
        """``heard 0.4 s ago`` or ``unreachable, last heard 12 s ago``."""
        ago = f"{self.heard_s:.1f}" if self.heard_s < 10 else f"{self.heard_s:.0f}"
        said = f"last heard {ago} s ago"
        return f"heard {ago} s ago" if self.state == "up" else f"{self.state}, {said}"


@dataclass
class Hearing:
    """Each service's last answer and token, across successive status readings."""

    lease_s: float = DEFAULT_LEASE_S
    _heard: dict[str, float] = field(default_factory=dict)  # name: its last answer
    _gone: dict[str, float] = field(default_factory=dict)  # name: when its token went away
    _answered: set[str] = field(default_factory=set)  # in the last reading

    def on_status(
        self, now: float, alive: set[str], answered: set[str], ago: dict[str, float] | None = None
    ) -> None:
        """One reading at ``now``: the names holding a token, and those that answered (each
        ``ago[name]`` seconds before ``now``, 0 where not given)."""
        for name in answered:
            self._heard[name] = now - (ago or {}).get(name, 0.0)
            self._gone.pop(name, None)
        for name in self._heard:
            if name not in alive and name not in answered:
                self._gone.setdefault(name, now)
            elif name in alive:
                self._gone.pop(name, None)
        self._answered = set(answered)

    def rows(self, now: float) -> dict[str, Row]:
        """Every service ever heard, by name."""
        out: dict[str, Row] = {}
        for name, heard in sorted(self._heard.items()):
            silent = now - heard
            if name in self._answered:
                state = "up"
            elif name in self._gone:
                state = "unreachable" if self._gone[name] - heard >= self.lease_s else "gone"
            else:
                state = "unreachable" if silent >= self.lease_s else "not answering"
            out[name] = Row(state, max(0.0, silent))
        return out

    def troubles(self, now: float) -> list[str]:
        """``actor/3 unreachable, last heard 12 s ago``, for every service not up; one gone for
        :data:`FORGET_S` is left out (actors of a host that left the run)."""
        return [
            f"{name} {row.text()}"
            for name, row in self.rows(now).items()
            if row.state != "up" and now - self._gone.get(name, now) < FORGET_S
        ]
