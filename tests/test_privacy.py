"""Chains private to their members (``chain.privacy``), on real daemons over plain Zenoh:
an eavesdropper on the mesh reads no payload of a chain (nor of an invitation, a catch-up
reply or a robot's status), and a member removed from a chain reads nothing sealed after
its removal, while the others go on."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
import zenoh

from chain.encoding import decode
from chain.exceptions import EncodingError
from chain.privacy import MAGIC
from chain.zenoh_transport import make_config
from flotilla.cluster import Cluster, eventually, json_of
from flotilla.demo import run_case_study

TIMEOUT = 60
PUBLIC = ("flotilla/v1/peer/", "flotilla/v1/alive/", "flotilla/v1/enrol/")  # cards, names
SECRETS = (b'"payload"', b'"value_milli"', b'"position_milli"', b'"genesis"', b'"capabilities"')


class Eavesdropper:
    """A Zenoh peer on the mesh without any key: it records everything it can."""

    def __init__(self, session: Any) -> None:
        self.session = session
        self.samples: list[tuple[str, bytes]] = []
        self._lock = threading.Lock()

    def record(self, sample: Any) -> None:
        with self._lock:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes()))

    def seen(self) -> list[tuple[str, bytes]]:
        with self._lock:
            return list(self.samples)

    def ask(self, selector: str) -> list[tuple[str, bytes]]:
        replies = self.session.get(selector, timeout=5)
        return [(str(r.ok.key_expr), r.ok.payload.to_bytes()) for r in replies if r.ok]


@pytest.fixture
def eve(flooding: Cluster) -> Iterator[Eavesdropper]:
    endpoints = [d.endpoint for d in flooding.daemons.values()]
    session = zenoh.open(make_config([], endpoints))
    eve = Eavesdropper(session)
    subscriber = session.declare_subscriber("flotilla/**", eve.record)
    try:
        yield eve
    finally:
        subscriber.undeclare()
        session.close()


def readable(data: bytes) -> bool:
    try:
        decode(data, max_size=len(data) + 1)
    except EncodingError:
        return False
    return True


def test_an_eavesdropper_on_the_mesh_reads_no_payload(flooding: Cluster, eve: Eavesdropper) -> None:
    result = run_case_study(flooding, lambda line: None, timeout=TIMEOUT)
    chain_id = result["chain_id"]
    org = flooding.client("org")
    json_of(org.post(f"/chains/{chain_id}/transactions",
                     json={"payload": {"kind": "note", "data": {"position_milli": [1, 2]}}}))  # fmt: skip
    # the organisation's page still shows where the robots are: statuses reach members
    eventually(lambda: all(r["position"] for r in json_of(org.get("/fleet"))),
               timeout=TIMEOUT, what="every robot's position on the organisation's page")  # fmt: skip
    # what it may ask for: an invitation, the chain's blocks for a member and for itself
    invites = eve.ask("flotilla/v1/invites/USV1/*")
    for_member = eve.ask(f"flotilla/v1/chain/{chain_id}/blocks/*?from=0;limit=64;for=USV1")
    for_eve = eve.ask(f"flotilla/v1/chain/{chain_id}/blocks/*?from=0;limit=64;for=eve")
    statuses = eve.ask(f"flotilla/v1/chain/{chain_id}/status/*")
    assert invites and for_member and statuses  # answered, but sealed: see below
    assert for_eve == []  # a catch-up for a non-member is answered by nobody
    seen = eve.seen()
    on_chain = [(k, d) for k, d in seen if k.startswith(f"flotilla/v1/chain/{chain_id}/")]
    channels = {k.split("/")[4] for k, _ in on_chain}
    assert {"tx", "block", "status"} <= channels, channels  # it did hear the chain's traffic
    assert all(d.startswith(MAGIC) for _, d in on_chain)
    everything = seen + invites + for_member + statuses
    private = [(k, d) for k, d in everything if not k.startswith(PUBLIC)]
    assert len(private) >= 50
    assert not [k for k, d in private if readable(d)]  # not one decodes
    assert not [(k, s) for k, d in private for s in SECRETS if s in d]


def test_a_removed_member_reads_nothing_after_its_removal(flooding: Cluster) -> None:
    chain_id = run_case_study(flooding, lambda line: None, timeout=TIMEOUT)["chain_id"]
    org = flooding.client("org")
    uav2 = flooding.daemons["UAV2"]

    def detail(name: str) -> dict[str, Any]:
        return dict(json_of(httpx.get(f"{flooding.daemons[name].url}/chains/{chain_id}")))

    assert detail("UAV2")["key_held"] == 0
    json_of(org.delete(f"/chains/{chain_id}/members/UAV2"))
    eventually(lambda: detail("org")["key_epoch"] == 1, timeout=TIMEOUT, what="a new chain key")
    removed_at = detail("org")["height"]
    for n in range(3):  # the chain goes on
        json_of(org.post(f"/chains/{chain_id}/transactions",
                         json={"payload": {"kind": "note", "data": n}}))  # fmt: skip
    eventually(
        lambda: all(detail(n)["height"] >= removed_at + 1 and detail(n)["key_held"] == 1
                    for n in ("org", "USV1", "UAV1")),
        timeout=TIMEOUT, what="the members to go on under the new key",
    )  # fmt: skip
    health = eventually(
        lambda: (h := json_of(httpx.get(f"{uav2.url}/health")))["metrics"].get(
            "sealed-unknown-epoch", 0) > 0 and h,
        timeout=TIMEOUT, what="UAV2 to receive what it cannot open",
    )  # fmt: skip
    assert health["metrics"].get("sealed-unknown-epoch", 0) > 0
    gone = detail("UAV2")
    assert gone["key_held"] == 0 and gone["key_epoch"] <= 1
    assert gone["height"] <= removed_at < detail("org")["height"]
    # its catch-up queries are refused: it is no member any more
    eventually(lambda: json_of(httpx.get(f"{flooding.daemons['org'].url}/health"))["metrics"]
               .get("rejected-query", 0) > 0, timeout=TIMEOUT, what="a refused catch-up")  # fmt: skip
