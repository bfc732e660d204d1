"""What the rules do to the state beyond accepting or refusing: gossip admission's verdicts,
what a lone transaction's projection keeps, assigned work under capacity and utility
changes, lost robots, repeated reports, several failures of one leaf, and the order of
things inside one block."""

from __future__ import annotations

from typing import Any

import pytest

from chain.exceptions import InvalidTransaction
from chain.memory import actor
from chain.rules import MAX_SEQ_AHEAD, Admission, Verdict, admit_tx, apply_tx, build_block, sign_tx
from tests.scenario import ORG, UAV1, UAV2, USV1, Scenario, case_study
from tests.test_rule_table import (
    FOUR,
    UAV3,
    bid,
    leaf,
    validators_four,
    with_bids,
)

NOTE = {"kind": "note", "data": 1}


def agree(sc: Scenario, *robots: Any) -> None:
    basis = sc.state.last_change
    sc.commit([sc.tx(r, {"kind": "agree", "basis": basis}) for r in robots])


# --- gossip admission -------------------------------------------------------------------


def test_admission_verdicts_say_exactly_why() -> None:
    sc = with_bids()  # USV1 and UAV1 have sent one transaction each
    state = sc.state
    chain = state.chain_id
    h = state.height
    cases = [
        (sign_tx(USV1, "other-1", 2, NOTE), Verdict(Admission.REJECT, "wrong chain id")),
        (sign_tx(actor("mallory"), chain, 1, NOTE), Verdict(Admission.REJECT, "mallory is not a member")),
        (sign_tx(USV1, chain, 1, NOTE), Verdict(Admission.IGNORE, "seq 1 already committed (last 1)")),
        (sign_tx(USV1, chain, 3, NOTE), Verdict(Admission.FUTURE, "seq 3 waits for 2")),
        (sign_tx(USV1, chain, 1 + MAX_SEQ_AHEAD, NOTE), Verdict(Admission.FUTURE, f"seq {1 + MAX_SEQ_AHEAD} waits for 2")),
        (sign_tx(USV1, chain, 2 + MAX_SEQ_AHEAD, NOTE),
         Verdict(Admission.REJECT, f"seq {2 + MAX_SEQ_AHEAD} too far ahead of 1")),
        (sign_tx(USV1, chain, 2, leaf("done", USV1, "t9")), Verdict(Admission.REJECT, "no atomic task t9 in this chain")),
        (sign_tx(USV1, chain, 2, NOTE), Verdict(Admission.ACCEPT)),
        # admitted as if in the next block: a basis up to it is no future, one beyond is
        (sign_tx(USV1, chain, 2, {"kind": "agree", "basis": h}), Verdict(Admission.ACCEPT)),
        (sign_tx(USV1, chain, 2, {"kind": "agree", "basis": h + 1}), Verdict(Admission.ACCEPT)),
        (sign_tx(USV1, chain, 2, {"kind": "agree", "basis": h + 2}),
         Verdict(Admission.REJECT, f"agree basis {h + 2} is in the future")),
    ]  # fmt: skip
    for tx, verdict in cases:
        assert admit_tx(state, tx) == verdict, tx.payload
    assert Verdict(Admission.ACCEPT).reason == ""


def test_a_lone_transaction_keeps_the_head_and_the_validator_set() -> None:
    """``apply_tx`` projects one transaction onto the next block without making it: the
    head, its timestamp and certificate stay, and a validator change due at that block
    does not happen yet."""
    sc = Scenario.new()
    sc.share(USV1, UAV1)
    sc.commit([sc.tx(ORG, {"kind": "validators", "validators": ["org", "USV1"]})])
    state = sc.state  # the new set signs the block after the next: the next one switches
    assert state.pending_validators == (state.height + 2, ("org", "USV1"))
    after = apply_tx(state, sign_tx(UAV1, state.chain_id, 1, NOTE), state.height + 1)
    assert after.seqs["UAV1"] == 1
    assert (after.head_hash, after.head_timestamp_ms, after.head_commit) == (
        state.head_hash, state.head_timestamp_ms, state.head_commit)  # fmt: skip
    assert after.validators == ("org",) and after.last_validators == state.last_validators
    assert after.pending_validators == state.pending_validators
    sc.commit([sc.tx(UAV1, NOTE)])
    assert sc.state.validators == ("org", "USV1") and sc.state.pending_validators is None


