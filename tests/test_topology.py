"""Zenoh topology with routers (``zenoh.mode``), on real daemon processes: orgd and USV1
route, the other robots are clients of one of them. The fleet works as on the mesh; with
orgd killed -9, its clients move to USV1 and the robots' validators keep committing; orgd
restarted catches up. No single daemon holds the fleet together."""

from __future__ import annotations

import secrets
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from alloc.case_study import CASE_STUDY_MISSION
from flotilla.cluster import EXAMPLES, Cluster, eventually, json_of
from flotilla.demo import wait_final
from tests.test_faults import new_chain, only

TIMEOUT = 60
VALIDATORS = ["org", "USV1", "UAV1", "UAV2"]
UAV3 = """
name = "UAV3"
capabilities = ["fly", "camera"]
max_tasks = 1
position = [10.0, 5.0]
"""


def without_zenoh(name: str, directory: Path) -> Path:
    """The example config of ``name`` with its [zenoh] table cut: the cluster's flags say
    where it listens and connects."""
    text = (EXAMPLES / f"{name}.toml").read_text().split("[zenoh]")[0]
    path = directory / f"{name}.toml"
    path.write_text(text)
    return path


@pytest.fixture
def routed(tmp_path: Path) -> Iterator[Cluster]:
    cluster = Cluster(tmp_path / "run", secrets.token_urlsafe(16))
    cluster.add("org", "orgd", without_zenoh("org", tmp_path), mode="router")
    cluster.add("USV1", "robotd", without_zenoh("USV1", tmp_path), connect_to="org",
                mode="router")  # fmt: skip
    uav3 = tmp_path / "UAV3.toml"
    uav3.write_text(UAV3)
    configs = {"UAV1": without_zenoh("UAV1", tmp_path), "UAV2": without_zenoh("UAV2", tmp_path),
               "UAV3": uav3}  # fmt: skip
    for i, (name, config) in enumerate(configs.items()):
        first = ["org", "USV1"] if i % 2 == 0 else ["USV1", "org"]
        cluster.add(name, "robotd", config, connect_to=first, mode="client")
    with cluster.running():
        yield cluster


def chain_of(cluster: Cluster, name: str, chain_id: str) -> dict[str, Any]:
    reply: dict[str, Any] = json_of(httpx.get(f"{cluster.daemons[name].url}/chains/{chain_id}"))
    return reply


def peers_alive(cluster: Cluster, name: str) -> list[str]:
    return sorted(json_of(httpx.get(f"{cluster.daemons[name].url}/health"))["peers"])


def test_clients_of_two_routers_keep_the_chain_going_with_the_organisation_killed(
    routed: Cluster, capsys: pytest.CaptureFixture[str]
) -> None:
    org = routed.client("org")
    robots = ["USV1", "UAV1", "UAV2", "UAV3"]
    chain_id = new_chain(routed, robots, validators=VALIDATORS)  # joined through the routers
    for name in routed.daemons:  # each sees all the others alive, through the routers
        others = sorted(set(routed.daemons) - {name})
        eventually(
            lambda: peers_alive(routed, name) == others,  # noqa: B023 (called at once)
            timeout=TIMEOUT,
            what=f"every other daemon alive at {name}",
        )
    # a robot's fleet, read for the first time, has the others' statuses in it
    positions = {r["name"]: r["position"] for r in json_of(routed.client("UAV3").get("/fleet"))}
    assert all(positions.get(r) for r in robots), positions
    json_of(org.post(f"/chains/{chain_id}/mission", json=CASE_STUDY_MISSION))
    views = wait_final(routed, chain_id, TIMEOUT)  # the same head on all five
    assert views["org"]["assignments"] == {"t1": "USV1", "t2": "UAV1", "t3": "UAV2"}

    # orgd, the router UAV1 and UAV3 first chose, is killed: they move to USV1, and the
    # three robot validators (a quorum of four) go on committing among themselves
    routed.daemons["org"].kill()
    killed = time.monotonic()
    left = only(routed, robots)
    height = {r: chain_of(left, r, chain_id)["height"] for r in robots}
    json_of(
        routed.client("UAV3").post(
            f"/chains/{chain_id}/transactions", json={"payload": {"kind": "note", "data": 3}}
        )
    )
    eventually(
        lambda: (
            all(chain_of(left, r, chain_id)["height"] > height[r] for r in robots)
            and len({chain_of(left, r, chain_id)["height"] for r in robots}) == 1
        ),
        timeout=TIMEOUT,
        what="a block committed on every robot without orgd",
        interval=0.02,
    )
    with capsys.disabled():
        print(f"\n  [measured] orgd killed -> a block on all four robots after "
              f"{time.monotonic() - killed:.2f} s")  # fmt: skip
    top = chain_of(left, "USV1", chain_id)["height"]

    # orgd restarted from its data dir: USV1 links to it again and it catches up
    routed.daemons["org"].start(routed.env())
    routed.wait_healthy("org")
    eventually(
        lambda: chain_of(routed, "org", chain_id)["height"] >= top,
        timeout=TIMEOUT,
        what="orgd to catch up",
    )
    headers = {
        n: [
            b["block"]["header"]
            for b in json_of(httpx.get(f"{d.url}/chains/{chain_id}/blocks?limit=500"))
        ][: top + 1]
        for n, d in routed.daemons.items()
    }
    assert all(h == headers["org"] for h in headers.values())


def test_a_client_waits_for_a_router_and_stops_when_told(tmp_path: Path) -> None:
    """A client cannot open its Zenoh session before a router answers: it says so once,
    serves nothing meanwhile, starts as soon as one does, and a SIGTERM while it waits
    stops it cleanly."""
    cluster = Cluster(tmp_path / "run", secrets.token_urlsafe(16))
    cluster.add("org", "orgd", without_zenoh("org", tmp_path), mode="router")  # not started
    cluster.add("UAV1", "robotd", without_zenoh("UAV1", tmp_path), connect_to="org",
                mode="client")  # fmt: skip
    cluster.add("UAV2", "robotd", without_zenoh("UAV2", tmp_path), connect_to="org",
                mode="client")  # fmt: skip
    uav1, uav2 = cluster.daemons["UAV1"], cluster.daemons["UAV2"]
    try:
        for daemon in (uav1, uav2):
            daemon.start(cluster.env())
        for daemon in (uav1, uav2):
            eventually(lambda d=daemon: "no router answers" in d.logs(), timeout=TIMEOUT,
                       what="the client to say it waits")  # fmt: skip
        with pytest.raises(httpx.ConnectError):
            httpx.get(f"{uav1.url}/health")
        assert uav2.proc is not None
        uav2.proc.terminate()
        uav2.proc.wait(timeout=TIMEOUT)  # uvicorn ends by raising the signal it was stopped by
        assert "Traceback" not in uav2.logs()
        assert uav2.logs().count("no router answers") == 1  # said once, not every second

        cluster.start("org")
        cluster.wait_healthy("UAV1")
        eventually(lambda: peers_alive(cluster, "UAV1") == ["org"], timeout=TIMEOUT,
                   what="UAV1 linked to org")  # fmt: skip
        assert "a router answered" in uav1.logs()
    finally:
        cluster.stop()
