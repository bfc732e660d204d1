"""Admission in the consensus machine: which proposals and votes a height keeps, which it
only notes (a round too far ahead), which it ignores (already held), and what it reports
(a double vote, once per slot, whether seen directly or inside a proof of lock).

Every test drives ``step`` with hand-made messages from the named validators; the
machine under test is ``org``'s, of a four-validator height (quorum 3, round skip 2).
"""

from __future__ import annotations

from dataclasses import replace

import pytest

from chain.consensus import (
    MAX_ROUNDS_AHEAD,
    Decide,
    Effect,
    Height,
    Misbehaviour,
    Received,
    Rejected,
    Step,
    Tick,
    TimeoutFired,
    TxsAvailable,
    new_height,
    step,
)
from chain.memory import actor
from chain.model import Block
from chain.rules import assemble_block
from chain.votes import PRECOMMIT, PREVOTE, Evidence, Message, Proposal, Vote, sign_proposal
from chain.votes import sign_vote as _sign_vote
from tests.test_consensus import NAMES, NOW, SIGNERS, chain_of, note

CHAIN = chain_of(NAMES)
CHAIN_ID = CHAIN.chain_id
ME = "org"


def fresh() -> Height:
    """``org``'s machine for height 1, not started."""
    return new_height(CHAIN, SIGNERS[ME])


def vote(name: str, round_: int, block: str | None, type_: str = PREVOTE) -> Vote:
    return _sign_vote(SIGNERS[name], type_, CHAIN_ID, 1, round_, block)


def block_of(text: str, round_: int = 0) -> Block:
    proposer = fresh().vset.proposer(1, round_)
    txs = note(CHAIN, text)
    return assemble_block(CHAIN, txs, proposer, timestamp_ms=NOW, round_=round_).block


def proposal(
    round_: int, block: Block, valid_round: int = -1, pol: tuple[Vote, ...] = ()
) -> Proposal:
    proposer = SIGNERS[fresh().vset.proposer(1, round_)]
    return sign_proposal(proposer, CHAIN_ID, 1, round_, valid_round, block, pol)


def feed(h: Height, *messages: Message) -> tuple[Height, list[Effect]]:
    """Deliver ``messages`` in order; the effects of them all."""
    out: list[Effect] = []
    for m in messages:
        h, effects = step(h, Received(m, NOW))
        out.extend(effects)
    return h, out


def in_round(round_: int) -> Height:
    """``org``'s machine in ``round_``, step propose, having seen nothing (every earlier
    round ended on its timeouts)."""
    h, _ = step(fresh(), TxsAvailable(NOW))
    for r in range(round_):
        for kind in (Step.PROPOSE, Step.PREVOTE, Step.PRECOMMIT):
            h, _ = step(h, TimeoutFired(kind, 1, r, NOW))
    assert (h.round, h.step) == (round_, Step.PROPOSE)
    return h


def reports(effects: list[Effect]) -> list[Evidence]:
    return [e.evidence for e in effects if isinstance(e, Misbehaviour)]


# --- how far ahead a message may be ---------------------------------------------------


@pytest.mark.parametrize(
    ("round_", "ahead", "kept"),
    [
        (-1, MAX_ROUNDS_AHEAD, True),  # not started: counted from round 0
        (-1, MAX_ROUNDS_AHEAD + 1, False),
        (0, MAX_ROUNDS_AHEAD, True),
        (0, MAX_ROUNDS_AHEAD + 1, False),
        (2, 2 + MAX_ROUNDS_AHEAD, True),
        (2, 2 + MAX_ROUNDS_AHEAD + 1, False),
    ],
)
def test_a_message_up_to_max_rounds_ahead_is_kept_and_one_further_only_noted(
    round_: int, ahead: int, kept: bool
) -> None:
    h = fresh() if round_ < 0 else in_round(round_)
    v = vote("USV1", ahead, None)
    after, effects = step(h, Received(v, NOW))
    assert not [e for e in effects if isinstance(e, Rejected)]
    if kept:
        assert after.votes[(ahead, PREVOTE)] == {"USV1": v}
        assert after.ahead == {}
    else:
        assert (ahead, PREVOTE) not in after.votes
        assert after.ahead == {"USV1": ahead}


FAR = 150  # beyond MAX_ROUNDS_AHEAD of rounds 0 and -1


@pytest.mark.parametrize("kind", ["proposal", "prevote", "precommit"])
def test_a_signed_message_too_far_ahead_is_noted_without_a_word_and_changes_nothing_else(
    kind: str,
) -> None:
    """Not kept, not refused: its round is remembered for its signer, nothing more (the
    height does not even start)."""
    h = fresh()
    msg: Message
    if kind == "proposal":
        msg = sign_proposal(SIGNERS["USV1"], CHAIN_ID, 1, FAR, -1, block_of("far"))
    else:
        msg = vote("USV1", FAR, None, PREVOTE if kind == "prevote" else PRECOMMIT)
    after, effects = step(h, Received(msg, NOW))
    assert effects == []
    assert after.ahead == {"USV1": FAR}
    assert (after.step, after.round) == (Step.WAITING, -1)
    assert (after.votes, after.proposals, after.blocks) == ({}, {}, {})


