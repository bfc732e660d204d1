"""The consensus machine's rounds, one validator at a time: how a height starts, what a
restart from the vote log resumes, which timeouts are armed and for how long, when a
later round pulls a validator there, and what the lock lets it prevote. Each test drives
one machine with hand-made messages and checks its effects, in order, and its state."""

from __future__ import annotations

from collections.abc import Callable

import pytest

from chain.consensus import (
    MAX_DRIFT_MS,
    BlockBuilt,
    Broadcast,
    BuildBlock,
    Decide,
    Effect,
    Event,
    Height,
    Misbehaviour,
    Persist,
    Received,
    Record,
    Rejected,
    ScheduleTimeout,
    Step,
    Tick,
    TimeoutFired,
    Timeouts,
    TxsAvailable,
    new_height,
    resume,
    step,
)
from chain.memory import actor
from chain.model import Block
from chain.rules import assemble_block
from chain.votes import PRECOMMIT, PREVOTE, Evidence, Proposal, Vote, sign_proposal, sign_vote
from tests.test_consensus import NAMES, NOW, SIGNERS, Net, chain_of, note

CHAIN = chain_of(NAMES)
CID = CHAIN.chain_id
# Height 1's proposers: round r is proposed by NAMES[(1 + r) % 4].
PROPOSER = {r: NAMES[(1 + r) % 4] for r in range(8)}
assert PROPOSER[0] == "USV1" and PROPOSER[2] == "UAV2" and PROPOSER[3] == "org"


def block(text: str, proposer: str = "USV1", round_: int = 0, ts: int = NOW) -> Block:
    return assemble_block(CHAIN, note(CHAIN, text), proposer, timestamp_ms=ts, round_=round_).block


A = block("A", "UAV1", 1)  # built for round 1 by its proposer
B = block("B")
FUTURE = block("F", ts=NOW + MAX_DRIFT_MS + 1)


def prevote(name: str, round_: int, b: Block | None) -> Vote:
    return sign_vote(SIGNERS[name], PREVOTE, CID, 1, round_, None if b is None else b.block_hash)


def precommit(name: str, round_: int, b: Block | None) -> Vote:
    return sign_vote(SIGNERS[name], PRECOMMIT, CID, 1, round_, None if b is None else b.block_hash)


def proposal(round_: int, b: Block, valid_round: int = -1, pol: tuple[Vote, ...] = ()) -> Proposal:
    return sign_proposal(SIGNERS[PROPOSER[round_]], CID, 1, round_, valid_round, b, pol)


def drive(h: Height, *events: Event) -> tuple[Height, list[Effect]]:
    """``h`` after ``events``; the effects of the last one."""
    effects: list[Effect] = []
    for event in events:
        h, effects = step(h, event)
    return h, effects


def timeouts_through(round_: int) -> list[Event]:
    """Every timeout of rounds ``0 .. round_ - 1``: nothing heard, on to ``round_``."""
    return [
        TimeoutFired(kind, 1, r, NOW)
        for r in range(round_)
        for kind in (Step.PROPOSE, Step.PREVOTE, Step.PRECOMMIT)
    ]


# --- starting a height ------------------------------------------------------------------


START_CASES: dict[str, tuple[str, Callable[[], Event], list[Effect]]] = {
    "txs, not the proposer": (
        "org",
        lambda: TxsAvailable(NOW),
        [ScheduleTimeout(Step.PROPOSE, 1, 0, 1000)],
    ),
    "txs, the proposer": (
        "USV1",
        lambda: TxsAvailable(NOW),
        [BuildBlock(1, 0), ScheduleTimeout(Step.PROPOSE, 1, 0, 1000)],
    ),
    "another validator's vote": (
        "org",
        lambda: Received(prevote("UAV1", 0, None), NOW),
        [ScheduleTimeout(Step.PROPOSE, 1, 0, 1000)],
    ),
    "another validator's vote, to the proposer": (
        "USV1",
        lambda: Received(prevote("UAV1", 0, None), NOW),
        [BuildBlock(1, 0), ScheduleTimeout(Step.PROPOSE, 1, 0, 1000)],
    ),
}


@pytest.mark.parametrize("case", sorted(START_CASES))
def test_a_height_starts_in_round_zero_on_txs_or_on_another_validators_message(
    case: str,
) -> None:
    name, event, expected = START_CASES[case]
    after, effects = step(new_height(CHAIN, SIGNERS[name]), event())
    assert (after.round, after.step) == (0, Step.PROPOSE)
    assert effects == expected


