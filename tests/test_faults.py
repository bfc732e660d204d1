"""What only real processes show: robots killed or frozen, the organisation killed -9 and
restarted from its data dir, with validators among the robots; tasks reported failed.
Every daemon is started by its CLI and driven over REST; figures are printed."""

from __future__ import annotations

import os
import secrets
import signal
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from alloc.case_study import CASE_STUDY_MISSION
from flotilla.cluster import Cluster, eventually, flooding_cluster, json_of
from flotilla.demo import wait_final

TIMEOUT = 60
FOUR = ["org", "USV1", "UAV1", "UAV2"]
UAV3 = """
name = "UAV3"
data_dir = "var/UAV3"
capabilities = ["fly", "camera"]
max_tasks = 1
position = [10.0, 5.0]
[utilities]
t2 = 3
t3 = 1
"""


@pytest.fixture
def fleet(tmp_path: Path) -> Iterator[Cluster]:
    """The case study's daemons and a spare drone, UAV3 (t2 is worth 3 to it)."""
    cluster = flooding_cluster(tmp_path, secrets.token_urlsafe(16))
    config = tmp_path / "UAV3.toml"
    config.write_text(UAV3)
    cluster.add("UAV3", "robotd", config, connect_to="org")
    with cluster.running():
        yield cluster


def new_chain(cluster: Cluster, members: list[str], **body: Any) -> str:
    org = cluster.client("org")

    def create() -> str | None:
        r = org.post("/chains", json={"name": "flood", **body})
        if r.status_code == 404:  # a robot named as validator is not reachable yet
            return None
        chain_id: str = json_of(r)["chain_id"]
        return chain_id

    chain_id = eventually(create, timeout=TIMEOUT, interval=0.2, what="the chain")
    others = [m for m in members if m not in body.get("validators", [])]
    if others:
        eventually(
            lambda: (
                org.post(f"/chains/{chain_id}/share", json={"members": others}).status_code == 200
            ),
            timeout=TIMEOUT,
            interval=0.2,
            what="share",
        )
    eventually(
        lambda: all(
            httpx.get(f"{cluster.daemons[m].url}/chains/{chain_id}").status_code == 200
            for m in members
        ),
        timeout=TIMEOUT,
        what="every robot to join",
    )
    return chain_id


def views_of(cluster: Cluster, chain_id: str, names: list[str]) -> dict[str, dict[str, Any]]:
    return {
        n: json_of(httpx.get(f"{cluster.daemons[n].url}/chains/{chain_id}/allocation"))
        for n in names
    }


def only(cluster: Cluster, names: list[str]) -> Cluster:
    part = Cluster(cluster.base, cluster.token)
    part.daemons = {n: cluster.daemons[n] for n in names}
    return part


def headers(cluster: Cluster, name: str, chain_id: str) -> list[dict[str, Any]]:
    blocks = json_of(httpx.get(f"{cluster.daemons[name].url}/chains/{chain_id}/blocks?limit=500"))
    return [b["block"]["header"] for b in blocks]


def report(capsys: pytest.CaptureFixture[str], line: str) -> None:
    with capsys.disabled():
        print(f"\n  [measured] {line}")


@pytest.mark.parametrize("strategy", ["propose", "market", "bundles"])
def test_the_robot_holding_a_task_is_killed_and_another_takes_it(
    fleet: Cluster, strategy: str, capsys: pytest.CaptureFixture[str]
) -> None:
    robots = ["USV1", "UAV1", "UAV2", "UAV3"]
    chain_id = new_chain(fleet, robots, strategy=strategy)  # default settings: org validates
    json_of(fleet.client("org").post(f"/chains/{chain_id}/mission", json=CASE_STUDY_MISSION))
    views = wait_final(fleet, chain_id, TIMEOUT)
    assert views["org"]["assignments"] == {"t1": "USV1", "t2": "UAV1", "t3": "UAV2"}
    killed = time.monotonic()
    fleet.daemons["UAV1"].kill()
    live = only(fleet, ["org", "USV1", "UAV2", "UAV3"])

    def taken() -> dict[str, dict[str, Any]] | None:
        views = views_of(live, chain_id, list(live.daemons))
        held = {v["assignments"].get("t2") for v in views.values()}
        return views if held == {"UAV3"} else None

    eventually(taken, timeout=TIMEOUT, interval=0.02, what="t2 to go to UAV3 everywhere")
    moved = time.monotonic() - killed
    views = wait_final(live, chain_id, TIMEOUT)
    settled = time.monotonic() - killed
    report(
        capsys,
        f"{strategy}: UAV1 killed -> t2 held by UAV3 on every live peer after {moved:.2f} s, "
        f"final without UAV1 after {settled:.2f} s",
    )
    for view in views.values():
        assert view["assignments"] == {"t1": "USV1", "t2": "UAV3", "t3": "UAV2"}
        assert view["lost"] == ["UAV1"]
    assert moved < 10  # generous; the aim is 3 s (printed above)

    # UAV1 comes back: it is a member again, its old task stays where it went
    fleet.daemons["UAV1"].start(fleet.env())
    fleet.wait_healthy("UAV1")
    eventually(
        lambda: views_of(fleet, chain_id, ["org"])["org"]["lost"] == [],
        timeout=TIMEOUT,
        what="UAV1 back",
    )
    views = wait_final(fleet, chain_id, TIMEOUT)
    assert views["UAV1"]["assignments"]["t2"] == "UAV3"


