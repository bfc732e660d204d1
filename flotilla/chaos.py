"""Deterministic simulation of a whole fleet under faults (``make chaos``).

The real nodes (``chain.node.Node``: consensus, chain rules, sync, the vote log) and the
real allocators (``robotd.bidder.Bidder``) of an organisation and its robots run in one
process over the in-memory transport and store (``chain.memory``), on a virtual clock.
A seeded scheduler decides everything that would be chance on real machines: the delay,
loss, duplication and order of every message, and when peers crash and restart (from
their stored chain and vote log), freeze and thaw, fall into partitions, find their disk
full or their clock skewed; one validator may be a liar that signs two votes for one
slot and tells different peers different things. The same seed gives the same run, to
the message: ``python -m flotilla.chaos --seed N --verbose`` replays a failure.

Checked after every block any peer adopts, and at the end of a run:
- agreement: every honest peer holds the same block at every height;
- nothing committed is lost or rewritten: a restarted peer reloads what it had;
- the same state everywhere: the same state root at every height (so the same
  allocation, which is a function of the state);
- no honest validator signs two different votes for one (height, round, type), across
  its restarts;
- progress: once the faults heal, every peer reaches the same head, the mission (and a
  second one posted after the healing) is allocated and ``final`` everywhere.

Run ``python -m flotilla.chaos --seeds 1000`` for a table of seeds, faults injected by
kind, blocks committed and violations.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import heapq
import logging
import multiprocessing
import random
import sys
import time
import traceback
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from functools import partial
from typing import Any

from alloc.allocation import compute_allocation, get_provisional
from alloc.bundles import block_quote
from alloc.case_study import CASE_STUDY_MISSION, CASE_STUDY_PROFILES
from alloc.problem import Problem
from alloc.simulation import MemoSolver
from alloc.utility import RobotProfile
from chain.consensus import Timeouts
from chain.crypto import Signer
from chain.encoding import decode, encode
from chain.exceptions import ChainError
from chain.memory import MemoryNetwork, MemoryStore, MemoryTransport, actor
from chain.mission import mission_payloads
from chain.model import KIND_ORGANISATION, KIND_ROBOT, CommittedBlock, Member
from chain.node import Node
from chain.privacy import NONCE_BYTES, open_sealed, seal
from chain.replica import Replica
from chain.validators import quorum
from chain.votes import (
    PRECOMMIT,
    PREVOTE,
    Proposal,
    Vote,
    decode_consensus,
    sign_proposal,
    sign_vote,
)
from chain.wire import MAX_CONSENSUS_BYTES, chain_of_key
from robotd.bidder import Bidder

BASE_MS = 1_750_000_000_000  # virtual wall-clock time of the simulation's start
LEASE_MS = 1000  # a frozen or cut-off peer disappears from the others' liveliness after it
SOLVE_MS = 20
MISSION_TIMEOUT_MS = 20_000
CONVERGE_MS = 90_000


def _pair(tid: str, first: str, second: str) -> dict[str, Any]:
    """A CN task of two leaves in regionA, worth 6 each: two robots' work, all or none."""
    leaves = [
        {"id": f"{tid}.{i}", "name": "job", "region": "regionA", "role": role, "reward": 6}
        for i, role in ((1, first), (2, second))
    ]
    return {"id": tid, "name": "job", "type": "CN", "subtasks": leaves}


# On a bundles chain the first mission has three such tasks in an odd cycle (USV1 and a
# drone, the two drones, USV1 and a drone, each robot taking one unit): the bids' best
# fractional allocation does each half (18) where a whole one does one and a single
# task (17), so the proposers' search runs under the faults (``alloc.bundles.Search``).
SEARCH_TASKS = [
    _pair("c1", "collector", "mapper"),
    _pair("c2", "mapper", "mapper"),
    _pair("c3", "collector", "mapper"),
]
SECOND_MISSION = {
    "tasks": [
        {"id": "t7", "name": "collectWater", "region": "regionB", "role": "collector"},
        {"id": "t8", "name": "takeImage", "region": "regionB", "role": "mapper", "reward": 9},
    ]
}


FAULTS = (
    "crash",
    "crash-on-decide",
    "freeze",
    "partition",
    "loss",
    "disk",
    "skew",
    "equivocation",
    "death",
)


class Violation(Exception):
    pass


# --- time ------------------------------------------------------------------------------


