"""The `[network]` section as Zenoh sessions: closed by default (clients of a loopback router, no
listening port, no scouting), a listening endpoint beyond loopback refused without TLS and
authentication, Zenoh files (`network.zenoh_config`) with user/password authentication on a real
`tfd router`, templates and broken files as clear errors. Per-role access control over TLS:
tests/test_auth.py."""

from __future__ import annotations

import json
import logging
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from bench.harness import free_port
from common.bus import session_config
from common.config import ConfigError, NetworkConfig
from tests.conftest import tfd


def write(path: Path, text: str) -> str:
    path.write_text(text)
    return str(path)


def test_a_router_with_passwords_admits_known_users_only(tmp_path: Path) -> None:
    users = write(tmp_path / "users.txt", "actor:secret\nlearner:other\n")
    router_conf = write(
        tmp_path / "router.json5",
        '{ transport: { auth: { usrpwd: { user: "router", password: "r", dictionary_file: '
        + json.dumps(users)
        + " } } } }",
    )
    good = write(
        tmp_path / "good.json5",
        '{ transport: { auth: { usrpwd: { user: "actor", password: "secret" } } } }',
    )
    wrong = write(
        tmp_path / "wrong.json5",
        '{ transport: { auth: { usrpwd: { user: "actor", password: "guess" } } } }',
    )
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    log = tmp_path / "router.log"
    with open(log, "wb") as out:
        router = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "router", "--set", f"network.listen={endpoint}",
             "--set", f"network.zenoh_config={router_conf}"],
            stdout=out, stderr=out,
        )  # fmt: skip

    def client(conf: str | None) -> zenoh.Session:
        net = NetworkConfig(mode="client", connect=endpoint, zenoh_config=conf or "")
        session = session_config(net)
        session.insert_json5("connect/timeout_ms", "3000")  # a refusal: "Unable to connect"
        return zenoh.open(session)

    try:
        deadline = time.monotonic() + 30
        while b"listening" not in log.read_bytes() and time.monotonic() < deadline:
            assert router.poll() is None, "the router exited"
            time.sleep(0.2)
        with client(good) as a:
            token = a.liveliness().declare_token("tfd/auth/alive/a")
            with client(good) as b:
                seen: list[str] = []
                while not seen and time.monotonic() < deadline:
                    replies = b.liveliness().get("tfd/auth/alive/**", timeout=2.0)
                    seen = [str(r.ok.key_expr) for r in replies if r.ok is not None]
                assert seen == ["tfd/auth/alive/a"]
            del token
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            client(wrong)
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            client(None)  # no credentials
    finally:
        router.send_signal(signal.SIGTERM)
        router.wait(timeout=20)
        print(log.read_text(errors="replace"))


def test_a_broken_zenoh_config_is_a_clear_error(tmp_path: Path) -> None:
    broken = write(tmp_path / "broken.json5", "{ transport: { auth: ")
    with pytest.raises(ConfigError, match=r"network.zenoh_config: .*broken.json5"):
        session_config(NetworkConfig(zenoh_config=broken))
    out = tfd("router", "--set", f"network.zenoh_config={broken}", timeout=60)
    assert out.returncode == 2 and "broken.json5 is not a usable Zenoh config" in out.stderr
    missing = tfd("status", "--set", f"network.zenoh_config={tmp_path / 'nope.json5'}")
    assert missing.returncode == 2 and "network.zenoh_config: no such file" in missing.stderr


@pytest.mark.parametrize("name", ["router-tls-auth.json5", "client-tls-auth.json5"])
def test_the_shipped_zenoh_files_are_templates_every_command_refuses(name: str) -> None:
    path = Path(__file__).parent.parent / "deploy" / "zenoh" / name
    zenoh.Config.from_file(str(path))  # a valid Zenoh file...
    with pytest.raises(ConfigError, match=r"placeholder password 'SET-BY-TFD-AUTH-INIT'") as err:
        session_config(NetworkConfig(zenoh_config=str(path), connect="tls/127.0.0.1:7447"))
    assert f"{name} has the placeholder" in str(err.value)  # ...that logs nobody in
    assert "tfd auth init" in str(err.value)
    out = tfd("status", "--set", f"network.zenoh_config={path}", timeout=60)
    assert out.returncode == 2 and "placeholder password" in out.stderr


def test_a_file_never_makes_a_service_listen_where_the_router_does(tmp_path: Path) -> None:
    router_file = write(tmp_path / "r.json5", '{ listen: { endpoints: ["tcp/127.0.0.1:7500"] } }')
    for role in ("replay", "learner", "actor", "viewer", "observer"):
        service = session_config(NetworkConfig(zenoh_config=router_file), role)
        assert json.loads(service.get_json("mode")) == "client"
        assert json.loads(service.get_json("listen/endpoints")) == []
        assert json.loads(service.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    router = session_config(NetworkConfig(zenoh_config=router_file), "router")
    assert json.loads(router.get_json("mode")) == "router"
    assert json.loads(router.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7500"]
    assert json.loads(router.get_json("connect/endpoints")) == []
    given = session_config(
        NetworkConfig(zenoh_config=router_file, listen="tcp/[::1]:7501"), "router"
    )
    assert json.loads(given.get_json("listen/endpoints")) == ["tcp/[::1]:7501"]


def test_every_session_is_closed_by_default() -> None:
    net = NetworkConfig()
    for role in ("replay", "learner", "actor", "viewer", "observer"):
        conf = session_config(net, role)
        assert json.loads(conf.get_json("mode")) == "client"
        assert json.loads(conf.get_json("listen/endpoints")) == []
        assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
        assert json.loads(conf.get_json("scouting/gossip/enabled")) is False
        assert json.loads(conf.get_json("scouting/multicast/enabled")) is False


def test_the_router_listens_on_loopback_by_default() -> None:
    net = NetworkConfig()
    router = session_config(net, "router")
    assert json.loads(router.get_json("mode")) == "router"
    assert json.loads(router.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(router.get_json("connect/endpoints")) == []
    assert json.loads(router.get_json("scouting/gossip/enabled")) is False


@pytest.mark.parametrize("listen", ["tcp/0.0.0.0:{port}", "tcp/[::]:{port}", "tls/myhost:{port}"])
def test_listening_beyond_loopback_without_auth_is_refused_unless_insecure(
    listen: str, caplog: pytest.LogCaptureFixture
) -> None:
    endpoint = listen.format(port=free_port())
    with pytest.raises(
        ConfigError, match=r"network.listen: .* without TLS and authentication"
    ) as e:
        session_config(NetworkConfig(listen=endpoint), "router")
    assert endpoint in str(e.value)
    assert "network.insecure" in str(e.value) and "network.auth_dir" in str(e.value)
    assert e.value.key == "network.listen"
    with caplog.at_level(logging.WARNING, logger="tfd.network"):
        conf = session_config(NetworkConfig(listen=endpoint, insecure=True), "router")
    assert json.loads(conf.get_json("listen/endpoints")) == [endpoint]
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warned) == 1 and endpoint in warned[0] and "network.insecure" in warned[0]


def test_a_peer_listens_only_where_it_is_told() -> None:
    peer = session_config(NetworkConfig(mode="peer"), "replay")
    assert json.loads(peer.get_json("listen/endpoints")) == []  # Zenoh's default: every interface
    local = session_config(NetworkConfig(mode="peer", listen="tcp/127.0.0.1:7600"), "replay")
    assert json.loads(local.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7600"]
    with pytest.raises(ConfigError, match="network.insecure"):
        session_config(NetworkConfig(mode="peer", listen="tcp/0.0.0.0:7600"), "replay")
