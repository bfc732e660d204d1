"""The consensus engine of one daemon: it runs the pure machine of every chain it
validates, feeding it events and carrying out its effects.

For each chain where this daemon is a validator of the next height, ``Replica.machine``
is a ``chain.consensus.Height``. The engine feeds it:
- ``TxsAvailable`` when the mempool has something for the next block (once a burst of
  transactions is over: every robot in sight said it answered the head, ``chain.ready``,
  or none came for a while, or ``batch_ms`` after it began: it shares one block);
- ``Received`` for every proposal and vote of the current height that arrives on
  ``flotilla/v1/chain/<id>/consensus``; messages for later heights wait (bounded) while
  the daemon catches up, and a message for a height already decided is answered by
  announcing that block again, so a validator that missed the decision learns it;
- ``TimeoutFired`` when a timer it asked for rings, ``Tick`` every second (re-send).

It carries out the effects in order, after writing every ``Persist`` of the batch to the
vote log in one transaction (unless this daemon is the only one voting: then nothing it
signs leaves before the block is stored, and its votes are neither kept nor sent): if
the disk refuses, the machine keeps its previous state, nothing is sent, and the same
event is fed again a second later. ``BuildBlock`` is answered from the mempool
(``chain.rules.assemble_block``); ``Decide`` hands the block to the node, which stores
and announces it and starts the next height.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import TYPE_CHECKING, Any

from chain.consensus import (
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
    Rejected,
    ScheduleTimeout,
    Step,
    Tick,
    TimeoutFired,
    Timeouts,
    TxsAvailable,
    new_height,
    resume,
)
from chain.consensus import step as consensus_step
from chain.crypto import Signer
from chain.exceptions import InvalidSignature, StorageError
from chain.model import KIND_ROBOT, ChainState
from chain.rules import ADVICE_SEQ, Assembled, assemble_block, sign_tx, with_advice
from chain.transport import Transport
from chain.votes import Evidence, Message, Proposal, verify_proposal, verify_vote
from chain.wal import VoteLog

if TYPE_CHECKING:
    from chain.node import Node
    from chain.replica import Replica

QUIET_MS = 5
MIN_BATCH_MS, MAX_BATCH_MS = 10, 40
MAX_MARKET_BATCH_MS = 400  # bundles chains (``batch_ms``)
MAX_FUTURE_HEIGHTS = 10
MAX_FUTURE_MESSAGES = 1000
REANNOUNCE_EVERY_MS = 1000
RETRY_MS = 1000


class Engine:
    def __init__(self, node: Node, timeouts: Timeouts | None = None) -> None:
        self.node = node
        self.signer: Signer = node.signer
        self.transport: Transport = node.transport
        self.timeouts = timeouts or Timeouts()
        self.on_evidence: list[Callable[[Replica, Evidence], None]] = []
        # What this daemon, as proposer, adds to its block: a payload made from the state
        # the block's other transactions leave (``alloc.bundles.block_quote``), or None.
        self.advise: Callable[[ChainState], dict[str, Any] | None] | None = None

    # --- heights -------------------------------------------------------------------

    def start_height(self, rep: Replica) -> None:
        """After the head moved (or the chain was loaded): the machine of the next height,
        if this daemon validates it."""
        rep.machine = None
        state = rep.state
        if rep.private or self.signer.name not in state.validators:
            rep.future.clear()
            return
        height = state.height + 1
        log = VoteLog(self.node.store, rep.local_id)
        signer: Signer | None = self.signer
        try:
            records = log.load(height)
        except StorageError as exc:
            self.node.log.error("%s: not signing at height %d: %s", rep.local_id, height, exc)
            signer, records = None, []
        machine = new_height(state, signer, self.timeouts, records)
        rep.machine = machine
        if records:
            self.node.log.info(
                "%s: resuming height %d, round %d, from the vote log",
                rep.local_id,
                height,
                machine.round,
            )
            self._resume(rep)
        for h in [h for h in rep.future if h < height]:
            del rep.future[h]
        for message in rep.future.pop(height, []):
            if rep.machine is None or rep.machine.height != height:
                break
            self.feed(rep, Received(message, self.node.clock.now_ms()))
        if rep.machine is not None and rep.mempool.candidates(state):
            self.wake(rep)

    def wake(self, rep: Replica) -> None:
        """The mempool has something: start the height once the burst it belongs to is
        over: once every robot of the chain in sight said it answered the head and its
        transactions are here (``answered``), else after ``quiet_ms`` without a new
        transaction, or ``batch_ms`` after it began; so that a fleet's answers to one
        block share the next (every block costs every peer a verification) while a lone
        transaction waits only ``quiet_ms``."""
        now = self.node.clock.now_ms()
        rep.last_arrival_ms = now
        machine = rep.machine
        if machine is None or machine.step != Step.WAITING:
            return
        if not rep.waking:
            rep.waking, rep.woke_ms, rep.wakes = True, now, rep.wakes + 1
            self.node.later(quiet_ms(rep.state), partial(self._go, rep, rep.wakes))
        if self.answered(rep):
            self._cut_soon(rep)

    def _cut_soon(self, rep: Replica) -> None:
        """Cut the burst's block from the event loop, not here: this may run inside the
        commit of the block before (a robot validator's own word, or the first
        transaction of the next burst), and blocks must not nest."""
        self.node.later(0, partial(self._go, rep, rep.wakes))

    def _go(self, rep: Replica, wake: int) -> None:
        if not rep.waking or wake != rep.wakes:
            return  # cut already, by the robots' word or an earlier timer
        node = self.node
        now = node.clock.now_ms()
        answered = self.answered(rep)
        if not answered:
            quiet, longest = quiet_ms(rep.state), batch_ms(rep.state)
            wait = min(rep.last_arrival_ms + quiet, rep.woke_ms + longest) - now
            if wait > 0:
                node.later(wait, partial(self._go, rep, wake))
                return
        rep.waking = False
        if rep.machine is not None and rep.mempool.candidates(rep.state):
            node.metrics["blocks-cut-answered" if answered else "blocks-cut-waited"] += 1
            self.feed(rep, TxsAvailable(now))

    def on_ready(self, rep: Replica, robot: str, height: int, seq: int) -> None:
        """``robot`` answered the block at ``height`` (``chain.ready``), its transactions
        up to ``seq`` sent: once every robot in sight has, a burst need wait no longer."""
        if height != rep.state.height:
            self.node.metrics["ignored-ready"] += 1  # a block behind, or (another
            return  # validator decided it first) ahead
        if rep.ready_height != height:
            rep.ready_height, rep.ready = height, {}
        rep.ready[robot] = max(seq, rep.ready.get(robot, 0))
        if rep.waking and self.answered(rep):
            self._cut_soon(rep)

    def answered(self, rep: Replica) -> bool:
        """Whether every robot of the chain in sight (and not reported lost) said it
        answered the head, the mempool holds its transactions up to the last it named,
        and nothing else: a transaction no robot said it sent (the organisation's, a
        robot's later one) may be the first of a burst, and waits as before (so does
        every one on a chain with no robot in sight)."""
        state, node = rep.state, self.node
        if rep.ready_height != state.height or not rep.ready:
            return False
        if not rep.mempool.within(rep.ready):
            return False
        for name, member in state.members.items():
            if member.kind != KIND_ROBOT or name in state.lost:
                continue
            if name != node.name and name not in node.peers_alive:
                continue
            last = rep.ready.get(name)
            if last is None:
                return False
            committed = state.seqs.get(name, 0)
            if last - committed > rep.mempool.held_by(name) or any(
                (name, seq) not in rep.mempool for seq in range(committed + 1, last + 1)
            ):
                return False
        return True

    def tick(self, rep: Replica) -> None:
        machine = rep.machine
        if machine is not None and machine.step not in (Step.WAITING, Step.DECIDED):
            self.feed(rep, Tick(self.node.clock.now_ms()))

    # --- messages ------------------------------------------------------------------

    def on_message(self, rep: Replica, message: Message) -> None:
        signer = message.proposer if isinstance(message, Proposal) else message.validator
        if message.chain_id != rep.chain_id:
            return
        if signer == self.signer.name:
            # Ours go to the others only: a copy of one of ours, or a forgery.
            if not _signed_by(message, (signer,), rep.state):
                self.node.reject("consensus", f"{rep.local_id}: message in our name, not ours")
            return
        height = rep.state.height + 1
        if message.height == height:
            if rep.machine is not None:  # the machine checks it like any other
                self.feed(rep, Received(message, self.node.clock.now_ms()))
            return
        # Another height: worth anything only when a validator signed it.
        if message.height < height:
            signers = rep.signers[message.height] if message.height < len(rep.signers) else ()
        else:
            signers = rep.state.voters
        if not _signed_by(message, signers, rep.state):
            self.node.reject("consensus", f"{rep.local_id}: message from {signer} not signed")
            return
        if message.height < height:
            self._reannounce(rep, message.height)
        else:
            self._hold(rep, message)
            self.node.sync(rep)

    def _hold(self, rep: Replica, message: Message) -> None:
        if message.height > rep.state.height + MAX_FUTURE_HEIGHTS:
            self.node.metrics["ignored-consensus"] += 1
            return
        if sum(len(v) for v in rep.future.values()) >= MAX_FUTURE_MESSAGES:
            self.node.metrics["ignored-consensus"] += 1
            return
        rep.future.setdefault(message.height, []).append(message)

    def _reannounce(self, rep: Replica, height: int) -> None:
        """A validator is still at a height we decided: tell it how it ended."""
        if height < rep.state.height - MAX_FUTURE_HEIGHTS:
            return  # far behind: it catches up by itself
        now = self.node.clock.now_ms()
        if now - rep.announced.get(height, -REANNOUNCE_EVERY_MS) < REANNOUNCE_EVERY_MS:
            return
        rows = self.node.store.blocks(rep.local_id, height, 1)
        if rows:
            self.announced(rep, height)
            self.node.sealing.publish(rep, "block", rows[0])

    def announced(self, rep: Replica, height: int) -> None:
        """The block at ``height`` was announced (or decided) now: not again for a while."""
        rep.announced[height] = self.node.clock.now_ms()
        for old in [h for h in rep.announced if h < rep.state.height - MAX_FUTURE_HEIGHTS]:
            del rep.announced[old]
            rep.copies.discard(old)

    # --- the machine's events and effects -------------------------------------------

    def feed(self, rep: Replica, event: Event) -> None:
        with self.node.meter.stage("consensus"):
            queue = [event]
            while queue and rep.machine is not None:
                current, before = queue.pop(0), rep.machine
                follow = self._carry_out(rep, *consensus_step(before, current))
                if follow is None:  # the disk refused: the same again in a while
                    self.node.later(RETRY_MS, partial(self._retry, rep, before, current))
                    return
                queue.extend(follow)

    def _retry(self, rep: Replica, before: Height, event: Event) -> None:
        # The machine ignores an event that no longer applies (another round, a step
        # already taken), so feeding it again is safe whatever happened meanwhile.
        if rep.machine is not None and rep.machine.height == before.height:
            self.feed(rep, event)

    def _resume(self, rep: Replica) -> None:
        machine = rep.machine
        if machine is None:
            return
        follow = self._carry_out(rep, *resume(machine, self.node.clock.now_ms()))
        if follow is None:
            self.node.later(RETRY_MS, lambda: self._retry_resume(rep, machine))
            return
        for event in follow:
            self.feed(rep, event)

    def _retry_resume(self, rep: Replica, machine: Height) -> None:
        if rep.machine is not None and rep.machine.height == machine.height:
            self._resume(rep)

    def _carry_out(self, rep: Replica, after: Height, effects: list[Effect]) -> list[Event] | None:
        """Persist, adopt the machine's new state, then execute its effects in order; the
        events they give back (a built block) are fed next. None when the vote log refused
        the write: then the machine keeps its old state and nothing is sent."""
        persists = [e.record for e in effects if isinstance(e, Persist)]
        try:
            if not self._alone(rep):
                VoteLog(self.node.store, rep.local_id).append(after.height, persists)
        except StorageError as exc:
            self.node.metrics["task-errors"] += 1
            self.node.log.error("vote log of %s refused a write: %s", rep.local_id, exc)
            return None  # nothing signed leaves unless it is on disk
        rep.machine = after
        follow: list[Event] = []
        for effect in effects:
            if rep.machine is not after:
                break  # decided: the rest belongs to a finished height
            event = self._execute(rep, effect)
            if event is not None:
                follow.append(event)
        return follow

    def _execute(self, rep: Replica, effect: Effect) -> Event | None:
        node = self.node
        if isinstance(effect, Broadcast):
            if not self._alone(rep):
                self.node.sealing.publish(rep, "consensus", effect.message.encoded())
        elif isinstance(effect, ScheduleTimeout):
            timeout = TimeoutFired(effect.step, effect.height, effect.round, 0)

            def ring(t: TimeoutFired = timeout) -> None:
                if rep.machine is not None and rep.machine.height == t.height:
                    self.feed(rep, TimeoutFired(t.step, t.height, t.round, node.clock.now_ms()))

            node.later(effect.delay_ms, ring)
        elif isinstance(effect, BuildBlock):
            return self._build(rep, effect)
        elif isinstance(effect, Decide):
            node.decided(rep, effect.block, effect.state)
        elif isinstance(effect, Misbehaviour):
            node.metrics["equivocations"] += 1
            node.log.warning(
                "%s: %s signed two votes for round %d at height %d",
                rep.local_id,
                effect.evidence.validator,
                effect.evidence.first.round,
                effect.evidence.first.height,
            )
            for listener in list(self.on_evidence):
                listener(rep, effect.evidence)
        elif isinstance(effect, Rejected):
            node.reject("consensus", f"{rep.local_id}: {effect.reason}")
        return None

    def _alone(self, rep: Replica) -> bool:
        """Whether this daemon is the only one that votes (no change of validators is
        pending): then no vote of its leaves before the block it decides is stored, so
        there is no one to tell and nothing to remember across a crash (a restart begins
        the height afresh, having signed nothing anyone saw)."""
        return rep.state.voters == (self.signer.name,)

    def _build(self, rep: Replica, effect: BuildBlock) -> Event | None:
        state: ChainState = rep.state
        if state.height + 1 != effect.height:
            return None
        with self.node.meter.stage("block-build"):
            made = assemble_block(
                state,
                rep.mempool.candidates(state),
                self.signer.name,
                timestamp_ms=self.node.clock.now_ms(),
                round_=effect.round,
            )
        for tx, reason in made.rejected:
            # The sender drops its later transactions too and re-signs from this sequence
            # number on, so those still waiting here are obsolete.
            rep.mempool.drop_from(tx.sender, tx.seq)
            self.node.reject("tx", f"{tx.sender}#{tx.seq} left out of block: {reason}")
        with self.node.meter.stage("quote"):
            made = self._advised(rep, made)
        return BlockBuilt(effect.round, made.block, self.node.clock.now_ms(), made.state)

    def _advised(self, rep: Replica, made: Assembled) -> Assembled:
        """``made`` with this proposer's advice (``advise``) after its transactions: a
        transaction bound to this block (``ADVICE_SEQ``: the rules take it from the
        block's proposer only, once, on the market the block leaves), so it takes no
        sequence number of this daemon's own transactions. If the block is not decided
        the advice is gone, as advice may be."""
        if self.advise is None:
            return made
        try:
            payload = self.advise(made.state)
            if payload is None:
                return made
            tx = sign_tx(self.signer, rep.chain_id, ADVICE_SEQ, payload)  # (may not encode)
            advised = with_advice(rep.state, made, tx)
        except Exception:  # advice that fails is no reason to hold a block back
            self.node.log.exception("%s: no advice for block %d", rep.local_id, made.state.height)
            return made
        if advised is None:
            return made  # refused, or no room left in the block
        self.node.metrics["advice"] += 1
        return advised


def batch_ms(state: ChainState) -> int:
    """How long a burst may hold the next block back: a millisecond per member, within
    ``MIN_BATCH_MS`` and ``MAX_BATCH_MS``. A block costs each peer its verification and a
    fleet answers a block together (declarations, agreements: one per member), so the
    larger the fleet the more a longer wait saves; a small one gets its blocks sooner
    (four daemons at 200 tx/s: 10 ms; 36 answering a proposal: 36 ms). On a bundles
    chain eight milliseconds a member, at most ``MAX_MARKET_BATCH_MS`` (``quiet_ms``)."""
    if state.strategy == "bundles":
        return min(MAX_MARKET_BATCH_MS, max(MIN_BATCH_MS, 8 * len(state.members)))
    return min(MAX_BATCH_MS, max(MIN_BATCH_MS, len(state.members)))


def quiet_ms(state: ChainState) -> int:
    """How long without a new transaction ends a burst, unless every robot in sight said
    it answered the head first (``Engine.answered``): ``QUIET_MS``; on a bundles chain two
    milliseconds per member. There every robot answers the block's quote, or an offer,
    after it verified the block and made a plan of its own (35 of them share two cores
    here: the answers spread over 300 ms), and a block cut before the last answers moves
    the market again: it costs every peer one more verification and every robot one more
    plan. At 35 robots, a millisecond and four per member cut most rounds in two (19
    blocks, 5.5 s to final); two and eight, none (11 blocks, 4.0 s). With the robots'
    word the wait after the last answer is gone (72 ms a round at 35 robots)."""
    return max(QUIET_MS, 2 * len(state.members)) if state.strategy == "bundles" else QUIET_MS


def _signed_by(message: Message, names: tuple[str, ...], state: ChainState) -> bool:
    signer = message.proposer if isinstance(message, Proposal) else message.validator
    member = state.members.get(signer)
    if signer not in names or member is None:
        return False
    try:
        if isinstance(message, Proposal):
            verify_proposal(message, member.key)
        else:
            verify_vote(message, member.key)
    except InvalidSignature:
        return False
    return True
