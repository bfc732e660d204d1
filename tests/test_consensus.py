"""The consensus machine, pure: several validators in one test, messages handed over by
hand (so a test decides what is lost, late or reordered), timeouts fired on purpose."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field, replace

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from chain.consensus import (
    BlockBuilt,
    Broadcast,
    BuildBlock,
    Decide,
    Effect,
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
    TxsAvailable,
    describe,
    may_prevote,
    new_height,
    resume,
    step,
)
from chain.exceptions import EncodingError, InvalidTransaction
from chain.memory import actor
from chain.model import ChainState, Member
from chain.rules import (
    apply_block,
    apply_tx,
    assemble_block,
    genesis_state,
    get_proposer,
    make_genesis,
    sign_tx,
    validate_block,
)
from chain.votes import (
    PRECOMMIT,
    PREVOTE,
    Evidence,
    Message,
    Proposal,
    Vote,
    check_evidence,
    sign_proposal,
    sign_vote,
)
from tests.scenario import ORG, UAV1, UAV2, USV1, case_study

NAMES = ("org", "USV1", "UAV1", "UAV2")
SIGNERS = {n: actor(n) for n in NAMES}
NOW = 10_000


def chain_of(validators: tuple[str, ...]) -> ChainState:
    robots = tuple(Member(n, SIGNERS[n].public_key, "robot") for n in validators if n != "org")
    genesis = make_genesis(
        SIGNERS["org"], "c", created_ms=1_000, nonce="00", validators=validators, members=robots
    )
    return genesis_state(genesis)


def note(state: ChainState, text: str = "hello") -> list:
    return [sign_tx(SIGNERS["org"], state.chain_id, 1, {"kind": "note", "data": text})]


@dataclass
class Net:
    """Validators of one height; ``broadcasts`` wait in ``inbox`` until delivered."""

    chain: ChainState
    names: tuple[str, ...]
    machines: dict[str, Height] = field(default_factory=dict)
    inbox: list[tuple[str, Message]] = field(default_factory=list)  # (to, message)
    decided: dict[str, Decide] = field(default_factory=dict)
    timers: list[tuple[str, ScheduleTimeout]] = field(default_factory=list)
    persisted: dict[str, list[Record]] = field(default_factory=dict)
    effects: dict[str, list[Effect]] = field(default_factory=dict)
    txs: list = field(default_factory=list)

    @classmethod
    def of(cls, names: tuple[str, ...], validators: tuple[str, ...] | None = None) -> Net:
        chain = chain_of(validators or names)
        net = cls(chain, names)
        net.txs = note(chain)
        for n in names:
            net.machines[n] = new_height(chain, SIGNERS[n])
        return net

    def feed(self, name: str, event: object) -> None:
        out, effects = step(self.machines[name], event)  # type: ignore[arg-type]
        self.machines[name] = out
        self.run(name, effects)

    def run(self, name: str, effects: Iterable[Effect]) -> None:
        for effect in effects:
            self.effects.setdefault(name, []).append(effect)
            if isinstance(effect, Persist):
                self.persisted.setdefault(name, []).append(effect.record)
            elif isinstance(effect, Broadcast):
                signed = effect.message
                assert any(r.message == signed for r in self.persisted.get(name, [])), (
                    "a message left before it was persisted"
                )
                self.inbox.extend((to, signed) for to in self.names if to != name)
            elif isinstance(effect, BuildBlock):
                made = assemble_block(
                    self.chain, self.txs, name, timestamp_ms=NOW, round_=effect.round
                )
                self.feed(name, BlockBuilt(effect.round, made.block, NOW, made.state))
            elif isinstance(effect, Decide):
                self.decided[name] = effect
            elif isinstance(effect, ScheduleTimeout):
                self.timers.append((name, effect))

    def deliver(self, keep: object = None) -> int:
        """Deliver everything waiting (and what it causes) unless ``keep(to, msg)`` holds
        it back (dropped)."""
        count = 0
        while self.inbox:
            to, msg = self.inbox.pop(0)
            if keep is not None and not keep(to, msg):  # type: ignore[operator]
                continue
            if to in self.machines:
                self.feed(to, Received(msg, NOW))
                count += 1
        return count

    def fire(self, kind: Step, round_: int, names: Iterable[str] | None = None) -> None:
        for n in names or self.names:
            self.feed(n, TimeoutFired(kind, self.chain.height + 1, round_, NOW))

    def start(self, names: Iterable[str] | None = None) -> None:
        for n in names or self.names:
            self.feed(n, TxsAvailable(NOW))


def test_one_validator_decides_in_one_cascade_with_every_vote_persisted_first() -> None:
    net = Net.of(("org",))
    net.start()
    decision = net.decided["org"]
    assert decision.block.block.txs == tuple(net.txs)
    assert set(decision.block.commit.signatures) == {"org"}
    kinds = [type(e).__name__ for e in net.effects["org"]]
    # proposal, prevote, precommit: each written to the log before it is sent
    for i, e in enumerate(net.effects["org"]):
        if isinstance(e, Broadcast):
            assert isinstance(net.effects["org"][i - 1], Persist)
    assert kinds.count("Persist") == 3 and kinds.count("Decide") == 1
    after = apply_block(net.chain, decision.block)
    assert after.state_root == decision.state.state_root
    assert after.head_commit == decision.block.commit


def test_four_validators_decide_one_block_in_round_zero() -> None:
    net = Net.of(NAMES)
    net.start()
    net.deliver()
    assert set(net.decided) == set(NAMES)
    hashes = {d.block.block.block_hash for d in net.decided.values()}
    assert len(hashes) == 1
    for d in net.decided.values():
        assert len(d.block.commit.signatures) >= 3 and d.block.commit.round == 0
        apply_block(net.chain, d.block)  # every certificate verifies


def test_a_silent_proposer_costs_one_round() -> None:
    net = Net.of(NAMES)
    proposer = net.machines["org"].vset.proposer(1, 0)
    others = tuple(n for n in NAMES if n != proposer)
    del net.machines[proposer]  # crashed
    net.start(others)
    net.fire(Step.PROPOSE, 0, others)  # nobody proposed: prevote nil
    net.deliver()
    assert all(net.machines[n].step == Step.PRECOMMIT for n in others)
    net.fire(Step.PRECOMMIT, 0, others)  # nil precommits: next round
    net.deliver()
    assert set(net.decided) == set(others)
    (d,) = {d.block.block.block_hash: d for d in net.decided.values()}.values()
    assert d.block.commit.round == 1 and d.block.block.header.round == 1
    assert d.block.block.header.proposer == net.machines[others[0]].vset.proposer(1, 1)


def test_the_lock_rule() -> None:
    assert may_prevote(None, "A", -1)
    assert may_prevote((0, "A"), "A", -1)
    assert not may_prevote((0, "A"), "B", -1)  # locked on A: nothing else without a polka
    assert not may_prevote((2, "A"), "B", 1)  # a polka older than the lock does not free it
    assert may_prevote((0, "A"), "B", 1)  # a later polka for B frees it
    assert may_prevote((1, "A"), "B", 1)  # so does one from the lock's own round


def lock_one_in_round_zero(net: Net) -> str:
    """Round 0 where every prevote reaches one validator only: it sees the polka, locks on
    the block and precommits it; nobody decides. Returns it (neither round 0's proposer nor
    round 1's, so round 1's proposer, who saw no polka, proposes another block)."""
    vset = net.machines["org"].vset
    lucky = next(n for n in NAMES if n not in (vset.proposer(1, 0), vset.proposer(1, 1)))
    net.start()
    net.deliver(keep=lambda to, m: isinstance(m, Proposal) or to == lucky)
    assert net.machines[lucky].locked is not None and not net.decided
    net.inbox.clear()
    for n in NAMES:
        if net.machines[n].step == Step.PREVOTE:
            net.fire(Step.PREVOTE, 0, [n])  # the others: no polka seen, precommit nil
    net.deliver(keep=lambda to, m: not isinstance(m, Vote) or m.type == PRECOMMIT)
    return lucky


def round_one_prevote_of(net: Net, lucky: str) -> Vote:
    net.txs = note(net.chain, "something else")
    net.fire(Step.PRECOMMIT, 0)
    fresh = next(m for _, m in net.inbox if isinstance(m, Proposal) and m.round == 1)
    assert fresh.valid_round == -1 and fresh.block.block_hash != net.machines[lucky].locked[1]  # type: ignore[index]
    net.deliver(keep=lambda to, m: isinstance(m, Proposal))
    prevote = net.machines[lucky].signed[(1, PREVOTE)]
    assert isinstance(prevote, Vote)
    return prevote


def test_a_locked_validator_refuses_another_block_in_a_later_round() -> None:
    net = Net.of(NAMES)
    lucky = lock_one_in_round_zero(net)
    assert round_one_prevote_of(net, lucky).block is None  # locked: nil, not the new block


def test_a_restarted_validator_keeps_its_lock() -> None:
    """Its vote log holds its precommit and the proposal it locked on: a restart forgets
    neither (a validator that came back unlocked could help decide a second block)."""
    net = Net.of(NAMES)
    lucky = lock_one_in_round_zero(net)
    locked = net.machines[lucky].locked
    net.machines[lucky] = again = new_height(
        net.chain, SIGNERS[lucky], records=net.persisted[lucky]
    )
    assert again.locked == locked and again.valid == locked
    assert locked is not None and locked[1] in again.blocks  # it can propose it again
    assert round_one_prevote_of(net, lucky).block is None


def test_a_locked_validator_prevotes_its_lock_again_without_the_proof() -> None:
    """Whoever re-proposes the block a validator is locked on gets its prevote, even if
    the polka itself is lost to it (a restart with a log that kept only its own votes):
    otherwise three honest validators locked on one block could wait for ever."""
    net = Net.of(NAMES)
    lucky = lock_one_in_round_zero(net)
    own = [r for r in net.persisted[lucky] if getattr(r.message, "validator", lucky) == lucky]
    machine = new_height(net.chain, SIGNERS[lucky], records=own)
    machine, _ = step(machine, TimeoutFired(Step.PRECOMMIT, 1, 0, NOW))  # on to round 1
    assert machine.round == 1 and machine.locked is not None
    block = machine.blocks[machine.locked[1]]
    proposer = SIGNERS[machine.vset.proposer(1, 1)]
    again = sign_proposal(proposer, net.chain.chain_id, 1, 1, 0, block)  # no proof of lock
    machine, _ = step(machine, Received(again, NOW))
    prevote = machine.signed[(1, PREVOTE)]
    assert isinstance(prevote, Vote) and prevote.block == block.block_hash


def test_a_quorum_one_round_apart_still_decides() -> None:
    """UAV2 is down for good; the other three are exactly a quorum. One precommit lost
    leaves two of them in round 0 with 2f precommits (no timeout armed) and org in round 1:
    re-sending the previous round's votes brings them together."""
    net = Net.of(NAMES)
    del net.machines["UAV2"]
    live = ("org", "USV1", "UAV1")
    net.start(live)
    net.inbox = [(to, m) for to, m in net.inbox if not isinstance(m, Proposal)]
    net.fire(Step.PROPOSE, 0, live)
    net.deliver()
    net.timers.clear()
    net.fire(Step.PREVOTE, 0, live)
    lost = lambda to, m: not (isinstance(m, Vote) and m.type == PRECOMMIT and m.validator == "org")  # noqa: E731
    net.deliver(keep=lost)
    assert [n for n, t in net.timers if t.step == Step.PRECOMMIT] == ["org"]
    net.timers.clear()
    net.fire(Step.PRECOMMIT, 0, ["org"])
    net.fire(Step.PROPOSE, 1, ["org"])
    assert net.machines["org"].round == 1 and net.machines["USV1"].round == 0
    for _ in range(20):  # healed: re-sends, every message delivered, every timer rings
        for n in live:
            net.feed(n, Tick(NOW))
        net.deliver()
        due, net.timers = net.timers, []
        for n, t in due:
            if n not in net.decided:
                net.feed(n, TimeoutFired(t.step, t.height, t.round, NOW))
        net.deliver()
    assert set(net.decided) == set(live)