def test_organisation_killed_mid_auction_with_a_validator_frozen_then_back(
    fleet: Cluster, capsys: pytest.CaptureFixture[str]
) -> None:
    """Four validators (orgd and three robots): one frozen and orgd killed -9 leaves two,
    short of the quorum of three: nothing commits, nothing forks. orgd restarted from its
    data dir catches up, the quorum is back, the frozen robot is found lost and the
    allocation becomes final without it; thawed, it catches up and takes part again."""
    fleet.daemons["UAV3"].stop()
    robots = ["USV1", "UAV1", "UAV2"]
    chain_id = new_chain(fleet, robots, validators=FOUR, strategy="market")
    org = fleet.client("org")
    assert json_of(org.get(f"/chains/{chain_id}"))["validators"] == FOUR
    uav2 = fleet.daemons["UAV2"]
    assert uav2.proc is not None
    # Frozen before the mission, so it cannot have bid and agreed already (a race that let
    # the allocation become final with UAV2 still in it): org, USV1 and UAV1 are a quorum.
    os.kill(uav2.proc.pid, signal.SIGSTOP)
    try:
        json_of(org.post(f"/chains/{chain_id}/mission", json=CASE_STUDY_MISSION))
        eventually(
            lambda: json_of(httpx.get(f"{fleet.daemons['USV1'].url}/chains/{chain_id}"))["tasks"],
            timeout=TIMEOUT,
            what="the mission on USV1",
        )
        fleet.daemons["org"].kill()
        stuck = only(fleet, ["USV1", "UAV1"])
        before = {
            n: json_of(httpx.get(f"{d.url}/chains/{chain_id}"))["height"]
            for n, d in stuck.daemons.items()
        }
        json_of(
            fleet.client("USV1").post(
                f"/chains/{chain_id}/transactions", json={"payload": {"kind": "note", "data": 1}}
            )
        )
        time.sleep(3)  # long enough for several rounds: none may commit with 2 of 4
        after = {
            n: json_of(httpx.get(f"{d.url}/chains/{chain_id}"))["height"]
            for n, d in stuck.daemons.items()
        }
        assert after == before, "two of four validators committed a block"
        assert len({tuple(map(str, headers(fleet, n, chain_id))) for n in stuck.daemons}) == 1

        restarted = time.monotonic()
        fleet.daemons["org"].start(fleet.env())
        fleet.wait_healthy("org")
        live = only(fleet, ["org", "USV1", "UAV1"])
        views = wait_final(live, chain_id, TIMEOUT)
        report(
            capsys,
            f"orgd restarted -> final on org, USV1, UAV1 after {time.monotonic() - restarted:.2f} s",
        )
        for view in views.values():
            assert view["lost"] == ["UAV2"]
            assert view["assignments"] == {"t1": "USV1", "t2": "UAV1"}
        chains = [headers(fleet, n, chain_id) for n in live.daemons]
        assert chains[0] == chains[1] == chains[2]  # the same header at every height
    finally:
        os.kill(uav2.proc.pid, signal.SIGCONT)
    views = wait_final(only(fleet, FOUR), chain_id, TIMEOUT)
    for view in views.values():
        assert view["lost"] == []
        assert view["assignments"] == {"t1": "USV1", "t2": "UAV1", "t3": "UAV2"}
    chains = [headers(fleet, n, chain_id) for n in FOUR]
    assert all(c == chains[0] for c in chains)


def test_a_task_reported_failed_goes_to_another_robot(fleet: Cluster) -> None:
    robots = ["USV1", "UAV1", "UAV2", "UAV3"]
    chain_id = new_chain(fleet, robots)
    json_of(fleet.client("org").post(f"/chains/{chain_id}/mission", json=CASE_STUDY_MISSION))
    wait_final(fleet, chain_id, TIMEOUT)
    uav1 = fleet.client("UAV1")
    refused = uav1.post("/robot/tasks/t3/failed")
    assert refused.status_code == 404 and "holds no open task t3" in refused.json()["detail"]
    json_of(uav1.post("/robot/tasks/t2/failed"))
    eventually(
        lambda: all(
            v["assignments"].get("t2") == "UAV3"
            for v in views_of(fleet, chain_id, list(fleet.daemons)).values()
        ),
        timeout=TIMEOUT,
        what="t2 to go to UAV3",
    )
    views = wait_final(fleet, chain_id, TIMEOUT)
    for view in views.values():
        assert view["assignments"] == {"t1": "USV1", "t2": "UAV3", "t3": "UAV2"}
        assert view["failed"] == {"t2": ["UAV1"]}
    robot = json_of(uav1.get("/robot"))
    assert robot["tasks"] == {}
