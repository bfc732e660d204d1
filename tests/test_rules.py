"""Chain rules: admission, authorization, sequence numbers, blocks that must be rejected."""

from __future__ import annotations

from dataclasses import replace

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from chain.exceptions import InvalidBlock, InvalidTransaction
from chain.model import Block, Commit, CommittedBlock, Tx
from chain.rules import (
    MAX_SEQ_AHEAD,
    Admission,
    admit_tx,
    apply_block,
    apply_tx,
    build_block,
    genesis_state,
    make_genesis,
    seal,
    sign_tx,
    validate_block,
)
from chain.terms import parse_term
from chain.validators import quorum
from tests.scenario import ORG, UAV1, UAV2, USV1, Scenario, actor, case_study

BID_T1 = {"kind": "bid", "task": "t1", "value_milli": 5000, "robot": "USV1"}


def test_quorum_matches_the_consensus_notes() -> None:
    assert [quorum(n) for n in (1, 3, 4, 7)] == [1, 2, 3, 5]


def test_genesis_verifies_and_a_tampered_one_does_not() -> None:
    genesis = make_genesis(ORG, "bcTaskAlloc1", created_ms=5, nonce="ab")
    state = genesis_state(genesis)
    assert state.members["org"].key == ORG.public_key
    assert state.validators == ("org",)
    forged = replace(genesis, commit=replace(genesis.commit, signatures={"org": "00" * 64}))
    with pytest.raises(InvalidBlock):
        genesis_state(forged)
    mallory = actor("mallory")
    other = make_genesis(mallory, "bcTaskAlloc1", created_ms=5, nonce="ab")
    swapped = CommittedBlock(genesis.block, other.commit)
    with pytest.raises(InvalidBlock):
        genesis_state(swapped)


def test_admission_accepts_ignores_holds_and_rejects() -> None:
    sc = case_study()
    state = sc.state
    good = sign_tx(USV1, state.chain_id, 1, BID_T1)
    assert admit_tx(state, good).admission is Admission.ACCEPT
    sc.commit([good])
    assert admit_tx(sc.state, good).admission is Admission.IGNORE  # replay
    later = sign_tx(USV1, state.chain_id, 3, {"kind": "agree", "basis": 0})
    assert admit_tx(sc.state, later).admission is Admission.FUTURE
    far = sign_tx(USV1, state.chain_id, 2 + MAX_SEQ_AHEAD, {"kind": "agree", "basis": 0})
    assert admit_tx(sc.state, far).admission is Admission.REJECT
    forged = Tx(state.chain_id, "USV1", 2, {**BID_T1, "value_milli": 1}, good.signature)
    verdict = admit_tx(sc.state, forged)
    assert verdict.admission is Admission.REJECT and "signature" in verdict.reason
    other_chain = sign_tx(USV1, "elsewhere-1", 2, BID_T1)
    assert admit_tx(sc.state, other_chain).admission is Admission.REJECT
    stranger = sign_tx(actor("mallory"), state.chain_id, 1, BID_T1)
    assert "not a member" in admit_tx(sc.state, stranger).reason


@pytest.mark.parametrize(
    ("signer", "payload", "reason"),
    [
        (USV1, parse_term("role(spy, [fly])"), "only the organisation"),
        (UAV1, parse_term("task(t9, x, regionA, mapper)"), "only the organisation"),
        (ORG, BID_T1, "only robots"),
        (UAV1, BID_T1, "only as itself"),
        (USV1, {**BID_T1, "task": "t42"}, "not a task one robot can bid for"),
        (
            USV1,
            {"kind": "declare", "max_tasks": 1, "utilities": {}},
            "belongs to the propose strategy",
        ),
        (USV1, {**BID_T1, "value_milli": 0}, "positive"),
        (USV1, {**BID_T1, "extra": 1}, "unexpected"),
        (USV1, {"kind": "mint", "amount": 1}, "unknown payload kind"),
        (USV1, {"kind": "withdraw", "task": "t1", "robot": "USV1"}, "no bid"),
        (USV1, {"kind": "done", "task": "t1", "robot": "USV1"}, "does not hold"),
        (ORG, parse_term("task(t1, again, regionA, mapper)"), "already used"),
        (ORG, parse_term("task(t9, x, regionZ, mapper)"), "unknown region"),
        (ORG, parse_term("task(t9, x, regionA, pilot)"), "unknown role"),
        (ORG, parse_term("role(mapper, [fly])"), "already defined"),
    ],
)
def test_transactions_that_break_a_rule(signer: object, payload: dict, reason: str) -> None:
    sc = case_study()
    tx = sign_tx(signer, sc.state.chain_id, sc.seqs.get(signer.name, 0) + 1, payload)  # type: ignore[attr-defined]
    with pytest.raises(InvalidTransaction, match=reason):
        apply_tx(sc.state, tx, sc.state.height + 1)
    assert admit_tx(sc.state, tx).admission is Admission.REJECT


