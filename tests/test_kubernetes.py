"""deploy/kubernetes/, rendered and validated offline: no cluster runs here.

Both kustomizations (``base``: plain objects; ``rayjob``: one KubeRay RayJob) are rendered with
``kubectl kustomize`` after ``tfd auth init`` has written their credentials (as
docs/operations.md says, naming the router Service's DNS name). Then:

- every object validates against Kubernetes' schemas (``kubernetes-validate --strict``: no key
  the API does not know); the RayJob against KubeRay's schema (tests/k8s/, vendored, made
  strict here the same way), its pod templates against Kubernetes' PodTemplateSpec;
- every container command (and the RayJob's entrypoint) parses as a ``tfd`` command of this
  version, and its configuration resolves (the ConfigMap's file, its ``--set`` flags);
- every ``rayStartParams`` entry of the RayJob parses as an option of this Ray's ``ray start``;
- every service reaches the router at the router Service's DNS name, and the router's
  certificate (in its Secret) names it;
- every Secret, ConfigMap and claim a pod names is rendered, and every Service selects a pod;
- the learner asks for one GPU, the replay keeps its data on a claim, the actors have replicas.
"""

from __future__ import annotations

import base64
import copy
import json
import shlex
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from common import auth
from common import config as cfgmod
from services.cli import build_parser

yaml = pytest.importorskip("yaml")
kubernetes_validate = pytest.importorskip("kubernetes_validate")
jsonschema = pytest.importorskip("jsonschema")

DEPLOY = Path(__file__).resolve().parents[1] / "deploy" / "kubernetes"
RAYJOB_SCHEMA = Path(__file__).with_name("k8s") / "rayjob-v1.schema.json"
K8S_VERSION = "1.32.0"
ROUTER_DNS = "tfd-router.tfd.svc.cluster.local"
MOUNT = "/etc/tfd/auth"
Doc = dict[str, Any]


@pytest.fixture(scope="module")
def rendered(tmp_path_factory: pytest.TempPathFactory) -> dict[str, list[Doc]]:
    if shutil.which("kubectl") is None:
        pytest.skip("kubectl is missing (make test installs Debian's kubernetes-client)")
    tmp = tmp_path_factory.mktemp("k8s")
    shutil.copytree(DEPLOY, tmp / "kubernetes", ignore=shutil.ignore_patterns("auth"))
    auth.init(tmp / "kubernetes" / "common" / "auth", [ROUTER_DNS], mounted_at=MOUNT)
    out: dict[str, list[Doc]] = {}
    for name in ("base", "rayjob"):
        done = subprocess.run(
            ["kubectl", "kustomize", str(tmp / "kubernetes" / name)],
            capture_output=True, text=True, check=False, timeout=120,
        )  # fmt: skip
        assert done.returncode == 0, f"kubectl kustomize {name}: {done.stderr}"
        out[name] = [d for d in yaml.safe_load_all(done.stdout) if d]
    out["tmp"] = [{"path": str(tmp)}]
    return out


def strict(schema: Any) -> Any:
    """``schema`` refusing unknown keys wherever it lists the known ones (as the Kubernetes
    schemas' strict variants do)."""
    if isinstance(schema, dict):
        out = {k: strict(v) for k, v in schema.items()}
        if "properties" in out and "additionalProperties" not in out:
            out["additionalProperties"] = False
        return out
    if isinstance(schema, list):
        return [strict(v) for v in schema]
    return schema


def pod_templates(doc: Doc) -> Iterator[tuple[str, Doc]]:
    """Every pod template of an object: (where, template)."""
    spec = doc.get("spec", {})
    if doc["kind"] in ("Deployment", "StatefulSet"):
        yield doc["metadata"]["name"], spec["template"]
    if doc["kind"] == "RayJob":
        cluster = spec["rayClusterSpec"]
        yield "RayJob head", cluster["headGroupSpec"]["template"]
        for group in cluster.get("workerGroupSpecs", []):
            yield f"RayJob {group['groupName']}", group["template"]