def test_a_restarted_validator_resumes_its_round_and_never_signs_twice() -> None:
    net = Net.of(NAMES)
    net.start()
    net.deliver(keep=lambda to, m: isinstance(m, Proposal))  # prevotes get lost
    name = next(n for n in NAMES if (0, PREVOTE) in net.machines[n].signed)
    before = net.machines[name].signed[(0, PREVOTE)]
    log = net.persisted[name]
    again = new_height(net.chain, SIGNERS[name], records=log)  # after a crash
    assert again.round == 0 and again.step == Step.PREVOTE
    resumed, effects = resume(again, NOW)
    assert Broadcast(before) in effects  # the same vote, sent again
    timeout = again.timeouts.of(Step.PREVOTE, 0)
    assert ScheduleTimeout(Step.PREVOTE, 1, 0, timeout) in effects
    assert resumed.now_ms == NOW
    # a machine that had not started its height, or does not sign, has nothing to resume
    fresh = new_height(net.chain, SIGNERS[name])
    assert resume(fresh, NOW) == (fresh, [])
    watcher = new_height(net.chain, None, records=log)
    assert resume(watcher, NOW)[1] == []
    # a nil prevote is what a fresh machine would sign on a timeout; the log forbids it
    after, effects = step(resumed, TimeoutFired(Step.PROPOSE, 1, 0, NOW))
    assert after.signed[(0, PREVOTE)] == before
    assert not any(isinstance(e, Persist) for e in effects)