def test_a_signer_outside_the_validator_set_only_watches() -> None:
    """A key that is not a validator of the height signs nothing: the machine runs as a
    watcher (no signer), and its height starts without asking for a block."""
    h = new_height(CHAIN, actor("mallory"), records=[Record(prevote("org", 0, B))])
    assert h.signer is None and h.me is None and h.signed == {} and h.votes == {}
    after, effects = step(h, TxsAvailable(NOW))
    assert effects == [ScheduleTimeout(Step.PROPOSE, 1, 0, 1000)]
    assert after.signed == {}


# --- restarting from the vote log -------------------------------------------------------


@pytest.mark.parametrize(
    "record",
    [
        Record(sign_vote(SIGNERS["org"], PREVOTE, CID, 2, 0, None)),  # the next height
        Record(sign_vote(SIGNERS["org"], PREVOTE, "other-chain", 1, 0, None)),
    ],
    ids=["another height", "another chain"],
)
def test_a_vote_log_record_of_another_height_or_chain_is_ignored(record: Record) -> None:
    h = new_height(CHAIN, SIGNERS["org"], records=[record])
    assert (h.round, h.step, h.signed, h.votes, h.locked) == (-1, Step.WAITING, {}, {}, None)


B_HASH = B.block_hash
A_HASH = A.block_hash
RESTARTS: dict[str, tuple[list[Record], int, Step, tuple[int, str] | None, tuple[int, str] | None]] = {
    # log -> round, step, locked, valid
    "a prevote for a block is no lock": ([Record(prevote("org", 0, B))], 0, Step.PREVOTE, None, None),
    "a nil precommit is no lock": (
        [Record(prevote("org", 0, None)), Record(precommit("org", 0, None))],
        0, Step.PRECOMMIT, None, None,
    ),
    "a precommit for a block locks, with the block kept": (
        [Record(prevote("org", 1, A)), Record(proposal(1, A)), Record(precommit("org", 1, A))],
        1, Step.PRECOMMIT, (1, A_HASH), (1, A_HASH),
    ),
    "a precommit whose block was not kept still locks": (
        [Record(prevote("org", 1, A)), Record(precommit("org", 1, A))],
        1, Step.PRECOMMIT, (1, A_HASH), None,
    ),
    "the lock is the latest precommit for a block": (
        [Record(proposal(0, B)), Record(precommit("org", 0, B)),
         Record(proposal(1, A)), Record(precommit("org", 1, A)),
         Record(prevote("org", 2, None)), Record(precommit("org", 2, None))],
        2, Step.PRECOMMIT, (1, A_HASH), (1, A_HASH),
    ),
    "the lock is the latest precommit, whatever the log's order": (
        [Record(proposal(1, A)), Record(precommit("org", 1, A)),
         Record(proposal(0, B)), Record(precommit("org", 0, B))],
        1, Step.PRECOMMIT, (1, A_HASH), (1, A_HASH),
    ),
}  # fmt: skip


@pytest.mark.parametrize("case", sorted(RESTARTS))
def test_a_restart_resumes_the_latest_round_step_and_lock_of_the_log(case: str) -> None:
    records, round_, step_, locked, valid = RESTARTS[case]
    h = new_height(CHAIN, SIGNERS["org"], records=records)
    assert (h.round, h.step, h.locked, h.valid) == (round_, step_, locked, valid)
    votes = [r.message for r in records if isinstance(r.message, Vote)]
    assert h.signed == {(v.round, v.type): v for v in votes}  # the proposals are others'


def test_a_proposer_restarted_after_its_proposal_resends_it_and_prevotes() -> None:
    """The proposer crashed between writing its proposal and prevoting: it comes back in
    the propose step with the proposal as its own, sends it again, arms the propose timeout
    and prevotes the block, in that order."""
    mine = proposal(0, B)
    h = new_height(CHAIN, SIGNERS["USV1"], records=[Record(mine)])
    assert (h.round, h.step, h.locked) == (0, Step.PROPOSE, None)
    assert h.signed == {(0, "proposal"): mine}
    assert h.proposals == {0: mine} and h.blocks == {B_HASH: B}
    resumed, effects = resume(h, NOW)
    vote = prevote("USV1", 0, B)
    assert effects == [
        Broadcast(mine),
        ScheduleTimeout(Step.PROPOSE, 1, 0, 1000),
        Persist(Record(vote)),
        Broadcast(vote),
    ]
    assert resumed.step == Step.PREVOTE and resumed.signed[(0, PREVOTE)] == vote


