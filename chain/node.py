"""The blockchain controller of one daemon (paper section 3.3): the shell around the rules.

A ``Node`` owns the daemon's chains (``Replica``), its store and its transport. It carries
out the controller actions (create, share, join, stop perceiving, delete, duplicate,
insert transaction), replicates over Zenoh and emits percepts.

How a transaction travels: the sender signs it with its next sequence number, keeps it in
its outbox and publishes it on ``flotilla/v1/chain/<id>/tx`` (again every second until it
is committed). The validator admits it (``chain.rules.admit_tx``) into its mempool, orders
what it has into a block (``build_block``), writes the block to disk, then publishes it on
``.../block``. Every peer verifies a block (``apply_block``) before storing it. A peer that
missed blocks (late join, restart, partition, lost message) fetches them by height from the
others' queryables ``.../blocks/<peer>``; it does so when it joins, when a block arrives
ahead of its head, when a peer appears, and every few seconds.

Key expressions (``<id>`` a chain id, ``<name>`` a daemon name):
    flotilla/v1/peer/<name>                signed peer card (name, public key, kind)
    flotilla/v1/alive/<name>               liveliness token
    flotilla/v1/invite/<robot>             an organisation's invitation, pushed
    flotilla/v1/invites/<robot>/<org>      the same, pulled (queryable on the organisation)
    flotilla/v1/chain/<id>/tx              transactions
    flotilla/v1/chain/<id>/block           committed blocks
    flotilla/v1/chain/<id>/blocks/<name>   catch-up by height: ?from=<h>;limit=<n>
    flotilla/v1/status/<name>              a robot's signed status (capabilities, capacity,
                                           position) for the operators' page, every 5 s

Every message from the wire is decoded canonically, size-limited and verified; anything
else is rejected, logged and counted in ``Node.metrics``, and the node keeps running.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import secrets
import time
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

from alloc.allocation import compute_allocation
from chain.crypto import Signer, verify
from chain.encoding import TAG_INVITE, TAG_PEER, TAG_STATUS, decode, encode, sign_input
from chain.exceptions import (
    ChainError,
    Conflict,
    EncodingError,
    InvalidBlock,
    InvalidSignature,
    InvalidTransaction,
    NotFound,
    UnknownChain,
)
from chain.model import (
    KIND_ORGANISATION,
    KIND_ROBOT,
    ChainState,
    CommittedBlock,
    Member,
    Tx,
    is_name,
)
from chain.payloads import validate_payload_shape
from chain.rules import (
    MAX_BLOCK_BYTES,
    Admission,
    admit_tx,
    apply_block,
    apply_tx,
    build_block,
    genesis_state,
    get_proposer,
    make_genesis,
    sign_tx,
    validate_commit,
)
from chain.store import SqliteStore
from chain.terms import format_payload
from chain.transport import ZenohTransport

PREFIX = "flotilla/v1"
MAX_TX_BYTES = 256 * 1024
MAX_SMALL_BYTES = 64 * 1024
MAX_MEMPOOL = 10_000
CATCH_UP_BATCH = 64
RESEND_AFTER_S = 1.0
MAINTENANCE_EVERY_S = 1.0
CATCH_UP_EVERY_S = 3.0
STATUS_EVERY_S = 5.0
MAX_FUTURE_DRIFT_MS = 30_000
BATCH_WINDOW_S = 0.005

_log = logging.getLogger("flotilla.node")


class PeerLog(logging.LoggerAdapter):  # type: ignore[type-arg]
    """Attaches the daemon's name to every record (``record.peer``), so logs of several
    peers can be merged and filtered."""

    def process(self, msg: Any, kwargs: Any) -> tuple[Any, Any]:
        kwargs.setdefault("extra", {}).update(self.extra or {})
        return msg, kwargs


@dataclass
class Replica:
    """One chain as this node holds it."""

    local_id: str
    state: ChainState
    hashes: list[str]
    perceiving: bool = True
    private: bool = False
    source: str | None = None
    outbox: dict[int, tuple[Tx, float]] = field(default_factory=dict)
    mempool: dict[tuple[str, int], Tx] = field(default_factory=dict)
    lock: asyncio.Lock = field(default_factory=asyncio.Lock)
    txs: dict[str, int] = field(default_factory=dict)  # tx id -> height
    history: list[dict[str, Any]] = field(default_factory=list)  # allocation changes

    @property
    def chain_id(self) -> str:
        return self.state.chain_id

    def meta(self) -> dict[str, Any]:
        return {"perceiving": self.perceiving, "private": self.private, "source": self.source}


@dataclass(frozen=True)
class Invite:
    chain_id: str
    org: Member
    genesis: CommittedBlock
    raw: bytes


CommitHook = Callable[[Replica], None]
StatusProvider = Callable[[], dict[str, Any]]


def record_history(rep: Replica) -> None:
    """Append the allocation to the chain's history when it differs from the last entry."""
    a = compute_allocation(rep.state)
    entry = {
        "height": a.height,
        "status": a.status,
        "assignments": a.assignments,
        "value_milli": a.value_milli,
    }
    last = rep.history[-1] if rep.history else None
    if last is None or (last["status"], last["assignments"]) != (a.status, a.assignments):
        rep.history.append(entry)


