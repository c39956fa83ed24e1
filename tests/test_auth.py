"""`tfd auth init` and per-role access control: the files it writes, and a real `tfd router` over
TLS with them, where each role may do only what its rules allow (default deny), wrong or missing
credentials cannot connect, and the whole smoke stack runs with TLS and passwords on."""

from __future__ import annotations

import base64
import json
import os
import signal
import stat
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh
from cryptography import x509

from bench.harness import free_port, query_status, tfd_argv
from common import auth
from common import config as cfgmod
from common.bus import WeightsOut, session_config
from common.config import ConfigError, NetworkConfig
from common.wire import ActorStatus, Keys, LearnerStatus
from tests.conftest import tfd

RUN = "auth-test"
PREFIX = f"tfd/{RUN}"
SECRET_FILES = ["ca.key", "router.key", "users.txt", *(f"{r}.json5" for r in auth.ROLES)]


def wait_until(check: Callable[[], Any], timeout_s: float, what: str) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if value := check():
            return value
        time.sleep(0.1)
    raise TimeoutError(what)


@pytest.fixture(scope="module")
def auth_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("auth") / "creds"
    out = tfd("auth", "init", str(folder), "--host", "127.0.0.1", timeout=120)
    assert out.returncode == 0, out.stderr
    assert f"wrote {folder}" in out.stdout and "network.auth_dir" in out.stdout
    return folder


def start_router(auth_dir: Path, endpoint: str, log: Path) -> subprocess.Popen[bytes]:
    with open(log, "wb") as out:
        proc = subprocess.Popen(
            tfd_argv("router", "--set", f"network.auth_dir={auth_dir}",
                     "--set", f"network.listen={endpoint}"),
            stdout=out, stderr=out,
        )  # fmt: skip
    deadline = time.monotonic() + 60
    while b"listening" not in log.read_bytes():
        assert proc.poll() is None, log.read_text(errors="replace")
        assert time.monotonic() < deadline, "the router did not start"
        time.sleep(0.1)
    return proc


@pytest.fixture(scope="module")
def router(auth_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A real `tfd router` on TLS with the folder's files; yields its endpoint."""
    endpoint = f"tls/127.0.0.1:{free_port()}"
    log = tmp_path_factory.mktemp("router") / "router.log"
    proc = start_router(auth_dir, endpoint, log)
    yield endpoint
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=30) == 0
    print(log.read_text(errors="replace"))


def role_config(auth_dir: Path, endpoint: str, role: str) -> zenoh.Config:
    conf = session_config(NetworkConfig(auth_dir=str(auth_dir), connect=endpoint), role)
    conf.insert_json5("connect/timeout_ms", "2000")  # a refusal: "Unable to connect" in 2 s
    return conf


def login(auth_dir: Path, endpoint: str, role: str) -> zenoh.Session:
    return zenoh.open(role_config(auth_dir, endpoint, role))


def answers(session: zenoh.Session, key: str, payload: bytes = b"") -> list[bytes]:
    replies = session.get(
        key,
        payload=payload,
        target=zenoh.QueryTarget.ALL,
        consolidation=zenoh.ConsolidationMode.NONE,
        timeout=1.0,
    )
    return [r.ok.payload.to_bytes() for r in replies if r.ok is not None]


def serve(session: zenoh.Session, key: str, name: bytes, asked: list[bytes]) -> Any:
    """A queryable on ``key`` that notes each query's payload in ``asked`` and replies ``name``."""

    def on_query(query: zenoh.Query) -> None:
        asked.append(query.payload.to_bytes() if query.payload is not None else b"")
        with query:
            query.reply(key, name)

    return session.declare_queryable(key, on_query)


