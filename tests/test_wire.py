"""Never trust the transport: garbage, forged, replayed and oversized messages sent to real
daemons over Zenoh are rejected, counted, and change nothing; the daemons keep running.

Two kinds of attacker: an outsider, who holds no chain key (everything it sends on a chain
is refused before it is parsed: it is not sealed with the chain's key), and an insider who
got hold of the chain key (a captured robot's disk) but not the members' signing keys."""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterator
from dataclasses import replace
from typing import Any

import httpx
import pytest
import zenoh

from chain.encoding import encode
from chain.model import Block, Commit, CommittedBlock, Tx
from chain.privacy import NONCE_BYTES, seal
from chain.rules import sign_tx
from chain.votes import PRECOMMIT, PREVOTE, sign_vote
from chain.zenoh_transport import make_config
from flotilla.cluster import Cluster, eventually, json_of
from flotilla.demo import run_case_study
from tests.scenario import actor

TIMEOUT = 60


@pytest.fixture
def attacker(flooding: Cluster) -> Iterator[Any]:
    """A raw Zenoh session of someone who reached the network but holds no member key."""
    endpoints = [d.endpoint for d in flooding.daemons.values()]
    session = zenoh.open(make_config([], endpoints))
    try:
        yield session
    finally:
        session.close()


def metrics(cluster: Cluster, name: str) -> dict[str, int]:
    return dict(json_of(httpx.get(f"{cluster.daemons[name].url}/health"))["metrics"])


def heads(cluster: Cluster, chain_id: str) -> set[tuple[int, str]]:
    out = set()
    for d in cluster.daemons.values():
        s = json_of(httpx.get(f"{d.url}/chains/{chain_id}"))
        out.add((s["height"], s["head_hash"]))
    return out


def test_bad_messages_are_rejected_counted_and_harmless(flooding: Cluster, attacker: Any) -> None:
    chain_id = run_case_study(flooding, lambda line: None, timeout=TIMEOUT)["chain_id"]
    before = heads(flooding, chain_id)
    assert len(before) == 1
    blocks = json_of(httpx.get(f"{flooding.daemons['org'].url}/chains/{chain_id}/blocks?limit=500"))
    committed_bid = next(
        tx for b in blocks for tx in b["block"]["txs"] if tx["body"]["payload"]["kind"] == "bid"
    )
    tx_key = f"flotilla/v1/chain/{chain_id}/tx"
    block_key = f"flotilla/v1/chain/{chain_id}/block"
    consensus_key = f"flotilla/v1/chain/{chain_id}/consensus"
    mallory = actor("mallory")
    height = len(blocks)  # the validator's machine works on this height
    forged_vote = replace(
        sign_vote(mallory, PREVOTE, chain_id, height, 0, None), validator="org"
    )  # mallory's signature under the validator's name
    stranger_vote = sign_vote(mallory, PREVOTE, chain_id, height, 0, None)
    stale_forged = replace(sign_vote(mallory, PRECOMMIT, chain_id, 1, 0, None), validator="org")
    forged = sign_tx(
        mallory,
        chain_id,
        99,
        {"kind": "bid", "task": "t1", "value_milli": 9_000_000, "robot": "USV1"},
    )
    impostor = Tx(chain_id, "USV1", 99, forged.payload, forged.signature)
    last = CommittedBlock.from_json(blocks[-1])
    header = replace(
        last.block.header,
        height=last.block.height + 1,
        parent=last.block.block_hash,
        parent_commit=last.commit.commit_hash,
        timestamp_ms=last.block.header.timestamp_ms + 1,
    )
    # A well-formed next block, with the validator's old signature pasted on.
    fake_next = CommittedBlock(
        Block(header, (), last_commit=last.commit),
        Commit(header.height, 0, header.block_hash, dict(last.commit.signatures)),
    ).to_json()
    attacks = [
        (tx_key, b"\x00\xffgarbage"),
        (tx_key, json.dumps(committed_bid, indent=2).encode()),  # not canonical
        (tx_key, b'{"body":' + b"[" * 300_000),  # oversized (the limit is 256 KiB)
        (tx_key, encode(impostor.to_json())),  # forged signature for USV1
        (tx_key, encode(forged.to_json())),  # a stranger
        (tx_key, encode(committed_bid)),  # replay of a committed bid
        (block_key, b"not a block"),
        (block_key, encode(fake_next)),  # a block the validator never signed
        ("flotilla/v1/invite/USV1", b"{}"),
        (consensus_key, b"\x00garbage"),
        (consensus_key, encode(forged_vote.to_json())),
        (consensus_key, encode(stranger_vote.to_json())),
        (consensus_key, encode(stale_forged.to_json())),  # would make org re-announce block 1
    ]
    keys = flooding.chain_keys("UAV2", chain_id)
    assert keys

    def send(key: str, data: bytes) -> None:  # every one counted below: none may be dropped
        attacker.put(key, data, congestion_control=zenoh.CongestionControl.BLOCK)

    for key, data in attacks:
        send(key, data)  # the outsider's
        if "/chain/" in key:  # the insider's, sealed with the captured chain key
            send(key, seal(keys, key, data, os.urandom(NONCE_BYTES)))
    # sealed, but not with the chain's key; and a sealed transaction moved to another channel
    send(tx_key, seal({0: os.urandom(32)}, tx_key, encode(forged.to_json()), os.urandom(24)))
    send(block_key, seal(keys, tx_key, encode(forged.to_json()), os.urandom(24)))

    def all_counted() -> bool:
        org, usv1 = metrics(flooding, "org"), metrics(flooding, "USV1")
        return (
            org.get("rejected-tx", 0) >= 6 + 5 + 1
            and org.get("ignored-tx", 0) >= 1
            and org.get("rejected-consensus", 0) >= 4 + 4
            and usv1.get("rejected-block", 0) >= 2 + 2 + 1
            and usv1.get("rejected-invite", 0) >= 1
        )

    eventually(all_counted, timeout=TIMEOUT, what="every bad message to be counted")
    assert heads(flooding, chain_id) == before  # nothing entered any chain
    org_log, usv1_log = flooding.daemons["org"].logs(), flooding.daemons["USV1"].logs()
    for reason in (
        "not a sealed chain message",
        "sealed message does not open under epoch 0",
        "exceeds",
        "not in canonical form",
        "signature",
        "mallory is not a member",
        "message in our name, not ours",
        "vote from mallory, not a validator",
    ):
        assert reason in org_log, reason
    assert "bad vote signature from org" in usv1_log
    assert "sealed message does not open" in usv1_log  # the transaction moved to /block
    for daemon in flooding.daemons.values():
        assert daemon.alive()
    # and the chain still works for its members
    json_of(
        flooding.client("org").post(
            f"/chains/{chain_id}/transactions",
            json={"payload": {"kind": "note", "data": "still here"}},
        )
    )
    eventually(
        lambda: (
            len(h := heads(flooding, chain_id)) == 1 and next(iter(h))[0] > next(iter(before))[0]
        ),
        timeout=TIMEOUT,
        what="every peer to commit the next block",
    )