def test_a_sealed_block_carries_its_own_certificate_into_the_state() -> None:
    sc = case_study()
    sealed = build_block(sc.state, [sc.tx(USV1, NOTE)], ORG, timestamp_ms=0)
    assert sealed.state.head_commit == sealed.block.commit
    assert sealed.state.head_hash == sealed.block.block.block_hash


# --- the standing proposal and assigned work (propose) ----------------------------------


def settled_propose(utilities: dict[str, dict[str, int]] | None = None) -> Scenario:
    """The case study under propose, final: t1 USV1, t2 UAV1, t3 UAV2, all assigned."""
    sc = case_study(strategy="propose")
    declared = utilities or {"USV1": {"t1": 5000}, "UAV1": {"t2": 5000, "t3": 2000},
                             "UAV2": {"t2": 4000, "t3": 3000}}  # fmt: skip
    robots = {"USV1": USV1, "UAV1": UAV1, "UAV2": UAV2}
    sc.commit([sc.tx(robots[r], {"kind": "declare", "max_tasks": 1, "utilities": u})
               for r, u in declared.items()])  # fmt: skip
    sc.commit(
        [
            sc.tx(
                UAV2, {"kind": "propose", "assignments": {"t1": "USV1", "t2": "UAV1", "t3": "UAV2"}}
            )
        ]
    )
    assert sc.state.best is not None and sc.state.best.height == sc.state.height
    agree(sc, USV1, UAV1, UAV2)
    assert sc.state.assigned == {"t1": "USV1", "t2": "UAV1", "t3": "UAV2"}
    return sc


def test_assigned_work_cannot_be_moved_by_a_better_proposal() -> None:
    sc = settled_propose()
    sc.commit(
        [sc.tx(UAV2, {"kind": "declare", "max_tasks": 2, "utilities": {"t2": 9000, "t3": 3000}})]
    )
    moved = sc.tx(
        UAV2, {"kind": "propose", "assignments": {"t1": "USV1", "t2": "UAV2", "t3": "UAV2"}}
    )
    with pytest.raises(InvalidTransaction) as refused:
        apply_tx(sc.state, moved, sc.state.height + 1)
    assert str(refused.value) == "task t2 is assigned to UAV1 and stays with it"


@pytest.mark.parametrize(
    ("utility", "released"),
    [(None, True), (0, True), (-1000, True), (1, False), (5000, False)],
)
def test_assigned_work_a_robot_no_longer_values_is_released(
    utility: int | None, released: bool
) -> None:
    """UAV1 declares again: without t2, or with t2 worth nothing or less, it gives t2 up;
    worth anything at all, it keeps it."""
    sc = settled_propose()
    utilities = {"t3": 2000} if utility is None else {"t2": utility, "t3": 2000}
    sc.commit([sc.tx(UAV1, {"kind": "declare", "max_tasks": 1, "utilities": utilities})])
    assert ("t2" in sc.state.assigned) is not released
    assert sc.state.assigned["t1"] == "USV1" and sc.state.assigned["t3"] == "UAV2"


def test_a_released_leaf_still_valid_stays_in_the_standing_proposal() -> None:
    """Worth 0 now, t2 is no longer assigned to UAV1, but the proposal with it is still
    valid (worth less): it stands until a better one comes."""
    sc = settled_propose()
    sc.commit(
        [sc.tx(UAV1, {"kind": "declare", "max_tasks": 1, "utilities": {"t2": 0, "t3": 2000}})]
    )
    assert "t2" not in sc.state.assigned
    best = sc.state.best
    assert best is not None and best.assignments == {"t1": "USV1", "t2": "UAV1", "t3": "UAV2"}
    assert best.value_milli == 8000