def test_a_message_too_far_ahead_from_a_stranger_or_forged_is_refused() -> None:
    mallory = actor("mallory")
    block = block_of("far")
    forged_vote = replace(_sign_vote(mallory, PREVOTE, CHAIN_ID, 1, FAR, None), validator="USV1")
    forged_proposal = replace(sign_proposal(mallory, CHAIN_ID, 1, FAR, -1, block), proposer="USV1")
    strangers: list[Message] = [
        _sign_vote(mallory, PREVOTE, CHAIN_ID, 1, FAR, None),
        sign_proposal(mallory, CHAIN_ID, 1, FAR, -1, block),
    ]
    for msg in [forged_vote, forged_proposal, *strangers]:  # signed by someone else
        after, effects = step(fresh(), Received(msg, NOW))
        assert effects == [Rejected(f"round {FAR} too far ahead, and not signed")], msg
        assert after.ahead == {}


def test_f_plus_one_validators_far_ahead_pull_it_to_the_highest_round_they_share() -> None:
    """Each validator is noted at the highest far round it signed in, whatever the order
    its messages came in; f + 1 of them at round r or later take the machine to r at its
    next event (a tick here)."""
    h = in_round(0)
    h, effects = feed(h, vote("USV1", 200, None), vote("USV1", 150, None), vote("UAV1", 200, None))
    assert effects == [] and h.round == 0
    assert h.ahead == {"USV1": 200, "UAV1": 200}
    h, _ = step(h, Tick(NOW))
    assert (h.round, h.step) == (200, Step.PROPOSE)


def test_one_validator_far_ahead_pulls_nobody() -> None:
    h = in_round(0)
    h, _ = feed(h, vote("USV1", 300, None), vote("USV1", 200, None))
    assert h.ahead == {"USV1": 300}
    h, _ = step(h, Tick(NOW))
    assert h.round == 0


# --- what it holds already ------------------------------------------------------------


def test_a_message_it_holds_already_is_ignored_and_does_not_move_the_machine() -> None:
    """A repeated proposal or vote, or a second proposal for the round, is not news: the
    machine does not even apply its rules again (here, the pull of two validators noted
    far ahead waits for the next tick)."""
    block = block_of("a")
    first = proposal(0, block)
    prevote = vote("USV1", 0, block.block_hash)
    h, _ = feed(in_round(0), first, prevote)
    h, _ = feed(h, vote("USV1", FAR, None), vote("UAV1", FAR, None))
    assert h.round == 0
    second = proposal(0, block_of("b"))
    repeats: list[tuple[Message, list[Effect]]] = [
        (first, []),
        (prevote, []),
        (second, [Rejected(f"second proposal from {first.proposer} for round 0")]),
    ]
    for again, expected in repeats:
        after, effects = step(h, Received(again, NOW))
        assert effects == expected, again
        assert (after.round, after.step, after.votes, after.proposals) == (
            h.round,
            h.step,
            h.votes,
            h.proposals,
        )
    after, _ = step(h, Tick(NOW))
    assert after.round == FAR


# --- double votes ---------------------------------------------------------------------

A = block_of("a").block_hash
B = block_of("b").block_hash


DOUBLE_VOTES: dict[str, tuple[list[Vote], list[tuple[Vote, Vote]]]] = {
    "the same vote twice": ([vote("UAV2", 0, A), vote("UAV2", 0, A)], []),
    "two votes": ([vote("UAV2", 0, A), vote("UAV2", 0, None)], [(vote("UAV2", 0, A), vote("UAV2", 0, None))]),
    "three votes: one report": (
        [vote("UAV2", 0, A), vote("UAV2", 0, B), vote("UAV2", 0, None), vote("UAV2", 0, B)],
        [(vote("UAV2", 0, A), vote("UAV2", 0, B))],
    ),
    "two equivocators: two reports": (
        [vote("UAV2", 0, A), vote("USV1", 0, A), vote("UAV2", 0, B), vote("USV1", 0, None)],
        [(vote("UAV2", 0, A), vote("UAV2", 0, B)), (vote("USV1", 0, A), vote("USV1", 0, None))],
    ),
    "another slot: another report": (
        [vote("UAV2", 0, A), vote("UAV2", 0, B), vote("UAV2", 0, A, PRECOMMIT),
         vote("UAV2", 0, B, PRECOMMIT), vote("UAV2", 1, A), vote("UAV2", 1, B)],
        [(vote("UAV2", 0, A), vote("UAV2", 0, B)),
         (vote("UAV2", 0, A, PRECOMMIT), vote("UAV2", 0, B, PRECOMMIT)),
         (vote("UAV2", 1, A), vote("UAV2", 1, B))],
    ),
}  # fmt: skip


