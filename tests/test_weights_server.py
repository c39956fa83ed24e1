"""The learner's weights server on real Zenoh sessions through a real router on loopback."""

from __future__ import annotations

import signal
import subprocess
import threading
import time

import zenoh

from bench import harness
from bench.harness import free_port
from common.bus import session_config
from common.config import NetworkConfig
from common.wire import Keys
from services.learner.weights_server import WeightsServer

KEYS = Keys("wserver")


def test_the_newest_weights_are_put_and_answered_and_a_publish_never_waits() -> None:
    port = free_port()
    router = subprocess.Popen(
        harness.tfd_argv("router", "--set", f"network.listen=tcp/127.0.0.1:{port}"),
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    conf = session_config(NetworkConfig(mode="client", connect=f"tcp/127.0.0.1:{port}"))
    try:
        with zenoh.open(conf) as learner, zenoh.open(conf) as actor:
            got: list[bytes] = []
            arrived = threading.Event()

            def on_weights(sample: zenoh.Sample) -> None:
                got.append(sample.payload.to_bytes())
                arrived.set()

            sub = actor.declare_subscriber(KEYS.weights, on_weights)
            server = WeightsServer(learner, KEYS, b"v0")
            time.sleep(1.0)  # the subscriber's declaration reaches the router
            big = bytes(range(256)) * (6 * 4096)  # 6 MB, as the paper's network is
            server.publish(big)
            assert arrived.wait(10), "the publication never arrived"
            assert got[-1] == big
            # a router that reads nothing (stopped): puts of 3 x 6 MB would fill the socket and
            # wait; a publish hands over and returns
            router.send_signal(signal.SIGSTOP)
            try:
                newest = [bytes([k]) * len(big) for k in (1, 2, 3)]
                start = time.monotonic()
                for payload in newest:
                    server.publish(payload)
                took = time.monotonic() - start
            finally:
                router.send_signal(signal.SIGCONT)
            assert took < 0.05, f"publish waited {took:.3f} s for the network"
            deadline = time.monotonic() + 10
            while got[-1] != newest[-1]:
                assert time.monotonic() < deadline, "the newest publication never arrived"
                time.sleep(0.05)
            big = newest[-1]
            replies = [r.ok.payload.to_bytes() for r in actor.get(KEYS.weights_latest, timeout=5)
                       if r.ok is not None]  # fmt: skip
            assert replies == [big]
            server.close()
            assert not any(t.name == "weights" and t.is_alive() for t in threading.enumerate())
            after = [r for r in actor.get(KEYS.weights_latest, timeout=1) if r.ok is not None]
            assert after == [], "weights/latest still answered after close"
            del sub
    finally:
        harness.stop(router)