# ------------------------------------------------------------------ the rules, as data
def holders(flow: str, message: str, key: str) -> set[str]:
    """The roles whose rules let ``message`` on ``key`` through the router in ``flow``."""
    acl = auth.access_control()
    rules = {r["id"]: r for r in acl["rules"]}
    users = {s["id"]: set(s["usernames"]) for s in acl["subjects"]}
    out: set[str] = set()
    for policy in acl["policies"]:
        for rule in (rules[i] for i in policy["rules"]):
            assert rule["permission"] == "allow"
            if flow in rule["flows"] and message in rule["messages"]:
                target = zenoh.KeyExpr(key)
                if any(zenoh.KeyExpr(k).includes(target) for k in rule["key_exprs"]):
                    for subject in policy["subjects"]:
                        out |= users[subject]
    return out


def test_each_write_of_a_run_is_granted_to_one_role_and_the_rest_is_denied() -> None:
    acl = auth.access_control()
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert all(s["usernames"] == [s["id"]] for s in acl["subjects"])
    run = "tfd/any-run"
    assert holders("ingress", "put", f"{run}/weights") == {"learner"}
    assert holders("ingress", "declare_queryable", f"{run}/weights/latest") == {"learner"}
    assert holders("ingress", "reply", f"{run}/weights/latest") == {"learner"}
    for key in ("replay/insert", "replay/sample"):
        assert holders("ingress", "declare_queryable", f"{run}/{key}") == {"replay"}
        assert holders("ingress", "reply", f"{run}/{key}") == {"replay"}
    assert holders("ingress", "declare_subscriber", f"{run}/replay/priorities") == {"replay"}
    assert holders("ingress", "put", f"{run}/replay/priorities") == {"learner"}
    assert holders("ingress", "put", f"{run}/replay/stats") == {"replay"}
    assert holders("ingress", "query", f"{run}/replay/insert") == {"actor"}
    assert holders("ingress", "query", f"{run}/replay/sample") == {"learner"}
    for kind in ("poses", "frames", "episodes"):
        assert holders("ingress", "put", f"{run}/telemetry/{kind}") == {"actor"}
    for service in auth.SERVICES:  # each answers for itself only
        assert holders("ingress", "reply", f"{run}/status/{service}/0") == {service}
        assert holders("ingress", "liveliness_token", f"{run}/alive/{service}/0") == {service}
    readers = {"replay", "learner", "actor", "viewer", "observer"}
    assert holders("ingress", "query", f"{run}/status/**") == readers
    assert holders("ingress", "liveliness_query", f"{run}/alive/**") == readers
    for message in ("put", "delete", "declare_queryable", "reply", "liveliness_token"):
        assert holders("ingress", message, f"{run}/**") == set()  # nobody writes everything
    assert holders("ingress", "delete", f"{run}/weights") == set()
    assert holders("ingress", "put", "other/weights") == set()  # outside tfd/<run>/
    assert holders("ingress", "query", "@/**") == set()  # Zenoh's admin space
    for role in ("viewer", "observer"):  # readers only: no put, no handlers, no replies
        for message in ("put", "delete", "declare_queryable", "reply"):
            assert not any(role in holders("ingress", message, f"{run}/{k}") for k in (
                "weights", "weights/bf16", "weights/latest", "replay/insert", "replay/sample",
                "replay/priorities", "replay/stats", "telemetry/poses",
            ))  # fmt: skip


def test_the_shipped_router_template_has_the_same_access_control() -> None:
    path = Path(__file__).parent.parent / "deploy" / "zenoh" / "router-tls-auth.json5"
    shipped = json.loads(zenoh.Config.from_file(str(path)).get_json("access_control"))
    conf = zenoh.Config()
    conf.insert_json5("access_control", json.dumps(auth.access_control()))
    built = json.loads(conf.get_json("access_control"))
    assert shipped == built


