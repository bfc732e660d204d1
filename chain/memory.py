"""Everything in memory: the twins of the store and the transport, and an ordered log.

- ``MemoryStore`` keeps what ``chain.store.SqliteStore`` keeps, in dicts. It outlives the
  node that uses it, so a simulated crash loses only what the node held in memory; writes
  can be made to fail (``fail_writes``), as a full disk does.
- ``MemoryNetwork`` connects ``MemoryTransport``s in one process. Nothing is delivered at
  once: every sample, query and reply is handed to a ``Scheduler`` with a delay that a
  ``Links`` policy chooses (no delay; or the simulator's seeded delays, losses, duplicates
  and partitions). Each delivery names the daemon it runs on (``owner``), so a simulator
  can hold a frozen daemon's work back and discard a crashed one's. Liveliness tokens are
  seen by every daemon the links say can reach their owner (``refresh`` after a change).
- ``MemoryLog`` plays the validators for the allocation simulator and the pure-logic
  tests: it signs transactions for named actors with their next sequence numbers and
  orders them into blocks with the real ``assemble_block`` and ``apply_block``, every
  validator precommitting each one. Keys are derived from the actors' names (``actor``),
  so a run is exactly reproducible.

Nothing here reads a clock or draws a random number: time and chance are the scheduler's
and the links' (arguments), so a simulation replays exactly from its seed.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

from chain.crypto import Signer
from chain.exceptions import StorageError
from chain.model import ChainState, CommittedBlock, Tx
from chain.rules import (
    ADVICE_SEQ,
    apply_block,
    assemble_block,
    genesis_state,
    make_genesis,
    sign_tx,
    with_advice,
)
from chain.transport import LivelinessHandler, QueryHandler, RepliesHandler, SampleHandler
from chain.validators import get_proposer
from chain.votes import PRECOMMIT, make_commit, sign_vote
from chain.wire import key_intersects, parse_parameters

# --- the store ---------------------------------------------------------------------------


@dataclass
class MemoryStore:
    """A ``BlockStore`` in dicts."""

    meta: dict[str, dict[str, Any]] = field(default_factory=dict)
    rows: dict[str, dict[int, tuple[str, bytes]]] = field(default_factory=dict)
    log: dict[tuple[str, int], list[bytes]] = field(default_factory=dict)
    outbox: dict[str, dict[int, bytes]] = field(default_factory=dict)
    kv: dict[str, str] = field(default_factory=dict)
    fail_writes: bool = False
    closed: bool = False
    failing: str | None = None

    def _write(self) -> None:
        if self.closed:
            raise StorageError("store is closed")
        if self.fail_writes:
            self.failing = "database or disk is full"
            raise StorageError(self.failing)
        self.failing = None

    def put_chain(self, local_id: str, meta: dict[str, Any]) -> None:
        self._write()
        self.meta[local_id] = dict(meta)

    def chains(self) -> dict[str, dict[str, Any]]:
        return {k: dict(v) for k, v in sorted(self.meta.items())}

    def delete_chain(self, local_id: str) -> None:
        self._write()
        self.meta.pop(local_id, None)
        self.rows.pop(local_id, None)
        self.outbox.pop(local_id, None)  # the vote log stays (see SqliteStore)

    def put_block(
        self, local_id: str, height: int, block_hash: str, data: bytes, *, durable: bool = True
    ) -> None:
        self._write()
        rows = self.rows.setdefault(local_id, {})
        if height in rows:
            raise StorageError(f"UNIQUE constraint failed: block {height} of {local_id}")
        rows[height] = (block_hash, bytes(data))

    def blocks(self, local_id: str, start: int = 0, limit: int = -1) -> list[bytes]:
        rows = self.rows.get(local_id, {})
        out = [rows[h][1] for h in sorted(rows) if h >= start]
        return out if limit < 0 else out[:limit]

    def copy_blocks(self, source: str, target: str) -> None:
        self._write()
        rows = self.rows.setdefault(target, {})
        clash = set(rows) & set(self.rows.get(source, {}))
        if clash:
            raise StorageError(f"UNIQUE constraint failed: block {min(clash)} of {target}")
        rows.update(self.rows.get(source, {}))

    def append_wal(self, local_id: str, height: int, records: list[bytes]) -> None:
        self._write()
        self.log.setdefault((local_id, height), []).extend(bytes(r) for r in records)

    def wal(self, local_id: str, height: int) -> list[bytes]:
        return list(self.log.get((local_id, height), []))

    def prune_wal(self, local_id: str, below: int) -> None:
        self._write()
        for key in [k for k in self.log if k[0] == local_id and k[1] < below]:
            del self.log[key]

    def put_pending(
        self, local_id: str, txs: list[tuple[int, bytes]], *, durable: bool = True
    ) -> None:
        self._write()
        self.outbox.setdefault(local_id, {}).update((seq, bytes(data)) for seq, data in txs)

    def pending(self, local_id: str) -> list[bytes]:
        held = self.outbox.get(local_id, {})
        return [held[seq] for seq in sorted(held)]

    def drop_pending(self, local_id: str, seqs: list[int]) -> None:
        self._write()
        held = self.outbox.get(local_id, {})
        for seq in seqs:
            held.pop(seq, None)

    def get(self, key: str) -> str | None:
        return self.kv.get(key)

    def set(self, key: str, value: str) -> None:
        self._write()
        self.kv[key] = value

    def close(self) -> None:
        self.closed = True

    def reopen(self) -> MemoryStore:
        """The same data, as a restarted daemon finds it."""
        self.closed = False
        return self


# --- the network -------------------------------------------------------------------------


class Scheduler(Protocol):
    def call_later(self, delay_ms: int, fn: Callable[[], None], *, owner: str | None) -> None:
        """Run ``fn`` after ``delay_ms`` on the thread of daemon ``owner``."""


class Links(Protocol):
    def delays(self, src: str, dst: str) -> list[int]:
        """Delays of the copies of one message from ``src`` to ``dst``: [] when it is
        lost, several when it is duplicated."""

    def reachable(self, a: str, b: str) -> bool:
        """Whether ``a`` and ``b`` see each other (liveliness, queries)."""


class PerfectLinks:
    def delays(self, src: str, dst: str) -> list[int]:
        return [0]

    def reachable(self, a: str, b: str) -> bool:
        return True


@dataclass
class _Query:
    on_replies: RepliesHandler
    replies: list[tuple[str, bytes]] = field(default_factory=list)
    waiting: int = 0
    done: bool = False


class MemoryNetwork:
    def __init__(self, scheduler: Scheduler, links: Links | None = None) -> None:
        self.scheduler = scheduler
        self.links: Links = links or PerfectLinks()
        self.transports: dict[str, MemoryTransport] = {}
        self.taps: list[Callable[[str, str, bytes], None]] = []  # (sender, key, data)
        self.sent = 0

    def attach(self, name: str) -> MemoryTransport:
        old = self.transports.get(name)
        if old is not None:
            old.close()
        transport = MemoryTransport(self, name)
        self.transports[name] = transport
        return transport

    def _peers(self) -> list[MemoryTransport]:
        return [self.transports[n] for n in sorted(self.transports)]

    def _copies(self, src: str, dst: str) -> list[int]:
        return [0] if src == dst else self.links.delays(src, dst)

    def _later(self, delay: int, fn: Callable[[], None], owner: str) -> None:
        self.scheduler.call_later(delay, fn, owner=owner)

    def publish(
        self,
        src: MemoryTransport,
        key: str,
        data: bytes,
        only: Callable[[str], bool] | None = None,
    ) -> None:
        """Deliver to every subscriber (``only`` those it names: a simulated liar's way of
        telling peers different things)."""
        for tap in self.taps:
            tap(src.name, key, data)
        for dst in self._peers():
            if only is not None and not only(dst.name):
                continue
            handlers = [h for expr, h in dst.subscriptions if key_intersects(expr, key)]
            if not handlers:
                continue
            for delay in self._copies(src.name, dst.name):
                self.sent += 1
                self._later(delay, _deliver(dst, handlers, key, data), dst.name)

    def query(
        self, src: MemoryTransport, selector: str, on_replies: RepliesHandler, timeout_ms: int
    ) -> None:
        expr, _, text = selector.partition("?")
        params = parse_parameters(text)
        pending = _Query(on_replies)
        targets = []
        for dst in self._peers():
            if dst is not src and not self.links.reachable(src.name, dst.name):
                continue
            for queryable_expr, handler in dst.queryables:
                if key_intersects(queryable_expr, expr):
                    targets.append((dst, handler))
        pending.waiting = len(targets)

        def finish() -> None:
            if not pending.done:
                pending.done = True
                pending.on_replies(list(pending.replies))

        for dst, handler in targets:
            delays = self._copies(src.name, dst.name)
            if not delays:
                continue  # the query is lost: the timeout answers for this peer
            self._later(delays[0], self._answer(src, dst, handler, expr, params, pending), dst.name)
        if not targets:
            self._later(0, finish, src.name)
        self._later(timeout_ms, finish, src.name)

    def _answer(
        self,
        src: MemoryTransport,
        dst: MemoryTransport,
        handler: QueryHandler,
        expr: str,
        params: dict[str, str],
        pending: _Query,
    ) -> Callable[[], None]:
        def run() -> None:
            if dst.closed:
                return
            replies = handler(expr, params)
            delays = self._copies(dst.name, src.name)
            if not delays:
                return

            def arrive() -> None:
                if pending.done or src.closed:
                    return
                pending.replies.extend(replies)
                pending.waiting -= 1
                if pending.waiting == 0:
                    pending.done = True
                    pending.on_replies(list(pending.replies))

            self._later(delays[0], arrive, src.name)

        return run

    def refresh(self) -> None:
        """Tell every liveliness watcher what it can see now (after a change of links,
        tokens or daemons)."""
        for watcher in self._peers():
            for expr, handler, seen in watcher.watchers:
                now = {
                    token
                    for owner in self._peers()
                    if owner is watcher or self.links.reachable(watcher.name, owner.name)
                    for token in owner.tokens
                    if key_intersects(expr, token)
                }
                for token in sorted(now - seen):
                    self._later(0, _live(watcher, handler, token, True), watcher.name)
                for token in sorted(seen - now):
                    self._later(0, _live(watcher, handler, token, False), watcher.name)
                seen.clear()
                seen.update(now)


def _deliver(
    dst: MemoryTransport, handlers: list[SampleHandler], key: str, data: bytes
) -> Callable[[], None]:
    def run() -> None:
        if not dst.closed:
            for handler in handlers:
                if any(h is handler for _, h in dst.subscriptions):  # (not undeclared since)
                    handler(key, data)

    return run


def _live(
    dst: MemoryTransport, handler: LivelinessHandler, token: str, alive: bool
) -> Callable[[], None]:
    def run() -> None:
        if not dst.closed:
            handler(token, alive)

    return run


@dataclass(eq=False)
class _Subscribed:
    subscriptions: list[tuple[str, SampleHandler]]
    entry: tuple[str, SampleHandler]

    def undeclare(self) -> None:
        if self.entry in self.subscriptions:
            self.subscriptions.remove(self.entry)


class MemoryTransport:
    """One daemon's ``Transport`` on a ``MemoryNetwork``."""

    def __init__(self, network: MemoryNetwork, name: str) -> None:
        self.network = network
        self.name = name
        self.subscriptions: list[tuple[str, SampleHandler]] = []
        self.queryables: list[tuple[str, QueryHandler]] = []
        self.tokens: set[str] = set()
        self.watchers: list[tuple[str, LivelinessHandler, set[str]]] = []
        self.closed = False

    def publish(self, key: str, data: bytes, *, others_only: bool = False) -> None:
        if not self.closed:
            self.network.publish(
                self, key, data, (lambda n: n != self.name) if others_only else None
            )

    def publish_to(self, key: str, data: bytes, only: Callable[[str], bool]) -> None:
        if not self.closed:
            self.network.publish(self, key, data, only)

    def subscribe(self, key_expr: str, handler: SampleHandler) -> _Subscribed:
        entry = (key_expr, handler)
        self.subscriptions.append(entry)
        return _Subscribed(self.subscriptions, entry)

    def serve(self, key_expr: str, handler: QueryHandler) -> None:
        self.queryables.append((key_expr, handler))

    def query(self, selector: str, on_replies: RepliesHandler, *, timeout_ms: int) -> None:
        if self.closed:
            return
        self.network.query(self, selector, on_replies, timeout_ms)

    def declare_token(self, key: str) -> None:
        self.tokens.add(key)
        self.network.refresh()

    def watch_liveliness(self, key_expr: str, handler: LivelinessHandler) -> None:
        self.watchers.append((key_expr, handler, set()))
        self.network.refresh()

    def close(self) -> None:
        """The daemon is gone (stopped or crashed): nothing more reaches it or leaves it."""
        if self.closed:
            return
        self.closed = True
        self.subscriptions.clear()
        self.queryables.clear()
        self.tokens.clear()
        self.watchers.clear()
        if self.network.transports.get(self.name) is self:
            del self.network.transports[self.name]
        self.network.refresh()


