"""Fixtures of the Slurm tests: one real cluster per module (:mod:`tests.slurm.cluster`),
always stopped in the finalizer, with every process of its nodes killed and its folder
removed; every test here is marked ``cluster`` and skipped, with the reason, where Slurm,
munge or network namespaces are missing."""

from __future__ import annotations

import shutil
import tempfile
import warnings
from collections.abc import Iterator
from pathlib import Path

import pytest

from bench.netns import Network
from tests.slurm.cluster import SlurmCluster, unavailable


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if "tests/slurm/" in item.nodeid.replace("\\", "/"):
            item.add_marker(pytest.mark.cluster)


@pytest.fixture(scope="module")
def slurm() -> Iterator[SlurmCluster]:
    reason = unavailable()
    if reason is not None:
        pytest.skip(f"cluster: {reason}")
    # munged runs as the munge user: its folder must be reachable (pytest's tmp is 0700)
    tmp = Path(tempfile.mkdtemp(prefix="tfd-slurm-"))
    tmp.chmod(0o755)
    net = Network()
    cluster: SlurmCluster | None = None
    try:
        cluster = SlurmCluster(tmp, net)
        cluster.wait_ready()
        yield cluster
    finally:
        if cluster is not None:
            cluster.close()
        for problem in net.close():
            warnings.warn(f"slurm teardown: {problem}", stacklevel=1)
        shutil.rmtree(tmp, ignore_errors=True)