# ------------------------------------------------------------------ tfd auth init
def test_tfd_auth_init_keeps_secrets_private_and_never_overwrites(
    auth_dir: Path, tmp_path: Path
) -> None:
    modes = {p.name: stat.S_IMODE(p.stat().st_mode) for p in auth_dir.iterdir()}
    assert modes == {
        **dict.fromkeys(SECRET_FILES, 0o600), "ca.crt": 0o644, "router.crt": 0o644
    }  # fmt: skip
    assert stat.S_IMODE(auth_dir.stat().st_mode) == 0o700
    users = dict(line.split(":", 1) for line in (auth_dir / "users.txt").read_text().splitlines())
    assert list(users) == list(auth.ROLES) and len(set(users.values())) == len(auth.ROLES)
    for role in auth.ROLES:
        conf = zenoh.Config.from_file(str(auth_dir / f"{role}.json5"))
        usrpwd = json.loads(conf.get_json("transport/auth/usrpwd"))
        assert (usrpwd["user"], usrpwd["password"]) == (role, users[role])
        assert len(users[role]) >= 32  # secrets.token_urlsafe(24)
    before = {name: (auth_dir / name).read_bytes() for name in modes}
    again = tfd("auth", "init", str(auth_dir), "--host", "127.0.0.1", timeout=120)
    assert again.returncode == 1 and "not overwritten" in again.stderr, again.stderr
    assert "--force" in again.stderr
    assert {name: (auth_dir / name).read_bytes() for name in modes} == before

    other = tmp_path / "other"
    hosts = ["--host", "node1.example", "--host", "10.0.0.5", "--host", "[::1]"]
    first = tfd("auth", "init", str(other), *hosts, "--port", "7500", timeout=120)
    assert first.returncode == 0, first.stderr
    old = (other / "users.txt").read_text()
    forced = tfd("auth", "init", str(other), *hosts, "--port", "7500", "--force", timeout=120)
    assert forced.returncode == 0, forced.stderr
    assert (other / "users.txt").read_text() != old  # new passwords
    assert stat.S_IMODE((other / "users.txt").stat().st_mode) == 0o600
    cert = x509.load_pem_x509_certificate((other / "router.crt").read_bytes())
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert san.get_values_for_type(x509.DNSName) == ["node1.example", "localhost"]
    assert [str(a) for a in san.get_values_for_type(x509.IPAddress)] == [
        "10.0.0.5", "::1", "127.0.0.1"
    ]  # fmt: skip
    ca = x509.load_pem_x509_certificate((other / "ca.crt").read_bytes())
    assert cert.issuer == ca.subject
    cert.verify_directly_issued_by(ca)  # raises unless the CA signed it
    actor = zenoh.Config.from_file(str(other / "actor.json5"))
    assert json.loads(actor.get_json("connect/endpoints")) == ["tls/node1.example:7500"]
    inline = json.loads(actor.get_json("transport/link/tls"))  # the CA travels in the file
    assert "root_ca_certificate" not in inline or inline["root_ca_certificate"] is None
    ca_pem = (other / "ca.crt").read_bytes()
    assert base64.b64decode(_ca_inline(other / "actor.json5")) == ca_pem
    router = session_config(NetworkConfig(auth_dir=str(other)), "router")
    assert json.loads(router.get_json("listen/endpoints")) == ["tls/0.0.0.0:7500"]
    bad = tfd("auth", "init", str(tmp_path / "bad"), "--host", "no such host", timeout=120)
    assert bad.returncode == 1 and "neither an IP address nor a DNS name" in bad.stderr


def _ca_inline(path: Path) -> str:
    text = "".join(line for line in path.read_text().splitlines() if not line.startswith("//"))
    tls = json.loads(text)["transport"]["link"]["tls"]
    return str(tls["root_ca_certificate_base64"])


