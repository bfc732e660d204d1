"""The blockchain controller of one daemon (paper section 3.3): a thin shell around the rules.

A ``Node`` owns the daemon's chains (``Replica``) and carries out the controller actions
(create, share, join, stop perceiving, delete, duplicate, insert transaction). It is
driven by events and touches the world only through what it is given: a ``BlockStore``, a
``Transport``, a ``Clock`` and a source of random bytes. So the same node runs in the
daemons (SQLite, Zenoh, the asyncio loop) and in the simulator (all in memory, virtual
time) unchanged. Every handler runs on one thread, one at a time.

How a transaction travels: the sender signs it with its next sequence number, keeps it in
its outbox and publishes it (again every second until it is committed). Every validator
admits it (``chain.rules.admit_tx``) into its mempool; the validators agree on the next
block by consensus (``chain.engine`` runs ``chain.consensus``), and each one that decides
writes the block with its certificate to disk, then publishes it. Every other peer
verifies a block (``apply_block``) before it stores it; one that missed blocks catches up
(``chain.sync``).
Percepts reach the layers above through ``observers``: ``(replica, block, live)`` after
every block adopted; ``live`` is False while the store is reloaded and while the chain is
not perceived (stopPerceivingBlockchain), so only bookkeeping follows then.

Every message from the wire is decoded by ``chain.wire`` and verified; anything else is
rejected, logged and counted in ``Node.metrics``, and the node keeps running.
"""

from __future__ import annotations

import contextlib
import logging
from collections import Counter
from collections.abc import Callable, Iterable
from functools import partial
from typing import Any

from chain.clock import Clock, Timer
from chain.consensus import Timeouts, describe
from chain.crypto import Signer
from chain.engine import Engine
from chain.enrol import Enrolments
from chain.exceptions import (
    ChainError,
    Conflict,
    CorruptStore,
    EncodingError,
    InvalidBlock,
    InvalidSignature,
    InvalidTransaction,
    NotFound,
    StorageError,
    UnknownChain,
)
from chain.invites import Invitations, Invite
from chain.liveness import LOST_AFTER_MS, Watch
from chain.meter import Meter, metered
from chain.model import KIND_ORGANISATION, KIND_ROBOT, ChainState, CommittedBlock, Member, Tx
from chain.model import is_name as is_valid_name
from chain.outbox import Outbox
from chain.privacy import Sealing, usable_key
from chain.ready import open_ready, ready_bytes
from chain.replica import Replica
from chain.rules import (
    RECHECKED,
    Admission,
    admit_tx,
    apply_block,
    genesis_state,
    make_genesis,
    validate_commit,
)
from chain.store import BlockStore
from chain.sync import Done, Syncer
from chain.throttle import ThrottledLog
from chain.transport import Subscription, Transport
from chain.validators import get_proposer
from chain.votes import Evidence
from chain.wal import VoteLog
from chain.wire import (
    Kind,
    chain_of_key,
    decode_message,
    key_alive,
    key_chain,
    last_part,
    peek_header,
)

RESEND_AFTER_MS = 1000
TICK_MS = 1000
CATCH_UP_EVERY_MS = 3000
BACKUP_ANNOUNCE_MS = 250
MAX_FUTURE_DRIFT_MS = 30_000

_log = logging.getLogger("flotilla.node")

Observer = Callable[[Replica, CommittedBlock, bool], None]


class PeerLog(logging.LoggerAdapter):  # type: ignore[type-arg]
    """Attaches the daemon's name to every record (``record.peer``), so logs of several
    peers can be merged and filtered."""

    def process(self, msg: Any, kwargs: Any) -> tuple[Any, Any]:
        kwargs.setdefault("extra", {}).update(self.extra or {})
        return msg, kwargs


def _usable(member: Member) -> None:
    if not usable_key(member.key):
        raise InvalidTransaction(
            f"the key given for {member.name} ({member.key[:16]}...) is no Ed25519 public "
            "key (not a point of the curve): check it"
        )