class Scheduler:
    """Virtual time: events run in (time, order of scheduling). An event belongs to a peer
    (``owner``): a crashed peer's events are dropped, a frozen peer's wait for its thaw."""

    def __init__(self) -> None:
        self.now = 0
        self._queue: list[tuple[int, int, str | None, int, Callable[[], None]]] = []
        self._seq = 0
        self.incarnation: Counter[str] = Counter()
        self.frozen: dict[str, list[Callable[[], None]]] = {}
        self.steps = 0
        self.before_event: Callable[[str | None], None] | None = None  # given the owner

    def call_later(self, delay_ms: int, fn: Callable[[], None], *, owner: str | None) -> None:
        self._seq += 1
        inc = self.incarnation[owner] if owner is not None else 0
        heapq.heappush(self._queue, (self.now + max(delay_ms, 0), self._seq, owner, inc, fn))

    def next_time(self) -> int | None:
        return self._queue[0][0] if self._queue else None

    def step(self) -> bool:
        if not self._queue:
            return False
        at, _, owner, inc, fn = heapq.heappop(self._queue)
        self.now = max(self.now, at)
        self.steps += 1
        if owner is not None:
            if inc != self.incarnation[owner]:
                return True  # the peer crashed since: its pending work died with it
            if owner in self.frozen:
                self.frozen[owner].append(fn)
                return True
        if self.before_event is not None:
            self.before_event(owner)
        fn()
        return True

    def run_until(self, t: int, stop: Callable[[], bool] | None = None) -> None:
        while self._queue and self._queue[0][0] <= t:
            self.step()
            if stop is not None and stop():
                return
        self.now = max(self.now, t)

    def freeze(self, owner: str) -> None:
        self.frozen.setdefault(owner, [])

    def thaw(self, owner: str) -> None:
        for fn in self.frozen.pop(owner, []):
            self.call_later(0, fn, owner=owner)

    def crash(self, owner: str) -> None:
        self.incarnation[owner] += 1
        self.frozen.pop(owner, None)


@dataclass(eq=False)
class _Timer:
    cancelled: bool = False

    def cancel(self) -> None:
        self.cancelled = True


@dataclass
class SimClock:
    """One peer's clock: virtual time, skewed as its peer's clock is."""

    scheduler: Scheduler
    owner: str
    skew_ms: int = 0

    def now_ms(self) -> int:
        return BASE_MS + self.scheduler.now + self.skew_ms

    def call_later(self, delay_ms: int, fn: Callable[[], None]) -> _Timer:
        timer = _Timer()

        def run() -> None:
            if not timer.cancelled:
                fn()

        self.scheduler.call_later(delay_ms, run, owner=self.owner)
        return timer


# --- the network's faults --------------------------------------------------------------


@dataclass
class ChaosLinks:
    rng: random.Random
    drop: float = 0.0
    duplicate: float = 0.0
    max_delay_ms: int = 5
    groups: list[set[str]] = field(default_factory=list)  # a partition, when not empty
    unreachable: set[str] = field(default_factory=set)  # frozen past the lease

    def reachable(self, a: str, b: str) -> bool:
        if a == b:
            return True
        if a in self.unreachable or b in self.unreachable:
            return False
        return not self.groups or any(a in g and b in g for g in self.groups)

    def delays(self, src: str, dst: str) -> list[int]:
        if not self.reachable(src, dst):
            return []
        if self.drop and self.rng.random() < self.drop:
            return []
        first = self.rng.randint(1, self.max_delay_ms)
        if self.duplicate and self.rng.random() < self.duplicate:
            return [first, first + self.rng.randint(0, self.max_delay_ms)]
        return [first]


# --- peers ---------------------------------------------------------------------------


@dataclass
class Peer:
    name: str
    kind: str
    signer: Signer
    profile: RobotProfile | None = None
    store: MemoryStore = field(default_factory=MemoryStore)
    node: Node | None = None
    bidder: Bidder | None = None
    transport: MemoryTransport | None = None
    liar: bool = False
    skew_ms: int = 0
    rng: random.Random = field(default_factory=random.Random)

    @property
    def up(self) -> bool:
        return self.node is not None


@dataclass
class Config:
    seed: int
    strategy: str
    validators: tuple[str, ...]
    robots: tuple[str, ...]
    liars: tuple[str, ...]
    dead: str | None  # a robot validator that crashes during the faults and stays down
    fault_ms: int
    plan: list[tuple[int, str, dict[str, Any]]]  # (at, kind, details)
    work: list[tuple[int, str, dict[str, Any]]]  # what the peers are asked to do meanwhile