def test_a_keyless_flood_is_counted_not_logged_line_by_line(
    flooding: Cluster, attacker: Any
) -> None:
    """20,000 transactions from no member (half of them under a member's name, with a
    signature that does not verify): every one counted, a few log lines and a summary, and
    the chain goes on for its members meanwhile."""
    chain_id = run_case_study(flooding, lambda line: None, timeout=TIMEOUT)["chain_id"]
    before = heads(flooding, chain_id)
    mallory = actor("mallory")
    tx_key = f"flotilla/v1/chain/{chain_id}/tx"
    stranger = [sign_tx(mallory, chain_id, n, {"kind": "note", "data": n}) for n in range(1, 101)]
    messages = [encode(tx.to_json()) for tx in stranger]
    messages += [encode(Tx(chain_id, "USV1", tx.seq, tx.payload, tx.signature).to_json())
                 for tx in stranger]  # fmt: skip
    sent = 0
    for _ in range(100):
        for data in messages:  # blocking: what Zenoh drops on the way was never refused
            attacker.put(tx_key, data, congestion_control=zenoh.CongestionControl.BLOCK)
            sent += 1
    # a member's transaction still commits, during the flood's aftermath
    json_of(flooding.client("org").post(
        f"/chains/{chain_id}/transactions", json={"payload": {"kind": "note", "data": "member"}}))  # fmt: skip
    eventually(
        lambda: metrics(flooding, "org").get("rejected-tx", 0) >= sent * 0.9,
        timeout=TIMEOUT,
        what="the flood to be counted",
    )
    eventually(
        lambda: len(h := heads(flooding, chain_id)) == 1 and next(iter(h))[0] > next(iter(before))[0],
        timeout=TIMEOUT,
        what="every peer to commit the member's note",
    )  # fmt: skip
    eventually(lambda: "more in 10 s, not logged one by one" in flooding.daemons["org"].logs(),
               timeout=30, what="the summary line")  # fmt: skip
    lines = [line for line in flooding.daemons["org"].logs().splitlines() if "rejected tx" in line]
    assert len(lines) < 40, len(lines)
    assert flooding.daemons["org"].alive()


def test_a_member_spamming_notes_gets_its_byte_rate_and_the_others_go_on(
    flooding: Cluster,
) -> None:
    """USV1 posts 24 MB of notes at once through its own API: the validator takes its
    burst (4 MiB) and 512 KiB a second after it, so the chain (every peer's store) grows by
    that and no more, and another member's note commits meanwhile."""
    chain_id = run_case_study(flooding, lambda line: None, timeout=TIMEOUT)["chain_id"]
    org = flooding.client("org")
    before = json_of(org.get(f"/chains/{chain_id}"))["transactions"]
    usv1 = flooding.client("USV1")
    batch = [{"payload": {"kind": "note", "data": "x" * 15_000}} for _ in range(60)]
    started = time.monotonic()
    for _ in range(27):
        r = usv1.post(f"/chains/{chain_id}/transactions", json=batch)
        assert r.status_code == 202, r.text
    uav1 = flooding.client("UAV1")
    mine = json_of(uav1.post(f"/chains/{chain_id}/transactions",
                             json={"payload": {"kind": "note", "data": "UAV1 here"}}))  # fmt: skip
    eventually(
        lambda: (
            uav1.get(f"/chains/{chain_id}/transactions/{mine['tx_ids'][0]}").json().get("status")
            == "committed"
        ),
        timeout=TIMEOUT,
        what="UAV1's note to commit during the spam",
    )
    time.sleep(3)  # the flood goes on: the bound below is one over time, not an event
    elapsed = time.monotonic() - started
    committed = json_of(org.get(f"/chains/{chain_id}"))["transactions"] - before
    # each note is over 15,000 bytes: the burst and the rate bound how many went in
    allowed = (4 * 2**20 + elapsed * 512 * 2**10) / 15_000 + 2  # + UAV1's note, rounding
    assert 0 < committed <= allowed, (committed, allowed, elapsed)
    assert committed < 27 * 60 / 2  # far from all of it
    assert metrics(flooding, "org")["rejected-tx"] > 0
    assert json_of(usv1.get(f"/chains/{chain_id}"))["pending"] > 0  # the rest waits, kept