def test_compound_tasks_become_units() -> None:
    sc = case_study()
    payload = {
        "kind": "task",
        "task": {
            "id": "t4", "name": "surveyLevee", "type": "CN",
            "subtasks": [
                {"id": "t4.1", "name": "takeImage", "type": "AT", "region": "regionB",
                 "role": "mapper", "reward_milli": 8000},
                {"id": "t4.2", "name": "sweep", "type": "DS", "subtasks": [
                    {"id": "t4.2.1", "name": "takeImage", "type": "AT", "region": "regionB",
                     "role": "mapper", "reward_milli": 8000},
                    {"id": "t4.2.2", "name": "takeImage", "type": "AT", "region": "regionA",
                     "role": "mapper", "reward_milli": 8000}]},
            ],
        },
    }  # fmt: skip
    sc.commit([sc.tx(ORG, payload)])
    units = sc.state.units
    assert units["t4.1"].leaves == ("t4.1",)
    assert units["t4.2"].leaves == ("t4.2.1", "t4.2.2")
    assert units["t4.2"].groups == (("t4", "t4.2"),)
    assert "t4.2.1" not in units  # inside a DS: bid for the bundle
    bid_leaf = sc.tx(UAV1, {"kind": "bid", "task": "t4.2.1", "value_milli": 1, "robot": "UAV1"})
    with pytest.raises(InvalidTransaction, match="DS task that contains it"):
        apply_tx(sc.state, bid_leaf, sc.state.height + 1)


def test_build_block_leaves_out_invalid_transactions_and_reports_them() -> None:
    sc = case_study()
    good = sc.tx(USV1, BID_T1)
    bad = sign_tx(UAV1, sc.state.chain_id, 1, BID_T1)  # UAV1 bidding as USV1
    proposal = build_block(sc.state, [bad, good], ORG, timestamp_ms=0)
    assert proposal.block.block.txs == (good,)
    assert [tx for tx, _ in proposal.rejected] == [bad]
    assert proposal.block.block.header.timestamp_ms > sc.state.head_timestamp_ms
    assert apply_block(sc.state, proposal.block).state_root == proposal.state.state_root


def test_only_the_proposer_builds_blocks() -> None:
    sc = case_study()
    with pytest.raises(InvalidBlock, match="proposer"):
        build_block(sc.state, [], UAV1, timestamp_ms=0)


def _next_block(sc: Scenario) -> CommittedBlock:
    txs = [sc.tx(USV1, BID_T1), sc.tx(UAV1, {**BID_T1, "task": "t2", "robot": "UAV1"})]
    return build_block(sc.state, txs, ORG, timestamp_ms=sc.clock + 10).block


def _resign(block: Block, round_: int | None = None) -> CommittedBlock:
    """A block altered by a validator who re-signs it (so only the content rules can catch it)."""
    return seal(ORG, block, round_)


MUTATIONS = [
    ("height", lambda b: _resign(replace(b.block, header=replace(b.block.header, height=9)))),
    ("parent", lambda b: _resign(replace(b.block, header=replace(b.block.header, parent="ab" * 32)))),
    ("timestamp", lambda b: _resign(replace(b.block, header=replace(b.block.header, timestamp_ms=0)))),
    ("state root", lambda b: _resign(replace(b.block, header=replace(b.block.header, state_root="00" * 32)))),
    ("tx root", lambda b: _resign(replace(b.block, txs=b.block.txs[:1]))),
    ("unsigned", lambda b: replace(b, commit=Commit(b.commit.height, 0, b.commit.block_hash, {}))),
    ("forged vote", lambda b: replace(b, commit=replace(b.commit, signatures={"org": "11" * 64}))),
    ("foreign voter", lambda b: replace(b, commit=replace(b.commit, signatures={"UAV1": "11" * 64}))),
    ("proposer", lambda b: _resign(replace(b.block, header=replace(b.block.header, proposer="UAV1")))),
    ("no parent certificate", lambda b: _resign(replace(b.block, last_commit=None))),
    ("parent certificate unsigned", lambda b: _resign(replace(b.block, last_commit=replace(b.block.last_commit, signatures={})))),
    ("commit before the block's round", lambda b: _resign(replace(b.block, header=replace(b.block.header, round=1)), 0)),
]  # fmt: skip


@pytest.mark.parametrize(("what", "mutate"), MUTATIONS, ids=[m[0] for m in MUTATIONS])
def test_a_rejected_block_changes_nothing(what: str, mutate: object) -> None:
    sc = case_study()
    before = sc.state
    snapshot = before.to_json()
    bad = mutate(_next_block(sc))  # type: ignore[operator]
    with pytest.raises(InvalidBlock):
        apply_block(before, bad)
    assert before.to_json() == snapshot and sc.state is before