def make_config(
    seed: int,
    *,
    fault_ms: int = 15_000,
    faults: bool = True,
    validators: tuple[str, ...] | None = None,
    liars: tuple[str, ...] | None = None,
    strategy: str | None = None,
) -> Config:
    """Everything a seed decides before the run starts (``validators``, ``liars`` and
    ``strategy``, when given, replace what the seed would choose)."""
    rng = random.Random(seed)
    drawn_strategy = rng.choice(["market", "propose"])
    strategy = drawn_strategy if strategy is None else strategy
    robots = ("USV1", "UAV1", "UAV2") + (("UAV3",) if rng.random() < 0.3 else ())
    layout = rng.choice(["org", "three", "four", "four", "robots"])
    drawn = {
        "org": ("org",),
        "three": ("org", "UAV1", "UAV2"),
        "four": ("org", "USV1", "UAV1", "UAV2"),
        "robots": ("USV1", "UAV1", "UAV2", "org"),
    }[layout]
    liar = (rng.choice(drawn),) if len(drawn) >= 4 and rng.random() < 0.4 else ()
    validators = drawn if validators is None else validators
    liars = liar if liars is None else liars
    # One fault in four validators is all they bear: a liar, or one that dies for good (then
    # the other three must decide on their own, exactly a quorum, after the healing).
    robot_validators = [v for v in validators if v != "org"]
    dead = None
    if not liars and len(validators) >= 4 and rng.random() < 0.3:
        dead = rng.choice(robot_validators)
    plan: list[tuple[int, str, dict[str, Any]]] = []
    if faults:
        peers = ["org", *robots]
        for _ in range(rng.randint(2, 7)):
            at = rng.randint(0, fault_ms - 500)
            kind = rng.choice(
                ["crash", "freeze", "partition", "loss", "disk", "skew", "crash-on-decide"]
            )
            span = rng.randint(200, 5000)
            if kind in ("crash", "freeze", "disk", "skew", "crash-on-decide"):
                who = rng.choice(peers)
                plan.append((at, kind, {"peer": who, "ms": span, "skew": rng.randint(-2000, 2000)}))
            elif kind == "partition":
                shuffled = rng.sample(peers, len(peers))
                cut = rng.randint(1, len(peers) - 1)
                plan.append(
                    (at, kind, {"groups": [set(shuffled[:cut]), set(shuffled[cut:])], "ms": span})
                )
            else:
                drop, dup = rng.choice([0.05, 0.2, 0.5]), rng.choice([0.0, 0.1, 0.3])
                delay = rng.choice([5, 50, 400])
                plan.append((at, kind, {"drop": drop, "dup": dup, "delay": delay, "ms": span}))
        plan.sort(key=lambda p: p[0])
    # Work during the faults, so that blocks are being decided while they strike: notes
    # from every member, and robots whose capacity changes (they re-plan and re-bid).
    work: list[tuple[int, str, dict[str, Any]]] = []
    at = 0
    while at < fault_ms:
        at += rng.randint(100, 700)
        who = rng.choice(["org", *robots])
        roll = rng.random()
        if who != "org" and roll < 0.25:
            work.append((at, "capacity", {"peer": who, "max_tasks": rng.randint(0, 2)}))
        elif who != "org" and roll < 0.35:
            work.append((at, rng.choice(["done", "failed"]), {"peer": who}))
        elif who == "org" and roll < 0.1:  # a new chain key, while faults strike
            work.append((at, "rotate", {"peer": who}))
        elif who == "org" and roll < 0.16:  # a task cancelled (refused once work is done)
            work.append((at, "cancel", {"peer": who, "task": "t3"}))
        elif who != "org" and roll < 0.41:  # a robot paused (by itself) or resumed
            work.append((at, "pause", {"peer": who, "paused": roll < 0.38}))
        else:
            work.append((at, "note", {"peer": who, "n": at}))
    if dead is not None:
        plan.append((rng.randint(0, fault_ms - 500), "death", {"peer": dead}))
        plan.sort(key=lambda p: p[0])
    return Config(seed, strategy, validators, robots, liars, dead, fault_ms, plan, work)


def _profile(name: str) -> RobotProfile:
    if name in CASE_STUDY_PROFILES:
        return CASE_STUDY_PROFILES[name]
    return RobotProfile(name, frozenset({"fly", "camera"}), 2, position=(30.0, 10.0))


@dataclass
class Result:
    seed: int
    config: Config
    faults: Counter[str]
    blocks: int
    violations: list[str]
    digest: str
    virtual_ms: int
    steps: int
    outcomes: Counter[str] = field(default_factory=Counter)

    @property
    def ok(self) -> bool:
        return not self.violations