def test_the_router_may_listen_beyond_loopback_only_with_tls_and_passwords(
    auth_dir: Path, caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level("WARNING", logger="tfd.network"):
        conf = session_config(
            NetworkConfig(auth_dir=str(auth_dir), listen="tls/0.0.0.0:7447"), "router"
        )
    assert json.loads(conf.get_json("listen/endpoints")) == ["tls/0.0.0.0:7447"]
    assert not caplog.records  # secure: nothing to warn about
    with pytest.raises(ConfigError, match="network.insecure"):  # passwords, but in clear text
        session_config(NetworkConfig(auth_dir=str(auth_dir), listen="tcp/0.0.0.0:7447"), "router")
    for role in auth.CLIENT_ROLES:  # the role files never make a service listen
        conf = session_config(NetworkConfig(auth_dir=str(auth_dir)), role)
        assert json.loads(conf.get_json("listen/endpoints")) == []
        assert json.loads(conf.get_json("mode")) == "client"


# ------------------------------------------------------------------ a real router
@pytest.mark.parametrize("which", ["weights", "weights/bf16"])
def test_only_the_learner_may_publish_weights(auth_dir: Path, router: str, which: str) -> None:
    """Either precision's key: the learner's :class:`WeightsOut` reaches an actor subscribed to
    it (through the router's access control, which tells the learner it is matched), a rogue
    actor's puts never do."""
    key = f"{PREFIX}/{which}"
    got: list[bytes] = []
    with (
        login(auth_dir, router, "actor") as receiver,
        login(auth_dir, router, "actor") as rogue,
        login(auth_dir, router, "learner") as learner,
    ):
        sub = receiver.declare_subscriber(key, lambda s: got.append(s.payload.to_bytes()))
        rogue_pub = rogue.declare_publisher(key)
        learner_out = WeightsOut(learner, Keys(RUN))

        def learner_put_arrives(payload: bytes) -> bool:
            learner_out.put(payload, lambda: payload)
            time.sleep(0.1)
            return payload in got

        wait_until(lambda: learner_put_arrives(b"learner"), 20, "the learner's weights")
        for _ in range(20):
            rogue_pub.put(b"rogue")
            rogue.put(key, b"rogue")
        wait_until(lambda: learner_put_arrives(b"after"), 20, "the learner's second weights")
        time.sleep(0.5)
        assert b"rogue" not in got and b"learner" in got
        del sub


def test_a_viewer_cannot_query_replay_insert_but_an_actor_can(auth_dir: Path, router: str) -> None:
    key = f"{PREFIX}/replay/insert"
    asked: list[bytes] = []
    with (
        login(auth_dir, router, "replay") as replay,
        login(auth_dir, router, "viewer") as viewer,
        login(auth_dir, router, "actor") as actor,
    ):
        queryable = serve(replay, key, b"ack", asked)
        assert wait_until(lambda: answers(actor, key, b"actor"), 20, "the actor's insert") == [
            b"ack"
        ]  # fmt: skip
        assert answers(viewer, key, b"viewer") == []
        assert answers(viewer, f"{PREFIX}/replay/**", b"viewer") == []
        assert b"actor" in asked and b"viewer" not in asked
        del queryable


def test_an_actor_cannot_answer_for_the_replay(auth_dir: Path, router: str) -> None:
    key = f"{PREFIX}/replay/sample"
    asked_rogue: list[bytes] = []
    asked_replay: list[bytes] = []
    with (
        login(auth_dir, router, "actor") as rogue,
        login(auth_dir, router, "replay") as replay,
        login(auth_dir, router, "learner") as learner,
    ):
        fake = serve(rogue, key, b"rogue", asked_rogue)
        fake_status = serve(rogue, f"{PREFIX}/status/replay/0", b"rogue", asked_rogue)
        time.sleep(0.5)
        real = serve(replay, key, b"replay", asked_replay)
        real_status = serve(replay, f"{PREFIX}/status/replay/0", b"replay", asked_replay)
        wait_until(lambda: answers(learner, key, b"learner"), 20, "the replay's sample")
        for _ in range(3):
            assert answers(learner, key, b"learner") == [b"replay"]
            assert answers(learner, f"{PREFIX}/status/**", b"learner") == [b"replay"]
        assert asked_rogue == [] and b"learner" in asked_replay
        del fake, fake_status, real, real_status


def test_wrong_or_missing_credentials_cannot_connect(
    auth_dir: Path, router: str, tmp_path: Path
) -> None:
    with login(auth_dir, router, "actor"):
        pass  # the right ones can
    learner_password = json.loads(
        role_config(auth_dir, router, "learner").get_json("transport/auth/usrpwd/password")
    )
    for password in ("guess", learner_password):  # a wrong one, another role's
        conf = role_config(auth_dir, router, "actor")
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            zenoh.open(conf)
    anonymous = session_config(NetworkConfig(connect=router))  # TLS with the CA, no user
    anonymous.insert_json5(
        "transport/link/tls/root_ca_certificate", json.dumps(str(auth_dir / "ca.crt"))
    )
    anonymous.insert_json5("connect/timeout_ms", "2000")
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        zenoh.open(anonymous)
    stranger = tmp_path / "stranger"  # right user names, another CA: TLS refuses the router
    auth.init(stranger, ["127.0.0.1"])
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        zenoh.open(role_config(stranger, router, "actor"))


# ------------------------------------------------------------------ the whole stack
def children(pid: int) -> list[int]:
    """Every process below ``pid`` (``tfd up``'s supervisord and its services), from /proc."""
    parents: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            parents.setdefault(int(fields[1]), []).append(int(entry.name))
    out, todo = [], list(parents.get(pid, []))
    while todo:
        out.append(child := todo.pop())
        todo += parents.get(child, [])
    return out


def test_the_smoke_stack_trains_over_tls_with_access_control(
    auth_dir: Path, tmp_path: Path
) -> None:
    run = "auth-smoke"
    endpoint = f"tls/127.0.0.1:{free_port()}"
    overrides = [
        f"network.auth_dir={auth_dir}", "viewer.enabled=false", f"run.root_dir={tmp_path}",
        "replay.min_size_transitions=100", "learner.publish_every_updates=5",
        "learner.batch_size=8", "learner.batches_per_request=2", "actor.chunk_steps=16",
    ]  # fmt: skip
    sets = [arg for item in overrides for arg in ("--set", item)]
    log = tmp_path / "up.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "up", "--preset", "smoke", "--actors", "1",
             "--run", run, "--connect", endpoint, *sets],
            stdout=out, stderr=out,
        )  # fmt: skip
    config = cfgmod.load(
        "smoke", None, [*overrides, f"run.name={run}", f"network.connect={endpoint}"]
    )

    keys = Keys(run)

    def trained() -> bool:
        """Asked of each service by its own key (tfd status below asks status/**)."""
        try:
            with zenoh.open(session_config(config.network)) as session:
                learner = query_status(session, keys.status("learner"), LearnerStatus)
                actor = query_status(session, keys.status("actor", 0), ActorStatus)
        except zenoh.ZError:  # the router is not up yet
            return False
        return bool(
            learner and learner.updates > 0 and actor and actor.weights_version >= 0
            and actor.chunks_sent > 0
        )  # fmt: skip

    try:
        wait_until(
            trained,
            120,
            "the stack did not train over TLS",
        )
        shown = tfd("status", "--run", run, "--connect", endpoint,
                    "--set", f"network.auth_dir={auth_dir}", "--json", timeout=60)  # fmt: skip
        assert shown.returncode == 0, shown.stderr
        seen = json.loads(shown.stdout)
        assert set(seen["alive"]) == {"replay/0", "learner/0", "actor/0"}
        assert {"replay", "learner"} <= set(seen), f"tfd status got no status replies: {seen}"
        assert seen["learner"]["updates"] > 0
        assert seen["actors"][0]["weights_version"] >= 0 and seen["actors"][0]["chunks_sent"] > 0
        assert not any(seen[s].get("rejected") for s in ("replay", "learner"))
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=90) == 0
    finally:
        if proc.poll() is None:  # failed: stop supervisord's services, then it, by pid
            for pid in children(proc.pid):
                os.kill(pid, signal.SIGKILL)
            proc.kill()
            proc.wait()
        print(log.read_text(errors="replace"))
        for name in ("router", "replay", "learner", "actor-0"):
            service_log = tmp_path / run / "logs" / f"{name}.log"
            if service_log.exists():
                print(f"--- {name}\n{service_log.read_text(errors='replace')[-3000:]}")