def test_a_double_vote_is_reported_as_evidence_the_chain_records() -> None:
    net = Net.of(NAMES)
    bad = SIGNERS["UAV2"]
    h = net.machines["org"]
    a = sign_vote(bad, PREVOTE, net.chain.chain_id, 1, 0, None)
    b = sign_vote(bad, PREVOTE, net.chain.chain_id, 1, 0, "ab" * 32)
    h, _ = step(h, Received(a, NOW))
    h, effects = step(h, Received(b, NOW))
    (report,) = [e for e in effects if isinstance(e, Misbehaviour)]
    assert h.votes[(0, PREVOTE)]["UAV2"] == a  # the first one counts
    check_evidence(report.evidence, net.chain.chain_id, bad.public_key)
    tx = sign_tx(
        SIGNERS["USV1"],
        net.chain.chain_id,
        1,
        {"kind": "evidence", "votes": report.evidence.to_json()},
    )
    recorded = apply_tx(net.chain, tx, 1)
    assert ("UAV2", 1, 0, PREVOTE) in recorded.evidence
    again = apply_tx(recorded, replace(tx, seq=2), 1)  # a second report changes nothing
    assert again.evidence == recorded.evidence
    forged = Evidence.of(a, replace(b, signature=a.signature))
    bad_tx = sign_tx(
        SIGNERS["USV1"], net.chain.chain_id, 1, {"kind": "evidence", "votes": forged.to_json()}
    )
    with pytest.raises(InvalidTransaction, match="evidence vote not signed"):
        apply_tx(net.chain, bad_tx, 1)
    same = Evidence.of(a, a)
    bad_tx = sign_tx(
        SIGNERS["USV1"], net.chain.chain_id, 1, {"kind": "evidence", "votes": same.to_json()}
    )
    with pytest.raises(InvalidTransaction, match="do not conflict"):
        apply_tx(net.chain, bad_tx, 1)