class World:
    def __init__(self, config: Config, *, timeouts: Timeouts | None = None) -> None:
        self.config = config
        self.rng = random.Random(config.seed * 7919 + 1)
        self.scheduler = Scheduler()
        self.links = ChaosLinks(random.Random(config.seed * 104729 + 3))
        self.net = MemoryNetwork(self.scheduler, self.links)
        self.timeouts = timeouts or Timeouts()
        self.solver = MemoSolver()
        self.peers: dict[str, Peer] = {}
        self.faults: Counter[str] = Counter()
        self.violations: list[str] = []
        self.canonical: dict[int, str] = {}
        self.roots: dict[int, str] = {}
        self.history: dict[str, dict[int, str]] = {}  # what each peer committed, by height
        self.votes: dict[tuple[str, int, int, str], str | None] = {}
        self.proposals: dict[tuple[int, int, str], int] = {}  # (h, r, block) -> valid round
        self.polkas: dict[tuple[int, int, str], set[str]] = {}  # (h, r, block) -> prevoters
        self.locks: dict[tuple[str, int], tuple[int, str]] = {}  # (validator, h) -> its lock
        self.q = quorum(len(config.validators))
        self.digest = hashlib.sha256()
        self.chain_id: str | None = None
        self.outcomes: Counter[str] = Counter()
        self.armed: dict[str, int] = {}  # peer -> how long it stays down after it crashes
        self.outcomes_at: dict[int, bool] = {}
        self.lost_before: set[str] = set()
        self.net.taps.append(self._tap)
        org = Peer("org", KIND_ORGANISATION, actor("org"), rng=random.Random(self.rng.random()))
        self.peers["org"] = org
        for name in config.robots:
            self.peers[name] = Peer(
                name, KIND_ROBOT, actor(name), _profile(name), rng=random.Random(self.rng.random())
            )
        for name in config.liars:
            self.peers[name].liar = True
        self.plot = Conspiracy(random.Random(config.seed * 31 + 7))

    # --- peers' lives ---------------------------------------------------------------

    def start(self, peer: Peer) -> None:
        transport = self.net.attach(peer.name)
        peer.transport = transport
        clock = SimClock(self.scheduler, peer.name, peer.skew_ms)
        node = Node(
            signer=peer.signer,
            kind=peer.kind,
            store=peer.store.reopen(),
            transport=_Liar(transport, peer.signer, self.plot) if peer.liar else transport,
            clock=clock,
            random_bytes=peer.rng.randbytes,
            strict=True,
            timeouts=self.timeouts,
            trusted_orgs=(actor("org").public_key,),  # the robots' `organisations`
        )
        if isinstance(node.transport, _Liar):
            node.transport.keys = lambda chain_id: node.replicas[chain_id].keys
        node.engine.advise = block_quote  # as daemons do: a bundles chain's blocks quote
        node.observers.append(partial(self._observe, peer))
        node.load()
        for rep in node.replicas.values():
            self._check_reloaded(peer, rep)
        if peer.profile is not None:
            peer.bidder = Bidder(node, peer.profile, self._solve(peer))
        peer.node = node
        node.start()
        if peer.bidder is not None:
            peer.bidder.kick()

    def _solve(self, peer: Peer) -> Callable[[Problem, Callable[[dict[str, str]], None]], None]:
        def solve(problem: Problem, done: Callable[[dict[str, str]], None]) -> None:
            answer = self.solver(problem)
            if peer.node is not None:
                peer.node.later(SOLVE_MS, lambda: done(answer))

        return solve

    def crash(self, peer: Peer) -> None:
        if peer.node is None:
            return
        peer.node.stop()
        if peer.transport is not None:
            peer.transport.close()
        peer.store.close()
        peer.node = peer.bidder = peer.transport = None
        self.scheduler.crash(peer.name)

    # --- invariants ----------------------------------------------------------------

    def _tap(self, sender: str, key: str, data: bytes) -> None:
        """Every consensus message anyone sends. An honest validator must never sign two
        votes for one slot; it precommits a block only after a polka for it; and once it
        precommitted a block, it prevotes another in a later round only for a proposal
        that shows a polka for that one no older than its lock."""
        if not key.endswith("/consensus"):
            return
        node = self.peers[sender].node
        rep = node.replicas.get(chain_of_key(key) or "") if node is not None else None
        try:  # the world reads what the sender sealed with the sender's keys
            plain = open_sealed(rep.keys if rep is not None else {}, key, data)
            message = decode_consensus(decode(plain, max_size=MAX_CONSENSUS_BYTES))
        except ChainError:
            return  # the peers refuse it too
        if isinstance(message, Proposal):
            self.proposals.setdefault(
                (message.height, message.round, message.block.block_hash), message.valid_round
            )
            return
        h, r, block = message.height, message.round, message.block
        if message.type == PREVOTE and block is not None:
            self.polkas.setdefault((h, r, block), set()).add(message.validator)
        if self.peers[sender].liar:
            return
        who = message.validator
        slot = (who, h, r, message.type)
        if slot in self.votes and self.votes[slot] != block:
            self.violate(f"{who} (honest) signed two {message.type}s at {slot[1:3]}")
        self.votes.setdefault(slot, block)
        if block is None:
            return
        if message.type == PRECOMMIT:
            if len(self.polkas.get((h, r, block), ())) < self.q:
                self.violate(f"{who} precommitted at {(h, r)} without a polka")
            last = self.locks.get((who, h))
            if last is None or last[0] < r:
                self.locks[(who, h)] = (r, block)
            return
        self._check_lock(who, h, r, block)

    def _check_lock(self, who: str, h: int, r: int, block: str) -> None:
        lock = self.locks.get((who, h))
        if lock is None or lock[1] == block or lock[0] >= r:
            return
        vr = self.proposals.get((h, r, block), -1)
        if vr < lock[0] or len(self.polkas.get((h, vr, block), ())) < self.q:
            self.violate(f"lock broken: {who}, locked at {lock}, prevoted another at {(h, r)}")

    def _observe(self, peer: Peer, rep: Replica, cblock: CommittedBlock, live: bool) -> None:
        self._check_block(peer, rep, cblock)
        if peer.name in self.armed and rep.machine is not None:
            # It has just decided (the block is on its disk) and not yet told anyone.
            ms = self.armed.pop(peer.name)
            self.crash(peer)
            self.scheduler.call_later(ms, lambda: self._restart(peer), owner=None)

    def _check_block(self, peer: Peer, rep: Replica, cblock: CommittedBlock) -> None:
        height, block_hash = cblock.block.height, cblock.block.block_hash
        self.digest.update(f"{self.scheduler.now}|{peer.name}|{height}|{block_hash}".encode())
        if peer.liar:
            return
        known = self.canonical.setdefault(height, block_hash)
        if known != block_hash:
            self.violate(
                f"agreement: {peer.name} committed {block_hash[:12]} at height {height}, "
                f"others {known[:12]}"
            )
        # The node checked that the state it derived has the root the header claims.
        root = self.roots.setdefault(height, cblock.block.header.state_root)
        if root != cblock.block.header.state_root:
            self.violate(f"state: {peer.name} derives another state at height {height}")
        self.history.setdefault(peer.name, {})[height] = block_hash
        if peer.name == "org" or self.outcomes_at.get(height) is not None:
            return
        self.outcomes_at[height] = True
        for tx in cblock.block.txs:
            kind = tx.payload.get("kind")
            if kind in ("done", "failed"):
                self.outcomes[f"tasks {kind}"] += 1
            elif kind == "cancel":
                self.outcomes["tasks cancelled"] += 1
            elif kind == "pause":
                self.outcomes["robots paused" if tx.payload["paused"] else "robots resumed"] += 1
            elif kind == "quote" and tx.payload.get("search", {}).get("path"):
                self.outcomes["search nodes quoted"] += 1
            elif kind == "agree" and "search" in tx.payload:
                self.outcomes["passes"] += 1
        lost = rep.state.lost
        self.outcomes["robots lost"] += len(lost - self.lost_before)
        self.outcomes["robots back"] += len(self.lost_before - lost)
        self.lost_before = set(lost)

    def _check_reloaded(self, peer: Peer, rep: Replica) -> None:
        """A restarted peer must reload every block it committed, unchanged."""
        for height, block_hash in sorted(self.history.get(peer.name, {}).items()):
            if height >= len(rep.hashes):
                self.violate(
                    f"lost: {peer.name} reloaded {len(rep.hashes) - 1} blocks, had {height}"
                )
            if rep.hashes[height] != block_hash:
                self.violate(f"rewritten: {peer.name} reloaded another block at height {height}")

    def violate(self, what: str) -> None:
        self.violations.append(f"t={self.scheduler.now}ms {what}")
        raise Violation(what)

    # --- the run -----------------------------------------------------------------------

    def run(self) -> Result:
        try:
            self._run()
        except Violation:
            pass
        except Exception as exc:  # a peer's handler raised: a bug, never noise
            tb = traceback.format_exception(exc)
            self.violations.append(f"t={self.scheduler.now}ms exception: {''.join(tb[-6:])}")
        heights = [
            len(p.node.replicas[self.chain_id].hashes) - 1
            for p in self.peers.values()
            if p.node is not None and self.chain_id in p.node.replicas
        ]
        return Result(
            self.config.seed,
            self.config,
            self.faults,
            max(heights, default=0),
            self.violations,
            self.digest.hexdigest(),
            self.scheduler.now,
            self.scheduler.steps,
            self.outcomes,
        )

    def _run(self) -> None:
        for peer in self.peers.values():
            self.start(peer)
        self.scheduler.run_until(200)
        org = self.peers["org"].node
        assert org is not None
        robots = {
            n: Member(n, p.signer.public_key, KIND_ROBOT)
            for n, p in self.peers.items()
            if n != "org"
        }
        rep = org.create_chain(
            "sim",
            list(self.config.validators),
            self.config.strategy,
            [robots[v] for v in self.config.validators if v in robots],
        )
        self.chain_id = rep.chain_id
        org.share(rep.local_id, [m for n, m in robots.items() if n not in self.config.validators])
        mission: dict[str, Any] = dict(CASE_STUDY_MISSION)
        if self.config.strategy == "bundles":
            mission["tasks"] = [*mission["tasks"], *SEARCH_TASKS]
        org.submit(rep.local_id, mission_payloads(mission))
        self.scheduler.run_until(self.scheduler.now + MISSION_TIMEOUT_MS, self._mission_committed)
        if not self._mission_committed():
            self.violate("the mission was not committed before any fault")
        start = self.scheduler.now
        for at, kind, details in self.config.plan:
            self.scheduler.call_later(at, partial(self._inject, kind, details), owner=None)
        for at, kind, details in self.config.work:
            self.scheduler.call_later(at, partial(self._work, kind, details), owner=None)
        self._liar_on(True)
        self.scheduler.run_until(start + self.config.fault_ms)
        self._heal()
        self.scheduler.run_until(self.scheduler.now + 500)
        org = self.peers["org"].node
        assert org is not None
        copy = org.replicas.get(self.chain_id or "")
        if copy is not None:  # the robots paused meanwhile bid again on what comes next
            resume = [
                {"kind": "pause", "robot": r, "paused": False} for r in sorted(copy.state.paused)
            ]
            if resume:  # (refused if a robot resumed itself meanwhile: then it is)
                with contextlib.suppress(ChainError):
                    org.submit(self.chain_id, resume)
                self.scheduler.run_until(self.scheduler.now + 5_000, lambda: not copy.outbox)
        self._post_when_possible(mission_payloads(SECOND_MISSION))
        deadline = self.scheduler.now + CONVERGE_MS
        self.scheduler.run_until(deadline, self._converged)
        if not self._converged():
            self.violate(f"no progress after healing: {self._describe()}")

    def _post_when_possible(self, payloads: list[dict[str, Any]]) -> None:
        org = self.peers["org"].node
        if org is not None and self.chain_id in org.replicas:
            org.submit(self.chain_id, payloads)

    def _mission_committed(self) -> bool:
        org = self.peers["org"].node
        rep = org.replicas.get(self.chain_id or "") if org else None
        return rep is not None and bool(rep.state.tasks)

    def _live(self) -> list[Peer]:
        return [p for p in self.peers.values() if p.name != self.config.dead]

    def _converged(self) -> bool:
        views = []
        for peer in self._live():
            if peer.node is None or self.chain_id not in peer.node.replicas:
                return False
            rep = peer.node.replicas[self.chain_id]
            if rep.outbox:
                return False
            views.append(rep.state)
        if len({(s.height, s.head_hash) for s in views}) != 1:
            return False
        state = views[0]
        if not {"t1", "t7"} <= set(state.leaves):
            return False
        if compute_allocation(state).status != "final":
            return False
        # Checked once more from scratch: every peer's own state has the agreed root, and
        # every peer computes the same allocation from it.
        for peer, s in zip(self._live(), views, strict=True):
            if s.state_root != self.roots[s.height]:
                self.violate(f"state: {peer.name}'s state is not the one its head claims")
        if len({str(compute_allocation(s)) for s in views}) != 1:
            self.violate("allocation: peers at the same head compute different allocations")
        for peer in self._live():  # every member holds the chain key of the head's epoch
            keys = peer.node.replicas[state.chain_id].keys if peer.node else {}
            if max(keys, default=-1) != state.key_epoch:
                self.violate(f"keys: {peer.name} lacks the chain key of epoch {state.key_epoch}")
        return True

    def _describe(self) -> str:
        parts = []
        for peer in self.peers.values():
            if peer.node is None or self.chain_id not in peer.node.replicas:
                parts.append(f"{peer.name}: down")
                continue
            rep = peer.node.replicas[self.chain_id]
            a = compute_allocation(rep.state)
            m = rep.machine
            parts.append(
                f"{peer.name}: h{rep.state.height} {a.status} outbox {len(rep.outbox)}"
                + (f" r{m.round} {m.step.name}" if m is not None else "")
            )
        return "; ".join(parts)

    # --- faults --------------------------------------------------------------------

    def _inject(self, kind: str, d: dict[str, Any]) -> None:
        self.faults[kind] += 1
        later = self.scheduler.call_later
        if kind == "crash":
            peer = self.peers[d["peer"]]
            self.crash(peer)
            later(d["ms"], lambda: self._restart(peer), owner=None)
        elif kind == "death":
            self.crash(self.peers[d["peer"]])  # and it never comes back
        elif kind == "crash-on-decide":
            self.armed[d["peer"]] = d["ms"]  # crashes the moment it next decides a block
        elif kind == "freeze":
            name = d["peer"]
            self.scheduler.freeze(name)
            later(LEASE_MS, lambda: self._cut_off(name), owner=None)
            later(d["ms"], lambda: self._thaw(name), owner=None)
        elif kind == "partition":
            self.links.groups = d["groups"]
            self.net.refresh()
            later(d["ms"], self._heal_partition, owner=None)
        elif kind == "loss":
            self.links.drop, self.links.duplicate = d["drop"], d["dup"]
            self.links.max_delay_ms = d["delay"]
            later(d["ms"], self._perfect_links, owner=None)
        elif kind == "disk":
            store = self.peers[d["peer"]].store
            store.fail_writes = True
            later(d["ms"], lambda: setattr(store, "fail_writes", False), owner=None)
        elif kind == "skew":
            peer = self.peers[d["peer"]]
            peer.skew_ms = d["skew"]
            if peer.node is not None and isinstance(peer.node.clock, SimClock):
                peer.node.clock.skew_ms = d["skew"]

    def _work(self, kind: str, d: dict[str, Any]) -> None:
        peer = self.peers[d["peer"]]
        if peer.node is None or self.chain_id not in peer.node.replicas:
            return
        if kind == "note":
            # not (yet) a member, or the state moved: an operator would retry
            with contextlib.suppress(ChainError):
                peer.node.submit(self.chain_id, [{"kind": "note", "data": d["n"]}])
        elif kind == "capacity" and peer.bidder is not None:
            peer.bidder.update(max_tasks=d["max_tasks"])
        elif kind == "pause":
            payload = {"kind": "pause", "robot": peer.name, "paused": d["paused"]}
            with contextlib.suppress(ChainError):  # paused, or not, already
                peer.node.submit(self.chain_id, [payload])
        elif kind == "cancel":
            with contextlib.suppress(ChainError):  # cancelled, or done, already
                peer.node.submit(self.chain_id, [{"kind": "cancel", "task": d["task"]}])
        elif kind == "rotate":
            with contextlib.suppress(ChainError):
                peer.node.sealing.rotate(peer.node.replicas[self.chain_id])
                self.outcomes["key rotations"] += 1
        elif kind in ("done", "failed"):
            rep = peer.node.replicas[self.chain_id]
            mine = sorted(
                leaf
                for leaf, robot in get_provisional(rep.state).items()
                if robot == peer.name and leaf not in rep.state.done
            )
            if mine:
                report = {"kind": kind, "task": mine[0], "robot": peer.name}
                with contextlib.suppress(ChainError):
                    peer.node.submit(self.chain_id, [report])

    def _restart(self, peer: Peer) -> None:
        if peer.node is None and peer.name != self.config.dead:
            self.start(peer)

    def _cut_off(self, name: str) -> None:
        if name in self.scheduler.frozen:
            self.links.unreachable.add(name)
            self.net.refresh()

    def _thaw(self, name: str) -> None:
        self.links.unreachable.discard(name)
        self.scheduler.thaw(name)
        self.net.refresh()

    def _heal_partition(self) -> None:
        self.links.groups = []
        self.net.refresh()

    def _perfect_links(self) -> None:
        self.links.drop = self.links.duplicate = 0.0
        self.links.max_delay_ms = 5

    def _heal(self) -> None:
        self._liar_on(False)
        self.armed.clear()
        self._heal_partition()
        self._perfect_links()
        for peer in self.peers.values():
            peer.store.fail_writes = False
            if peer.name in self.scheduler.frozen:
                self._thaw(peer.name)
            if peer.node is None and peer.name != self.config.dead:
                self.start(peer)
            if peer.bidder is not None and peer.profile is not None:
                peer.bidder.update(max_tasks=peer.profile.max_tasks)

    def _liar_on(self, on: bool) -> None:
        for peer in self.peers.values():
            if peer.liar and peer.node is not None and isinstance(peer.node.transport, _Liar):
                peer.node.transport.lying = on
        if on:
            self.faults["equivocation"] += len(self.config.liars)


