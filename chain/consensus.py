"""Consensus on each block: Tendermint's round machine, pure.

The algorithm is the one of Buchman, Kwon and Milosevic, "The latest gossip on BFT
consensus" (2018). For each height the validators run rounds; in round r the proposer
``validators[(h + r) % n]`` proposes a block, every validator prevotes for it (or for
nil), and a validator that sees a quorum of prevotes for the block (a *polka*) locks on it
and precommits it. A quorum of precommits for a block decides it: those precommits are its
commit certificate. A validator locked on a block prevotes for nothing else until it sees
a polka for another block in a later round; this is what keeps two blocks from being
decided at one height, even when messages are lost or late and validators crash. Rounds
end on timeouts that grow linearly with the round, so a live quorum eventually waits long
enough; seeing ``f + 1`` validators in a later round makes a validator jump there.

The machine is a value and a function, driven like h11: ``step(height, event) ->
(height, effects)``. Nothing here reads a clock, draws a random number or does IO: time
arrives in events (``now_ms``), the shell builds blocks when asked (``BuildBlock`` ->
``BlockBuilt``), stores what the validator signed before it is sent (``Persist`` comes
before its ``Broadcast`` in the effects, and the shell writes the vote log first), sends,
arms timers, and adopts the decision (``Decide``). The validator's own proposal and votes
go through the same path as everyone else's (``_admit``).

Differences from the paper, each for a reason:
- A height starts (round 0) only when there is something to order (``TxsAvailable``) or
  another validator has started it (any of its messages for the height): no empty blocks
  while nothing happens (CometBFT's ``create_empty_blocks = false``).
- The validity of a proposed block is the chain's rules (``chain.rules.validate_block``),
  plus, for prevoting, a timestamp no further than ``MAX_DRIFT_MS`` ahead of this
  validator's clock.
- Restarted from its vote log (``new_height(records=...)``), a validator resumes in the
  latest round it signed in, locked on what it last precommitted, and never signs a second,
  different vote for a (round, type) it signed before.
- ``Tick`` re-sends what the validator signed in the current round, so that lost messages
  do not stall a round (the gossip of CometBFT's reactor, in its simplest form).
- Two different votes of one validator for one (round, type) are reported as evidence
  (``Misbehaviour``); the first one counts, the second is ignored.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any

from chain.crypto import Signer
from chain.encoding import JsonValue
from chain.exceptions import EncodingError, InvalidBlock, InvalidSignature
from chain.model import Block, ChainState, CommittedBlock
from chain.rules import validate_block, with_commit
from chain.validators import ValidatorSet
from chain.votes import (
    PRECOMMIT,
    PREVOTE,
    Evidence,
    Message,
    Proposal,
    Vote,
    make_commit,
    sign_proposal,
    sign_vote,
    verify_proposal,
    verify_vote,
)

MAX_DRIFT_MS = 30_000
MAX_ROUNDS_AHEAD = 100  # messages further ahead than this are dropped (bounded memory)


class Step(IntEnum):
    WAITING = 0  # the height has not started: nothing to order yet
    PROPOSE = 1
    PREVOTE = 2
    PRECOMMIT = 3
    DECIDED = 4


@dataclass(frozen=True, slots=True)
class Timeouts:
    """Timeouts in milliseconds, linear in the round: ``base + delta * round``."""

    propose_ms: int = 1000
    prevote_ms: int = 500
    precommit_ms: int = 500
    delta_ms: int = 500

    def of(self, step: Step, round_: int) -> int:
        base = {Step.PROPOSE: self.propose_ms, Step.PREVOTE: self.prevote_ms}.get(
            step, self.precommit_ms
        )
        return base + self.delta_ms * round_


# --- events --------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class TxsAvailable:
    """The mempool holds transactions for the next block."""

    now_ms: int


@dataclass(frozen=True, slots=True)
class Received:
    """A proposal or vote for this height, from the wire."""

    message: Message
    now_ms: int


@dataclass(frozen=True, slots=True)
class TimeoutFired:
    step: Step
    height: int
    round: int
    now_ms: int


@dataclass(frozen=True, slots=True)
class BlockBuilt:
    """The shell's answer to ``BuildBlock``: the block, and the state after it as the rules
    derived it while building (``chain.rules.assemble_block``), so that this validator does
    not check its own block again."""

    round: int
    block: Block
    now_ms: int
    state: ChainState | None = None


@dataclass(frozen=True, slots=True)
class Tick:
    """Time to re-send what this validator signed in the current round."""

    now_ms: int


Event = TxsAvailable | Received | TimeoutFired | BlockBuilt | Tick


# --- effects -------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class BuildBlock:
    height: int
    round: int


@dataclass(frozen=True, slots=True)
class Persist:
    """Write to the vote log before the matching ``Broadcast`` leaves."""

    record: Record


@dataclass(frozen=True, slots=True)
class Broadcast:
    message: Message


@dataclass(frozen=True, slots=True)
class ScheduleTimeout:
    step: Step
    height: int
    round: int
    delay_ms: int


@dataclass(frozen=True, slots=True)
class Decide:
    block: CommittedBlock
    state: ChainState  # the state after it, holding its certificate


@dataclass(frozen=True, slots=True)
class Misbehaviour:
    evidence: Evidence


@dataclass(frozen=True, slots=True)
class Rejected:
    reason: str


Effect = BuildBlock | Persist | Broadcast | ScheduleTimeout | Decide | Misbehaviour | Rejected


@dataclass(frozen=True, slots=True)
class Record:
    """What the vote log keeps: a message this validator signed."""

    message: Message

    def to_json(self) -> dict[str, JsonValue]:
        return {"signed": self.message.to_json()}

    @classmethod
    def from_json(cls, obj: object) -> Record:
        if not isinstance(obj, dict) or set(obj) != {"signed"}:
            raise EncodingError("a vote log record is {signed}")
        signed = obj["signed"]
        if isinstance(signed, dict) and "proposal" in signed:
            return cls(Proposal.from_json(signed))
        return cls(Vote.from_json(signed))


# --- the machine ---------------------------------------------------------------------


@dataclass(slots=True)
class Height:
    """The consensus state of one height. A ``Height`` returned by ``step`` is never
    changed afterwards (``step`` works on a copy), so it can be kept, compared, replayed."""

    chain: ChainState  # the state after the previous height: what the block builds on
    vset: ValidatorSet
    signer: Signer | None  # None: this node is not a validator of the height
    timeouts: Timeouts
    round: int = -1
    step: Step = Step.WAITING
    locked: tuple[int, str] | None = None  # (round, block hash)
    valid: tuple[int, str] | None = None
    proposals: dict[int, Proposal] = field(default_factory=dict)
    blocks: dict[str, Block] = field(default_factory=dict)
    checked: dict[str, ChainState | None] = field(default_factory=dict)
    votes: dict[tuple[int, str], dict[str, Vote]] = field(default_factory=dict)
    # Prevotes learned from a proof of lock that conflict with a vote already counted (an
    # equivocator's): they still count for the polka of their block.
    extra: dict[tuple[int, str], frozenset[str]] = field(default_factory=dict)
    fired: frozenset[tuple[str, int]] = frozenset()
    ahead: dict[str, int] = field(default_factory=dict)  # validator -> a round far ahead
    signed: dict[tuple[int, str], Message] = field(default_factory=dict)
    evidence: frozenset[tuple[str, int, str]] = frozenset()
    now_ms: int = 0
    decision: CommittedBlock | None = None

    @property
    def height(self) -> int:
        return self.chain.height + 1

    @property
    def me(self) -> str | None:
        return self.signer.name if self.signer is not None else None

    def copy(self) -> Height:
        return Height(
            self.chain,
            self.vset,
            self.signer,
            self.timeouts,
            self.round,
            self.step,
            self.locked,
            self.valid,
            dict(self.proposals),
            dict(self.blocks),
            dict(self.checked),
            dict(self.votes),  # the inner maps are copied when written (_add_vote)
            dict(self.extra),
            self.fired,
            dict(self.ahead),
            dict(self.signed),
            self.evidence,
            self.now_ms,
            self.decision,
        )


def new_height(
    chain: ChainState,
    signer: Signer | None,
    timeouts: Timeouts | None = None,
    records: Iterable[Record] = (),
) -> Height:
    """The machine for the height after ``chain``'s head; ``records`` are what this
    validator signed at that height before a restart (its vote log)."""
    vset = ValidatorSet.of(chain.members, chain.validators)
    if signer is not None and signer.name not in vset:
        signer = None
    h = Height(chain, vset, signer, timeouts or Timeouts())
    records = [
        r for r in records if r.message.height == h.height and r.message.chain_id == chain.chain_id
    ]
    if signer is None or not records:
        return h
    for record in records:
        msg = record.message
        if isinstance(msg, Proposal):
            # Its own, or the one it locked on (kept so it can propose it again).
            if msg.proposer == signer.name:
                h.signed[(msg.round, "proposal")] = msg
            h.proposals.setdefault(msg.round, msg)
            h.blocks[msg.block.block_hash] = msg.block
        else:
            if msg.validator == signer.name:
                h.signed[(msg.round, msg.type)] = msg
            _add_vote(h, msg)  # its own, or a prevote of the polka it locked on
    if not h.signed:
        return h
    h.round = max(r for r, _ in h.signed)
    types = {t for r, t in h.signed if r == h.round}
    h.step = (
        Step.PRECOMMIT if PRECOMMIT in types else Step.PREVOTE if PREVOTE in types else Step.PROPOSE
    )
    precommits = [
        m for (r, t), m in h.signed.items() if t == PRECOMMIT and isinstance(m, Vote) and m.block
    ]
    if precommits:
        # Its last precommit for a block is its lock: safety rests on keeping it, so it
        # holds even if the block itself was not kept.
        last = max(precommits, key=lambda v: v.round)
        if last.block is not None:
            h.locked = (last.round, last.block)
            if last.block in h.blocks:
                h.valid = h.locked
    return h


def resume(h: Height, now_ms: int) -> tuple[Height, list[Effect]]:
    """After a restart: send again what was signed in the current round and arm the timer
    of the current step, so the round can end."""
    if h.step == Step.WAITING or h.signer is None:
        return h, []
    w = h.copy()
    w.now_ms = now_ms
    effects: list[Effect] = _resend(w)
    effects.append(ScheduleTimeout(w.step, w.height, w.round, w.timeouts.of(w.step, w.round)))
    _advance(w, effects)
    return w, effects


def _resend(w: Height) -> list[Effect]:
    """What this validator signed in the current round and the one before: a peer still in
    the previous round may need our precommit of it to end that round (2f + 1 precommits
    arm its timeout), and one validator ahead of it is not enough to pull it along."""
    return [Broadcast(m) for (r, _), m in sorted(w.signed.items()) if r >= w.round - 1]


def step(h: Height, event: Event) -> tuple[Height, list[Effect]]:
    """The machine's one entry point: the height after ``event``, and what to do."""
    w = h.copy()
    w.now_ms = max(w.now_ms, event.now_ms)
    effects: list[Effect] = []
    if w.step == Step.DECIDED:
        return w, effects
    if isinstance(event, TxsAvailable):
        if w.step == Step.WAITING:
            _start_round(w, 0, effects)
    elif isinstance(event, Received):
        if not _admit(w, event.message, effects):
            return w, effects
        if w.step == Step.WAITING:
            _start_round(w, 0, effects)
    elif isinstance(event, TimeoutFired):
        _on_timeout(w, event, effects)
    elif isinstance(event, BlockBuilt):
        _on_block_built(w, event, effects)
    elif isinstance(event, Tick):
        effects.extend(_resend(w))
    _advance(w, effects)
    return w, effects