class Node:
    def __init__(
        self,
        *,
        signer: Signer,
        kind: str,
        store: BlockStore,
        transport: Transport,
        clock: Clock,
        random_bytes: Callable[[int], bytes],
        trusted_orgs: Iterable[str] = (),
        auto_join: bool = True,
        strict: bool = False,
        timeouts: Timeouts | None = None,
        lost_after_ms: int = LOST_AFTER_MS,
    ) -> None:
        self.signer = signer
        self.name = signer.name
        self.kind = kind
        self.store = store
        self.transport = transport
        self.clock = clock
        self.random_bytes = random_bytes
        self.trusted_orgs = set(trusted_orgs)
        self.auto_join = auto_join
        self.strict = strict  # the simulator: a handler that raises is a bug, not noise
        self.replicas: dict[str, Replica] = {}
        self.invites: dict[str, Invite] = {}
        self.metrics: Counter[str] = Counter()
        self.meter = Meter()  # where this daemon's CPU goes, by stage (``/health``)
        self.observers: list[Observer] = []
        self.peers_alive: set[str] = set()
        self.peer_watchers: list[Callable[[str, bool], None]] = []  # (peer, alive) on change
        self.caught_up_watchers: list[Callable[[Replica], None]] = []  # first catch-up ended
        self.left: set[str] = set()  # chains deleted here: never re-joined automatically
        self.log = PeerLog(_log, {"peer": self.name})
        self.rejections = ThrottledLog(self.log)
        self.sealing = Sealing(self)
        self.syncer = Syncer(
            self.name,
            self.sealing.boxes,
            store,
            transport,
            lookup=self.replicas.get,
            adopt=lambda rep, cblock: self.on_block(rep, cblock, fresh=False),
            reject=self.reject,
            on_round=self._synced,
        )
        self.engine = Engine(self, timeouts)
        self.engine.on_evidence.append(self._report_evidence)
        self.watch = Watch(self, lost_after_ms)
        self.outbox = Outbox(self)
        self.invitations = Invitations(self)
        self.enrolments = Enrolments(self)
        self._timers: set[Timer] = set()
        self._running = False
        self._voting: dict[str, list[Subscription]] = {}  # chain id -> its tx and votes
        self._last_catch_up = 0

    # --- lifecycle ---------------------------------------------------------------------

    def load(self) -> None:
        """Rebuild every chain from the store, verifying each block again; a chain that
        does not verify is a ``CorruptStore`` (nothing is loaded)."""
        for local_id, meta in self.store.chains().items():
            if meta.get("invite"):
                self.invitations.load(local_id, meta)
                continue
            height, name = 0, "?"
            try:
                # Reading every block back is the integrity check too: a damaged page is
                # a StorageError here, like a block that does not verify.
                rows = self.store.blocks(local_id)
                if not rows:
                    continue
                genesis = decode_message(Kind.BLOCK, rows[0])
                state = genesis_state(genesis)
                name = state.genesis.name
                rep = Replica(local_id, state, [state.head_hash], signers=[(state.creator,)])
                self.sealing.load(rep)
                for row in rows[1:]:
                    height += 1
                    cblock = decode_message(Kind.BLOCK, row)
                    state = apply_block(rep.state, cblock, own=(self.name,))
                    self._adopt(rep, cblock, state, live=False)
            except ChainError as exc:
                # Never serve, extend or re-sign on top of a chain that does not verify
                # (a damaged disk, or a hand-edited file): the operator decides.
                raise CorruptStore(
                    f"chain {name} ({local_id}) in the store does not verify at height "
                    f"{height}: {exc}"
                ) from exc
            rep.perceiving = bool(meta.get("perceiving", True))
            rep.private = bool(meta.get("private", False))
            rep.source = meta.get("source")
            self.outbox.load(rep)
            self.replicas[local_id] = rep
            self.log.info("loaded %s at height %d", local_id, rep.state.height)

    def start(self) -> None:
        """Declare the node on the network and start its periodic work."""
        t = self.transport
        t.subscribe(key_chain("*", "block"), self.guard(self._on_block_message))
        t.serve(key_chain("*", f"blocks/{self.name}"), self.guard(self.syncer.serve))
        self._running = True
        self.watch.start()
        t.watch_liveliness(key_alive("*"), self.guard(self._on_liveliness))
        t.declare_token(key_alive(self.name))
        self._last_catch_up = self.clock.now_ms()
        self.later(TICK_MS, self._tick)
        for rep in list(self.replicas.values()):
            if not rep.keys and not rep.private and rep.state.creator == self.name:
                # a chain created before chains were sealed (at epoch 0, then: the later
                # keys are in the chain): a key, delivered to its robots by invitation
                self.sealing.first_key(rep)
                self.invitations.push(rep, rep.state.robots())
            self._start_height(rep)
            self.sync(rep)
        self.invitations.start()
        self.enrolments.start()

    def _start_height(self, rep: Replica) -> None:
        """The head moved (or the chain was loaded, created or joined): listen for the
        chain's transactions and votes while this node validates it, and only then (a
        follower learns the blocks from their announcements: every transaction sent to
        every daemon would cost a fleet N² deliveries), then start the next height."""
        self._listen(rep)
        self.engine.start_height(rep)

    def _listen(self, rep: Replica) -> None:
        chain_id = rep.chain_id
        voting = self.name in rep.state.voters
        listening = self._voting.get(chain_id)
        if voting and self._running and not rep.private and listening is None:
            t = self.transport
            self._voting[chain_id] = [
                t.subscribe(key_chain(chain_id, "tx"), self.guard(self._on_tx_message)),
                t.subscribe(key_chain(chain_id, "ready"), self.guard(self._on_ready_message)),
                t.subscribe(
                    key_chain(chain_id, "consensus"), self.guard(self._on_consensus_message)
                ),
            ]
        elif not voting and listening is not None and not rep.private:
            self._unlisten(chain_id)

    def _unlisten(self, chain_id: str) -> None:
        for subscription in self._voting.pop(chain_id, []):
            subscription.undeclare()

    def stop(self) -> None:
        self._running = False
        for chain_id in list(self._voting):
            self._unlisten(chain_id)
        for timer in list(self._timers):
            timer.cancel()
        self._timers.clear()

    def later(self, delay_ms: int, fn: Callable[[], None]) -> None:
        """Run ``fn`` on the node's thread after ``delay_ms`` (not once the node stopped)."""
        holder: list[Timer] = []

        def run() -> None:
            if holder:
                self._timers.discard(holder[0])
            if self._running:
                self.guard(fn)()

        timer = self.clock.call_later(delay_ms, run)
        holder.append(timer)
        self._timers.add(timer)

    def guard(self, fn: Callable[..., Any]) -> Callable[..., Any]:
        """A handler that fails is logged and counted; the node keeps running."""

        def run(*args: Any) -> Any:
            try:
                return fn(*args)
            except StorageError as exc:  # the disk, not a bug: logged, retried later
                self.metrics["task-errors"] += 1
                self.log.error("handler %s: %s", getattr(fn, "__name__", fn), exc)
                return []
            except Exception:
                if self.strict:
                    raise
                self.metrics["task-errors"] += 1
                self.log.exception("handler %s failed", getattr(fn, "__name__", fn))
                return []

        return run

    def _tick(self) -> None:
        try:
            self._every_tick()
        finally:  # whatever failed is logged by guard; the periodic work goes on
            self.later(TICK_MS, self._tick)

    def _every_tick(self) -> None:
        now = self.clock.now_ms()
        for rep in list(self.replicas.values()):
            if rep.private:
                continue
            for tx in self.outbox.due(rep, now, RESEND_AFTER_MS):
                self._send_tx(rep, tx)
            if rep.state.rekey_due:
                self.sealing.rotate_if_due(rep)
            self.engine.tick(rep)
        self.watch.check()
        self.rejections.flush(now)
        if self.store.failing is not None:  # see whether the disk works again
            with contextlib.suppress(StorageError):
                self.store.set("probe", str(now))
        if now - self._last_catch_up >= CATCH_UP_EVERY_MS:
            self._last_catch_up = now
            for rep in list(self.replicas.values()):
                self.sync(rep)

    # --- lookups -----------------------------------------------------------------------

    def replica(self, local_id: str) -> Replica:
        rep = self.replicas.get(local_id)
        if rep is None:
            raise UnknownChain(f"no chain {local_id!r} on {self.name}")
        return rep

    def writable(self, local_id: str) -> Replica:
        rep = self.replica(local_id)
        if rep.private:
            raise Conflict(f"{local_id} is a private copy (duplicateBlockchain): read-only")
        return rep

    def is_member(self, rep: Replica) -> bool:
        """Whether ``rep`` names this daemon a member under its own key (a daemon that lost
        its key signs nothing the chain would take until the organisation re-keys it)."""
        member = rep.state.members.get(self.name)
        return member is not None and member.key == self.signer.public_key

    def is_validator(self, rep: Replica) -> bool:
        """Whether this daemon validates the next block of ``rep``."""
        return self.name in rep.state.validators and not rep.private

    def consensus(self, rep: Replica) -> dict[str, Any] | None:
        """Where this validator's consensus on the next block stands (None: not one)."""
        return None if rep.machine is None else describe(rep.machine)

    def has_outbox(self, local_id: str) -> bool:
        rep = self.replicas.get(local_id)
        return bool(rep and rep.outbox)

    def known_key(self, name: str) -> str | None:
        for rep in self.replicas.values():
            member = rep.state.members.get(name)
            if member is not None:
                return member.key
        return None

    def read_block(self, rep: Replica, height: int) -> dict[str, Any]:
        rows = self.store.blocks(rep.local_id, height, 1)
        if not rows or height > rep.state.height:
            raise NotFound(f"no block {height} in {rep.local_id} (height {rep.state.height})")
        return dict(decode_message(Kind.BLOCK, rows[0]).to_json())

    def read_blocks(self, rep: Replica, start: int, limit: int) -> list[dict[str, Any]]:
        return [b.to_json() for b in self.stored_blocks(rep, start, limit)]

    def stored_blocks(self, rep: Replica, start: int, limit: int) -> list[CommittedBlock]:
        rows = self.store.blocks(rep.local_id, start, limit)
        return [decode_message(Kind.BLOCK, row) for row in rows]

    def find_tx(self, rep: Replica, tx_id: str) -> dict[str, Any]:
        height = rep.txs.get(tx_id)
        if height is None:
            pending = [tx for tx, _ in rep.outbox.values() if tx.tx_id == tx_id]
            if pending:
                return {"tx_id": tx_id, "status": "pending", "tx": pending[0].to_json()}
            raise NotFound(f"no transaction {tx_id} in {rep.local_id}")
        cblock = self.stored_blocks(rep, height, 1)[0]
        for tx in cblock.block.txs:
            if tx.tx_id == tx_id:
                return {"tx_id": tx_id, "status": "committed", "height": height, "tx": tx.to_json()}
        raise NotFound(f"transaction {tx_id} not found in block {height}")

    # --- controller actions ------------------------------------------------------------

    def create_chain(
        self,
        name: str,
        validators: list[str] | None = None,
        strategy: str = "propose",
        members: list[Member] | None = None,
    ) -> Replica:
        """createBlockchain: a new chain. Its validators (default: this organisation) are
        members from the first block; robots among them are given in ``members`` (with
        their keys) and invited at once."""
        if self.kind != KIND_ORGANISATION:
            raise Conflict("only an organisation creates chains (robots are invited)")
        if not is_valid_name(name):
            raise InvalidTransaction(f"chain name {name!r} must match [A-Za-z0-9_-]{{1,64}}")
        taken = [
            r.local_id
            for r in self.replicas.values()
            if not r.private and r.state.genesis.name == name and r.state.creator == self.name
        ]
        if taken:
            raise Conflict(f"name taken: this organisation's chain {taken[0]} is named {name}")
        robots = {m.name: m for m in members or []}
        for m in robots.values():
            _usable(m)
        chosen = list(dict.fromkeys(validators or [self.name]))
        missing = [v for v in chosen if v != self.name and v not in robots]
        if missing:
            raise NotFound(f"validator {missing[0]} is not a known robot")
        cblock = make_genesis(
            self.signer,
            name,
            created_ms=self.clock.now_ms(),
            nonce=self.random_bytes(8).hex(),
            strategy=strategy,
            validators=tuple(chosen),
            members=tuple(robots[v] for v in chosen if v in robots),
        )
        state = genesis_state(cblock)
        rep = Replica(state.chain_id, state, [state.head_hash], signers=[(state.creator,)])
        rep.caught_up = True  # new: nothing to catch up on
        self.store.put_chain(rep.local_id, rep.meta())
        self.store.put_block(rep.local_id, 0, state.head_hash, cblock.encoded())
        self.sealing.first_key(rep)
        self.replicas[rep.local_id] = rep
        self.log.info("createBlockchain %s, validators %s", rep.local_id, ", ".join(chosen))
        genesis = cblock.block.genesis
        self.invitations.push(rep, [m.name for m in genesis.members] if genesis else [])
        self._start_height(rep)
        return rep

    def share(self, local_id: str, members: list[Member]) -> list[str]:
        """shareBlockchain: add robots as members (one transaction); invitations follow the
        commit."""
        rep = self._creator_only(local_id, "shares it")
        for m in members:
            _usable(m)
            known = rep.state.members.get(m.name)
            if known is not None and known.key != m.key:
                raise Conflict(
                    f"{m.name} is a member of this chain with key {known.key[:16]}..., "
                    f"not {m.key[:16]}...: another key is another robot"
                )
        new = [m for m in members if m.name not in rep.state.members]
        if not new:
            return []
        payload = {"kind": "share", "members": [m.to_json() for m in new]}
        return self.submit(local_id, [payload])

    def remove_member(self, local_id: str, name: str) -> list[str]:
        """Take a robot off the chain (its work goes back to the others)."""
        projected = self.projected(self._creator_only(local_id, "removes members"))
        members = {n: m.key for n, m in projected.members.items() if n != name}
        chain_key = self.sealing.next_key(projected, members)  # in the same step: it reads no more
        return self.submit(local_id, [{"kind": "remove", "member": name, "chain_key": chain_key}])

    def rekey_member(self, local_id: str, member: Member) -> list[str]:
        """Give a robot a new key: from the block on, only that key signs for its name."""
        projected = self.projected(self._creator_only(local_id, "re-keys members"))
        _usable(member)
        members = {n: m.key for n, m in projected.members.items()}
        members[member.name] = member.key  # the old key reads no more
        chain_key = self.sealing.next_key(projected, members)
        payload = {"kind": "rekey", "member": member.name, "key": member.key}
        return self.submit(local_id, [{**payload, "chain_key": chain_key}])

    def attest_member(self, local_id: str, name: str, capabilities: list[str]) -> list[str]:
        """State what a robot can do: it bids and is allocated only for roles within it."""
        self._creator_only(local_id, "attests members")
        payload = {"kind": "attest", "member": name, "capabilities": capabilities}
        return self.submit(local_id, [payload])

    def _creator_only(self, local_id: str, what: str) -> Replica:
        rep = self.writable(local_id)
        if rep.state.creator != self.name:
            raise Conflict(f"only the chain's creator {what}")
        return rep

    def join(self, chain_id: str, done: Done | None = None) -> Replica:
        """joinBlockchain: take an invitation, fetch the chain from the peers (``done``
        when the first catch-up ends)."""
        rep = self.replicas.get(chain_id)
        if rep is None:
            invite = self.invites.get(chain_id)
            if invite is None:
                raise UnknownChain(f"{self.name} has no invitation to {chain_id}")
            state = genesis_state(invite.genesis)
            self.left.discard(chain_id)
            rep = Replica(chain_id, state, [state.head_hash], signers=[(state.creator,)])
            self.store.put_chain(chain_id, rep.meta())
            self.store.put_block(chain_id, 0, state.head_hash, invite.genesis.encoded())
            self.sealing.load(rep)  # a chain joined again after a delete
            if invite.key is not None:
                self.sealing.keep(rep, *invite.key)
            self.replicas[chain_id] = rep
            self.log.info("joinBlockchain %s (invited by %s)", chain_id, invite.org.name)
            self._start_height(rep)
        self.sync(rep, done)
        return rep

    def set_perceiving(self, local_id: str, perceiving: bool, done: Done | None = None) -> Replica:
        """stopPerceivingBlockchain (false) and its resumption (true, then a catch-up)."""
        rep = self.replica(local_id)
        rep.perceiving = perceiving
        self.store.put_chain(local_id, rep.meta())
        self.log.info("perceiving %s: %s", local_id, perceiving)
        if perceiving:
            self.sync(rep, done)
        elif done is not None:
            done(0)
        return rep

    def delete(self, local_id: str) -> None:
        """deleteBlockchain: remove this node's copy (the others keep theirs).

        An invitation to the chain is kept, so the chain is listed as not joined and can
        be joined again on purpose, but it is never joined again automatically."""
        rep = self.replica(local_id)
        del self.replicas[local_id]
        if not rep.private:
            self._unlisten(rep.chain_id)
        self.store.delete_chain(local_id)
        self.sealing.forget(rep)
        invite = self.invites.get(local_id)
        if invite is not None:
            self.left.add(local_id)
            self.store.put_chain(local_id, {"invite": invite.raw.hex(), "left": True})
        self.log.info("deleteBlockchain %s", local_id)

    def duplicate(self, local_id: str, name: str) -> Replica:
        """duplicateBlockchain: a private, read-only copy of the chain as it is now."""
        rep = self.replica(local_id)
        if not is_valid_name(name):
            raise InvalidTransaction(f"copy name {name!r} must match [A-Za-z0-9_-]{{1,64}}")
        if name in self.replicas or name in self.invites:
            raise Conflict(f"a chain named {name} already exists here")
        copy = Replica(name, rep.state, list(rep.hashes), perceiving=False, private=True)
        copy.signers = list(rep.signers)
        copy.source = rep.local_id
        copy.txs = dict(rep.txs)
        self.store.put_chain(name, copy.meta())
        self.store.copy_blocks(rep.local_id, name)
        self.replicas[name] = copy
        self.log.info("duplicateBlockchain %s -> %s", local_id, name)
        return copy

    def projected(self, rep: Replica) -> ChainState:
        """The committed state with this node's own pending transactions applied."""
        return self.outbox.projected(rep)

    @metered("submit")
    def submit(
        self, local_id: str, payloads: list[dict[str, Any]], *, durable: bool = True
    ) -> list[str]:
        """insertTransaction: sign and send payloads, in order, all or none.

        Each is checked against the committed state plus this node's pending transactions,
        so a call that would be rejected by the chain fails here with the reason; what is
        accepted is on disk before this returns (``chain.outbox``), or with ``durable``
        false (an allocator's moves, which it makes again from the chain) kept where a
        crash of the daemon does not lose it, without waiting for the disk."""
        rep = self.writable(local_id)
        if not self.is_member(rep):
            member = rep.state.members.get(self.name)
            raise InvalidTransaction(
                f"{self.name} is not (yet) a member of {local_id}"
                if member is None
                else f"{local_id} names {self.name} with another key ({member.key[:16]}...): "
                "the organisation must re-key it to this daemon's key "
                f"({self.signer.public_key[:16]}...)"
            )
        txs = self.outbox.sign(rep, payloads, durable=durable)
        self._send_due(rep)
        return [tx.tx_id for tx in txs]

    def _send_due(self, rep: Replica) -> None:
        """Send what of the outbox is in the window and not sent yet."""
        for tx in self.outbox.due(rep, self.clock.now_ms(), None):
            self._send_tx(rep, tx)

    def _hold(self, rep: Replica, tx: Tx, size: int = 0) -> str | None:
        """Keep ``tx`` in the mempool (``Mempool.add``). One its sender signed under the
        same number stays, unless the chain refuses it now: then ``tx`` stands in for
        it (the note the sender's outbox put in its place, ``chain.outbox``)."""
        held = rep.mempool.get(tx.sender, tx.seq)
        if (
            held is not None
            and held.tx_id != tx.tx_id
            and admit_tx(rep.state, held).admission is Admission.REJECT
        ):
            rep.mempool.discard(tx.sender, tx.seq)
            self.metrics["tx-replaced"] += 1
        return rep.mempool.add(tx, size, self.clock.now_ms())

    def _send_tx(self, rep: Replica, tx: Tx) -> None:
        if self.is_validator(rep):
            self._hold(rep, tx)
            self.engine.wake(rep)
        if self._others_validate(rep):
            self.sealing.publish(rep, "tx", tx.encoded())

    def _others_validate(self, rep: Replica) -> bool:
        """Whether a daemon other than this one validates ``rep`` (what this one tells
        the validators must then be sent)."""
        return len(rep.state.validators) > 1 or not self.is_validator(rep)

    @metered("ready")
    def ready(self, rep: Replica) -> bool:
        """Tell the validators this robot answered the block at the head of ``rep``
        (``chain.ready``): every transaction it has is signed, so the next block need
        wait for no more of its own once those are in (those the outbox's window holds
        back leave it to the timers). False when it could not say so yet (not caught up,
        or not given the chain's key: it says so at its next chance)."""
        if rep.private or not self._running or not self.is_member(rep):
            return False
        height = rep.state.height
        seq = max(rep.outbox, default=rep.state.seqs.get(self.name, 0))
        if self.is_validator(rep):
            self.engine.on_ready(rep, self.name, height, seq)
        if self._others_validate(rep):
            return self.sealing.publish(
                rep, "ready", ready_bytes(self.signer, rep.chain_id, height, seq)
            )
        return True

    def _report_evidence(self, rep: Replica, evidence: Evidence) -> None:
        """Record a double vote on the chain (once per validator and height from here)."""
        key = (evidence.validator, evidence.first.height)
        recorded = (evidence.validator, *evidence.first.slot) in rep.state.evidence
        if recorded or key in rep.reported or not self.is_member(rep):
            return
        rep.reported.add(key)
        try:
            self.submit(rep.local_id, [{"kind": "evidence", "votes": evidence.to_json()}])
        except ChainError as exc:
            self.log.warning("could not report equivocation on %s: %s", rep.local_id, exc)

    def sync(self, rep: Replica, done: Done | None = None) -> None:
        """Catch up ``rep`` from the peers."""
        self.syncer.sync(rep, done)

    def _synced(self, rep: Replica, adopted: int, first: bool) -> None:
        """A catch-up round ended (``first``: the first since this daemon started or
        joined the chain, so what it held back till now may go: ``chain.privacy``)."""
        if adopted:
            self.log.info(
                "caught up %d block(s) on %s, height %d", adopted, rep.local_id, rep.state.height
            )
        if first:
            for watch in list(self.caught_up_watchers):
                watch(rep)

    # --- committing --------------------------------------------------------------------

    def _adopt(
        self, rep: Replica, cblock: CommittedBlock, state: ChainState, *, live: bool
    ) -> None:
        """Take a verified block as the new head (in memory), and tell the observers."""
        rep.state = state
        rep.hashes.append(state.head_hash)
        rep.signers.append(state.last_validators)
        self.sealing.on_block(rep, cblock)
        for tx in cblock.block.txs:
            rep.txs[tx.tx_id] = cblock.block.height
            if tx.payload.get("kind") in ("rekey", "remove"):
                # what the member's old key signed can never commit; its new key resends
                rep.mempool.drop_from(str(tx.payload["member"]), 0)
        rep.mempool.prune(state)
        displaced = self.outbox.settle(rep)
        with self.meter.stage("observers"):
            for observer in list(self.observers):
                try:
                    observer(rep, cblock, live)
                except Exception:  # a percept consumer must not stop replication
                    if self.strict:
                        raise
                    self.log.exception("observer failed on %s", rep.local_id)
        if displaced and self._running:
            self.outbox.resign(rep, displaced)
        if rep.outbox and self._running and not rep.private:
            self._send_due(rep)  # the window moved (``chain.outbox``)

    @metered("block-commit")
    def _commit(
        self, rep: Replica, cblock: CommittedBlock, state: ChainState, *, announce: bool = False
    ) -> None:
        """Store, adopt and (``announce``) publish a verified block (the store first: never
        lose it), then start the next height."""
        with self.meter.stage("block-store"):
            data = cblock.encoded()
            # A validator's copy waits for the disk (it decided the block; what a
            # follower loses to a power cut, it fetches again).
            durable = self.name in rep.state.voters
            self.store.put_block(
                rep.local_id, cblock.block.height, cblock.block.block_hash, data, durable=durable
            )
        self.metrics["blocks-committed"] += 1
        if announce:  # sealed with the key the block was made under: before adopting it
            self.sealing.publish(rep, "block", data)
        self._adopt(rep, cblock, state, live=rep.perceiving)
        self.invitations.on_block(rep, cblock)
        self._start_height(rep)

    def decided(self, rep: Replica, cblock: CommittedBlock, state: ChainState) -> None:
        """The validators decided the next block (``chain.engine``). Its proposer and the
        next height's first announce it at once; every other validator that decided it
        does ``BACKUP_ANNOUNCE_MS`` later unless it heard a copy meanwhile (the two may
        not have decided it, or may have failed): so a fleet receives each block about
        twice, not once per validator, and never waits for it more than a moment. A
        late vote for this height is no reason to announce it again for a second
        (``Engine._reannounce``)."""
        height = cblock.block.height
        announcers = {cblock.block.header.proposer, get_proposer(state.validators, height + 1, 0)}
        announce = self.name in announcers
        self.engine.announced(rep, height)  # (so no late vote has it announced again soon)
        if not announce:
            self.later(BACKUP_ANNOUNCE_MS, partial(self._backup_announce, rep, height))
        try:
            self._commit(rep, cblock, state, announce=announce)
        except StorageError as exc:  # e.g. the disk is full: the block comes back by sync
            self.metrics["task-errors"] += 1
            self.log.error(
                "could not store block %d of %s: %s", cblock.block.height, rep.local_id, exc
            )
            self._start_height(rep)
            return
        try:
            VoteLog(self.store, rep.local_id).decided(cblock.block.height)
        except StorageError as exc:
            self.log.warning("could not prune the vote log of %s: %s", rep.local_id, exc)

    def _backup_announce(self, rep: Replica, height: int) -> None:
        if self.replicas.get(rep.local_id) is not rep or height in rep.copies:
            return  # gone, or another's copy was heard
        rows = self.store.blocks(rep.local_id, height, 1)
        if rows:
            self.metrics["blocks-backup-announced"] += 1
            self.engine.announced(rep, height)
            self.sealing.publish(rep, "block", rows[0])

    def on_block(self, rep: Replica, cblock: CommittedBlock, *, fresh: bool) -> bool:
        """Verify and adopt a block that extends the head; True when adopted. A ``fresh``
        block (just announced, not fetched) may not claim a time far ahead of ours."""
        height = cblock.block.height
        if height <= rep.state.height:
            if height < len(rep.hashes) and rep.hashes[height] != cblock.block.block_hash:
                self._check_fork(rep, cblock)
            return False
        if height > rep.state.height + 1:
            return False
        drift = cblock.block.header.timestamp_ms - self.clock.now_ms()
        if fresh and drift > MAX_FUTURE_DRIFT_MS:
            self.reject("block", f"block {height} timestamp too far in the future")
            return False
        rechecked = RECHECKED.total()
        try:
            with self.meter.stage("block-apply"):
                state = apply_block(rep.state, cblock, own=(self.name,))
        except InvalidBlock as exc:
            self.reject("block", f"{rep.local_id} block {height}: {exc}")
            return False
        if RECHECKED.total() != rechecked:  # a fault of the rules' fast path, not the block's
            self.metrics["blocks-rechecked"] += 1
            self.log.warning("block %d of %s taken only with every check", height, rep.local_id)
        try:
            self._commit(rep, cblock, state)
        except StorageError as exc:
            self.metrics["task-errors"] += 1
            self.log.error("could not store block %d of %s: %s", height, rep.local_id, exc)
            return False
        return True

    def _check_fork(self, rep: Replica, cblock: CommittedBlock) -> None:
        height = cblock.block.height
        try:
            validate_commit(
                rep.state.members,
                rep.signers[height],
                rep.chain_id,
                height,
                cblock.block.block_hash,
                cblock.commit,
                min_round=cblock.block.header.round,
            )
        except InvalidBlock:
            self.reject("block", f"stale block {cblock.block.height} with a bad certificate")
            return
        self.metrics["safety-violations"] += 1
        self.log.critical(
            "SAFETY VIOLATION on %s: two certified blocks at height %d (%s and %s)",
            rep.local_id,
            cblock.block.height,
            rep.hashes[cblock.block.height][:16],
            cblock.block.block_hash[:16],
        )
        self.store.set(
            f"evidence:{rep.local_id}:{cblock.block.height}:{cblock.block.block_hash}",
            cblock.encoded().decode(),
        )

    # --- wire handlers -----------------------------------------------------------------

    def reject(self, what: str, reason: str) -> None:
        self.metrics[f"rejected-{what}"] += 1
        self.rejections.rejected(what, reason, self.clock.now_ms())

    def _chain_of(self, key: str) -> Replica | None:
        chain_id = chain_of_key(key)
        rep = self.replicas.get(chain_id) if chain_id is not None else None
        if rep is None or rep.private:
            return None
        return rep

    def _for_validators(self, key: str, data: bytes, kind: Kind) -> tuple[Replica, bytes] | None:
        """A message to a chain's validators (a transaction, a robot's readiness): the
        chain and the plaintext, or None (not a chain this daemon validates, or sealed
        with no key of it)."""
        rep = self._chain_of(key)
        if rep is None or not self.is_validator(rep):
            return None
        plain = self.sealing.open(rep, key, data, kind)
        return None if plain is None else (rep, plain)

    @metered("tx-in")
    def _on_tx_message(self, key: str, data: bytes) -> None:
        opened = self._for_validators(key, data, Kind.TX)
        if opened is None:
            return
        rep, plain = opened
        try:
            tx = decode_message(Kind.TX, plain)
        except EncodingError as exc:
            self.reject("tx", f"undecodable: {exc}")
            return
        verdict = admit_tx(rep.state, tx)
        if verdict.admission is Admission.REJECT:
            self.reject("tx", f"{tx.sender}#{tx.seq}: {verdict.reason}")
            return
        if verdict.admission is Admission.IGNORE:
            self.metrics["ignored-tx"] += 1
            return
        # A FUTURE transaction (a sequence gap) waits in the mempool for its predecessors;
        # the producer takes each sender's transactions only in sequence.
        refused = self._hold(rep, tx, len(plain))
        if refused is not None:
            self.reject("tx", f"{tx.sender}#{tx.seq}: {refused}")
            return
        self.engine.wake(rep)

    @metered("ready-in")
    def _on_ready_message(self, key: str, data: bytes) -> None:
        opened = self._for_validators(key, data, Kind.READY)
        if opened is None:
            return
        rep, plain = opened
        try:
            ready = open_ready(decode_message(Kind.READY, plain), rep.state)
        except (EncodingError, InvalidSignature) as exc:
            self.reject("ready", str(exc))
            return
        self.metrics["ready-heard"] += 1
        self.engine.on_ready(rep, ready.robot, ready.height, ready.seq)

    @metered("block-in")
    def _on_block_message(self, key: str, data: bytes) -> None:
        rep = self._chain_of(key)
        if rep is None or not (rep.perceiving or self.is_validator(rep)):
            return
        plain = self.sealing.open(rep, key, data, Kind.BLOCK)
        if plain is None:
            return
        header = peek_header(plain)
        if header is not None and rep.holds(header.height, header.block_hash):
            self.metrics["blocks-known"] += 1
            rep.copies.add(header.height)  # someone announced it: no backup from us
            self.engine.announced(rep, header.height)
            return
        try:
            cblock = decode_message(Kind.BLOCK, plain)
        except EncodingError as exc:
            self.reject("block", f"undecodable: {exc}")
            return
        if cblock.block.height > rep.state.height + 1:
            self.sync(rep)
            return
        if self.on_block(rep, cblock, fresh=True):
            self.engine.announced(rep, cblock.block.height)  # (a late vote: no need again)

    @metered("consensus-in")
    def _on_consensus_message(self, key: str, data: bytes) -> None:
        rep = self._chain_of(key)
        if rep is None:
            return
        plain = self.sealing.open(rep, key, data, Kind.CONSENSUS)
        if plain is None:
            return
        try:
            message = decode_message(Kind.CONSENSUS, plain)
        except EncodingError as exc:
            self.reject("consensus", f"undecodable: {exc}")
            return
        self.engine.on_message(rep, message)

    # --- peers ---------------------------------------------------------------------

    def _on_liveliness(self, key: str, alive: bool) -> None:
        peer = last_part(key)
        if not alive:
            if peer in self.peers_alive:
                self.peers_alive.discard(peer)
                for watch in list(self.peer_watchers):
                    watch(peer, False)
            return
        if peer == self.name or peer in self.peers_alive:
            return
        self.peers_alive.add(peer)
        for watch in list(self.peer_watchers):
            watch(peer, True)
        # A peer came (back): a validator may hold blocks we missed (what a follower holds,
        # it had from the validators too: the periodic catch-up covers the rest, and a
        # fleet of robots coming up does not make every daemon ask every other).
        for rep in list(self.replicas.values()):
            if peer in rep.state.validators or peer in rep.state.last_validators:
                self.sync(rep)
        if self.kind == KIND_ROBOT:  # (only an organisation answers)
            self.invitations.pull(peer)
