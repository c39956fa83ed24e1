"""Zenoh configuration files (`network.zenoh_config`): user/password authentication on a real
`tfd router`, and a broken file as a clear error."""

from __future__ import annotations

import json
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

    def client(conf: str) -> zenoh.Session:
        return zenoh.open(
            session_config(NetworkConfig(mode="client", connect=endpoint, zenoh_config=conf))
        )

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
        no_auth = session_config(NetworkConfig(mode="client", connect=endpoint))
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            zenoh.open(no_auth)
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
def test_the_shipped_zenoh_configs_are_valid(name: str) -> None:
    path = Path(__file__).parent.parent / "deploy" / "zenoh" / name
    conf = session_config(NetworkConfig(zenoh_config=str(path), connect="tls/127.0.0.1:7447"))
    assert "usrpwd" in conf.get_json("transport/auth")


def test_a_file_never_makes_a_service_listen_where_the_router_does(tmp_path: Path) -> None:
    router_file = write(tmp_path / "r.json5", '{ listen: { endpoints: ["tcp/127.0.0.1:7447"] } }')
    service = session_config(NetworkConfig(zenoh_config=router_file))
    assert json.loads(service.get_json("listen/endpoints")) == []
    assert json.loads(service.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    router = session_config(NetworkConfig(zenoh_config=router_file, listen="tcp/0.0.0.0:7500"))
    assert json.loads(router.get_json("listen/endpoints")) == ["tcp/0.0.0.0:7500"]