# --- admission: the same for everyone's messages and our own ---------------------------


def _admit(w: Height, msg: Message, effects: list[Effect]) -> bool:
    """Keep a proposal or vote for this height if it is signed by whom it must be; True
    when it is new."""
    if msg.chain_id != w.chain.chain_id or msg.height != w.height:
        effects.append(Rejected(f"message for {msg.chain_id}@{msg.height}, not this height"))
        return False
    if msg.round > max(w.round, 0) + MAX_ROUNDS_AHEAD:
        # Not kept (memory stays bounded), but its round is: f + 1 validators that far
        # ahead pull this one there, where their re-sent votes then count.
        signer = msg.proposer if isinstance(msg, Proposal) else msg.validator
        key = w.vset.keys.get(signer)
        try:
            if key is None:
                raise InvalidSignature(signer)
            verify_proposal(msg, key) if isinstance(msg, Proposal) else verify_vote(msg, key)
        except InvalidSignature:
            effects.append(Rejected(f"round {msg.round} too far ahead, and not signed"))
            return False
        w.ahead[signer] = max(w.ahead.get(signer, 0), msg.round)
        return False
    if isinstance(msg, Proposal):
        return _admit_proposal(w, msg, effects)
    return _admit_vote(w, msg, effects)


def _admit_proposal(w: Height, p: Proposal, effects: list[Effect]) -> bool:
    expected = w.vset.proposer(w.height, p.round)
    if p.proposer != expected:
        effects.append(Rejected(f"{p.proposer} is not the proposer of round {p.round}"))
        return False
    try:
        verify_proposal(p, w.vset.keys[expected])
    except InvalidSignature:
        effects.append(Rejected(f"proposal of round {p.round} not signed by {expected}"))
        return False
    if p.block.header.round > p.round:
        effects.append(Rejected("a proposal's block cannot come from a later round"))
        return False
    known = w.proposals.get(p.round)
    if known is not None:
        if known.block.block_hash != p.block.block_hash:
            effects.append(Rejected(f"second proposal from {p.proposer} for round {p.round}"))
        return False
    for v in p.pol:
        key = w.vset.keys.get(v.validator)
        try:
            if key is None:
                raise InvalidSignature(f"{v.validator} is not a validator")
            verify_vote(v, key)
        except InvalidSignature:
            effects.append(Rejected(f"proposal of round {p.round} with a forged proof of lock"))
            return False
    w.proposals[p.round] = p
    w.blocks[p.block.block_hash] = p.block
    for v in p.pol:
        known_vote = w.votes.get((v.round, PREVOTE), {}).get(v.validator)
        if known_vote is None:
            _add_vote(w, v)
        elif known_vote.block != v.block:
            slot = (v.validator, v.round, PREVOTE)
            if slot not in w.evidence:
                w.evidence = w.evidence | {slot}
                effects.append(Misbehaviour(Evidence.of(known_vote, v)))
            polka = (v.round, p.block.block_hash)
            w.extra[polka] = w.extra.get(polka, frozenset()) | {v.validator}
    return True


