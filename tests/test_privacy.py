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
from chain.privacy import MAGIC, open_sealed, sealed_epoch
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

    def forget(self) -> None:
        with self._lock:
            self.samples.clear()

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


def report(capsys: pytest.CaptureFixture[str], line: str) -> None:
    with capsys.disabled():
        print(f"\n  [measured] {line}")


def test_an_eavesdropper_on_the_mesh_reads_no_payload(
    flooding: Cluster, eve: Eavesdropper, capsys: pytest.CaptureFixture[str]
) -> None:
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
    assert len(private) >= 25  # (each block is announced about twice, not once per peer)
    assert not [k for k, d in private if readable(d)]  # not one decodes
    assert not [(k, s) for k, d in private for s in SECRETS if s in d]
    report(capsys, f"eavesdropper: {len(private)} messages heard or answered "
           f"({len(on_chain)} on the chain's keys, {len(invites)} invitations, "
           f"{len(for_member)} catch-up replies), 0 readable")  # fmt: skip


def test_a_removed_member_reads_nothing_after_its_removal(
    flooding: Cluster, eve: Eavesdropper, capsys: pytest.CaptureFixture[str]
) -> None:
    chain_id = run_case_study(flooding, lambda line: None, timeout=TIMEOUT)["chain_id"]
    org, usv1 = flooding.client("org"), flooding.client("USV1")

    def detail(name: str) -> dict[str, Any]:
        return dict(json_of(httpx.get(f"{flooding.daemons[name].url}/chains/{chain_id}")))

    assert detail("UAV2")["key_held"] == 0
    removed = json_of(org.delete(f"/chains/{chain_id}/members/UAV2"))
    # the removal carries the next chain key, sealed to those who remain
    eventually(lambda: detail("org")["key_epoch"] == 1, timeout=TIMEOUT, what="a new chain key")
    rotated_at = detail("org")["height"]
    tx = json_of(org.get(f"/chains/{chain_id}/transactions/{removed['tx_ids'][0]}"))
    assert tx["tx"]["body"]["payload"]["chain_key"]["epoch"] == 1
    assert set(tx["tx"]["body"]["payload"]["chain_key"]["keys"]) == {"org", "USV1", "UAV1"}
    eventually(lambda: all(detail(n)["key_held"] == 1 for n in ("org", "USV1", "UAV1")),
               timeout=TIMEOUT, what="the members to hold the new key")  # fmt: skip
    # what the removed robot holds, as whoever has its disk: and what the mesh carries now
    stolen = flooding.chain_keys("UAV2", chain_id)
    assert set(stolen) == {0} and detail("UAV2")["key_held"] == 0
    eve.forget()
    for n in range(3):  # the chain goes on: the organisation's notes and a robot's
        json_of(org.post(f"/chains/{chain_id}/transactions",
                         json={"payload": {"kind": "note", "data": n}}))  # fmt: skip
    json_of(usv1.post(f"/chains/{chain_id}/transactions",
                      json={"payload": {"kind": "note", "data": "USV1"}}))  # fmt: skip
    eventually(lambda: all(detail(n)["height"] > rotated_at for n in ("org", "USV1", "UAV1")),
               timeout=TIMEOUT, what="the members to go on under the new key")  # fmt: skip
    eventually(lambda: {"tx", "block", "status"} <= channels(eve.seen(), chain_id),
               timeout=TIMEOUT, what="the chain's traffic after the rotation")  # fmt: skip
    after = [(k, d) for k, d in eve.seen() if k.startswith(f"flotilla/v1/chain/{chain_id}/")]
    assert after and not [k for k, d in after if opens(stolen, k, d)]
    assert all(sealed_epoch(d) == 1 for k, d in after if "/blocks/" not in k)
    report(capsys, f"removed member: {len(after)} messages after the rotation, "
           f"0 open with its key")  # fmt: skip
    # nor can UAV2 itself: it stays where it was removed, and its catch-ups are refused
    eventually(lambda: json_of(httpx.get(f"{flooding.daemons['org'].url}/health"))["metrics"]
               .get("rejected-query", 0) > 0, timeout=TIMEOUT, what="a refused catch-up")  # fmt: skip
    assert detail("UAV2")["height"] <= rotated_at < detail("org")["height"]


def channels(seen: list[tuple[str, bytes]], chain_id: str) -> set[str]:
    prefix = f"flotilla/v1/chain/{chain_id}/"
    return {k.split("/")[4] for k, _ in seen if k.startswith(prefix)}


def opens(keys: dict[int, bytes], key: str, data: bytes) -> bool:
    try:
        open_sealed(keys, key, data)
    except EncodingError:
        return False
    return True
