"""What each service of a run asks of Ray, from the run's configuration; pure (no Ray here).

- The router, the replay and the viewer ask for a sliver of ``ray.run_folder_resource``, a
  custom resource only the node holding the run folder has: a restarted replay finds its log
  and snapshot on the same disk, and the router's address (which its certificate names) stays.
- The learner asks for ``ray.learner_cpus`` and, with ``learner.device`` on CUDA, one GPU; and
  for the run folder's node too unless ``ray.learner_with_run_folder`` is false (its
  checkpoint is on that disk; elsewhere ``run.root_dir`` must be shared to resume from it).
- Each actor asks for ``ray.actor_cpus`` and is spread across nodes (Ray's ``SPREAD``); it
  claims its id as under ``tfd join`` (``--id auto``, its slot ``k``).

Each service runs ``tfd <service> --config <run folder>/config.toml`` plus the network flags of
``tfd up``: the router listens on ``<proto>/{node_ip}:<port>``, which its owner fills in with its
node's address; every other service connects to that endpoint.

Example::

    specs = plan(config, actors=2, endpoint="tls/10.0.0.1:7447")
    [s.service for s in specs]  # ['router', 'replay', 'learner', 'actor-0', 'actor-1']
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import PurePath

from common.config import Config, ConfigError

NAMESPACE = "tfd"  # the Ray namespace of every run's actors
NODE_IP = "{node_ip}"  # in a service's arguments: its owner's node address
RESOURCE_SHARE = 0.01  # of the run-folder resource, per service that needs that node


@dataclass(frozen=True)
class ServiceSpec:
    """One service: its name in the run (``actor-0``), its ``tfd`` arguments (before
    ``--config``) and what it asks of Ray."""

    service: str
    args: tuple[str, ...]
    num_cpus: float
    num_gpus: float = 0.0
    resources: dict[str, float] = field(default_factory=dict)
    spread: bool = False

    def actor_name(self, run: str) -> str:
        return actor_name(run, self.service)


def actor_name(run: str, service: str) -> str:
    """The Ray actor's name: ``tfd/<run>/<service>``."""
    return f"tfd/{run}/{service}"


def check(config: Config) -> None:
    """Refuse what cannot work across nodes, before anything starts.

    Raises:
        ConfigError: a relative ``run.root_dir`` or ``network.auth_dir`` (each node would read
            it against its own working folder), or a router beyond loopback without TLS and
            authentication and without ``network.insecure``.
    """
    for key, path in (("run.root_dir", config.run.root_dir),
                      ("network.auth_dir", config.network.auth_dir)):  # fmt: skip
        if path and not PurePath(path).is_absolute():
            raise ConfigError(
                f"{key}: {path!r} must be an absolute path under Ray (every node reads it on "
                "its own disk)", key,
            )  # fmt: skip
    if not config.network.auth_dir and not config.network.insecure:
        raise ConfigError(
            "tfd ray: the router listens on its node's address, beyond loopback: give "
            "network.auth_dir (tfd auth init DIR --host HEAD_ADDRESS) or --insecure",
            "network.auth_dir",
        )  # fmt: skip


def router_endpoint(config: Config, address: str) -> str:
    """The router's endpoint on ``address``: TLS where ``network.auth_dir`` is set."""
    proto = "tls" if config.network.auth_dir else "tcp"
    return f"{proto}/{address}:{config.ray.router_port}"


def connect_endpoint(config: Config, router_node_ip: str) -> str:
    """Where the other services reach the router: ``ray.router_host`` (a name its certificate
    names, e.g. a Kubernetes Service's), else its node's address."""
    return router_endpoint(config, config.ray.router_host or router_node_ip)


def router_spec(config: Config) -> ServiceSpec:
    folder = {config.ray.run_folder_resource: RESOURCE_SHARE}
    listen = router_endpoint(config, NODE_IP)
    return ServiceSpec(
        "router", ("router", "--set", f"network.listen={listen}"), config.ray.router_cpus,
        resources=folder,
    )  # fmt: skip


def service_specs(config: Config, endpoint: str) -> list[ServiceSpec]:
    """The replay, the learner and (``viewer.enabled``) the viewer, connecting to ``endpoint``."""
    connect = ("--set", f"network.connect={endpoint}")
    folder = {config.ray.run_folder_resource: RESOURCE_SHARE}
    gpus = 1.0 if config.learner.device.startswith("cuda") else 0.0
    beside = folder if config.ray.learner_with_run_folder else {}
    out = [
        ServiceSpec("replay", ("replay", *connect), config.ray.replay_cpus, resources=folder),
        ServiceSpec(
            "learner",
            ("learner", *connect),
            config.ray.learner_cpus,
            num_gpus=gpus,
            resources=beside,
        ),
    ]
    if config.viewer.enabled:
        out.append(ServiceSpec("viewer", ("viewer", *connect), config.ray.router_cpus,
                               resources=folder))  # fmt: skip
    return out


def actor_spec(config: Config, slot: int, endpoint: str) -> ServiceSpec:
    """Actor ``slot``: claims a free id, its slot's when it can (its spool is the slot's)."""
    args = ("actor", "--id", "auto", "--slot", str(slot), "--set", f"network.connect={endpoint}")
    gpus = 1.0 if config.actor.device.startswith("cuda") else 0.0
    return ServiceSpec(f"actor-{slot}", args, config.ray.actor_cpus, num_gpus=gpus, spread=True)


def plan(config: Config, actors: int, endpoint: str) -> list[ServiceSpec]:
    """Every service of a run with ``actors`` actors, in start order."""
    specs = [router_spec(config), *service_specs(config, endpoint)]
    return specs + [actor_spec(config, k, endpoint) for k in range(actors)]


def actor_slot(service: str) -> int | None:
    """``actor-3`` -> 3; None for other services."""
    head, _, tail = service.partition("-")
    return int(tail) if head == "actor" and tail.isdigit() else None


def stop_stages(services: list[str]) -> list[list[str]]:
    """The order ``tfd ray down`` stops a run in, as ``tfd up``'s priorities do: the actors
    first (they deliver what they hold to the replay), then the viewer, then the learner and
    the replay (its checkpoint, its snapshot), the router last."""
    rank = {"viewer": 1, "learner": 2, "replay": 2, "router": 3}
    stages: dict[int, list[str]] = {}
    for name in services:
        stages.setdefault(0 if actor_slot(name) is not None else rank.get(name, 2), []).append(name)
    return [sorted(stages[k]) for k in sorted(stages)]