def test_another_proposers_proposal_in_the_log_is_kept_but_not_sent_as_its_own() -> None:
    kept = proposal(1, A)
    h = new_height(CHAIN, SIGNERS["org"], records=[Record(kept), Record(prevote("org", 1, A))])
    assert h.proposals == {1: kept} and h.blocks == {A_HASH: A}
    assert (1, "proposal") not in h.signed
    _, effects = resume(h, NOW)
    assert Broadcast(kept) not in effects


@pytest.mark.parametrize(
    ("step_", "records", "delay"),
    [
        (Step.PREVOTE, [Record(prevote("org", 2, None))], 700 + 2 * 100),
        (Step.PRECOMMIT, [Record(precommit("org", 2, None))], 300 + 2 * 100),
    ],
)
def test_a_resumed_validator_arms_the_timeout_of_its_step(
    step_: Step, records: list[Record], delay: int
) -> None:
    timeouts = Timeouts(propose_ms=1100, prevote_ms=700, precommit_ms=300, delta_ms=100)
    h = new_height(CHAIN, SIGNERS["org"], timeouts, records)
    assert (h.round, h.step) == (2, step_)
    _, effects = resume(h, NOW)
    assert effects == [Broadcast(records[0].message), ScheduleTimeout(step_, 1, 2, delay)]


def test_until_its_height_starts_a_validator_acts_on_nothing_its_log_holds() -> None:
    """A log that holds others' messages only (the pieces of a lock, written just before a
    crash that lost the precommit) leaves the machine waiting: a tick sends nothing and
    starts nothing; the height then starts on transactions, and the round the log knows of
    pulls it along."""
    records = [Record(proposal(1, A)), Record(prevote("USV1", 1, A)), Record(prevote("UAV2", 1, A))]
    h = new_height(CHAIN, SIGNERS["org"], records=records)
    assert (h.round, h.step, h.signed) == (-1, Step.WAITING, {})
    after, effects = step(h, Tick(NOW))
    assert effects == [] and (after.round, after.step) == (-1, Step.WAITING)
    after, effects = step(after, TxsAvailable(NOW))
    assert after.round == 1
    assert effects[:2] == [
        ScheduleTimeout(Step.PROPOSE, 1, 0, 1000),
        ScheduleTimeout(Step.PROPOSE, 1, 1, 1500),
    ]


# --- one validator alone: every timeout and its duration ---------------------------------


def test_a_lone_validator_arms_each_timeout_once_with_its_configured_duration() -> None:
    """Round 0 passes without a block: nil prevote, prevote timeout, nil precommit,
    precommit timeout; round 1 starts, a block built for round 0 arrives too late and is
    not proposed, round 1's block is, and decided."""
    net = Net.of(("org",))
    timeouts = Timeouts(propose_ms=1100, prevote_ms=700, precommit_ms=300, delta_ms=100)
    h = new_height(net.chain, SIGNERS["org"], timeouts)
    h, effects = step(h, TxsAvailable(NOW))
    assert effects == [BuildBlock(1, 0), ScheduleTimeout(Step.PROPOSE, 1, 0, 1100)]
    h, effects = step(h, TimeoutFired(Step.PROPOSE, 1, 0, NOW))
    nil_prevote = sign_vote(SIGNERS["org"], PREVOTE, net.chain.chain_id, 1, 0, None)
    nil_precommit = sign_vote(SIGNERS["org"], PRECOMMIT, net.chain.chain_id, 1, 0, None)
    assert effects == [
        Persist(Record(nil_prevote)),
        Broadcast(nil_prevote),
        ScheduleTimeout(Step.PREVOTE, 1, 0, 700),
        Persist(Record(nil_precommit)),
        Broadcast(nil_precommit),
        ScheduleTimeout(Step.PRECOMMIT, 1, 0, 300),
    ]
    assert (h.round, h.step) == (0, Step.PRECOMMIT)
    assert h.fired == {("prevotes", 0), ("precommits", 0)}  # each armed once per round
    h, effects = step(h, TimeoutFired(Step.PRECOMMIT, 1, 0, NOW))
    assert effects == [BuildBlock(1, 1), ScheduleTimeout(Step.PROPOSE, 1, 1, 1200)]
    late = assemble_block(net.chain, net.txs, "org", timestamp_ms=NOW).block
    h, effects = step(h, BlockBuilt(0, late, NOW))
    assert effects == [] and (1, "proposal") not in h.signed
    built = assemble_block(net.chain, net.txs, "org", timestamp_ms=NOW, round_=1).block
    h, effects = step(h, BlockBuilt(1, built, NOW))
    assert [type(e) for e in effects] == [
        Persist, Broadcast,  # the proposal
        Persist, Broadcast,  # the prevote
        ScheduleTimeout,
        Persist, Broadcast,  # the precommit
        Decide,
    ]  # fmt: skip
    assert effects[4] == ScheduleTimeout(Step.PREVOTE, 1, 1, 800)
    assert h.step == Step.DECIDED and h.decision is not None
    assert h.decision.block == built and h.decision.commit.round == 1
    assert h.fired == {("prevotes", 0), ("precommits", 0), ("prevotes", 1), ("polka", 1)}


