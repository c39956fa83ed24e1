"""Fixtures of the multi-host tests: a fresh :class:`~bench.netns.Network` per module,
always removed (its processes killed) in the finalizer; every test here is skipped, with the
reason, where network namespaces cannot be made (not root, no ``ip``)."""

from __future__ import annotations

import warnings
from collections.abc import Iterator

import pytest

from bench.netns import Network, unavailable


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if "tests/multihost/" in item.nodeid.replace("\\", "/"):
            item.add_marker(pytest.mark.multihost)


@pytest.fixture(scope="module")
def network() -> Iterator[Network]:
    reason = unavailable()
    if reason is not None:
        pytest.skip(f"multihost: {reason}")
    net = Network()
    try:
        yield net
    finally:
        for problem in net.close():
            warnings.warn(f"multihost teardown: {problem}", stacklevel=1)