def test_a_capacity_drop_releases_the_least_valued_root_then_the_smaller_id() -> None:
    """X holds two DS roots worth the same (r1 with leaf z, r2 with leaf a); its capacity
    drops to one: r1 goes (ties go by root id, not by leaf id), r2 stays."""
    sc = Scenario.new(strategy="propose")
    x, y = actor("X"), actor("Y")
    sc.share(x, y)
    sc.post([{"kind": "region", "name": "ra", "position_milli": [0, 0]},
             {"kind": "role", "name": "m", "capabilities": ["fly"]}])  # fmt: skip
    for root, child in (("r1", "z"), ("r2", "a")):
        sc.post([{"kind": "task", "task": {"id": root, "name": "x", "type": "DS", "subtasks": [
            {"id": child, "name": "x", "type": "AT", "region": "ra", "role": "m", "reward_milli": 0}]}}])  # fmt: skip
    sc.commit([sc.tx(x, {"kind": "declare", "max_tasks": 2, "utilities": {"z": 5000, "a": 5000}}),
               sc.tx(y, {"kind": "declare", "max_tasks": 0, "utilities": {}})])  # fmt: skip
    sc.commit([sc.tx(x, {"kind": "propose", "assignments": {"z": "X", "a": "X"}})])
    agree(sc, x, y)
    assert sc.state.assigned == {"z": "X", "a": "X"}
    sc.commit([sc.tx(x, {"kind": "declare", "max_tasks": 1, "utilities": {"z": 5000, "a": 5000}})])
    assert sc.state.assigned == {"a": "X"}


def x_holds_a_b_assigned_and_c_proposed() -> tuple[Scenario, Any, dict[str, int]]:
    """X holds a and b (assigned by a final allocation) and, by a later proposal, c."""
    sc = Scenario.new(strategy="propose")
    x, y = actor("X"), actor("Y")
    sc.share(x, y)
    sc.post([{"kind": "region", "name": "ra", "position_milli": [0, 0]},
             {"kind": "role", "name": "m", "capabilities": ["fly"]}])  # fmt: skip
    job = {"name": "x", "type": "AT", "region": "ra", "role": "m", "reward_milli": 0}
    sc.post([{"kind": "task", "task": {"id": t, **job}} for t in ("a", "b")])
    worth = {"a": 5000, "b": 1000, "c": 3000}
    sc.commit([sc.tx(x, {"kind": "declare", "max_tasks": 3, "utilities": {"a": 5000, "b": 1000}}),
               sc.tx(y, {"kind": "declare", "max_tasks": 0, "utilities": {}})])  # fmt: skip
    sc.commit([sc.tx(x, {"kind": "propose", "assignments": {"a": "X", "b": "X"}})])
    agree(sc, x, y)
    sc.post([{"kind": "task", "task": {"id": "c", **job}}])
    sc.commit([sc.tx(x, {"kind": "declare", "max_tasks": 3, "utilities": worth})])
    sc.commit([sc.tx(x, {"kind": "propose", "assignments": {"a": "X", "b": "X", "c": "X"}})])
    assert sc.state.assigned == {"a": "X", "b": "X"}
    return sc, x, worth


@pytest.mark.parametrize(
    ("capacity", "assigned", "proposal"),
    [
        (3, {"a": "X", "b": "X"}, {"a": "X", "b": "X", "c": "X"}),  # nothing changes
        (2, {"a": "X", "b": "X"}, {"a": "X", "b": "X"}),  # assigned work stays, c goes
        (1, {"a": "X"}, {"a": "X"}),  # b released (worth least); without it and c, a fits
    ],
)
def test_a_capacity_drop_shrinks_the_standing_proposal(
    capacity: int, assigned: dict[str, str], proposal: dict[str, str]
) -> None:
    sc, x, worth = x_holds_a_b_assigned_and_c_proposed()
    sc.commit([sc.tx(x, {"kind": "declare", "max_tasks": capacity, "utilities": worth})])
    assert sc.state.assigned == assigned
    best = sc.state.best
    assert best is not None and best.assignments == proposal
    assert best.value_milli == sum(worth[leaf] for leaf in proposal)


def test_holding_nothing_on_a_propose_chain_before_any_proposal() -> None:
    sc = case_study(strategy="propose")
    with pytest.raises(InvalidTransaction) as refused:
        apply_tx(sc.state, sc.tx(USV1, leaf("done", USV1, "t1")), sc.state.height + 1)
    assert str(refused.value) == "USV1 does not hold t1"


def test_holding_nothing_in_a_market_nobody_bid_on() -> None:
    sc = with_bids()
    with pytest.raises(InvalidTransaction) as refused:
        apply_tx(sc.state, sc.tx(UAV2, leaf("done", UAV2, "t3")), sc.state.height + 1)
    assert str(refused.value) == "UAV2 does not hold t3"


# --- failures, withdrawals and agreement in one block -------------------------------------


