"""``tfd join``: add this host's actors to a running run with one command.

The learner serves the run's resolved configuration on ``tfd/<run>/config`` (TOML and its
SHA-256, :class:`~common.wire.RunConfigText`; the access control lets actors and observers ask).
A joining host fetches it, checks the digest, keeps its own ``[network]`` section and
``run.root_dir`` (the serving host's paths and endpoints mean nothing here), writes the result
to its own ``runs/<run>/config.toml`` and runs its actors under supervisord, as ``tfd up --role
actors`` does. Their ids are not guessed: each actor runs ``--id auto`` and claims a free id
(:func:`services.actor.claim.claim_actor_id`), so two hosts never run the same one.
"""

from __future__ import annotations

import hashlib
import sys
import time
import tomllib
from collections.abc import Sequence
from typing import Any

import zenoh

from common import config as cfgmod
from common.bus import ACROSS_HOSTS, session_config
from common.config import Config, ConfigError
from common.wire import Keys, RunConfigText, WireError, decode
from services import up

POLL_S = 1.0


def fetch(local: Config, run: str, timeout_s: float) -> RunConfigText:
    """The configuration the run's learner serves, asked until ``timeout_s`` passes.

    Raises:
        ConfigError: no learner answered in time, or its reply is malformed or fails its digest.
    """
    keys = Keys(run)
    deadline = time.monotonic() + timeout_s
    said = False
    with zenoh.open(session_config(local.network, "actor")) as session:
        while True:
            timeout = min(POLL_S * 3, timeout_s)
            for reply in session.get(keys.config, timeout=timeout, congestion_control=ACROSS_HOSTS):
                if reply.ok is None:
                    continue
                try:
                    served = decode(reply.ok.payload.to_bytes(), RunConfigText)
                except WireError as exc:
                    raise ConfigError(f"{keys.config}: a malformed reply ({exc})") from exc
                if hashlib.sha256(served.toml.encode()).hexdigest() != served.sha256:
                    raise ConfigError(f"{keys.config}: the configuration fails its SHA-256")
                return served
            if time.monotonic() >= deadline:
                raise ConfigError(
                    f"no learner of run {run!r} answered on {keys.config} within {timeout_s:g} s "
                    "(is the run up, and are network.connect and network.auth_dir right?)"
                )
            if not said:
                print(f"tfd join: waiting for the learner of run {run!r}", file=sys.stderr)
                said = True
            time.sleep(POLL_S)


def joined_config(served: RunConfigText, local: Config, overrides: Sequence[str]) -> Config:
    """The served configuration with this host's ``[network]``, ``run.root_dir`` and
    ``--set`` overrides."""
    table: dict[str, Any] = tomllib.loads(served.toml)
    table.pop("network", None)
    table.get("run", {}).pop("root_dir", None)
    layers: list[tuple[str, dict[str, Any]]] = [("the run's learner", table)]
    layers.append(("this host", {"network": local.network.__dict__}))
    layers.append(("this host", {"run": {"root_dir": local.run.root_dir}}))
    for item in overrides:
        section, key, value = cfgmod.parse_override(item)
        if section != "network" and (section, key) != ("run", "root_dir"):
            layers.append((f"--set {item}", {section: {key: value}}))
    return cfgmod.from_layers(layers)


def join(
    local: Config,
    run: str,
    actors: int,
    overrides: Sequence[str],
    timeout_s: float,
    quiet: bool = False,
) -> int:
    """Fetch the run's configuration and run ``actors`` actors with claimed ids under
    supervisord in the foreground, with the console of ``tfd up`` for them."""
    served = fetch(local, run, timeout_s)
    config = joined_config(served, local, overrides)
    print(
        f"tfd join: run {run!r} ({config.learner.variant}, {config.world.num_robots} robots; "
        f"config {served.sha256[:12]}); starting {actors} actors",
        file=sys.stderr,
        flush=True,
    )
    here = up.HostServices("actors", actors, 0, local.network.connect, auto_ids=True)
    return up.up(config, here, quiet)