class Node:
    def __init__(
        self,
        *,
        signer: Signer,
        kind: str,
        store: SqliteStore,
        transport: ZenohTransport,
        trusted_orgs: Iterable[str] = (),
        auto_join: bool = True,
        clock_ms: Callable[[], int] | None = None,
    ) -> None:
        self.signer = signer
        self.name = signer.name
        self.kind = kind
        self.store = store
        self.transport = transport
        self.trusted_orgs = set(trusted_orgs)
        self.auto_join = auto_join
        self.clock_ms = clock_ms or (lambda: int(time.time() * 1000))
        self.replicas: dict[str, Replica] = {}
        self.invites: dict[str, Invite] = {}
        self.metrics: Counter[str] = Counter()
        self.commit_hooks: list[CommitHook] = []
        self.listeners: dict[asyncio.Queue[dict[str, Any]], str | None] = {}
        self.peers_alive: set[str] = set()
        self.left: set[str] = set()  # chains deleted here: never re-joined automatically
        self.fleet: dict[str, dict[str, Any]] = {}  # robot name -> latest verified status
        self.status_provider: StatusProvider | None = None
        self.log = PeerLog(_log, {"peer": self.name})
        self._wake = asyncio.Event()
        self._tasks: set[asyncio.Task[Any]] = set()
        self._tg: asyncio.TaskGroup | None = None
        self._early: list[Any] = []  # spawned before run() began

    # --- lifecycle ---------------------------------------------------------------------

    def load(self) -> None:
        """Rebuild every chain from the store, verifying each block again."""
        for local_id, meta in self.store.chains().items():
            if meta.get("invite"):
                self._load_invite(local_id, meta)
                continue
            rows = self.store.blocks(local_id)
            if not rows:
                continue
            try:
                state = genesis_state(
                    CommittedBlock.from_json(decode(rows[0], max_size=MAX_BLOCK_BYTES))
                )
                hashes = [state.head_hash]
                rep = Replica(local_id, state, hashes)
                for row in rows[1:]:
                    cblock = CommittedBlock.from_json(decode(row, max_size=MAX_BLOCK_BYTES))
                    rep.state = apply_block(rep.state, cblock)
                    rep.hashes.append(rep.state.head_hash)
                    self._index(rep, cblock)
                    record_history(rep)
            except ChainError as exc:
                self.log.error("chain %s in the store does not verify: %s", local_id, exc)
                continue
            rep.perceiving = bool(meta.get("perceiving", True))
            rep.private = bool(meta.get("private", False))
            rep.source = meta.get("source")
            self.replicas[local_id] = rep
            self.log.info("loaded %s at height %d", local_id, rep.state.height)

    def _load_invite(self, chain_id: str, meta: dict[str, Any]) -> None:
        try:
            invite = self._parse_invite(bytes.fromhex(meta["invite"]))
        except (ChainError, ValueError, KeyError) as exc:
            self.log.warning("stored invitation %s unreadable: %s", chain_id, exc)
            return
        self.invites[chain_id] = invite
        if meta.get("left"):
            self.left.add(chain_id)

    async def run(self) -> None:
        """Declare the node on the network and run its loops until cancelled."""
        t = self.transport
        t.serve(f"{PREFIX}/peer/{self.name}", self._serve_card)
        t.subscribe(f"{PREFIX}/chain/*/tx", self._on_tx_message)
        t.subscribe(f"{PREFIX}/chain/*/block", self._on_block_message)
        t.serve(f"{PREFIX}/chain/*/blocks/{self.name}", self._serve_blocks)
        if self.kind == KIND_ORGANISATION:
            t.serve(f"{PREFIX}/invites/*/{self.name}", self._serve_invites)
        else:
            t.subscribe(f"{PREFIX}/invite/{self.name}", self._on_invite_message)
        t.subscribe(f"{PREFIX}/status/*", self._on_status_message)
        if self.kind == KIND_ROBOT:
            t.serve(f"{PREFIX}/status/{self.name}", self._serve_status)
        t.watch_liveliness(f"{PREFIX}/alive/*", self._on_liveliness)
        t.declare_token(f"{PREFIX}/alive/{self.name}")
        async with asyncio.TaskGroup() as tg:
            self._tg = tg
            for coro in self._early:
                self.spawn(coro)
            self._early.clear()
            tg.create_task(self._producer())
            tg.create_task(self._maintenance())
            for rep in list(self.replicas.values()):
                self.spawn(self.catch_up(rep))
            if self.kind == KIND_ROBOT:
                self.spawn(self.pull_invites())
            self.spawn(self.pull_statuses())

    def spawn(self, coro: Any) -> None:
        """Run a coroutine in the node's task group (held until ``run`` starts it)."""
        if self._tg is None:
            self._early.append(coro)
            return
        task = self._tg.create_task(self._guarded(coro))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _guarded(self, coro: Any) -> None:
        # One failed background job (a catch-up, a solve) must not take the node down.
        try:
            await coro
        except Exception:
            self.metrics["task-errors"] += 1
            self.log.exception("background task failed")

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

    def is_validator(self, rep: Replica) -> bool:
        return self.name in rep.state.validators and not rep.private

    def has_outbox(self, local_id: str) -> bool:
        rep = self.replicas.get(local_id)
        return bool(rep and rep.outbox)

    def read_block(self, rep: Replica, height: int) -> dict[str, Any]:
        rows = self.store.blocks(rep.local_id, height, 1)
        if not rows or height > rep.state.height:
            raise NotFound(f"no block {height} in {rep.local_id} (height {rep.state.height})")
        return dict(decode(rows[0], max_size=MAX_BLOCK_BYTES))

    def read_blocks(self, rep: Replica, start: int, limit: int) -> list[dict[str, Any]]:
        rows = self.store.blocks(rep.local_id, start, limit)
        return [dict(decode(row, max_size=MAX_BLOCK_BYTES)) for row in rows]

    def find_tx(self, rep: Replica, tx_id: str) -> dict[str, Any]:
        height = rep.txs.get(tx_id)
        if height is None:
            pending = [tx for tx, _ in rep.outbox.values() if tx.tx_id == tx_id]
            if pending:
                return {"tx_id": tx_id, "status": "pending", "tx": pending[0].to_json()}
            raise NotFound(f"no transaction {tx_id} in {rep.local_id}")
        block = self.read_block(rep, height)
        for tx in block["block"]["txs"]:
            if Tx.from_json(tx).tx_id == tx_id:
                return {"tx_id": tx_id, "status": "committed", "height": height, "tx": tx}
        raise NotFound(f"transaction {tx_id} not found in block {height}")

    # --- controller actions ------------------------------------------------------------

    def create_chain(
        self, name: str, validators: list[str] | None = None, strategy: str = "propose"
    ) -> Replica:
        """createBlockchain: a new chain whose creator is its only member and validator."""
        if self.kind != KIND_ORGANISATION:
            raise Conflict("only an organisation creates chains (robots are invited)")
        if not is_name(name):
            raise InvalidTransaction(f"chain name {name!r} must match [A-Za-z0-9_-]{{1,64}}")
        if validators not in (None, [], [self.name]):
            raise InvalidTransaction(
                "multi-validator chains are not supported yet: validators must be "
                f"[{self.name!r}] (the creator) or omitted"
            )
        cblock = make_genesis(
            self.signer,
            name,
            created_ms=self.clock_ms(),
            nonce=secrets.token_hex(8),
            strategy=strategy,
        )
        state = genesis_state(cblock)
        rep = Replica(state.chain_id, state, [state.head_hash])
        self.store.put_chain(rep.local_id, rep.meta())
        self.store.put_block(rep.local_id, 0, state.head_hash, encode(cblock.to_json()))
        self.replicas[rep.local_id] = rep
        self.log.info("createBlockchain %s", rep.local_id)
        return rep

    async def resolve_member(self, name: str, timeout: float = 2.0) -> Member:
        """A robot's public key from its signed peer card; two keys for one name is refused."""
        if not is_name(name):
            raise InvalidTransaction(f"member name {name!r} is not a valid name")
        replies = await self.transport.query(f"{PREFIX}/peer/{name}", timeout=timeout)
        found: dict[str, Member] = {}
        for _key, data in replies:
            try:
                card = self._parse_card(data)
            except ChainError as exc:
                self._reject("peer-card", str(exc))
                continue
            if card.name == name:
                found[card.key] = card
        if not found:
            raise NotFound(f"robot {name} is not reachable: its public key is unknown")
        if len(found) > 1:
            raise Conflict(f"two different keys claim the name {name}")
        member = next(iter(found.values()))
        if member.kind != KIND_ROBOT:
            raise Conflict(f"{name} is a {member.kind}, not a robot")
        return member

    async def share(self, local_id: str, members: list[Member]) -> list[str]:
        """shareBlockchain: add robots as members (one transaction); invitations follow the
        commit."""
        rep = self.writable(local_id)
        if rep.state.creator != self.name:
            raise Conflict("only the chain's creator shares it")
        new = [m for m in members if m.name not in rep.state.members]
        if not new:
            return []
        payload = {"kind": "share", "members": [m.to_json() for m in new]}
        return self.submit(local_id, [payload])

    async def join(self, chain_id: str) -> Replica:
        """joinBlockchain: take an invitation, fetch the chain from the peers."""
        if chain_id in self.replicas:
            return self.replicas[chain_id]
        invite = self.invites.get(chain_id)
        if invite is None:
            raise UnknownChain(f"{self.name} has no invitation to {chain_id}")
        state = genesis_state(invite.genesis)
        self.left.discard(chain_id)
        rep = Replica(chain_id, state, [state.head_hash])
        self.store.put_chain(chain_id, rep.meta())
        self.store.put_block(chain_id, 0, state.head_hash, encode(invite.genesis.to_json()))
        self.replicas[chain_id] = rep
        self.log.info("joinBlockchain %s (invited by %s)", chain_id, invite.org.name)
        await self.catch_up(rep)
        return rep

    async def set_perceiving(self, local_id: str, perceiving: bool) -> Replica:
        """stopPerceivingBlockchain (false) and its resumption (true)."""
        rep = self.replica(local_id)
        rep.perceiving = perceiving
        self.store.put_chain(local_id, rep.meta())
        self.log.info("perceiving %s: %s", local_id, perceiving)
        if perceiving:
            await self.catch_up(rep)
        return rep

    def delete(self, local_id: str) -> None:
        """deleteBlockchain: remove this node's copy (the others keep theirs).

        An invitation to the chain is kept, so the chain is listed as not joined and can
        be joined again on purpose, but it is never joined again automatically."""
        self.replica(local_id)
        del self.replicas[local_id]
        self.store.delete_chain(local_id)
        invite = self.invites.get(local_id)
        if invite is not None:
            self.left.add(local_id)
            self.store.put_chain(local_id, {"invite": invite.raw.hex(), "left": True})
        self.log.info("deleteBlockchain %s", local_id)

    def duplicate(self, local_id: str, name: str) -> Replica:
        """duplicateBlockchain: a private, read-only copy of the chain as it is now."""
        rep = self.replica(local_id)
        if not is_name(name):
            raise InvalidTransaction(f"copy name {name!r} must match [A-Za-z0-9_-]{{1,64}}")
        if name in self.replicas or name in self.invites:
            raise Conflict(f"a chain named {name} already exists here")
        copy = Replica(name, rep.state, list(rep.hashes), perceiving=False, private=True)
        copy.source = rep.local_id
        copy.txs = dict(rep.txs)
        self.store.put_chain(name, copy.meta())
        self.store.copy_blocks(rep.local_id, name)
        self.replicas[name] = copy
        self.log.info("duplicateBlockchain %s -> %s", local_id, name)
        return copy

    def projected(self, rep: Replica) -> ChainState:
        """The committed state with this node's own pending transactions applied."""
        state = rep.state
        for tx, _ in sorted(rep.outbox.values(), key=lambda item: item[0].seq):
            with contextlib.suppress(InvalidTransaction):
                state = apply_tx(state, tx, state.height + 1)
        return state

    def submit(self, local_id: str, payloads: list[dict[str, Any]]) -> list[str]:
        """insertTransaction: sign and send payloads, in order, all or none.

        Each is checked against the committed state plus this node's pending transactions,
        so a call that would be rejected by the chain fails here with the reason."""
        rep = self.writable(local_id)
        if self.name not in rep.state.members:
            raise InvalidTransaction(f"{self.name} is not (yet) a member of {local_id}")
        projected = self.projected(rep)
        seq = rep.state.seqs.get(self.name, 0) + len(rep.outbox)
        txs = []
        for i, payload in enumerate(payloads):
            validate_payload_shape(payload)
            tx = sign_tx(self.signer, rep.chain_id, seq + 1 + i, payload)
            size = len(encode(tx.to_json()))
            if size > MAX_TX_BYTES:
                raise InvalidTransaction(
                    f"transaction of {size} bytes exceeds the {MAX_TX_BYTES} peers accept"
                )
            try:
                projected = apply_tx(projected, tx, projected.height + 1)
            except InvalidTransaction as exc:
                where = f" (item {i})" if len(payloads) > 1 else ""
                raise InvalidTransaction(f"{exc}{where}") from exc
            txs.append(tx)
        now = time.monotonic()
        for tx in txs:
            rep.outbox[tx.seq] = (tx, now)
            self._send_tx(rep, tx)
        return [tx.tx_id for tx in txs]

    def _send_tx(self, rep: Replica, tx: Tx) -> None:
        if self.is_validator(rep):
            rep.mempool[(tx.sender, tx.seq)] = tx
            self._wake.set()
        else:
            self.transport.publish(f"{PREFIX}/chain/{rep.chain_id}/tx", encode(tx.to_json()))

    # --- percepts ----------------------------------------------------------------------

    def listen(self, local_id: str | None) -> asyncio.Queue[dict[str, Any]]:
        queue: asyncio.Queue[dict[str, Any]] = asyncio.Queue(maxsize=1000)
        self.listeners[queue] = local_id
        return queue

    def unlisten(self, queue: asyncio.Queue[dict[str, Any]]) -> None:
        self.listeners.pop(queue, None)

    def _emit(self, rep: Replica, event: dict[str, Any]) -> None:
        for queue, chain in list(self.listeners.items()):
            if chain not in (None, rep.local_id):
                continue
            try:
                queue.put_nowait(event)
            except asyncio.QueueFull:
                self.metrics["percepts-dropped"] += 1
                self.listeners.pop(queue, None)
                with contextlib.suppress(asyncio.QueueFull):
                    queue.get_nowait()
                    queue.put_nowait({"type": "lagged", "chain": rep.local_id})

    @staticmethod
    def percepts(local_id: str, cblock: CommittedBlock) -> list[dict[str, Any]]:
        """The percepts of one committed block: one per transaction, then the block."""
        block = cblock.block
        events: list[dict[str, Any]] = []
        for tx in block.txs:
            payload = dict(tx.payload)
            events.append(
                {
                    "type": "transaction",
                    "chain": local_id,
                    "height": block.height,
                    "tx_id": tx.tx_id,
                    "sender": tx.sender,
                    "seq": tx.seq,
                    "payload": payload,
                    "term": format_payload(payload),
                }
            )
        events.append(
            {
                "type": "block",
                "chain": local_id,
                "height": block.height,
                "hash": block.block_hash,
                "proposer": block.header.proposer,
                "timestamp_ms": block.header.timestamp_ms,
                "txs": len(block.txs),
            }
        )
        return events

    def past_percepts(self, rep: Replica, start: int, stop: int) -> list[dict[str, Any]]:
        """Percepts of the stored blocks ``start..stop`` (for a client that resumes)."""
        out: list[dict[str, Any]] = []
        for row in self.store.blocks(rep.local_id, start, max(stop - start + 1, 0)):
            cblock = CommittedBlock.from_json(decode(row, max_size=MAX_BLOCK_BYTES))
            out.extend(self.percepts(rep.local_id, cblock))
        return out

    # --- committing --------------------------------------------------------------------

    def _index(self, rep: Replica, cblock: CommittedBlock) -> None:
        for tx in cblock.block.txs:
            rep.txs[tx.tx_id] = cblock.block.height

    def _commit(self, rep: Replica, cblock: CommittedBlock, state: ChainState) -> None:
        """Store, adopt and announce a verified block (the store first: never lose it)."""
        data = encode(cblock.to_json())
        self.store.put_block(rep.local_id, cblock.block.height, cblock.block.block_hash, data)
        rep.state = state
        rep.hashes.append(state.head_hash)
        self._index(rep, cblock)
        record_history(rep)
        self._settle_outbox(rep)
        for tx in cblock.block.txs:
            rep.mempool.pop((tx.sender, tx.seq), None)
        self.metrics["blocks-committed"] += 1
        if self.is_validator(rep):
            self.transport.publish(f"{PREFIX}/chain/{rep.chain_id}/block", data)
            self._push_invites(rep, cblock)
        if rep.perceiving:
            for event in self.percepts(rep.local_id, cblock):
                self._emit(rep, event)
            for hook in list(self.commit_hooks):
                try:
                    hook(rep)
                except Exception:  # a percept consumer must not stop replication
                    self.log.exception("commit hook failed on %s", rep.local_id)

    def _settle_outbox(self, rep: Replica) -> None:
        """Drop own transactions that are committed; drop the rest if the first can no
        longer be committed (its sequence number would block every later one)."""
        committed = rep.state.seqs.get(self.name, 0)
        for seq in [s for s in rep.outbox if s <= committed]:
            del rep.outbox[seq]
        if not rep.outbox:
            return
        first = min(rep.outbox)
        tx, _ = rep.outbox[first]
        try:
            if first != committed + 1:
                raise InvalidTransaction(f"seq {first} after committed {committed}")
            apply_tx(rep.state, tx, rep.state.height + 1)
        except InvalidTransaction as exc:
            self.log.warning(
                "dropping %d pending transaction(s) on %s: %s", len(rep.outbox), rep.local_id, exc
            )
            self.metrics["tx-dropped"] += len(rep.outbox)
            rep.outbox.clear()

    def on_block(self, rep: Replica, cblock: CommittedBlock, *, live: bool) -> bool:
        """Verify and adopt a block that extends the head; True when adopted."""
        height = cblock.block.height
        if height <= rep.state.height:
            if height < len(rep.hashes) and rep.hashes[height] != cblock.block.block_hash:
                self._check_fork(rep, cblock)
            return False
        if height > rep.state.height + 1:
            return False
        if live and cblock.block.header.timestamp_ms > self.clock_ms() + MAX_FUTURE_DRIFT_MS:
            self._reject("block", f"block {height} timestamp too far in the future")
            return False
        try:
            state = apply_block(rep.state, cblock)
        except InvalidBlock as exc:
            self._reject("block", f"{rep.local_id} block {height}: {exc}")
            return False
        self._commit(rep, cblock, state)
        return True

    def _check_fork(self, rep: Replica, cblock: CommittedBlock) -> None:
        try:
            validate_commit(
                rep.state.members, rep.state.validators, rep.chain_id, cblock.block, cblock.commit
            )
        except InvalidBlock:
            self._reject("block", f"stale block {cblock.block.height} with a bad certificate")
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
            encode(cblock.to_json()).decode(),
        )

    # --- block production (validators) -------------------------------------------------

    async def _producer(self) -> None:
        while True:
            await self._wake.wait()
            self._wake.clear()
            await asyncio.sleep(BATCH_WINDOW_S)  # let a burst of transactions share a block
            for rep in list(self.replicas.values()):
                if rep.mempool and self.is_validator(rep):
                    try:
                        self._produce(rep)
                    except ChainError:  # e.g. the disk refused the block: retry on next wake
                        self.metrics["task-errors"] += 1
                        self.log.exception("could not produce a block on %s", rep.local_id)

    def _produce(self, rep: Replica) -> None:
        state = rep.state
        if get_proposer(state.validators, state.height + 1, 0) != self.name:
            return
        expected = dict(state.seqs)
        candidates: list[Tx] = []
        for (sender, seq), tx in sorted(rep.mempool.items(), key=lambda kv: kv[0][1]):
            if seq <= state.seqs.get(sender, 0):
                del rep.mempool[(sender, seq)]
                continue
            if seq == expected.get(sender, 0) + 1:
                candidates.append(tx)
                expected[sender] = seq
        if not candidates:
            return
        proposal = build_block(state, candidates, self.signer, timestamp_ms=self.clock_ms())
        for tx, reason in proposal.rejected:
            # The sender drops its later transactions too and re-signs from this sequence
            # number on, so those still waiting here are obsolete.
            for key in [k for k in rep.mempool if k[0] == tx.sender and k[1] >= tx.seq]:
                del rep.mempool[key]
            self._reject("tx", f"{tx.sender}#{tx.seq} left out of block: {reason}")
        if proposal.block.block.txs:
            self._commit(rep, proposal.block, proposal.state)
        if rep.mempool:
            self._wake.set()

    # --- wire handlers -----------------------------------------------------------------

    def _reject(self, what: str, reason: str) -> None:
        self.metrics[f"rejected-{what}"] += 1
        self.log.warning("rejected %s: %s", what, reason)

    def _chain_of(self, key: str) -> Replica | None:
        parts = key.split("/")
        if len(parts) < 4:
            return None
        rep = self.replicas.get(parts[3])
        if rep is None or rep.private:
            return None
        return rep

    def _on_tx_message(self, key: str, data: bytes) -> None:
        rep = self._chain_of(key)
        if rep is None or not self.is_validator(rep):
            return
        try:
            tx = Tx.from_json(decode(data, max_size=MAX_TX_BYTES))
        except EncodingError as exc:
            self._reject("tx", f"undecodable: {exc}")
            return
        verdict = admit_tx(rep.state, tx)
        if verdict.admission is Admission.REJECT:
            self._reject("tx", f"{tx.sender}#{tx.seq}: {verdict.reason}")
            return
        if verdict.admission is Admission.IGNORE:
            self.metrics["ignored-tx"] += 1
            return
        if len(rep.mempool) >= MAX_MEMPOOL and (tx.sender, tx.seq) not in rep.mempool:
            self._reject("tx", "mempool full")
            return
        # A FUTURE transaction (a sequence gap) waits in the mempool for its predecessors;
        # the producer takes each sender's transactions only in sequence.
        rep.mempool.setdefault((tx.sender, tx.seq), tx)
        self._wake.set()

    def _on_block_message(self, key: str, data: bytes) -> None:
        rep = self._chain_of(key)
        if rep is None or self.is_validator(rep) or not rep.perceiving:
            return
        try:
            cblock = CommittedBlock.from_json(decode(data, max_size=MAX_BLOCK_BYTES))
        except EncodingError as exc:
            self._reject("block", f"undecodable: {exc}")
            return
        if cblock.block.height > rep.state.height + 1:
            self.spawn(self.catch_up(rep))
            return
        self.on_block(rep, cblock, live=True)

    def _serve_blocks(self, key: str, params: dict[str, str]) -> list[tuple[str, bytes]]:
        rep = self._chain_of(key)
        if rep is None:
            return []
        try:
            start = max(int(params.get("from", "0")), 0)
            limit = min(max(int(params.get("limit", str(CATCH_UP_BATCH))), 1), CATCH_UP_BATCH)
        except ValueError:
            self._reject("query", f"bad catch-up parameters {params}")
            return []
        reply_key = f"{PREFIX}/chain/{rep.chain_id}/blocks/{self.name}"
        return [(reply_key, row) for row in self.store.blocks(rep.local_id, start, limit)]

    async def catch_up(self, rep: Replica) -> int:
        """Fetch and adopt the blocks this node is missing; returns how many it adopted."""
        if rep.private or self.is_validator(rep):
            return 0
        adopted = 0
        async with rep.lock:
            for _ in range(10_000):  # bounded: each round must adopt something
                if rep.local_id not in self.replicas or not rep.perceiving:
                    break
                start = rep.state.height + 1
                selector = (
                    f"{PREFIX}/chain/{rep.chain_id}/blocks/*?from={start};limit={CATCH_UP_BATCH}"
                )
                replies = await self.transport.query(selector, timeout=3.0)
                by_height: dict[int, list[CommittedBlock]] = {}
                for _key, data in replies:
                    try:
                        cblock = CommittedBlock.from_json(decode(data, max_size=MAX_BLOCK_BYTES))
                    except EncodingError as exc:
                        self._reject("block", f"catch-up reply undecodable: {exc}")
                        continue
                    by_height.setdefault(cblock.block.height, []).append(cblock)
                progressed = False
                while rep.state.height + 1 in by_height:
                    options = by_height.pop(rep.state.height + 1)
                    if not any(self.on_block(rep, c, live=False) for c in options):
                        break
                    progressed = True
                    adopted += 1
                if not progressed:
                    break
        if adopted:
            self.log.info(
                "caught up %d block(s) on %s, height %d", adopted, rep.local_id, rep.state.height
            )
        return adopted

    # --- peers and invitations ---------------------------------------------------------

    def card(self) -> bytes:
        body = {"name": self.name, "key": self.signer.public_key, "kind": self.kind}
        signature = self.signer.sign(sign_input(TAG_PEER, body))
        return encode({"card": body, "signature": signature})

    def _serve_card(self, key: str, params: dict[str, str]) -> list[tuple[str, bytes]]:
        return [(f"{PREFIX}/peer/{self.name}", self.card())]

    @staticmethod
    def _parse_card(data: bytes) -> Member:
        obj = decode(data, max_size=MAX_SMALL_BYTES)
        if not isinstance(obj, dict) or set(obj) != {"card", "signature"}:
            raise EncodingError("peer card malformed")
        body = obj["card"]
        if not isinstance(body, dict) or set(body) != {"name", "key", "kind"}:
            raise EncodingError("peer card body malformed")
        verify(body["key"], obj["signature"], sign_input(TAG_PEER, body))
        if not is_name(body["name"]) or body["kind"] not in (KIND_ROBOT, KIND_ORGANISATION):
            raise EncodingError("peer card name or kind malformed")
        return Member(body["name"], body["key"], body["kind"])

    def _invite_bytes(self, rep: Replica, robot: str) -> bytes:
        genesis = self.store.blocks(rep.local_id, 0, 1)[0]
        body = {
            "chain": rep.chain_id,
            "robot": robot,
            "org": {"name": self.name, "key": self.signer.public_key},
            "genesis": decode(genesis, max_size=MAX_BLOCK_BYTES),
        }
        return encode({"invite": body, "signature": self.signer.sign(sign_input(TAG_INVITE, body))})

    def _push_invites(self, rep: Replica, cblock: CommittedBlock) -> None:
        for tx in cblock.block.txs:
            if tx.payload.get("kind") == "share":
                for m in tx.payload["members"]:
                    key = f"{PREFIX}/invite/{m['name']}"
                    self.transport.publish(key, self._invite_bytes(rep, m["name"]))

    def _serve_invites(self, key: str, params: dict[str, str]) -> list[tuple[str, bytes]]:
        parts = key.split("/")
        robot = parts[3] if len(parts) > 3 else ""
        if not is_name(robot):
            return []
        out = []
        for rep in self.replicas.values():
            if rep.private or rep.state.creator != self.name:
                continue
            if robot in rep.state.members and rep.state.members[robot].kind == KIND_ROBOT:
                reply_key = f"{PREFIX}/invites/{robot}/{self.name}"
                out.append((reply_key, self._invite_bytes(rep, robot)))
        return out

    def _parse_invite(self, data: bytes) -> Invite:
        obj = decode(data, max_size=MAX_BLOCK_BYTES)
        if not isinstance(obj, dict) or set(obj) != {"invite", "signature"}:
            raise EncodingError("invitation malformed")
        body = obj["invite"]
        if not isinstance(body, dict) or set(body) != {"chain", "robot", "org", "genesis"}:
            raise EncodingError("invitation body malformed")
        org = body["org"]
        if not isinstance(org, dict) or set(org) != {"name", "key"}:
            raise EncodingError("invitation org malformed")
        verify(org["key"], obj["signature"], sign_input(TAG_INVITE, body))
        if body["robot"] != self.name:
            raise InvalidBlock(f"invitation is for {body['robot']}, not {self.name}")
        genesis = CommittedBlock.from_json(body["genesis"])
        genesis_state(genesis)  # verifies the genesis block and its certificate
        creator = genesis.block.genesis.creator if genesis.block.genesis else None
        if creator is None or (creator.name, creator.key) != (org["name"], org["key"]):
            raise InvalidBlock("invitation comes from someone other than the chain's creator")
        if genesis.block.genesis is None or genesis.block.genesis.chain_id != body["chain"]:
            raise InvalidBlock("invitation chain id does not match its genesis")
        return Invite(
            body["chain"], Member(org["name"], org["key"], KIND_ORGANISATION), genesis, data
        )

    def _trusts(self, org: Member) -> bool:
        if self.trusted_orgs:
            return org.key in self.trusted_orgs
        first = self.store.get("trusted_org")
        if first is None:
            self.store.set("trusted_org", org.key)
            self.log.info("trusting organisation %s (%s…) on first use", org.name, org.key[:16])
            return True
        return first == org.key

    def _on_invite_message(self, key: str, data: bytes) -> None:
        self._take_invite(data)

    def _take_invite(self, data: bytes) -> None:
        try:
            invite = self._parse_invite(data)
        except (ChainError, InvalidSignature) as exc:
            self._reject("invite", str(exc))
            return
        if not self._trusts(invite.org):
            self._reject("invite", f"organisation {invite.org.name} is not trusted")
            return
        if invite.chain_id in self.replicas:
            self.spawn(self.catch_up(self.replicas[invite.chain_id]))
            return
        if invite.chain_id not in self.invites:
            self.invites[invite.chain_id] = invite
            self.store.put_chain(invite.chain_id, {"invite": data.hex()})
            self.log.info("invited to %s by %s", invite.chain_id, invite.org.name)
        if self.auto_join and invite.chain_id not in self.left:
            self.spawn(self.join(invite.chain_id))

    async def pull_invites(self) -> None:
        replies = await self.transport.query(f"{PREFIX}/invites/{self.name}/*", timeout=2.0)
        for _key, data in replies:
            self._take_invite(data)

    def _on_liveliness(self, key: str, alive: bool) -> None:
        peer = key.rsplit("/", 1)[-1]
        if not alive:
            self.peers_alive.discard(peer)
            return
        if peer == self.name or peer in self.peers_alive:
            return
        self.peers_alive.add(peer)
        # A peer came (back): it may hold blocks, invitations or a status we missed.
        for rep in list(self.replicas.values()):
            self.spawn(self.catch_up(rep))
        self.spawn(self.pull_statuses())
        if self.kind == KIND_ROBOT:
            self.spawn(self.pull_invites())

    # --- robot status (for the operators' page) ------------------------------------------

    def status_bytes(self) -> bytes | None:
        if self.status_provider is None:
            return None
        body = {"name": self.name, "key": self.signer.public_key, **self.status_provider()}
        signature = self.signer.sign(sign_input(TAG_STATUS, body))
        return encode({"status": body, "signature": signature})

    def publish_status(self) -> None:
        data = self.status_bytes()
        if data is not None:
            self.transport.publish(f"{PREFIX}/status/{self.name}", data)
            self._on_status_message(f"{PREFIX}/status/{self.name}", data)

    def _serve_status(self, key: str, params: dict[str, str]) -> list[tuple[str, bytes]]:
        data = self.status_bytes()
        return [] if data is None else [(f"{PREFIX}/status/{self.name}", data)]

    def known_key(self, name: str) -> str | None:
        for rep in self.replicas.values():
            member = rep.state.members.get(name)
            if member is not None:
                return member.key
        return None

    def _on_status_message(self, key: str, data: bytes) -> None:
        try:
            obj = decode(data, max_size=MAX_SMALL_BYTES)
            if not isinstance(obj, dict) or set(obj) != {"status", "signature"}:
                raise EncodingError("status malformed")
            body = obj["status"]
            if not isinstance(body, dict) or not is_name(body.get("name")):
                raise EncodingError("status body malformed")
            verify(str(body.get("key")), obj["signature"], sign_input(TAG_STATUS, body))
        except (ChainError, InvalidSignature) as exc:
            self._reject("status", str(exc))
            return
        known = self.known_key(body["name"])
        if known is not None and known != body["key"]:
            self._reject("status", f"status for {body['name']} signed by a key not its own")
            return
        self.fleet[body["name"]] = dict(body)

    async def pull_statuses(self) -> None:
        for _key, data in await self.transport.query(f"{PREFIX}/status/*", timeout=2.0):
            self._on_status_message(_key, data)

    async def _maintenance(self) -> None:
        last_catch_up = time.monotonic()
        last_status = 0.0
        while True:
            await asyncio.sleep(MAINTENANCE_EVERY_S)
            now = time.monotonic()
            if now - last_status >= STATUS_EVERY_S:
                last_status = now
                self.publish_status()
            for rep in list(self.replicas.values()):
                if self.is_validator(rep) or rep.private:
                    continue
                for seq, (tx, sent) in list(rep.outbox.items()):
                    if now - sent >= RESEND_AFTER_S:
                        rep.outbox[seq] = (tx, now)
                        self._send_tx(rep, tx)
            if now - last_catch_up >= CATCH_UP_EVERY_S:
                last_catch_up = now
                for rep in list(self.replicas.values()):
                    if rep.perceiving:
                        self.spawn(self.catch_up(rep))