MALLORY = actor("mallory")
BAD_VOTES = {
    "not a validator": lambda c: sign_vote(MALLORY, PREVOTE, c, 1, 0, None),
    "not signed by UAV1": lambda c: replace(
        sign_vote(MALLORY, PREVOTE, c, 1, 0, None), validator="UAV1"
    ),
    "not this height": lambda c: sign_vote(SIGNERS["UAV1"], PREVOTE, c, 7, 0, None),
    "too far ahead, and not signed": lambda c: replace(
        sign_vote(MALLORY, PREVOTE, c, 1, 10_000, None), validator="UAV1"
    ),
    "not this height ": lambda c: sign_vote(SIGNERS["UAV1"], PREVOTE, "other-chain", 1, 0, None),
}


@pytest.mark.parametrize("reason", sorted(BAD_VOTES))
def test_bad_votes_are_rejected_and_change_nothing(reason: str) -> None:
    h = new_height(chain_of(NAMES), SIGNERS["org"])
    c = h.chain.chain_id
    after, effects = step(h, Received(BAD_VOTES[reason](c), NOW))
    exact = {
        "not a validator": "vote from mallory, not a validator",
        "not signed by UAV1": "vote not signed by UAV1",
        "not this height": f"message for {c}@7, not this height",
        "too far ahead, and not signed": "round 10000 too far ahead, and not signed",
        "not this height ": "message for other-chain@1, not this height",
    }[reason]
    assert [e for e in effects if isinstance(e, Rejected)] == [Rejected(exact)], effects
    assert after.votes == h.votes and after.step == Step.WAITING


def test_the_state_a_proposer_builds_is_the_one_its_block_validates_to() -> None:
    """The proposer takes the state it built as its block's validity (``BlockBuilt``),
    so that state must be what every other validator derives from the block."""
    net = Net.of(NAMES)
    made = assemble_block(net.chain, net.txs, net.machines["org"].vset.proposer(1, 0),
                          timestamp_ms=NOW)  # fmt: skip
    assert made.block.txs
    derived = validate_block(net.chain, made.block)
    assert made.state == derived  # every field
    assert made.state.head_hash == made.block.block_hash
    assert made.state.state_root == made.block.header.state_root


def test_a_proposal_from_whoever_is_not_the_proposer_is_rejected() -> None:
    net = Net.of(NAMES)
    h = net.machines["org"]
    impostor = next(n for n in NAMES if n != h.vset.proposer(1, 0))
    block = assemble_block(net.chain, net.txs, h.vset.proposer(1, 0), timestamp_ms=NOW).block
    from chain.votes import sign_proposal

    p = sign_proposal(SIGNERS[impostor], net.chain.chain_id, 1, 0, -1, block)
    after, effects = step(h, Received(p, NOW))
    assert any(isinstance(e, Rejected) and "not the proposer" in e.reason for e in effects)
    assert after.proposals == {}


