"""Zenoh access control (``zenoh.peers``, ``chain.zenoh_transport.access_control``) on real
daemons over mutual TLS: the named daemons work as usual; one of them, captured, publishes
and declares only on its own keys (not on another robot's status, not another's
liveliness); a daemon with a certificate from the same authority but not named gets
nothing in at all. What access control drops never reaches Flotilla: the daemons' own
counters show it (a message on a key a peer may use is counted as refused, one on a key
it may not use is not seen). The same holds with orgd a router and the others its clients
(``zenoh.routers``): the router holds each client to its own keys."""

from __future__ import annotations

import json
import re
import secrets
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import zenoh

from chain.zenoh_transport import make_config
from flotilla.certs import make_certs
from flotilla.cluster import EXAMPLES, Cluster, eventually, json_of

TIMEOUT = 60
PEERS = ["org", "USV1", "UAV1"]


def tls_settings(certs: Path, name: str) -> dict[str, Any]:
    return {
        "root_ca_certificate": str(certs / "ca.pem"),
        "listen_certificate": str(certs / f"{name}.pem"),
        "listen_private_key": str(certs / f"{name}.key"),
        "connect_certificate": str(certs / f"{name}.pem"),
        "connect_private_key": str(certs / f"{name}.key"),
        "enable_mtls": True,
    }


@pytest.fixture(params=["mesh", "routers"])
def mesh(tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[tuple[Cluster, Path]]:
    """orgd and USV1 over mutual TLS: two peers, or orgd a router and USV1 its client."""
    certs = tmp_path / "certs"
    make_certs(certs, [*PEERS, "mallory"])
    cluster = Cluster(tmp_path / "run", secrets.token_urlsafe(8))
    routed = request.param == "routers"
    for name, kind in (("org", "orgd"), ("USV1", "robotd")):
        text = (EXAMPLES / f"{name}.toml").read_text()
        extra = f"require_tls = true\npeers = {json.dumps(PEERS)}"
        if routed:  # orgd routes (and names itself so); USV1 is its client
            extra += '\nrouters = ["org"]'
        if routed and name != "org":  # a client listens on nothing
            text = re.sub(r"(?m)^listen = .*$\n", "", text)
        text = text.replace("[zenoh]", f"[zenoh]\n{extra}")
        tls = "\n".join(f"{k} = {json.dumps(v)}" for k, v in tls_settings(certs, name).items())
        config = tmp_path / f"{name}.toml"
        config.write_text(f"{text}\n[zenoh.tls]\n{tls}\n")
        mode = ("router" if name == "org" else "client") if routed else "peer"
        cluster.add(name, kind, config, connect_to="org" if name != "org" else None, scheme="tls",
                    mode=mode)  # fmt: skip
    with cluster.running():
        yield cluster, certs


def session_as(name: str, certs: Path, cluster: Cluster) -> Any:
    org = cluster.daemons["org"]
    mode = "client" if org.mode == "router" else "peer"
    return zenoh.open(
        make_config([], [org.endpoint], mode=mode, tls=tls_settings(certs, name), tls_only=True)
    )


def linked(session: Any) -> bool:
    return bool(list(session.info.peers_zid()) or list(session.info.routers_zid()))


def org_metric(cluster: Cluster, key: str) -> int:
    health = json_of(httpx.get(f"{cluster.daemons['org'].url}/health"))
    return int(health["metrics"].get(key, 0))


def online(cluster: Cluster, robot: str) -> bool:
    return robot in json_of(httpx.get(f"{cluster.daemons['org'].url}/health"))["peers"]


def test_each_peer_publishes_only_on_its_own_keys(mesh: tuple[Cluster, Path]) -> None:
    cluster, certs = mesh
    org = cluster.client("org")
    usv1 = cluster.daemons["USV1"].url
    eventually(lambda: "org" in json_of(httpx.get(f"{usv1}/health"))["peers"],
               timeout=TIMEOUT, what="the TLS link up")  # fmt: skip
    code = json_of(org.post("/enrolments", json={"robot": "USV1"}))["code"]
    json_of(cluster.client("USV1").post("/enrol", json={"organisation": "org", "code": code}))
    chain_id = json_of(org.post("/chains", json={"name": "acl"}))["chain_id"]
    json_of(org.post(f"/chains/{chain_id}/share", json={"members": ["USV1"]}))
    # the named peers work as before: USV1 joins, and its (sealed) status reaches org
    eventually(lambda: httpx.get(f"{cluster.daemons['USV1'].url}/chains/{chain_id}").status_code
               == 200, timeout=TIMEOUT, what="USV1 to join over mutual TLS")  # fmt: skip
    eventually(lambda: any(r["name"] == "USV1" and r["position"] for r in json_of(org.get("/fleet"))),
               timeout=TIMEOUT, what="USV1's status at org")  # fmt: skip
    # and its word that it answered a block (``chain.ready``) does too
    json_of(org.post(f"/chains/{chain_id}/transactions",
                     json={"payload": {"kind": "note", "data": "a block to answer"}}))  # fmt: skip
    eventually(lambda: org_metric(cluster, "ready-heard") > 0, timeout=TIMEOUT,
               what="USV1's ready at org")  # fmt: skip
    status, tx, ready = (f"flotilla/v1/chain/{chain_id}/{c}" for c in ("status", "tx", "ready"))
    kinds = ("rejected-status", "rejected-tx", "rejected-ready")
    before = {k: org_metric(cluster, k) for k in kinds}
    cluster.daemons["USV1"].stop()
    eventually(lambda: not online(cluster, "USV1"), timeout=TIMEOUT, what="USV1 to be offline")

    mallory = session_as("mallory", certs, cluster)  # the authority's cert, but not named
    uav1 = session_as("UAV1", certs, cluster)  # a named peer, captured
    tokens = []
    try:
        eventually(lambda: all(linked(s) for s in (mallory, uav1)),
                   timeout=TIMEOUT, what="both links up")  # fmt: skip
        mallory.put(tx, b"mallory's")
        mallory.put(ready, b"mallory's")
        mallory.put(f"{status}/mallory", b"mallory's")
        tokens.append(mallory.liveliness().declare_token("flotilla/v1/alive/USV1"))
        uav1.put(f"{status}/USV1", b"UAV1 as USV1")  # not its key: dropped by Zenoh
        tokens.append(uav1.liveliness().declare_token("flotilla/v1/alive/USV1"))
        tokens.append(uav1.liveliness().declare_token("flotilla/v1/alive/UAV1"))
        uav1.put(f"{status}/UAV1", b"UAV1 as itself")  # its key: reaches org (and is refused)
        uav1.put(tx, b"UAV1's")  # a shared channel: reaches org (and is refused)
        uav1.put(ready, b"UAV1's")  # another
        eventually(lambda: all(org_metric(cluster, k) > before[k] for k in kinds),
                   timeout=TIMEOUT, what="UAV1's own messages at org")  # fmt: skip
        eventually(lambda: online(cluster, "UAV1"), timeout=TIMEOUT, what="UAV1's own token")
        time.sleep(2)  # what else was let in would have arrived by now
        for kind in kinds:
            assert org_metric(cluster, kind) == before[kind] + 1, kind
        assert not online(cluster, "USV1")  # nobody else's token speaks for it
    finally:
        for token in tokens:
            token.undeclare()
        mallory.close()
        uav1.close()
