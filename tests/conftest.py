"""Fixtures that start real daemons (their console scripts) on loopback and stop them."""

from __future__ import annotations

import secrets
from collections.abc import Iterator
from pathlib import Path

import pytest
from hypothesis import Phase, settings

from chain.rules import RECHECKED
from flotilla.cluster import Cluster, flooding_cluster

# Under `make mutation` (tests copied into mutants/): the same examples for every mutant,
# so a mutant is killed or not by the code, never by the draw; no shrinking (a failing
# example kills the mutant, the smallest one is not needed) and no example database.
if Path(__file__).resolve().parent.parent.name == "mutants":
    settings.register_profile(
        "mutation",
        derandomize=True,
        deadline=None,
        database=None,
        phases=[Phase.explicit, Phase.generate],
    )
    settings.load_profile("mutation")


@pytest.fixture(autouse=True)
def _no_block_rechecked() -> Iterator[None]:
    """No test's valid block is taken by a follower only once every check is made: the
    checks it leaves to a certificate never change what a transaction does
    (``chain.rules.RECHECKED``; in this process, daemons log and count their own)."""
    before = dict(RECHECKED)
    yield
    assert dict(RECHECKED) == before, f"blocks taken only with every check: {RECHECKED}"


@pytest.fixture
def flooding(tmp_path: Path) -> Iterator[Cluster]:
    """orgd and the paper's three robots, started and healthy; stopped afterwards."""
    cluster = flooding_cluster(tmp_path, secrets.token_urlsafe(16))
    with cluster.running():
        yield cluster