def test_every_robot_that_failed_a_leaf_is_remembered() -> None:
    sc = with_bids()
    sc.commit([sc.tx(UAV1, leaf("failed", UAV1, "t2"))])
    sc.commit([sc.tx(UAV2, bid(UAV2, "t2"))])
    sc.commit([sc.tx(UAV2, leaf("failed", UAV2, "t2"))])
    assert sc.state.failed == {"t2": frozenset({"UAV1", "UAV2"})}


def test_a_withdrawal_and_every_agreement_in_one_block_settle_without_it() -> None:
    """UAV2 withdraws its only bid (t3 now has none) and all agree on that very block: the
    allocation is final in it, t3 unallocated."""
    sc = with_bids()
    sc.commit([sc.tx(UAV2, bid(UAV2, "t3"))])
    h = sc.state.height + 1
    sc.commit([sc.tx(UAV2, leaf("withdraw", UAV2, "t3"))]
              + [sc.tx(r, {"kind": "agree", "basis": h}) for r in (USV1, UAV1, UAV2)])  # fmt: skip
    assert sc.state.assigned == {"t1": "USV1", "t2": "UAV1"}
    assert "t3" not in sc.state.bids


# --- robots lost ------------------------------------------------------------------------


def four_settled(strategy: str) -> Scenario:
    """Four validators (org, USV1, UAV1, UAV2), robots UAV1 on t2 and UAV3 on t3, final."""
    sc = validators_four(strategy)
    sc.post_terms(["task(t3, takeImage, regionA, mapper)"])
    if strategy == "market":
        sc.commit([sc.tx(UAV1, bid(UAV1, "t2")), sc.tx(UAV3, bid(UAV3, "t3"))])
    else:
        sc.commit([sc.tx(r, {"kind": "declare", "max_tasks": 1, "utilities": {"t2": 5000, "t3": 5000}})
                   for r in (USV1, UAV1, UAV2, UAV3)])  # fmt: skip
        sc.commit([sc.tx(UAV1, {"kind": "propose", "assignments": {"t2": "UAV1", "t3": "UAV3"}})])
    agree(sc, USV1, UAV1, UAV2, UAV3)
    assert sc.state.assigned == {"t2": "UAV1", "t3": "UAV3"}
    return sc


@pytest.mark.parametrize("strategy", ["market", "propose"])
def test_a_lost_robot_loses_its_work_and_only_its_work(strategy: str) -> None:
    sc = four_settled(strategy)
    sc.commit([sc.tx(v, {"kind": "liveness", "robot": "UAV3", "alive": False})
               for v in (USV1, UAV1, UAV2)])  # fmt: skip
    state = sc.state
    assert state.lost == {"UAV3"}
    assert state.assigned == {"t2": "UAV1"}
    if strategy == "propose":
        assert state.best is not None and state.best.assignments == {"t2": "UAV1"}


def test_a_report_on_a_robot_already_lost_changes_nothing() -> None:
    sc = four_settled("market")
    sc.commit([sc.tx(v, {"kind": "liveness", "robot": "UAV3", "alive": False})
               for v in (USV1, UAV1, UAV2)])  # fmt: skip
    agree(sc, USV1, UAV1, UAV2)
    before = sc.state
    sc.commit([sc.tx(ORG, {"kind": "liveness", "robot": "UAV3", "alive": False})])
    assert sc.state.last_change == before.last_change
    assert sc.state.agreed == before.agreed
    assert sc.state.lost == {"UAV3"}


def test_seen_again_then_lost_again_within_one_block() -> None:
    sc = validators_four()
    sc.commit([
        sc.tx(USV1, {"kind": "liveness", "robot": "UAV3", "alive": False}),
        sc.tx(USV1, {"kind": "liveness", "robot": "UAV3", "alive": True}),
        sc.tx(UAV1, {"kind": "liveness", "robot": "UAV3", "alive": False}),
        sc.tx(UAV2, {"kind": "liveness", "robot": "UAV3", "alive": False}),
    ])  # fmt: skip
    assert sc.state.suspicions == {"UAV3": frozenset({"UAV1", "UAV2"})}
    assert sc.state.lost == frozenset()
    assert sc.state.validators == FOUR


# --- members re-keyed and removed ---------------------------------------------------------