def _admit_vote(w: Height, v: Vote, effects: list[Effect]) -> bool:
    key = w.vset.keys.get(v.validator)
    if key is None:
        effects.append(Rejected(f"vote from {v.validator}, not a validator"))
        return False
    try:
        verify_vote(v, key)
    except InvalidSignature:
        effects.append(Rejected(f"vote not signed by {v.validator}"))
        return False
    known = w.votes.get((v.round, v.type), {}).get(v.validator)
    if known is not None:
        slot = (v.validator, v.round, v.type)
        if known.block != v.block and slot not in w.evidence:
            w.evidence = w.evidence | {slot}
            effects.append(Misbehaviour(Evidence.of(known, v)))
        return False
    _add_vote(w, v)
    return True


def _add_vote(w: Height, v: Vote) -> None:
    key = (v.round, v.type)
    inner = dict(w.votes.get(key, {}))
    inner[v.validator] = v
    w.votes[key] = inner


# --- the rules of the paper ------------------------------------------------------------


def _start_round(w: Height, round_: int, effects: list[Effect]) -> None:
    w.round = round_
    w.step = Step.PROPOSE
    if w.signer is not None and w.vset.proposer(w.height, round_) == w.me:
        old = w.signed.get((round_, "proposal"))
        if isinstance(old, Proposal):
            effects.append(Broadcast(old))  # signed before a restart: the same again
        elif w.valid is not None and w.valid[1] in w.blocks:
            _propose(w, w.blocks[w.valid[1]], w.valid[0], effects)
        else:
            effects.append(BuildBlock(w.height, round_))
    effects.append(
        ScheduleTimeout(Step.PROPOSE, w.height, round_, w.timeouts.of(Step.PROPOSE, round_))
    )