def test_a_transaction_tampered_inside_a_signed_block_is_caught() -> None:
    sc = case_study()
    block = _next_block(sc)
    tx = block.block.txs[0]
    tampered_tx = Tx(
        tx.chain_id, tx.sender, tx.seq, {**tx.payload, "value_milli": 9999}, tx.signature
    )
    from chain.rules import compute_tx_root

    txs = (tampered_tx, *block.block.txs[1:])
    with pytest.raises(InvalidBlock, match="transaction root mismatch"):  # on the way
        apply_block(sc.state, replace(block, block=replace(block.block, txs=txs)))
    header = replace(block.block.header, tx_root=compute_tx_root(txs))
    resigned = _resign(replace(block.block, header=header, txs=txs))  # a faulty validator
    with pytest.raises(InvalidBlock, match="signature"):
        validate_block(sc.state, resigned.block)  # the others' check of its proposal
    with pytest.raises(InvalidBlock, match="state root mismatch"):  # and a follower's
        apply_block(sc.state, resigned)


@settings(max_examples=25, deadline=None)
@given(st.permutations(["USV1", "UAV1", "UAV2"]), st.integers(min_value=1, max_value=3))
def test_applying_the_same_chain_is_deterministic(order: list[str], per_block: int) -> None:
    sc = case_study()
    signers = {"USV1": USV1, "UAV1": UAV1, "UAV2": UAV2}
    bids = {"USV1": ("t1", 5000), "UAV1": ("t2", 5000), "UAV2": ("t2", 4000)}
    txs = [
        sc.tx(
            signers[r], {"kind": "bid", "task": bids[r][0], "value_milli": bids[r][1], "robot": r}
        )
        for r in order
    ]
    for i in range(0, len(txs), per_block):
        sc.commit(txs[i : i + per_block])
    replay = genesis_state(sc.genesis)
    for block in sc.blocks:
        replay = apply_block(replay, block)
    assert replay == sc.state
    assert replay.state_root == sc.state.state_root


def _leaves(obj: object, path: tuple = ()) -> list[tuple]:
    if isinstance(obj, dict):
        return [p for k, v in obj.items() for p in _leaves(v, (*path, k))]
    if isinstance(obj, list):
        return [p for i, v in enumerate(obj) for p in _leaves(v, (*path, i))]
    return [path]


def _set(obj: object, path: tuple, value: object) -> object:
    if not path:
        return value
    head, rest = path[0], path[1:]
    if isinstance(obj, dict):
        return {**obj, head: _set(obj[head], rest, value)}
    assert isinstance(obj, list)
    return [_set(v, rest, value) if i == head else v for i, v in enumerate(obj)]


@settings(max_examples=200, deadline=None)
@given(st.data())
def test_any_changed_field_of_a_committed_block_is_rejected(data: st.DataObject) -> None:
    from chain.exceptions import EncodingError

    sc = case_study()
    block = _next_block(sc)
    wire = block.to_json()
    path = data.draw(st.sampled_from(_leaves(wire)))
    value = data.draw(
        st.one_of(st.integers(-3, 10**6), st.text(max_size=70), st.none(), st.booleans())
    )
    mutated = _set(wire, path, value)
    before = sc.state.to_json()
    if mutated == wire:
        return
    try:
        apply_block(sc.state, CommittedBlock.from_json(mutated))
    except (EncodingError, InvalidBlock):
        pass
    else:
        raise AssertionError(f"a block with {path} = {value!r} was accepted")
    assert sc.state.to_json() == before


def test_blocks_stay_under_the_size_every_peer_accepts() -> None:
    from chain.encoding import encode
    from chain.rules import MAX_BLOCK_BYTES

    sc = case_study()
    blob = "x" * 15_000
    txs = [sc.tx(ORG, {"kind": "note", "data": blob}) for _ in range(600)]  # ≈ 9 MB in all
    first = build_block(sc.state, txs, ORG, timestamp_ms=sc.clock + 10)
    assert 0 < len(first.block.block.txs) < 600
    assert first.rejected == ()
    assert len(encode(first.block.to_json())) <= MAX_BLOCK_BYTES
    state = apply_block(sc.state, first.block)
    rest = txs[len(first.block.block.txs) :]
    second = build_block(state, rest, ORG, timestamp_ms=sc.clock + 20)
    assert len(second.block.block.txs) == len(rest)