def test_f_plus_one_validators_in_a_later_round_pull_a_validator_there() -> None:
    net = Net.of(NAMES)
    h = net.machines["org"]
    chain_id = net.chain.chain_id
    for name in ("USV1", "UAV1"):  # f + 1 = 2 of 4
        h, _ = step(h, Received(sign_vote(SIGNERS[name], PREVOTE, chain_id, 1, 3, None), NOW))
    assert h.round == 3 and h.step == Step.PROPOSE


def test_timeouts_grow_linearly_with_the_round() -> None:
    from chain.consensus import Timeouts

    t = Timeouts()
    assert [t.of(Step.PROPOSE, r) for r in range(3)] == [1000, 1500, 2000]
    assert t.of(Step.PRECOMMIT, 4) - t.of(Step.PRECOMMIT, 3) == 500


@settings(max_examples=400, deadline=None)
@given(st.data())
def test_agreement_whatever_is_lost_or_reordered(data: st.DataObject) -> None:
    """However the network loses, delays and reorders messages, whichever timeouts fire
    and whoever restarts from its vote log, no two validators decide different blocks."""
    net = Net.of(NAMES)
    txs_a, txs_b = note(net.chain, "A"), note(net.chain, "B")
    net.start()
    for _ in range(data.draw(st.integers(5, 60))):
        action = data.draw(
            st.sampled_from(["deliver", "deliver", "drop", "swap", "timeout", "restart"])
        )
        if action == "restart":
            name = data.draw(st.sampled_from(NAMES))
            if name not in net.decided:
                machine = new_height(net.chain, SIGNERS[name], records=net.persisted.get(name, []))
                net.machines[name], effects = resume(machine, NOW)
                net.run(name, effects)
            continue
        if action == "deliver" and net.inbox:
            to, msg = net.inbox.pop(data.draw(st.integers(0, len(net.inbox) - 1)))
            net.feed(to, Received(msg, NOW))
        elif action == "drop" and net.inbox:
            net.inbox.pop(data.draw(st.integers(0, len(net.inbox) - 1)))
        elif action == "swap":
            net.txs = data.draw(st.sampled_from([txs_a, txs_b]))
        elif action == "timeout" and net.timers:
            name, t = net.timers.pop(data.draw(st.integers(0, len(net.timers) - 1)))
            if name not in net.decided:
                net.feed(name, TimeoutFired(t.step, t.height, t.round, NOW))
    net.deliver()
    hashes = {d.block.block.block_hash for d in net.decided.values()}
    assert len(hashes) <= 1, "two blocks decided at one height"


def test_every_record_of_the_vote_log_reads_back_as_written() -> None:
    """What the vote log keeps (a proposal, a prevote, a nil precommit) survives its JSON
    form, and anything else is refused with the reason."""
    net = Net.of(NAMES)
    net.start()
    net.deliver()
    records = [r for rs in net.persisted.values() for r in rs]
    kinds = {type(r.message).__name__ for r in records}
    assert kinds == {"Proposal", "Vote"}
    nil = Record(sign_vote(SIGNERS["UAV1"], PRECOMMIT, net.chain.chain_id, 1, 0, None))
    for record in [*records, nil]:
        assert Record.from_json(record.to_json()) == record
        assert set(record.to_json()) == {"signed"}
    for bad, reason in [
        ([], "a vote log record is {signed}"),
        ({"signed": {}, "x": 1}, "a vote log record is {signed}"),
        ({"signed": {"proposal": 1}}, None),
        ({"signed": {"vote": 1, "signature": "00"}}, "vote body malformed"),
    ]:
        with pytest.raises(EncodingError) as refused:
            Record.from_json(bad)
        if reason is not None:
            assert str(refused.value) == reason


def test_describe_shows_where_a_height_stands() -> None:
    net = Net.of(NAMES)
    before = describe(net.machines["USV1"])
    proposer = net.machines["USV1"].vset.proposer(1, 0)
    assert before == {"height": 1, "round": -1, "step": "waiting", "locked": None,
                      "prevotes": 0, "precommits": 0, "proposer": proposer}  # fmt: skip
    net.start()
    net.deliver()
    after = describe(net.machines["USV1"])
    block = net.decided["USV1"].block.block.block_hash
    assert after["height"] == 1 and after["round"] == 0 and after["step"] == "decided"
    assert after["locked"] == {"round": 0, "block": block}
    assert after["prevotes"] == 4 and after["precommits"] >= 3
    assert after["proposer"] == proposer