def _on_block_built(w: Height, event: BlockBuilt, effects: list[Effect]) -> None:
    if w.signer is None or event.round != w.round or (w.round, "proposal") in w.signed:
        return
    if w.vset.proposer(w.height, w.round) != w.me:
        return
    if event.state is not None:
        w.checked.setdefault(event.block.block_hash, event.state)
    _propose(w, event.block, -1, effects)


def _propose(w: Height, block: Block, valid_round: int, effects: list[Effect]) -> None:
    if w.signer is None:
        return
    pol: tuple[Vote, ...] = ()
    if valid_round >= 0:
        prevotes = w.votes.get((valid_round, PREVOTE), {})
        pol = tuple(v for _, v in sorted(prevotes.items()) if v.block == block.block_hash)
    p = sign_proposal(w.signer, w.chain.chain_id, w.height, w.round, valid_round, block, pol)
    w.signed[(w.round, "proposal")] = p
    effects.append(Persist(Record(p)))
    effects.append(Broadcast(p))
    _admit(w, p, effects)


def _vote(w: Height, type_: str, block: str | None, effects: list[Effect]) -> None:
    """Sign and send our vote for (current round, ``type_``), unless we signed one
    before (then that one, whatever it was: never two)."""
    if w.signer is None:
        return
    old = w.signed.get((w.round, type_))
    if isinstance(old, Vote):
        effects.append(Broadcast(old))
        return
    v = sign_vote(w.signer, type_, w.chain.chain_id, w.height, w.round, block)
    w.signed[(w.round, type_)] = v
    locks_on = w.proposals.get(w.round) if type_ == PRECOMMIT and block is not None else None
    if locks_on is not None and locks_on.block.block_hash == block:
        # What it locks on is kept with the vote: the block (to propose it again) and the
        # polka (its proof of lock, for whoever it proposes it to, after a restart too).
        if locks_on.proposer != w.me:
            effects.append(Persist(Record(locks_on)))
        polka = w.votes.get((w.round, PREVOTE), {})
        for voter, prevote in sorted(polka.items()):
            if voter != w.me and prevote.block == block:
                effects.append(Persist(Record(prevote)))
    effects.append(Persist(Record(v)))
    effects.append(Broadcast(v))
    _admit(w, v, effects)


