"""The validator's mempool: kept once, offered in sequence with no gap, the senders in
turn, and bounded in all and per sender (a flooding member fills its own share only)."""

from __future__ import annotations

import logging

import pytest

from chain.crypto import Signer
from chain.mempool import Mempool
from chain.model import Tx
from chain.rules import assemble_block, sign_tx
from chain.throttle import ThrottledLog
from tests.scenario import ORG, UAV1, USV1, Scenario, case_study


def notes(sc: Scenario, signer: Signer, seqs: range) -> list[Tx]:
    return [sign_tx(signer, sc.state.chain_id, s, {"kind": "note", "data": s}) for s in seqs]


def test_each_sender_in_sequence_with_no_gap_and_the_senders_in_turn() -> None:
    sc = case_study()
    base = {name: sc.state.seqs.get(name, 0) for name in ("org", "USV1", "UAV1")}
    pool = Mempool()
    flood = notes(sc, ORG, range(base["org"] + 1, base["org"] + 6))
    for tx in reversed(flood):  # arriving out of order changes nothing
        assert pool.add(tx) is None
    usv = notes(sc, USV1, range(base["USV1"] + 1, base["USV1"] + 3))
    gap = notes(sc, UAV1, range(base["UAV1"] + 2, base["UAV1"] + 3))  # its first is missing
    for tx in [*usv, *gap]:
        assert pool.add(tx) is None
    assert pool.add(usv[0]) is None and len(pool) == 8  # held once
    order = [(tx.sender, tx.seq - base[tx.sender]) for tx in pool.candidates(sc.state)]
    assert order == [("USV1", 1), ("org", 1), ("USV1", 2), ("org", 2), ("org", 3), ("org", 4),
                     ("org", 5)]  # fmt: skip
    # what a block commits leaves the pool; the gap stays until its predecessor comes
    block = assemble_block(sc.state, pool.candidates(sc.state), "org", timestamp_ms=sc.clock + 10)
    assert len(block.block.txs) == 7 and not block.rejected
    sc.commit(list(block.block.txs))
    assert pool.candidates(sc.state) == [] and len(pool) == 1
    first = notes(sc, UAV1, range(base["UAV1"] + 1, base["UAV1"] + 2))
    assert pool.add(first[0]) is None
    assert [tx.seq - base["UAV1"] for tx in pool.candidates(sc.state)] == [1, 2]


def test_a_sender_holds_at_most_its_share_and_others_still_get_in() -> None:
    sc = case_study()
    start = sc.state.seqs.get("USV1", 0) + 1
    pool = Mempool(limit=10, per_sender=4)
    flood = notes(sc, USV1, range(start, start + 6))
    refusals = [pool.add(tx) for tx in flood]
    assert refusals[:4] == [None] * 4
    assert refusals[4:] == ["USV1 holds its 4 places in the mempool"] * 2
    assert pool.held_by("USV1") == 4
    others = notes(sc, ORG, range(sc.state.seqs.get("org", 0) + 1, sc.state.seqs.get("org", 0) + 5))
    assert [pool.add(tx) for tx in others] == [None] * 4
    late = notes(
        sc, UAV1, range(sc.state.seqs.get("UAV1", 0) + 1, sc.state.seqs.get("UAV1", 0) + 4)
    )
    assert [pool.add(tx) for tx in late] == [None, None, "mempool full"]
    # committing frees the sender's places
    sc.commit(flood[:2])
    pool.prune(sc.state)
    assert pool.held_by("USV1") == 2 and pool.add(flood[4]) is None
    pool.drop_from("USV1", flood[3].seq)
    assert pool.held_by("USV1") == 1 and len(pool) == 7


def test_refusals_are_logged_a_few_at_a_time_then_summarised(
    caplog: pytest.LogCaptureFixture,
) -> None:
    log = logging.getLogger("test.throttle")
    throttled = ThrottledLog(log, burst=3, window_ms=10_000)
    with caplog.at_level(logging.WARNING, logger="test.throttle"):
        for i in range(1000):
            throttled.rejected("tx", f"forged #{i}", now_ms=i)
        throttled.rejected("block", "undecodable", now_ms=1000)  # its own window
        throttled.flush(now_ms=9_999)  # the window has not ended: nothing yet
        lines = [r.getMessage() for r in caplog.records]
        assert lines == ["rejected tx: forged #0", "rejected tx: forged #1",
                         "rejected tx: forged #2", "rejected block: undecodable"]  # fmt: skip
        throttled.flush(now_ms=10_000)
        assert caplog.records[-1].getMessage() == (
            "rejected tx (forged): 997 more in 10 s, not logged one by one (the last: forged #999)"
        )
        throttled.rejected("tx", "again", now_ms=10_001)  # a new window logs at once
        assert caplog.records[-1].getMessage() == "rejected tx: again"
        throttled.flush(now_ms=11_000)  # block's window ended with nothing held back
        assert len(caplog.records) == 6
        # another source's refusals have a window of their own
        throttled.rejected("tx", "USV1#3: seq 3 from USV1, expected 2", now_ms=10_002)
        assert caplog.records[-1].getMessage() == "rejected tx: USV1#3: seq 3 from USV1, expected 2"


def test_a_sender_gets_its_byte_rate_and_no_more() -> None:
    sc = case_study()
    start = sc.state.seqs.get("USV1", 0) + 1
    pool = Mempool(rate_bytes=1000, burst_bytes=3000)
    txs = notes(sc, USV1, range(start, start + 8))
    assert [pool.add(tx, 1000, now_ms=0) for tx in txs[:4]] == [None, None, None,
            "USV1 is over its 1000 bytes a second"]  # fmt: skip
    assert pool.add(txs[3], 1000, now_ms=999) == "USV1 is over its 1000 bytes a second"
    assert pool.add(txs[3], 1000, now_ms=1000) is None  # a second later, a second's worth
    other = notes(
        sc, UAV1, range(sc.state.seqs.get("UAV1", 0) + 1, sc.state.seqs.get("UAV1", 0) + 2)
    )
    assert pool.add(other[0], 3000, now_ms=1000) is None  # each sender its own budget
    assert pool.add(txs[4], 10, now_ms=1_000_000) is None  # never more than the burst saved
    assert [pool.add(tx, 1000, now_ms=1_000_000) for tx in txs[5:8]] == [None, None,
            "USV1 is over its 1000 bytes a second"]  # fmt: skip


def test_within_says_whether_every_transaction_held_is_one_its_sender_named() -> None:
    sc = case_study()
    pool = Mempool()
    assert pool.within({})  # nothing held
    for tx in notes(sc, USV1, range(1, 3)):
        pool.add(tx)
    assert pool.within({"USV1": 2}) and pool.within({"USV1": 5, "UAV1": 0})
    assert not pool.within({"USV1": 1})  # its second is beyond what it named
    pool.add(notes(sc, UAV1, range(1, 2))[0])
    assert not pool.within({"USV1": 2})  # UAV1 named nothing