def test_a_transaction_signed_with_a_key_rekeyed_away_is_left_out_of_blocks() -> None:
    """The old key's transaction, admitted before the rekey, is rejected by the proposer
    (not built into a block every peer would refuse), in the rekey's block and after it."""
    from chain.rules import assemble_block

    sc = case_study()
    old = sc.tx(USV1, NOTE)  # signed by USV1's key, not yet committed
    rekey = sc.tx(ORG, {"kind": "rekey", "member": "USV1", "key": UAV3.public_key})
    made = assemble_block(sc.state, [rekey, old], "org", timestamp_ms=sc.clock + 10)
    assert made.block.txs == (rekey,)
    assert [(tx, reason) for tx, reason in made.rejected] == [(old, "signature does not verify")]
    sc.commit([rekey])
    later = assemble_block(sc.state, [old], "org", timestamp_ms=sc.clock + 10)
    assert later.block.txs == () and later.rejected[0][1] == "signature does not verify"


def test_a_removed_robots_done_work_stays_but_is_worth_nothing_to_the_allocation() -> None:
    sc = case_study(strategy="propose")
    sc.commit([sc.tx(UAV1, {"kind": "declare", "max_tasks": 1, "utilities": {"t2": 5000}})])
    sc.commit([sc.tx(UAV1, {"kind": "propose", "assignments": {"t2": "UAV1"}})])
    sc.commit([sc.tx(UAV1, leaf("done", UAV1, "t2"))])
    assert sc.state.best is not None and sc.state.best.value_milli == 5000
    sc.commit([sc.tx(ORG, {"kind": "remove", "member": "UAV1"})])
    best = sc.state.best
    assert best is not None and best.assignments == {"t2": "UAV1"}  # done stays done
    assert best.value_milli == 0  # valued without the removed robot's declaration
    assert sc.state.done == {"t2": "UAV1"} and "UAV1" not in sc.state.declarations


def test_a_failed_leaf_leaves_the_rest_of_the_standing_proposal() -> None:
    sc = case_study(strategy="propose")
    sc.commit([sc.tx(USV1, {"kind": "declare", "max_tasks": 1, "utilities": {"t1": 5000}}),
               sc.tx(UAV1, {"kind": "declare", "max_tasks": 1, "utilities": {"t2": 4000}})])  # fmt: skip
    sc.commit([sc.tx(UAV1, {"kind": "propose", "assignments": {"t1": "USV1", "t2": "UAV1"}})])
    sc.commit([sc.tx(UAV1, leaf("failed", UAV1, "t2"))])
    best = sc.state.best
    assert best is not None and best.assignments == {"t1": "USV1"} and best.value_milli == 5000


def test_an_attestation_trims_declarations_and_the_standing_proposal() -> None:
    """Under the propose strategy: what the robot declared outside its attested
    capabilities goes (the rest stays), and so does its place in the proposal there, done
    work excepted; the problem has changed, so every robot re-plans."""
    sc = case_study(strategy="propose")
    sc.commit([sc.tx(USV1, {"kind": "declare", "max_tasks": 1, "utilities": {"t1": 5000}}),
               sc.tx(UAV1, {"kind": "declare", "max_tasks": 2, "utilities": {"t2": 4000, "t3": 1000}})])  # fmt: skip
    sc.commit(
        [
            sc.tx(
                UAV1, {"kind": "propose", "assignments": {"t1": "USV1", "t2": "UAV1", "t3": "UAV1"}}
            )
        ]
    )
    sc.commit([sc.tx(UAV1, leaf("done", UAV1, "t3"))])
    sc.commit(
        [
            sc.tx(
                ORG,
                {"kind": "attest", "member": "USV1", "capabilities": ["sail", "waterCollector"]},
            )
        ]
    )
    assert sc.state.declarations["USV1"].utilities == {"t1": 5000}  # within: kept
    assert sc.state.best is not None and sc.state.best.assignments == {
        "t1": "USV1",
        "t2": "UAV1",
        "t3": "UAV1",
    }
    sc.commit([sc.tx(ORG, {"kind": "attest", "member": "UAV1", "capabilities": []})])
    state = sc.state
    assert state.declarations["UAV1"].utilities == {}
    assert state.declarations["UAV1"].max_tasks == 2
    best = state.best
    assert best is not None and best.assignments == {"t1": "USV1", "t3": "UAV1"}  # done stays
    assert best.value_milli == 5000 and best.proposer == "UAV1"
    assert state.problem_height == state.height