def test_a_decided_height_stays_as_it_was_decided() -> None:
    net = Net.of(("org",))
    net.start()
    h = net.machines["org"]
    assert h.step == Step.DECIDED and h.decision == net.decided["org"].block
    for event in (Tick(NOW), TxsAvailable(NOW), TimeoutFired(Step.PRECOMMIT, 1, 0, NOW)):
        after, effects = step(h, event)
        assert effects == [] and after == h and after is not h
        assert after.decision == h.decision


# --- later rounds -----------------------------------------------------------------------


def started(name: str = "org") -> Height:
    h, _ = step(new_height(CHAIN, SIGNERS[name]), TxsAvailable(NOW))
    return h


P2 = proposal(2, B)  # by UAV2


@pytest.mark.parametrize(
    ("messages", "round_"),
    [
        ([P2], 0),
        ([P2, prevote("UAV2", 2, None)], 0),  # its proposal and its vote: one validator
        ([prevote("UAV2", 2, None), P2], 0),
        ([P2, prevote("USV1", 2, None)], 2),  # the proposer and another: f + 1
        ([prevote("USV1", 2, None), P2], 2),
        ([prevote("USV1", 2, None), prevote("UAV1", 3, None)], 0),  # not the same round
        ([prevote("USV1", 2, None), precommit("USV1", 2, None)], 0),
        ([prevote("USV1", 2, None), precommit("UAV1", 2, None)], 2),
    ],
)
def test_f_plus_one_distinct_validators_of_one_later_round_pull_a_validator_there(
    messages: list[Proposal | Vote], round_: int
) -> None:
    h = started()
    h, _ = drive(h, *(Received(m, NOW) for m in messages))
    assert h.round == round_


def test_pulled_into_a_later_round_a_validator_prevotes_its_proposal_at_once() -> None:
    h, effects = drive(started(), Received(P2, NOW), Received(prevote("USV1", 2, None), NOW))
    vote = prevote("org", 2, B)
    assert effects == [
        ScheduleTimeout(Step.PROPOSE, 1, 2, 2000),
        Persist(Record(vote)),
        Broadcast(vote),
    ]
    assert (h.round, h.step) == (2, Step.PREVOTE)
    h, effects = step(h, Received(prevote("UAV2", 2, None), NOW))
    assert effects == [ScheduleTimeout(Step.PREVOTE, 1, 2, 1500)]  # three prevotes of round 2


def test_validators_far_ahead_are_remembered_and_pull_it_to_their_lowest_common_round() -> None:
    """Votes more than MAX_ROUNDS_AHEAD rounds ahead are not kept, but their rounds are:
    USV1 in round 150 and UAV1 in 200 are two validators in round 150 or later, so the
    next event takes the validator to round 150 (once), not 200."""
    h = started()
    for vote in (prevote("USV1", 150, None), prevote("UAV1", 200, None)):
        h, effects = step(h, Received(vote, NOW))
        assert effects == [] and h.round == 0
    assert h.ahead == {"USV1": 150, "UAV1": 200} and h.votes == {}
    h, effects = step(h, Tick(NOW))
    assert (h.round, h.step) == (150, Step.PROPOSE)
    assert effects == [ScheduleTimeout(Step.PROPOSE, 1, 150, 1000 + 150 * 500)]
    h, effects = step(h, Tick(NOW))
    assert effects == [] and h.round == 150