def test_a_locked_validator_proposes_its_block_again_with_the_proof_of_lock() -> None:
    """The validator locked in round 0 becomes proposer rounds later: it proposes the same
    block again, with valid round 0 and the round-0 prevotes for it (its proof of lock); a
    block built late or for another round changes nothing; a tick re-sends what it signed
    in this round and the one before only."""
    net = Net.of(NAMES)
    lucky = lock_one_in_round_zero(net)
    machine = net.machines[lucky]
    locked = machine.locked
    assert locked is not None
    r = next(r for r in range(2, 8) if machine.vset.proposer(1, r) == lucky)
    for round_ in range(r):
        for kind in (Step.PROPOSE, Step.PREVOTE, Step.PRECOMMIT):
            machine, _ = step(machine, TimeoutFired(kind, 1, round_, NOW))
    assert machine.round == r
    proposal = machine.signed[(r, "proposal")]
    assert isinstance(proposal, Proposal)
    assert proposal.block.block_hash == locked[1] and proposal.valid_round == 0
    polka = [v for v in proposal.pol if v.type == PREVOTE and v.round == 0 and v.block == locked[1]]
    assert len(polka) >= 3
    other = assemble_block(
        net.chain, note(net.chain, "late"), lucky, timestamp_ms=NOW, round_=r
    ).block
    for late in (BlockBuilt(r, other, NOW), BlockBuilt(r - 1, other, NOW)):
        after, effects = step(machine, late)
        assert after.signed[(r, "proposal")] == proposal
        assert not any(
            isinstance(e, Broadcast) and isinstance(e.message, Proposal) for e in effects
        )
    _, effects = step(machine, Tick(NOW))
    sent = [e.message for e in effects if isinstance(e, Broadcast)]
    assert {m.round for m in sent} == {r - 1, r}
    expected = [m for (rr, _), m in machine.signed.items() if rr >= r - 1]
    assert len(sent) == len(expected) and all(m in expected for m in sent)


def _bad_proposals(net: Net) -> dict[str, tuple[list[Proposal], str]]:
    """Proposals a validator must refuse, each with the reason it gives (the ones before
    the last in the list are sent first, and are fine)."""
    from chain.votes import sign_proposal

    chain_id = net.chain.chain_id
    vset = net.machines["org"].vset
    p0, p1 = vset.proposer(1, 0), vset.proposer(1, 1)
    impostor = next(n for n in NAMES if n != p0)
    block0 = assemble_block(net.chain, net.txs, p0, timestamp_ms=NOW).block
    other0 = assemble_block(net.chain, note(net.chain, "other"), p0, timestamp_ms=NOW).block
    block1 = assemble_block(net.chain, net.txs, p1, timestamp_ms=NOW, round_=1).block
    good = sign_proposal(SIGNERS[p0], chain_id, 1, 0, -1, block0)
    forged_pol = replace(
        sign_vote(MALLORY, PREVOTE, chain_id, 1, 0, block0.block_hash), validator="UAV1"
    )
    stranger_pol = sign_vote(MALLORY, PREVOTE, chain_id, 1, 0, block0.block_hash)
    return {
        "impostor": ([sign_proposal(SIGNERS[impostor], chain_id, 1, 0, -1, block0)],
                     f"{impostor} is not the proposer of round 0"),
        "unsigned": ([replace(sign_proposal(SIGNERS[impostor], chain_id, 1, 0, -1, block0), proposer=p0)],
                     f"proposal of round 0 not signed by {p0}"),
        "later block": ([sign_proposal(SIGNERS[p0], chain_id, 1, 0, -1, block1)],
                        "a proposal's block cannot come from a later round"),
        "second": ([good, sign_proposal(SIGNERS[p0], chain_id, 1, 0, -1, other0)],
                   f"second proposal from {p0} for round 0"),
        "forged proof": ([sign_proposal(SIGNERS[p1], chain_id, 1, 1, 0, block0, (forged_pol,))],
                         "proposal of round 1 with a forged proof of lock"),
        "stranger's proof": ([sign_proposal(SIGNERS[p1], chain_id, 1, 1, 0, block0, (stranger_pol,))],
                             "proposal of round 1 with a forged proof of lock"),
    }  # fmt: skip


@pytest.mark.parametrize(
    "case", ["impostor", "unsigned", "later block", "second", "forged proof", "stranger's proof"]
)
def test_bad_proposals_are_rejected_with_the_reason_and_change_nothing(case: str) -> None:
    net = Net.of(NAMES)
    sent, reason = _bad_proposals(net)[case]
    h = net.machines["org"]
    for p in sent[:-1]:
        h, _ = step(h, Received(p, NOW))
    before = (dict(h.proposals), dict(h.blocks), h.step, h.round)
    after, effects = step(h, Received(sent[-1], NOW))
    assert [e for e in effects if isinstance(e, Rejected)] == [Rejected(reason)]
    assert (after.proposals, after.blocks, after.step, after.round) == before
    assert not any(isinstance(e, (Broadcast, Persist)) for e in effects)