def commands(docs: list[Doc]) -> list[tuple[str, list[str]]]:
    """Every command that runs ``tfd``: containers' command + args, the RayJob's entrypoint."""
    out = []
    for doc in docs:
        if doc["kind"] == "RayJob":
            out.append(("RayJob entrypoint", shlex.split(doc["spec"]["entrypoint"])))
        for where, template in pod_templates(doc):
            for c in template["spec"]["containers"]:
                argv = [*c.get("command", []), *c.get("args", [])]
                if argv:  # a Ray container runs what KubeRay gives it
                    out.append((f"{where}/{c['name']}", argv))
    return out


def by_kind(docs: list[Doc], kind: str) -> dict[str, Doc]:
    return {d["metadata"]["name"]: d for d in docs if d["kind"] == kind}


@pytest.mark.parametrize("name", ["base", "rayjob"])
def test_every_object_validates_against_the_schemas(
    rendered: dict[str, list[Doc]], name: str
) -> None:
    rayjob = strict(json.loads(RAYJOB_SCHEMA.read_text()))
    kinds = set()
    for doc in rendered[name]:
        kinds.add(doc["kind"])
        if doc["kind"] != "RayJob":
            kubernetes_validate.validate(doc, K8S_VERSION, strict=True)
            continue
        assert doc["apiVersion"] == "ray.io/v1", doc["apiVersion"]
        jsonschema.validate(doc, rayjob)
        for where, template in pod_templates(doc):
            wrapped = {"apiVersion": "v1", "kind": "PodTemplate", "template": template,
                       "metadata": {"name": where.lower().replace(" ", "-")}}  # fmt: skip
            kubernetes_validate.validate(wrapped, K8S_VERSION, strict=True)
    expected = {"base": {"Deployment", "StatefulSet", "Service", "Secret", "ConfigMap"},
                "rayjob": {"RayJob", "Service", "Secret", "ConfigMap"}}  # fmt: skip
    assert expected[name] <= kinds, kinds


def test_the_validation_refuses_a_key_the_api_does_not_know(
    rendered: dict[str, list[Doc]],
) -> None:
    """The checks above can fail: a misspelt key is refused by both schemas."""
    deployment = copy.deepcopy(by_kind(rendered["base"], "Deployment")["tfd-learner"])
    deployment["spec"]["template"]["spec"]["containers"][0]["comand"] = ["tfd"]
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(deployment, K8S_VERSION, strict=True)
    job = copy.deepcopy(by_kind(rendered["rayjob"], "RayJob")["tfd-run"])
    job["spec"]["entrypoints"] = job["spec"].pop("entrypoint")
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(job, strict(json.loads(RAYJOB_SCHEMA.read_text())))


@pytest.mark.parametrize("name", ["base", "rayjob"])
def test_every_command_is_a_tfd_command_whose_configuration_resolves(
    rendered: dict[str, list[Doc]], name: str
) -> None:
    docs, tmp = rendered[name], Path(rendered["tmp"][0]["path"])
    config_file = tmp / f"{name}-config.toml"
    config_file.write_text(by_kind(docs, "ConfigMap")["tfd-config"]["data"]["config.toml"])
    found = commands(docs)
    assert len(found) >= (4 if name == "base" else 1), found
    for where, argv in found:
        assert argv[0] == "tfd", (where, argv)
        try:
            args = build_parser().parse_args(argv[1:])
        except SystemExit as exc:
            raise AssertionError(f"{where}: {shlex.join(argv)} does not parse") from exc
        assert args.config == Path("/etc/tfd/config/config.toml"), (where, argv)
        local = [f"network.auth_dir={tmp / 'kubernetes' / 'common' / 'auth'}"]
        config = cfgmod.load(args.preset, config_file, [*args.overrides, *local])
        host = (config.ray.router_host if argv[1] == "ray" else
                config.network.connect.partition("/")[2].rpartition(":")[0])  # fmt: skip
        if argv[1] != "router":
            assert host == ROUTER_DNS, (where, host)


