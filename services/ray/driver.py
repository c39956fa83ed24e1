"""``tfd ray up|scale|down``: a run's services as named, detached Ray actors.

The driver is any process that can join the cluster (``ray.init(address=...)``; a node, or a
``ray job submit`` entrypoint). Ray keeps the actors, so the driver may exit: ``tfd ray scale``
and ``tfd ray down`` find them again by name (``tfd/<run>/<service>`` in the ``tfd``
namespace), and take the run's configuration and router address from its router's owner.
"""

from __future__ import annotations

import logging
import time
import tomllib
from typing import Any, cast

import ray
from ray.actor import ActorHandle

from common import config as cfgmod
from common.config import Config, ConfigError, to_toml
from common.run_record import RunPaths
from services.ray import placement
from services.ray.owner import ServiceOwner
from services.ray.placement import NAMESPACE, ServiceSpec, actor_name, actor_slot

READY_S = 120.0  # for every owner to be placed and its service started
STOP_S = 25.0  # tfd ray down: the SIGTERM of every stage together, within Ray's 30 s

Handle = ActorHandle[Any]


def connect(address: str, node_ip: str | None = None) -> None:
    """Join the cluster at ``address`` (``HOST:6379``) as a driver in the ``tfd`` namespace."""
    ray.init(
        address=address, namespace=NAMESPACE, log_to_driver=False, _node_ip_address=node_ip,
        logging_level=logging.WARNING,
    )  # fmt: skip


def owners(run: str) -> dict[str, Handle]:
    """The run's owners by service name."""
    prefix = actor_name(run, "")
    names = [n for n in ray.util.list_named_actors() if n.startswith(prefix)]
    return {n.removeprefix(prefix): ray.get_actor(n, namespace=NAMESPACE) for n in names}


def start(spec: ServiceSpec, config: Config, toml: str) -> Handle:
    """The owner of ``spec``'s service: detached, restarted by Ray without end."""
    run_dir = str(RunPaths.of(config.run).dir)
    options: dict[str, Any] = {
        "name": spec.actor_name(config.run.name), "namespace": NAMESPACE,
        "lifetime": "detached", "max_restarts": -1, "max_task_retries": 0,
        "num_cpus": spec.num_cpus, "num_gpus": spec.num_gpus, "resources": spec.resources,
    }  # fmt: skip
    if spec.spread:
        options["scheduling_strategy"] = "SPREAD"
    owner: Any = ServiceOwner  # Ray's decorator makes the class an actor class
    return cast(
        Handle, owner.options(**options).remote(run_dir, spec.service, list(spec.args), toml)
    )


def ready(handles: dict[str, Handle], timeout_s: float = READY_S) -> dict[str, Any]:
    """Each owner's :meth:`~ServiceOwner.where`, once placed and started.

    Raises:
        ConfigError: some were not placed in time (no node has what they ask for).
    """
    refs: dict[str, Any] = {name: h.where.remote() for name, h in handles.items()}
    _, pending = ray.wait(list(refs.values()), num_returns=len(refs), timeout=timeout_s)
    if pending:
        late = sorted(n for n, r in refs.items() if r in pending)
        raise ConfigError(
            f"tfd ray: {', '.join(late)} not started within {timeout_s:g} s: no node has the "
            "resources they ask for (`ray status`; see [ray] in `tfd config show`)"
        )
    return {name: ray.get(refs[name]) for name in refs}


def check_cluster(config: Config) -> None:
    """Refuse a run the cluster cannot place, naming what is missing."""
    have = ray.cluster_resources()
    folder = config.ray.run_folder_resource
    if have.get(folder, 0) <= 0:
        raise ConfigError(
            f"ray.run_folder_resource: no node of the cluster has the resource {folder!r}; "
            f"start the node that holds the run folder with --resources='{{\"{folder}\": 1}}'",
            "ray.run_folder_resource",
        )  # fmt: skip
    if config.learner.device.startswith("cuda") and have.get("GPU", 0) < 1:
        raise ConfigError("learner.device: 'cuda', but the cluster has no GPU", "learner.device")


def up(config: Config, actors: int) -> dict[str, Any]:
    """Start the run: the router first (its node's address is the others' endpoint), then the
    replay, the learner, the viewer and ``actors`` actors. Where each runs.

    Raises:
        ConfigError: the run is up already, or the configuration or the cluster refuses it.
    """
    placement.check(config)
    if owners(config.run.name):
        raise ConfigError(f"tfd ray: run {config.run.name!r} is up already (tfd ray down first)")
    check_cluster(config)
    toml = to_toml(config)
    started = {"router": start(placement.router_spec(config), config, toml)}
    try:
        where = ready(started)
        endpoint = placement.connect_endpoint(config, where["router"]["node_ip"])
        rest = placement.plan(config, actors, endpoint)[1:]
        started |= {s.service: start(s, config, toml) for s in rest}
        where |= ready(started)
    except ConfigError:  # nothing of a run that cannot be placed is left behind
        _stop(started, time.monotonic() + STOP_S)
        raise
    return {"endpoint": endpoint, "services": where}


def scale(run: str, actors: int) -> dict[str, Any]:
    """Run ``actors`` actors: new slots start (each claims a free id), the highest stop.

    Raises:
        ConfigError: the run is not up (no router).
    """
    found = owners(run)
    if "router" not in found:
        raise ConfigError(f"tfd ray: run {run!r} is not up on this cluster (no router)")
    router = found["router"]
    text = cast(str, ray.get(router.config.remote()))
    table = tomllib.loads(text)
    config = cfgmod.from_layers([("the run's configuration (its router's owner)", table)])
    endpoint = placement.connect_endpoint(config, ray.get(router.where.remote())["node_ip"])
    slots = sorted(s for s in (actor_slot(n) for n in found) if s is not None)
    added = [k for k in range(len(slots) + actors) if k not in slots][: max(actors - len(slots), 0)]
    specs = [placement.actor_spec(config, k, endpoint) for k in added]
    where = ready({s.service: start(s, config, to_toml(config)) for s in specs})
    removed = [f"actor-{k}" for k in slots[actors:]] if len(slots) > actors else []
    stopped = _stop({n: found[n] for n in removed}, time.monotonic() + STOP_S)
    return {"started": where, "stopped": stopped}


def _stop(handles: dict[str, Handle], deadline: float) -> dict[str, Any]:
    """SIGTERM each service, wait for them together until ``deadline``, then end the owners
    (no restart). Each one's exit status, or why there is none."""
    timeout = max(deadline - time.monotonic(), 1.0)
    refs: dict[str, Any] = {name: h.stop.remote(timeout) for name, h in handles.items()}
    out: dict[str, Any] = {}
    for name, ref in refs.items():
        try:
            out[name] = ray.get(ref, timeout=timeout + 5)
        except (ray.exceptions.RayError, TimeoutError) as exc:
            out[name] = f"no exit status ({type(exc).__name__})"
        ray.kill(handles[name], no_restart=True)
    return out


def down(run: str) -> dict[str, Any]:
    """Stop every service of the run with SIGTERM, in ``tfd up``'s order; their exit statuses.

    Raises:
        ConfigError: the run has no services on this cluster.
    """
    found = owners(run)
    if not found:
        raise ConfigError(f"tfd ray: run {run!r} has no services on this cluster")
    deadline = time.monotonic() + STOP_S
    out: dict[str, Any] = {}
    for stage in placement.stop_stages(list(found)):
        out |= _stop({n: found[n] for n in stage}, deadline)
    return out
