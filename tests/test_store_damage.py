"""A damaged or tampered chain store at start-up: the daemon (started by its CLI) refuses
it with one clear line and exit code 2, serves nothing from it, and starts once the file
is moved aside. Real orgd processes, real SQLite files."""

from __future__ import annotations

import contextlib
import secrets
import shutil
import sqlite3
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from alloc.case_study import CASE_STUDY_MISSION
from flotilla.cluster import EXAMPLES, Cluster, Daemon, eventually, json_of

TIMEOUT = 60


@pytest.fixture
def org(tmp_path: Path) -> Iterator[tuple[Cluster, Daemon, str]]:
    """orgd with a chain and the case study's mission on disk, stopped."""
    cluster = Cluster(tmp_path, secrets.token_urlsafe(16))
    daemon = cluster.add("org", "orgd", EXAMPLES / "org.toml")
    with cluster.running():
        client = cluster.client("org")
        chain_id = json_of(client.post("/chains", json={"name": "flood"}))["chain_id"]
        json_of(client.post(f"/chains/{chain_id}/mission", json=CASE_STUDY_MISSION))
        eventually(
            lambda: json_of(client.get(f"/chains/{chain_id}"))["tasks"],
            timeout=TIMEOUT,
            what="the mission to commit",
        )
    try:
        yield cluster, daemon, chain_id
    finally:
        cluster.stop()


def refused(cluster: Cluster, daemon: Daemon) -> str:
    """Start the daemon and return what it said as it exited 2 (it must not serve)."""
    daemon.start(cluster.env())
    assert daemon.proc is not None
    served = []
    for _ in range(int(TIMEOUT / 0.05)):
        if daemon.proc.poll() is not None:
            break
        with contextlib.suppress(httpx.TransportError):
            served.append(httpx.get(f"{daemon.url}/chains", timeout=1).status_code)
        time.sleep(0.05)
    assert daemon.proc.wait(TIMEOUT) == 2
    assert set(served) <= {503}, served  # nothing served from it, not even for a moment
    logs = daemon.logs()
    daemon.stop()
    return logs


def test_a_tampered_block_is_refused_and_the_file_can_be_moved_aside(
    org: tuple[Cluster, Daemon, str],
) -> None:
    cluster, daemon, chain_id = org
    path = daemon.data_dir / "chains.sqlite3"
    db = sqlite3.connect(path)
    height, data = db.execute(
        "SELECT height, data FROM blocks WHERE instr(data, ?) > 0", (b"collectWater",)
    ).fetchone()
    db.execute(
        "UPDATE blocks SET data = ? WHERE height = ?",
        (data.replace(b"collectWater", b"collectWine!"), height),
    )
    db.commit()
    db.close()
    said = refused(cluster, daemon)
    assert f"chain flood ({chain_id}) in the store does not verify at height {height}" in said
    assert f"move {path} aside to start afresh" in said
    assert "Traceback" not in said
    shutil.move(path, path.with_suffix(".damaged"))
    for suffix in ("-wal", "-shm"):
        Path(f"{path}{suffix}").unlink(missing_ok=True)
    cluster.start("org")
    assert json_of(cluster.client("org").get("/chains")) == []


def test_a_file_that_is_not_a_store_is_refused(org: tuple[Cluster, Daemon, str]) -> None:
    cluster, daemon, _ = org
    path = daemon.data_dir / "chains.sqlite3"
    for suffix in ("-wal", "-shm"):
        Path(f"{path}{suffix}").unlink(missing_ok=True)
    path.write_bytes(secrets.token_bytes(8192))
    said = refused(cluster, daemon)
    assert f"cannot open chain store {path}: file is not a database" in said
    assert "Traceback" not in said