def started(net: Net, name: str) -> Height:
    """``name``'s machine in round 0, step propose, proposal not yet seen."""
    h, _ = step(net.machines[name], TxsAvailable(NOW))
    assert h.step == Step.PROPOSE and h.round == 0
    return h


def non_proposer(net: Net) -> str:
    return next(n for n in NAMES if n != net.machines["org"].vset.proposer(1, 0))


def test_a_slot_is_signed_once_whatever_comes_later() -> None:
    """A validator that already signed its prevote of the round (before a restart, say)
    sends that one again when a timeout would have it sign nil: never two."""
    net = Net.of(NAMES)
    name = non_proposer(net)
    h = started(net, name)
    block = assemble_block(net.chain, net.txs, h.vset.proposer(1, 0), timestamp_ms=NOW).block
    earlier = sign_vote(SIGNERS[name], PREVOTE, net.chain.chain_id, 1, 0, block.block_hash)
    h.signed[(0, PREVOTE)] = earlier
    after, effects = step(h, TimeoutFired(Step.PROPOSE, 1, 0, NOW))
    assert after.signed[(0, PREVOTE)] == earlier
    assert [e for e in effects if isinstance(e, Broadcast)] == [Broadcast(earlier)]
    assert not any(isinstance(e, Persist) for e in effects)


def test_timeouts_of_another_round_or_step_do_nothing() -> None:
    net = Net.of(NAMES)
    name = non_proposer(net)
    h = started(net, name)
    for t in (TimeoutFired(Step.PREVOTE, 1, 0, NOW), TimeoutFired(Step.PROPOSE, 1, 1, NOW),
              TimeoutFired(Step.PROPOSE, 2, 0, NOW)):  # fmt: skip
        after, effects = step(h, t)
        assert (after.step, after.round, after.signed) == (h.step, h.round, h.signed), t
        assert effects == []
    after, effects = step(h, TimeoutFired(Step.PROPOSE, 1, 0, NOW))
    nil = after.signed[(0, PREVOTE)]
    assert isinstance(nil, Vote) and nil.block is None and after.step == Step.PREVOTE
    assert [e for e in effects if isinstance(e, Persist)] == [
        Persist(Record(nil))
    ]  # the vote alone


def test_an_invalid_or_future_block_gets_a_nil_prevote_every_time() -> None:
    """A proposal whose block the rules refuse, or stamped more than MAX_DRIFT_MS ahead,
    gets a nil prevote (and stays refused when a valid block was checked first); one
    exactly at the drift bound is fine."""
    from chain.consensus import MAX_DRIFT_MS
    from chain.votes import sign_proposal

    net = Net.of(NAMES)
    name = non_proposer(net)
    p0 = net.machines["org"].vset.proposer(1, 0)
    good = assemble_block(net.chain, net.txs, p0, timestamp_ms=NOW).block
    bad = replace(good, header=replace(good.header, state_root="00" * 32))
    at_bound = assemble_block(net.chain, net.txs, p0, timestamp_ms=NOW + MAX_DRIFT_MS).block
    ahead = assemble_block(net.chain, net.txs, p0, timestamp_ms=NOW + MAX_DRIFT_MS + 1).block
    cases = [(good, good.block_hash), (bad, None), (at_bound, at_bound.block_hash), (ahead, None)]
    for block, expected in cases:
        h = started(net, name)
        _valid_first = assemble_block(net.chain, note(net.chain, "x"), p0, timestamp_ms=NOW).block
        from chain.consensus import _valid

        assert _valid(h, _valid_first) is not None  # a valid block checked (and cached) first
        p = sign_proposal(SIGNERS[p0], net.chain.chain_id, 1, 0, -1, block)
        after, _ = step(h, Received(p, NOW))
        prevote = after.signed[(0, PREVOTE)]
        assert isinstance(prevote, Vote) and prevote.block == expected, block.header
        again, _ = step(after, Received(p, NOW))  # seen twice: the same verdict
        assert again.signed[(0, PREVOTE)] == prevote


def test_a_decision_holds_its_certificate_and_ends_the_height() -> None:
    net = Net.of(NAMES)
    net.start()
    net.deliver()
    for name, decided in net.decided.items():
        assert net.machines[name].step == Step.DECIDED
        assert decided.state.head_commit == decided.block.commit
        assert decided.state.head_hash == decided.block.block.block_hash