def test_one_validator_far_ahead_pulls_nobody() -> None:
    h, _ = drive(started(), Received(prevote("USV1", 150, None), NOW), Tick(NOW))
    assert h.round == 0


# --- the lock rule in a later round -----------------------------------------------------

POL_B = tuple(prevote(n, 0, B) for n in ("USV1", "UAV1", "UAV2"))
POL_F = tuple(prevote(n, 0, FUTURE) for n in ("USV1", "UAV1", "UAV2"))


def locked_on_a_in_round_one() -> Height:
    """org restarted after precommitting A in round 1, then on to round 2."""
    log = [Record(proposal(1, A)), Record(prevote("org", 1, A)), Record(precommit("org", 1, A))]
    h = new_height(CHAIN, SIGNERS["org"], records=log)
    assert h.locked == (1, A_HASH)
    h, _ = step(h, TimeoutFired(Step.PRECOMMIT, 1, 1, NOW))
    assert (h.round, h.step) == (2, Step.PROPOSE)
    return h


def unlocked_in_round_two() -> Height:
    h, _ = drive(started(), *timeouts_through(2))
    assert (h.round, h.step, h.locked) == (2, Step.PROPOSE, None)
    return h


WAIT = "wait"
LOCK_CASES: dict[str, tuple[Callable[[], Height], Proposal, str | None]] = {
    "locked, its block again, fresh": (locked_on_a_in_round_one, proposal(2, A), A_HASH),
    "locked, another block, fresh": (locked_on_a_in_round_one, proposal(2, B), None),
    "locked, another block, polka older than the lock": (
        locked_on_a_in_round_one, proposal(2, B, 0, POL_B), None),
    "locked, another block, polka claimed but unseen": (
        locked_on_a_in_round_one, proposal(2, B, 0), WAIT),
    "unlocked, a block with its polka": (unlocked_in_round_two, proposal(2, B, 0, POL_B), B_HASH),
    "unlocked, a block from the future with its polka": (
        unlocked_in_round_two, proposal(2, FUTURE, 0, POL_F), None),
    "unlocked, polka claimed but unseen": (unlocked_in_round_two, proposal(2, B, 0), WAIT),
}  # fmt: skip


@pytest.mark.parametrize("case", sorted(LOCK_CASES))
def test_what_a_validator_prevotes_for_a_later_rounds_proposal(case: str) -> None:
    machine, p, expected = LOCK_CASES[case]
    h, effects = step(machine(), Received(p, NOW))
    if expected == WAIT:  # until the polka the proposal claims arrives, or the timeout
        assert (h.step, h.signed.get((2, PREVOTE)), effects) == (Step.PROPOSE, None, [])
        return
    vote = prevote("org", 2, None if expected is None else h.blocks[expected])
    assert h.step == Step.PREVOTE and h.signed[(2, PREVOTE)] == vote
    assert effects[:2] == [Persist(Record(vote)), Broadcast(vote)]


def test_a_claimed_polka_that_arrives_later_gets_the_prevote() -> None:
    h, _ = step(unlocked_in_round_two(), Received(proposal(2, B, 0), NOW))
    for vote in POL_B[:2]:
        h, effects = step(h, Received(vote, NOW))
        assert effects == [] and h.step == Step.PROPOSE
    h, effects = step(h, Received(POL_B[2], NOW))
    assert h.signed[(2, PREVOTE)] == prevote("org", 2, B)


def test_a_lock_moves_to_the_polka_of_a_later_round() -> None:
    """Locked on A in round 1, org prevotes nil for B in round 2; the three others'
    prevotes for B make a polka there: it locks on B and precommits it. In round 3 it
    proposes B with that proof of lock, and the polka of round 3 locks it again: every
    round's polka counts, not only the first one the machine sees."""
    h, _ = step(locked_on_a_in_round_one(), Received(proposal(2, B), NOW))
    assert h.signed[(2, PREVOTE)] == prevote("org", 2, None)
    h, _ = drive(h, *(Received(prevote(n, 2, B), NOW) for n in ("USV1", "UAV1", "UAV2")))
    assert h.locked == (2, B_HASH) and h.valid == (2, B_HASH)
    assert h.signed[(2, PRECOMMIT)] == precommit("org", 2, B)
    h, _ = step(h, TimeoutFired(Step.PRECOMMIT, 1, 2, NOW))  # org proposes round 3
    mine = h.signed[(3, "proposal")]
    assert isinstance(mine, Proposal) and mine.block == B and mine.valid_round == 2
    assert h.signed[(3, PREVOTE)] == prevote("org", 3, B)
    h, _ = drive(h, *(Received(prevote(n, 3, B), NOW) for n in ("USV1", "UAV1", "UAV2")))
    assert h.locked == (3, B_HASH) and h.signed[(3, PRECOMMIT)] == precommit("org", 3, B)