@dataclass
class Conspiracy:
    """What the liars share: for each height, which peers they show which face, and the
    twin of every block one of them proposed (a second block they tell the others about)."""

    rng: random.Random
    faces: dict[int, tuple[set[str], set[str]]] = field(default_factory=dict)
    twins: dict[str, str] = field(default_factory=dict)

    def face(self, height: int, peers: list[str]) -> tuple[set[str], set[str]]:
        """(who sees the first version, who the second); a few see both."""
        if height not in self.faces:
            second = {n for n in peers if self.rng.random() < 0.5}
            both = {n for n in peers if self.rng.random() < 0.2}
            self.faces[height] = ((set(peers) - second) | both, second | both)
        return self.faces[height]


class _Liar:
    """A Byzantine validator's transport. Everything it signs it also signs a second time,
    differently, and shows each version to other peers: as proposer, a twin of its block
    (the same transactions a millisecond later); for a vote, the same vote for the twin
    block, or for nil, or for a block that does not exist."""

    def __init__(self, inner: MemoryTransport, signer: Signer, plot: Conspiracy) -> None:
        self.inner = inner
        self.signer = signer
        self.plot = plot
        self.lying = False
        self.keys: Callable[[str], dict[int, bytes]] = lambda chain_id: {}  # a member's

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def publish(self, key: str, data: bytes, *, others_only: bool = False) -> None:
        if not self.lying or not key.endswith("/consensus") or chain_of_key(key) is None:
            self.inner.publish(key, data, others_only=others_only)
            return
        keys = self.keys(str(chain_of_key(key)))  # an insider: it holds the chain key
        message = decode_consensus(
            decode(open_sealed(keys, key, data), max_size=MAX_CONSENSUS_BYTES)
        )
        if isinstance(message, Proposal):
            twin_block = replace(
                message.block,
                header=replace(
                    message.block.header, timestamp_ms=message.block.header.timestamp_ms + 1
                ),
            )
            self.plot.twins[message.block.block_hash] = twin_block.block_hash
            self.plot.twins[twin_block.block_hash] = message.block.block_hash
            twin: Proposal | Vote = sign_proposal(
                self.signer, message.chain_id, message.height, message.round, -1, twin_block
            )
        else:
            if message.block is not None:
                other = self.plot.twins.get(message.block)
            else:
                other = hashlib.sha256(data).hexdigest()
            twin = sign_vote(
                self.signer, message.type, message.chain_id, message.height, message.round, other
            )
        first, second = self.plot.face(message.height, sorted(self.inner.network.transports))
        self.inner.publish_to(key, data, first.__contains__)
        twin_bytes = encode(twin.to_json())
        nonce = hashlib.sha256(twin_bytes).digest()[:NONCE_BYTES]
        sealed = seal(keys, key, twin_bytes, nonce)
        self.inner.publish_to(key, sealed, second.__contains__)