# --- the ordered log ---------------------------------------------------------------------


def actor(name: str) -> Signer:
    """A deterministic signing identity for ``name`` (simulations and tests only)."""
    return Signer.from_seed(name, hashlib.sha256(f"flotilla-test/{name}".encode()).digest())


@dataclass
class MemoryLog:
    org: Signer
    genesis: CommittedBlock
    state: ChainState
    blocks: list[CommittedBlock] = field(default_factory=list)
    seqs: dict[str, int] = field(default_factory=dict)
    clock: int = 1_000
    rejected: list[tuple[Tx, str]] = field(default_factory=list)
    # What the proposer adds to each block, as a daemon's ``Engine.advise`` does.
    advise: Callable[[ChainState], dict[str, Any] | None] | None = None

    @classmethod
    def new(
        cls, org: Signer, name: str = "bcTaskAlloc1", *, strategy: str = "propose"
    ) -> MemoryLog:
        genesis = make_genesis(org, name, created_ms=1_000, nonce="00", strategy=strategy)
        return cls(org, genesis, genesis_state(genesis))

    def tx(self, signer: Signer, payload: dict[str, Any]) -> Tx:
        seq = self.seqs.get(signer.name, 0) + 1
        self.seqs[signer.name] = seq
        return sign_tx(signer, self.state.chain_id, seq, payload)

    def commit(self, txs: list[Tx], *, strict: bool = True) -> CommittedBlock:
        """Order ``txs`` into the next block. With ``strict`` a transaction the rules leave
        out is an error; otherwise it is recorded in ``rejected`` and its sender's sequence
        number is given back, as a real sender's outbox would be dropped."""
        self.clock += 10
        state = self.state
        proposer = get_proposer(state.validators, state.height + 1, 0)
        made = assemble_block(state, txs, proposer, timestamp_ms=self.clock)
        if made.rejected and strict:
            reasons = [(t.sender, t.payload.get("kind"), r) for t, r in made.rejected]
            raise ValueError(f"transactions rejected: {reasons}")
        self.rejected.extend(made.rejected)
        advice = self.advise(made.state) if self.advise is not None else None
        if advice is not None:  # bound to this block (ADVICE_SEQ), as a daemon's engine adds it
            signer = self.org if proposer == self.org.name else actor(proposer)
            advised = with_advice(state, made, sign_tx(signer, state.chain_id, ADVICE_SEQ, advice))
            if advised is None:  # the proposer's own advice: a rule refused what it made
                raise ValueError(f"advice rejected: {advice}")
            made = advised
        # Every validator precommits it (they are actors here: their keys follow from
        # their names).
        h = made.block.header
        votes = [
            sign_vote(actor(v), PRECOMMIT, h.chain_id, h.height, 0, made.block.block_hash)
            for v in state.validators
        ]
        cblock = CommittedBlock(made.block, make_commit(votes))
        self.state = apply_block(state, cblock)
        self.blocks.append(cblock)
        for sender in {t.sender for t, _ in made.rejected}:
            self.seqs[sender] = self.state.seqs.get(sender, 0)
        return cblock

    def share(self, *robots: Signer) -> None:
        members = [{"name": r.name, "key": r.public_key, "kind": "robot"} for r in robots]
        self.commit([self.tx(self.org, {"kind": "share", "members": members})])

    def post(self, payloads: list[dict[str, Any]]) -> None:
        self.commit([self.tx(self.org, p) for p in payloads])