# --- proposing again what it is locked on -----------------------------------------------


@pytest.mark.parametrize("with_prevote", [True, False], ids=["full log", "log without its prevote"])
def test_a_restarted_locked_proposer_reproposes_its_block_with_the_prevotes_it_has(
    with_prevote: bool,
) -> None:
    """org precommitted A in round 1 and restarted; in round 3 it proposes A again with
    valid round 1 and, as proof of lock, the round-1 prevotes for A its log kept (its own
    only; none if the log lost it)."""
    own = prevote("org", 1, A)
    log = [Record(proposal(1, A)), Record(precommit("org", 1, A))]
    if with_prevote:
        log.insert(1, Record(own))
    h = new_height(CHAIN, SIGNERS["org"], records=log)
    h, effects = drive(h, TimeoutFired(Step.PRECOMMIT, 1, 1, NOW), *timeouts_through(3)[6:])
    assert h.round == 3
    mine = h.signed[(3, "proposal")]
    assert mine == sign_proposal(SIGNERS["org"], CID, 1, 3, 1, A, (own,) if with_prevote else ())
    assert effects[:3] == [Persist(Record(mine)), Broadcast(mine), ScheduleTimeout(Step.PROPOSE, 1, 3, 2500)]  # fmt: skip


def test_a_proposal_already_signed_for_a_round_is_sent_again_when_the_round_starts() -> None:
    """Never two proposals for one round: one signed for the next round (a state no
    restart produces today, new_height resuming the latest round it signed in) is what
    goes out when that round starts, instead of a request for a new block."""
    h, _ = drive(started(), *timeouts_through(3)[:-1])  # round 2, in its precommit step
    mine = sign_proposal(SIGNERS["org"], CID, 1, 3, -1, B)
    h.signed[(3, "proposal")] = mine
    h, effects = step(h, TimeoutFired(Step.PRECOMMIT, 1, 2, NOW))
    assert effects == [Broadcast(mine), ScheduleTimeout(Step.PROPOSE, 1, 3, 2500)]
    assert h.signed[(3, "proposal")] == mine


# --- its own messages, heard back after a lost vote log ---------------------------------


def test_its_own_earlier_proposal_heard_back_makes_a_new_one_a_second_proposal() -> None:
    """A proposer whose vote log was lost hears its earlier proposal from a peer: that one
    counts (it starts the height and gets the prevote); the one it then signs for the new
    block is refused by its own machine like anyone's second proposal."""
    earlier = proposal(0, B)
    h, effects = step(new_height(CHAIN, SIGNERS["USV1"]), Received(earlier, NOW))
    assert effects[:2] == [BuildBlock(1, 0), ScheduleTimeout(Step.PROPOSE, 1, 0, 1000)]
    assert h.signed[(0, PREVOTE)] == prevote("USV1", 0, B)
    other = block("other")
    h, effects = step(h, BlockBuilt(0, other, NOW))
    second = sign_proposal(SIGNERS["USV1"], CID, 1, 0, -1, other)
    assert effects == [
        Persist(Record(second)),
        Broadcast(second),
        Rejected("second proposal from USV1 for round 0"),
    ]
    assert h.proposals == {0: earlier}


def test_its_own_earlier_vote_heard_back_makes_a_new_one_evidence_against_itself() -> None:
    earlier = prevote("org", 0, B)
    h, _ = step(new_height(CHAIN, SIGNERS["org"]), Received(earlier, NOW))
    assert h.round == 0 and h.signed == {}
    h, effects = step(h, TimeoutFired(Step.PROPOSE, 1, 0, NOW))
    nil = prevote("org", 0, None)
    assert effects == [
        Persist(Record(nil)),
        Broadcast(nil),
        Misbehaviour(Evidence.of(earlier, nil)),
    ]
    assert h.votes[(0, PREVOTE)] == {"org": earlier}  # the first one counts