# --- the command ---------------------------------------------------------------------


def run_seed(seed: int, *, quiet: bool = True, **kwargs: Any) -> Result:
    """One seed's run; the daemons' logs are silenced unless ``quiet`` is False."""
    log = logging.getLogger("flotilla")
    level = log.level
    if quiet:
        log.setLevel(logging.CRITICAL + 1)
    try:
        return World(make_config(seed, **kwargs)).run()
    finally:
        log.setLevel(level)


def run_seeds(seeds: range, *, processes: int = 1, **kwargs: Any) -> Iterator[Result]:
    """The results of ``seeds``, in order; with ``processes`` > 1 in that many worker
    processes (started fresh, never forked: a parent may hold a Zenoh session)."""
    if processes <= 1:
        for seed in seeds:
            yield run_seed(seed, **kwargs)
        return
    context = multiprocessing.get_context("spawn")
    with context.Pool(processes) as pool:
        yield from pool.imap(partial(_run_in_worker, kwargs), seeds, chunksize=4)


def _run_in_worker(kwargs: dict[str, Any], seed: int) -> Result:
    return run_seed(seed, **kwargs)


def describe(result: Result) -> str:
    c = result.config
    return (
        f"seed {result.seed}: {c.strategy}, validators {','.join(c.validators)}, "
        f"liars {','.join(c.liars) or '-'}, dead {c.dead or '-'}, {dict(result.faults)}, "
        f"{result.blocks} blocks, "
        f"{result.virtual_ms / 1000:.1f} s virtual, {result.steps} steps, "
        f"digest {result.digest[:16]}"
    )