@pytest.mark.parametrize("case", list(DOUBLE_VOTES))
def test_a_double_vote_is_reported_once_per_slot_and_the_first_vote_counts(case: str) -> None:
    sent, expected = DOUBLE_VOTES[case]
    h, effects = feed(in_round(0), *sent)
    assert reports(effects) == [Evidence.of(a, b) for a, b in expected]
    for v in sent:
        first = next(
            u for u in sent if (u.validator, u.round, u.type) == (v.validator, v.round, v.type)
        )
        assert h.votes[(v.round, v.type)][v.validator] == first


def _equivocators_then_a_proof_of_lock() -> tuple[Height, list[Effect], Block]:
    """``org`` sees USV1 and UAV2 prevote A in round 0, and ends the round on timeouts.
    Round 1's proposal brings block B with valid round 0 and a proof of lock: round-0
    prevotes for B from the three others (USV1's and UAV2's a second vote each)."""
    h = in_round(0)
    p1 = h.vset.proposer(1, 1)
    others = tuple(n for n in NAMES if n != ME)
    assert p1 in others
    h, _ = feed(h, vote("USV1", 0, A), vote("UAV2", 0, A))
    for kind in (Step.PROPOSE, Step.PREVOTE, Step.PRECOMMIT):
        h, _ = step(h, TimeoutFired(kind, 1, 0, NOW))
    assert (h.round, h.locked) == (1, None)
    block = block_of("b")
    assert block.block_hash == B
    pol = tuple(vote(n, 0, B) for n in others)
    return (*feed(h, proposal(1, block, 0, pol)), block)


def test_equivocators_in_a_proof_of_lock_are_reported_and_still_make_its_polka() -> None:
    h, effects, block = _equivocators_then_a_proof_of_lock()
    assert reports(effects) == [
        Evidence.of(vote("USV1", 0, A), vote("USV1", 0, B)),
        Evidence.of(vote("UAV2", 0, A), vote("UAV2", 0, B)),
    ]
    assert h.votes[(0, PREVOTE)]["USV1"] == vote("USV1", 0, A)  # the first one counts
    assert h.extra == {(0, B): frozenset({"USV1", "UAV2"})}
    prevote = h.signed[(1, PREVOTE)]  # 1 counted + 2 from the proof: a polka for B
    assert isinstance(prevote, Vote) and prevote.block == block.block_hash


def test_a_double_vote_seen_in_a_proof_of_lock_is_not_reported_again_when_it_arrives() -> None:
    h, _, _ = _equivocators_then_a_proof_of_lock()
    h, effects = feed(h, vote("UAV2", 0, B), vote("USV1", 0, B), vote("UAV2", 0, None))
    assert reports(effects) == []


def test_a_double_vote_reported_already_is_not_reported_again_from_a_proof_of_lock() -> None:
    h = in_round(0)
    h, effects = feed(h, vote("UAV2", 0, A), vote("UAV2", 0, B))
    assert len(reports(effects)) == 1
    for kind in (Step.PROPOSE, Step.PREVOTE, Step.PRECOMMIT):
        h, _ = step(h, TimeoutFired(kind, 1, 0, NOW))
    others = tuple(n for n in NAMES if n != ME)
    pol = tuple(vote(n, 0, B) for n in others)
    h, effects = feed(h, proposal(1, block_of("b"), 0, pol))
    assert reports(effects) == []
    assert h.extra == {(0, B): frozenset({"UAV2"})}  # yet its B prevote counts for B's polka


# --- what decides ---------------------------------------------------------------------


@pytest.mark.parametrize(
    ("blocks", "decides"),
    [
        (("b", "b", "b"), True),
        (("b", "b", None), False),  # a quorum of precommits, but not for one block
        (("b", None, None), False),
        (("b", "b"), False),
    ],
)
def test_a_block_is_decided_by_a_quorum_of_precommits_for_it_and_nothing_less(
    blocks: tuple[str | None, ...], decides: bool
) -> None:
    block = block_of("b")
    h, _ = feed(in_round(0), proposal(0, block))
    voters = [n for n in NAMES if n != ME]
    precommits = [
        vote(n, 0, None if b is None else block.block_hash, PRECOMMIT)
        for n, b in zip(voters, blocks, strict=False)
    ]
    h, effects = feed(h, *precommits)
    decided = [e for e in effects if isinstance(e, Decide)]
    assert (h.step == Step.DECIDED) == decides
    if decides:
        (d,) = decided
        assert d.block.block == block
        assert set(d.block.commit.signatures) == set(voters)
    else:
        assert decided == [] and h.decision is None