def _on_timeout(w: Height, t: TimeoutFired, effects: list[Effect]) -> None:
    if t.height != w.height or t.round != w.round:
        return
    if t.step == Step.PROPOSE and w.step == Step.PROPOSE:
        w.step = Step.PREVOTE
        _vote(w, PREVOTE, None, effects)
    elif t.step == Step.PREVOTE and w.step == Step.PREVOTE:
        w.step = Step.PRECOMMIT
        _vote(w, PRECOMMIT, None, effects)
    elif t.step == Step.PRECOMMIT:
        _start_round(w, w.round + 1, effects)


def _count_all(w: Height, round_: int, type_: str) -> int:
    return len(w.votes.get((round_, type_), {}))


def _count_for(w: Height, round_: int, type_: str, block: str | None) -> int:
    counted = sum(1 for v in w.votes.get((round_, type_), {}).values() if v.block == block)
    if type_ == PREVOTE and block is not None:
        counted += len(w.extra.get((round_, block), frozenset()))
    return counted


def _valid(w: Height, block: Block) -> ChainState | None:
    """The state after ``block`` if the chain's rules accept it (cached)."""
    h = block.block_hash
    if h not in w.checked:
        try:
            w.checked[h] = validate_block(w.chain, block)
        except InvalidBlock:
            w.checked[h] = None
    return w.checked[h]


def _acceptable(w: Height, block: Block) -> bool:
    """What a validator checks before it prevotes a block: valid, and not from the future."""
    return _valid(w, block) is not None and block.header.timestamp_ms <= w.now_ms + MAX_DRIFT_MS


def may_prevote(locked: tuple[int, str] | None, block: str, valid_round: int) -> bool:
    """The lock rule: a locked validator prevotes only its locked block, unless the
    proposal shows a polka for another block from the lock's round or later (then the lock
    is stale: a quorum has moved on; Tendermint's ``lockedRound <= vr``)."""
    if locked is None:
        return True
    return locked[1] == block or locked[0] <= valid_round


def _fire(w: Height, name: str, round_: int) -> bool:
    """True the first time (name, round) is asked for ("for the first time" in the paper)."""
    if (name, round_) in w.fired:
        return False
    w.fired = w.fired | {(name, round_)}
    return True