@dataclass
class Table:
    """What ``make chaos`` prints: seeds, faults by kind, outcomes, violations."""

    seeds: int = 0
    faults: Counter[str] = field(default_factory=Counter)
    outcomes: Counter[str] = field(default_factory=Counter)
    layouts: Counter[str] = field(default_factory=Counter)
    blocks: int = 0
    failed: list[Result] = field(default_factory=list)

    def add(self, result: Result) -> None:
        self.seeds += 1
        self.faults.update(result.faults)
        self.outcomes.update(result.outcomes)
        self.blocks += result.blocks
        layout = f"{len(result.config.validators)} validators"
        liars = len(result.config.liars)
        extra = f", {liars} lying" if liars else ", 1 dead" if result.config.dead else ""
        self.layouts[layout + extra] += 1
        if not result.ok:
            self.failed.append(result)

    def lines(self, elapsed: float) -> list[str]:
        rows: list[tuple[str, object]] = [("seeds", self.seeds)]
        for kind in FAULTS:
            rows.append((f"faults: {kind}", self.faults[kind]))
        rows += [(f"runs: {k}", n) for k, n in sorted(self.layouts.items())]
        rows.append(("blocks committed", self.blocks))
        for what in (
            "robots lost",
            "robots back",
            "tasks done",
            "tasks failed",
            "tasks cancelled",
            "robots paused",
            "robots resumed",
            "search nodes quoted",
            "passes",
        ):
            rows.append((what, self.outcomes[what]))
        rows.append(("violations", len(self.failed)))
        rows.append(("wall time", f"{elapsed:.1f} s"))
        width = max(len(k) for k, _ in rows) + 2
        out = [f"| {k:<{width}}| {v!s:>10} |" for k, v in rows]
        for result in self.failed[:20]:
            out.append("")
            out.append(f"seed {result.seed} FAILED; replay it:")
            out.append(f"  python -m flotilla.chaos --seed {result.seed} --verbose")
            out.extend(f"  {v}" for v in result.violations)
        return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m flotilla.chaos", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--seeds", type=int, default=200, help="how many seeds to run")
    parser.add_argument("--first", type=int, default=0, help="the first seed")
    parser.add_argument("--seed", type=int, help="run (replay) this one seed")
    parser.add_argument("--processes", type=int, default=1, help="worker processes")
    parser.add_argument("--verbose", action="store_true", help="describe each seed's run")
    parser.add_argument(
        "--strategy",
        choices=("market", "propose", "bundles"),
        help="every seed's chain uses this strategy (default: the seed draws market or propose)",
    )
    args = parser.parse_args(argv)
    if args.seed is not None:
        seeds = range(args.seed, args.seed + 1)
    else:
        seeds = range(args.first, args.first + args.seeds)
    started = time.monotonic()
    table = Table()
    for result in run_seeds(seeds, processes=args.processes, strategy=args.strategy):
        table.add(result)
        if args.verbose:
            print(describe(result))
            for v in result.violations:
                print(f"  VIOLATION {v}")
    print("\n".join(table.lines(time.monotonic() - started)))
    return 1 if table.failed else 0


if __name__ == "__main__":
    sys.exit(main())