def _sealed_by(signers: list, block: Block) -> CommittedBlock:
    from chain.model import Commit
    from chain.votes import PRECOMMIT, sign_vote

    h = block.header
    votes = [
        sign_vote(s, PRECOMMIT, h.chain_id, h.height, h.round, block.block_hash) for s in signers
    ]
    return CommittedBlock(
        block,
        Commit(h.height, h.round, block.block_hash, {v.validator: v.signature for v in votes}),
    )


def test_a_new_validator_set_signs_from_two_blocks_on() -> None:
    from chain.rules import assemble_block

    sc = case_study()
    everyone = ["org", "USV1", "UAV1", "UAV2"]
    sc.commit([sc.tx(ORG, {"kind": "validators", "validators": everyone})])
    h = sc.state.height
    assert sc.state.validators == ("org",)
    assert sc.state.pending_validators == (h + 2, tuple(everyone))
    sc.commit([sc.tx(ORG, {"kind": "note", "data": 1})])  # h + 1: still the old set
    assert sc.state.validators == tuple(everyone) and sc.state.pending_validators is None
    assert sc.state.last_validators == ("org",)
    made = assemble_block(
        sc.state, [sc.tx(ORG, {"kind": "note", "data": 2})], "UAV1", timestamp_ms=sc.clock + 10
    )  # h + 2: proposer (h + 2 + 0) % 4 of the new set
    assert made.block.header.proposer == everyone[(h + 2) % 4]
    with pytest.raises(InvalidBlock, match="quorum is 3"):
        apply_block(sc.state, _sealed_by([ORG], made.block))
    with pytest.raises(InvalidBlock, match="not a validator"):
        apply_block(sc.state, _sealed_by([ORG, UAV1, actor("mallory")], made.block))
    after = apply_block(sc.state, _sealed_by([ORG, UAV1, UAV2], made.block))
    assert after.height == h + 2 and after.last_validators == tuple(everyone)


@pytest.mark.parametrize(
    ("names", "reason"),
    [(["org", "ghost"], "ghost is not a member"), ([], "non-empty"), (["org", "org"], "twice")],
)
def test_a_validator_change_names_members_once(names: list, reason: str) -> None:
    sc = case_study()
    tx = sc.tx(ORG, {"kind": "validators", "validators": names})
    with pytest.raises(InvalidTransaction, match=reason):
        apply_tx(sc.state, tx, sc.state.height + 1)
    robot_tx = sign_tx(USV1, sc.state.chain_id, 1, {"kind": "validators", "validators": ["USV1"]})
    with pytest.raises(InvalidTransaction, match="only the organisation"):
        apply_tx(sc.state, robot_tx, sc.state.height + 1)


def test_a_genesis_with_robot_validators_makes_them_members() -> None:
    from chain.model import Member

    robots = tuple(Member(s.name, s.public_key, "robot") for s in (USV1, UAV1))
    genesis = make_genesis(
        ORG, "c", created_ms=5, nonce="ab", validators=("org", "USV1", "UAV1"), members=robots
    )
    state = genesis_state(genesis)
    assert state.validators == ("org", "USV1", "UAV1")
    assert set(state.members) == {"org", "USV1", "UAV1"}
    assert state.last_validators == ("org",)  # the creator alone signs the genesis
    with pytest.raises(InvalidTransaction, match="UAV2 is not a member"):
        make_genesis(ORG, "c", created_ms=5, nonce="ab", validators=("org", "UAV2"), members=robots)


@pytest.mark.parametrize("strategy", ["propose", "market", "bundles"])
def test_the_state_root_is_the_hash_of_the_whole_state_at_every_step(strategy: str) -> None:
    """The root is computed field by field, large fields reused while unchanged: at every
    state of a run it is still the hash of the state's one canonical encoding, also when
    a field changes to equal objects or back to a value seen before."""
    from dataclasses import replace as copy_of

    from alloc.simulation import Simulation
    from bench.generators import reference
    from chain.encoding import hash_value
    from flotilla.instances import parse_instance

    instance = reference(8, 5, 3)
    _, profiles = parse_instance(instance)
    sim = Simulation({k: instance[k] for k in ("regions", "roles", "tasks")}, profiles, strategy)
    seen = []
    while sim.step():
        state = sim.log.state
        assert state.state_root == hash_value(state.to_json())
        seen.append(state)
    assert len(seen) > 2
    for state in (seen[0], seen[-1], seen[1]):  # back to earlier states: the cache moves on
        assert state.state_root == hash_value(state.to_json())
    state = seen[-1]
    equal = {n: copy_of(m) for n, m in state.members.items()}  # equal, not the same objects
    assert copy_of(state, members=equal).state_root == state.state_root
    robot = state.robots()[0]
    other = copy_of(state.members[robot], capabilities=("swim",))
    changed = copy_of(state, members={**state.members, robot: other})
    assert changed.state_root == hash_value(changed.to_json()) != state.state_root