def test_a_lock_is_kept_with_its_proposal_and_polka_only() -> None:
    """What a validator persists when it precommits a block: the proposal (unless its
    own), the others' prevotes for that block (not for anything else), then the vote."""
    net = Net.of(NAMES)
    lucky = lock_one_in_round_zero(net)
    locked = net.machines[lucky].locked
    assert locked is not None
    records = [r.message for r in net.persisted[lucky]]
    precommit = net.machines[lucky].signed[(0, PRECOMMIT)]
    assert isinstance(precommit, Vote) and precommit.block == locked[1]
    i = records.index(precommit)
    kept = records[:i]
    proposals = [m for m in kept if isinstance(m, Proposal)]
    assert [p.block.block_hash for p in proposals] == [locked[1]]
    others = [m for m in kept if isinstance(m, Vote) and m.validator != lucky]
    assert len(others) >= 2 and all(v.type == PREVOTE and v.block == locked[1] for v in others)


def test_an_equivocators_prevote_in_a_proof_of_lock_still_counts_for_its_polka() -> None:
    """V saw UAV2 prevote block A in round 0. Round 1's proposal re-proposes block B with a
    proof of lock: round-0 prevotes for B from the three others, UAV2's among them (so
    UAV2 voted twice: evidence). The proof is a polka all the same, and V prevotes B."""
    from chain.votes import sign_proposal

    net = Net.of(NAMES)
    vset = net.machines["org"].vset
    p0, p1 = vset.proposer(1, 0), vset.proposer(1, 1)
    v = next(n for n in NAMES if n not in (p1, "UAV2"))
    chain_id = net.chain.chain_id
    block_a = assemble_block(net.chain, net.txs, p0, timestamp_ms=NOW).block
    block_b = assemble_block(net.chain, note(net.chain, "b"), p0, timestamp_ms=NOW).block
    h = started(net, v)
    seen = sign_vote(SIGNERS["UAV2"], PREVOTE, chain_id, 1, 0, block_a.block_hash)
    h, _ = step(h, Received(seen, NOW))
    for kind in (Step.PROPOSE, Step.PREVOTE, Step.PRECOMMIT):
        h, _ = step(h, TimeoutFired(kind, 1, 0, NOW))
    assert h.round == 1 and h.locked is None
    pol = tuple(sign_vote(SIGNERS[n], PREVOTE, chain_id, 1, 0, block_b.block_hash)
                for n in NAMES if n != v)  # fmt: skip
    proposal = sign_proposal(SIGNERS[p1], chain_id, 1, 1, 0, block_b, pol)
    after, effects = step(h, Received(proposal, NOW))
    assert any(isinstance(e, Misbehaviour) and e.evidence.validator == "UAV2" for e in effects)
    prevote = after.signed.get((1, PREVOTE))
    assert isinstance(prevote, Vote) and prevote.block == block_b.block_hash


CANDIDATE_KINDS = (
    lambda leaf, v: {"kind": "bid", "task": leaf, "value_milli": v, "robot": "?"},
    lambda leaf, v: {"kind": "withdraw", "task": leaf},
    lambda leaf, v: {"kind": "note", "data": v},
    lambda leaf, v: {"kind": "agree", "basis": "0" * 64},
    lambda leaf, v: {"kind": "task", "id": f"x{v}", "name": "x", "type": "AT"},
)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.lists(
        st.tuples(
            st.sampled_from(["org", "USV1", "UAV1", "UAV2"]),
            st.integers(0, len(CANDIDATE_KINDS) - 1),
            st.sampled_from(["t1", "t2", "t3", "t9"]),
            st.integers(-1000, 9000),
            # the sequence number: mostly the next; else one skipped, or one used already
            st.sampled_from([0, 0, 0, 0, 0, 1, -1]),
        ),
        max_size=14,
    )
)
def test_the_builders_state_is_what_the_block_validates_to_whatever_is_left_out(
    moves: list[tuple[str, int, str, int, int]],
) -> None:
    """Random candidates, many of them refused (a bid by the wrong robot or below the
    standing one, a sequence number out of turn, a robot posting a task): the state the
    proposer keeps for its block is, field for field, the one every other validator
    derives from the block."""
    sc = case_study()
    signers = {s.name: s for s in (ORG, USV1, UAV1, UAV2)}
    seqs = dict(sc.state.seqs)
    candidates = []
    for sender, kind, leaf, value, skew in moves:
        payload = CANDIDATE_KINDS[kind](leaf, value)
        if payload.get("robot") == "?":
            payload["robot"] = sender
        seq = seqs.get(sender, 0) + 1 + skew
        if skew == 0:
            seqs[sender] = seq
        candidates.append(sign_tx(signers[sender], sc.state.chain_id, seq, payload))
    proposer = get_proposer(sc.state.validators, sc.state.height + 1, 0)
    made = assemble_block(sc.state, candidates, proposer, timestamp_ms=NOW)
    assert made.state == validate_block(sc.state, made.block)