def _advance(w: Height, effects: list[Effect]) -> None:
    """Apply the paper's upon-rules until none applies."""
    q = w.vset.quorum
    for _ in range(10_000):  # bounded: every pass either changes the state or stops
        if w.step == Step.DECIDED or w.step == Step.WAITING:
            return
        r = w.round
        # Line 49: a block with a quorum of precommits in any round is decided (the block
        # known by its hash, from whichever proposal brought it).
        decided = _certified(w)
        if decided is not None:
            _decide(w, decided[0], w.blocks[decided[1]], effects)
            return
        # Line 55: f + 1 validators in a later round: go there.
        later = _later_round(w)
        if later is not None:
            _start_round(w, later, effects)
            continue
        p = w.proposals.get(r)
        if w.step == Step.PROPOSE and p is not None:
            b = p.block.block_hash
            if p.valid_round == -1:  # line 22
                ok = _acceptable(w, p.block) and may_prevote(w.locked, b, -1)
            elif w.locked is not None and w.locked[1] == b:
                ok = _acceptable(w, p.block)  # its own lock: prevoting it needs no proof
            elif _count_for(w, p.valid_round, PREVOTE, b) >= q:  # line 28
                ok = _acceptable(w, p.block) and may_prevote(w.locked, b, p.valid_round)
            else:
                ok = None  # wait for the polka the proposal claims, or the timeout
            if ok is not None:
                w.step = Step.PREVOTE
                _vote(w, PREVOTE, b if ok else None, effects)
                continue
        # Line 34: a quorum of prevotes of any kind: arm the prevote timeout.
        if w.step == Step.PREVOTE and _count_all(w, r, PREVOTE) >= q and _fire(w, "prevotes", r):
            effects.append(
                ScheduleTimeout(Step.PREVOTE, w.height, r, w.timeouts.of(Step.PREVOTE, r))
            )
            continue
        # Line 36: a polka for the proposal: lock and precommit it.
        if (
            p is not None
            and w.step >= Step.PREVOTE
            and _count_for(w, r, PREVOTE, p.block.block_hash) >= q
            and _valid(w, p.block) is not None
            and _fire(w, "polka", r)
        ):
            b = p.block.block_hash
            if w.step == Step.PREVOTE:
                w.locked = (r, b)
                w.step = Step.PRECOMMIT
                _vote(w, PRECOMMIT, b, effects)
            w.valid = (r, b)
            continue
        # Line 44: a polka for nil: precommit nil.
        if w.step == Step.PREVOTE and _count_for(w, r, PREVOTE, None) >= q:
            w.step = Step.PRECOMMIT
            _vote(w, PRECOMMIT, None, effects)
            continue
        # Line 47: a quorum of precommits of any kind: arm the precommit timeout.
        if _count_all(w, r, PRECOMMIT) >= q and _fire(w, "precommits", r):
            effects.append(
                ScheduleTimeout(Step.PRECOMMIT, w.height, r, w.timeouts.of(Step.PRECOMMIT, r))
            )
            continue
        return


def _certified(w: Height) -> tuple[int, str] | None:
    q = w.vset.quorum
    for (rnd, type_), votes in sorted(w.votes.items()):
        if type_ != PRECOMMIT or len(votes) < q:
            continue
        tally: dict[str, int] = {}
        for v in votes.values():
            if v.block is not None:
                tally[v.block] = tally.get(v.block, 0) + 1
        for block, n in sorted(tally.items()):
            if n >= q and block in w.blocks and _valid(w, w.blocks[block]) is not None:
                return rnd, block
    return None


def _later_round(w: Height) -> int | None:
    seen: dict[int, set[str]] = {}
    for (rnd, _), votes in w.votes.items():
        if rnd > w.round:
            seen.setdefault(rnd, set()).update(votes)
    for rnd, p in w.proposals.items():
        if rnd > w.round:
            seen.setdefault(rnd, set()).add(p.proposer)
    for rnd in {r for r in w.ahead.values() if r > w.round}:
        seen.setdefault(rnd, set()).update(v for v, r in w.ahead.items() if r >= rnd)
    ready = [rnd for rnd, who in seen.items() if len(who) >= w.vset.skip]
    return max(ready) if ready else None


def _decide(w: Height, round_: int, block: Block, effects: list[Effect]) -> None:
    precommits = [v for v in w.votes[(round_, PRECOMMIT)].values() if v.block == block.block_hash]
    commit = make_commit(sorted(precommits, key=lambda v: v.validator))
    after = _valid(w, block)
    if after is None:  # the caller checked: a decided block is valid
        return
    w.decision = CommittedBlock(block, commit)
    w.step = Step.DECIDED
    effects.append(Decide(w.decision, with_commit(after, commit)))


def describe(h: Height) -> dict[str, Any]:
    """The machine's state for operators (``GET /chains/{id}`` shows it)."""
    votes: Mapping[tuple[int, str], Mapping[str, Vote]] = h.votes
    return {
        "height": h.height,
        "round": h.round,
        "step": h.step.name.lower(),
        "locked": None if h.locked is None else {"round": h.locked[0], "block": h.locked[1]},
        "prevotes": len(votes.get((h.round, PREVOTE), {})),
        "precommits": len(votes.get((h.round, PRECOMMIT), {})),
        "proposer": h.vset.proposer(h.height, max(h.round, 0)),
    }