@pytest.mark.parametrize("name", ["base", "rayjob"])
def test_the_router_certificate_names_the_service_and_every_reference_resolves(
    rendered: dict[str, list[Doc]], name: str
) -> None:
    from cryptography import x509

    docs = rendered[name]
    service = by_kind(docs, "Service")["tfd-router"]
    dns = f"{service['metadata']['name']}.{service['metadata']['namespace']}.svc.cluster.local"
    assert dns == ROUTER_DNS
    secrets = by_kind(docs, "Secret")
    pem = base64.b64decode(secrets["tfd-auth-router"]["data"]["router.crt"])
    names = x509.load_pem_x509_certificate(pem).extensions.get_extension_for_class(
        x509.SubjectAlternativeName
    ).value.get_values_for_type(x509.DNSName)  # fmt: skip
    assert dns in names, names
    router_file = base64.b64decode(secrets["tfd-auth-router"]["data"]["router.json5"]).decode()
    assert f"{MOUNT}/router.key" in router_file  # where the pod mounts the Secret
    maps, claims = by_kind(docs, "ConfigMap"), by_kind(docs, "PersistentVolumeClaim")
    labels = []
    for where, template in (t for d in docs for t in pod_templates(d)):
        labels.append(template.get("metadata", {}).get("labels", {}))
        for volume in template["spec"].get("volumes", []):
            refs = [volume.get("secret", {}).get("secretName")]
            refs += [s["secret"]["name"] for s in volume.get("projected", {}).get("sources", [])]
            assert all(r in secrets for r in refs if r), (where, volume)
            assert volume.get("configMap", {}).get("name", "tfd-config") in maps, (where, volume)
            claim = volume.get("persistentVolumeClaim", {}).get("claimName")
            assert claim is None or claim in claims, (where, volume)
    for svc in by_kind(docs, "Service").values():
        selector = svc["spec"]["selector"].items()
        assert any(selector <= lab.items() for lab in labels), (svc["metadata"]["name"], labels)


def test_the_plain_manifests_place_each_service(rendered: dict[str, list[Doc]]) -> None:
    docs = rendered["base"]
    deployments = by_kind(docs, "Deployment")
    learner = deployments["tfd-learner"]["spec"]["template"]["spec"]["containers"][0]
    assert learner["resources"]["limits"]["nvidia.com/gpu"] == 1
    replay = by_kind(docs, "StatefulSet")["tfd-replay"]["spec"]
    assert replay["volumeClaimTemplates"][0]["metadata"]["name"] == "data"
    mounts = replay["template"]["spec"]["containers"][0]["volumeMounts"]
    assert {"name": "data", "mountPath": "/var/lib/tfd"} in mounts
    assert deployments["tfd-actors"]["spec"]["replicas"] >= 1
    for where, template in (t for d in docs for t in pod_templates(d)):
        for c in template["spec"]["containers"]:
            ports = [p["containerPort"] for p in c.get("ports", [])]
            assert ports == ([7447] if where == "tfd-router" else []), (where, ports)


def test_every_ray_start_parameter_is_an_option_of_this_ray(
    rendered: dict[str, list[Doc]],
) -> None:
    """KubeRay turns each ``rayStartParams`` entry into ``--key=value`` on ``ray start``: each
    parses as an option of the pinned Ray's ``ray start``, and a misspelt one would not."""
    click = pytest.importorskip("click")
    scripts = pytest.importorskip("ray.scripts.scripts")
    cluster = by_kind(rendered["rayjob"], "RayJob")["tfd-run"]["spec"]["rayClusterSpec"]
    groups = [("head", cluster["headGroupSpec"])]
    groups += [(g["groupName"], g) for g in cluster["workerGroupSpecs"]]
    for where, group in groups:
        argv = [f"--{k}={v}" for k, v in group["rayStartParams"].items()]
        assert argv, where
        try:
            scripts.start.make_context("ray start", argv)
        except click.UsageError as exc:
            raise AssertionError(f"RayJob {where}: ray start {shlex.join(argv)}: {exc}") from exc
    with pytest.raises(click.UsageError):
        scripts.start.make_context("ray start", ["--include-log-monitr=false"])
