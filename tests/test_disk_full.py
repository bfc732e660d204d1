"""A real orgd whose disk fills up (its data directory on a small tmpfs this test mounts):
nothing is acknowledged that is not on disk, ``/health`` says ``degraded`` with the reason
while writes fail, and what was acknowledged is committed once there is room again."""

from __future__ import annotations

import contextlib
import os
import secrets
import subprocess
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from flotilla.cluster import EXAMPLES, Cluster, eventually, json_of

TIMEOUT = 30


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    mount = tmp_path / "disk"
    mount.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4M", "tmpfs", str(mount)], check=True)
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=False)


def fill(disk: Path, leave_kb: int) -> Path:
    """Fill ``disk`` but for ``leave_kb`` KiB."""
    ballast = disk / "ballast"
    with open(ballast, "wb", buffering=0) as f, contextlib.suppress(OSError):
        while True:
            f.write(b"\0" * 4096)
    os.truncate(ballast, max(0, ballast.stat().st_size - leave_kb * 1024))
    return ballast


def health(org: httpx.Client) -> dict[str, object]:
    return dict(org.get("/health").json())


def test_a_full_disk_refuses_acknowledges_nothing_and_recovers(small_disk: Path) -> None:
    cluster = Cluster(small_disk / "run", secrets.token_urlsafe(12))
    cluster.add("org", "orgd", EXAMPLES / "org.toml")
    with cluster.running():
        org = cluster.client("org")
        chain_id = json_of(org.post("/chains", json={"name": "c"}))["chain_id"]
        assert health(org)["status"] == "ok" and health(org)["problems"] == []
        ballast = fill(small_disk, 0)
        note = {"payload": {"kind": "note", "data": "x" * 6000}}
        refused = org.post(f"/chains/{chain_id}/transactions", json=note)
        assert refused.status_code == 503, refused.text
        assert refused.json()["detail"] == "database or disk is full"
        state = health(org)
        assert state["status"] == "degraded"
        assert state["problems"] == ["storage: database or disk is full"]
        assert json_of(org.get(f"/chains/{chain_id}"))["pending"] == 0  # nothing kept half
        ballast.unlink()
        eventually(lambda: health(org)["status"] == "ok", timeout=TIMEOUT, what="health ok")
        # the disk fills between the acknowledgement and the block: the block waits for room
        outcomes: list[object] = []
        for leave_kb in (16, 24, 32):
            height = json_of(org.get(f"/chains/{chain_id}"))["height"]
            ballast = fill(small_disk, leave_kb)
            r = org.post(f"/chains/{chain_id}/transactions", json=note)
            outcomes.append(r.status_code)
            assert r.status_code in (202, 503), r.text
            if r.status_code == 202:

                def met(h: int = height) -> str | None:
                    if health(org)["status"] == "degraded":
                        return "degraded"
                    return (
                        "committed"
                        if json_of(org.get(f"/chains/{chain_id}"))["height"] > h
                        else None
                    )

                outcomes.append(eventually(met, timeout=TIMEOUT, what="the block or a full disk"))
            ballast.unlink()
            eventually(
                lambda: json_of(org.get(f"/chains/{chain_id}"))["pending"] == 0,
                timeout=TIMEOUT,
                what="what was acknowledged to commit",
            )
            if r.status_code == 202:
                tx_id = r.json()["tx_ids"][0]
                committed = json_of(org.get(f"/chains/{chain_id}/transactions/{tx_id}"))
                assert committed["height"] > height
        # at least one acknowledgement met the full disk (and was committed all the same)
        assert "degraded" in outcomes, outcomes
        eventually(lambda: health(org)["status"] == "ok", timeout=TIMEOUT, what="health ok")
        assert cluster.daemons["org"].alive()
