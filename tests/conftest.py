"""Fixtures that start real daemons (their console scripts) on loopback and stop them."""

from __future__ import annotations

import secrets
from collections.abc import Iterator
from pathlib import Path

import pytest

from flotilla.cluster import Cluster, flooding_cluster


@pytest.fixture
def flooding(tmp_path: Path) -> Iterator[Cluster]:
    """orgd and the paper's three robots, started and healthy; stopped afterwards."""
    cluster = flooding_cluster(tmp_path, secrets.token_urlsafe(16))
    with cluster.running():
        yield cluster
