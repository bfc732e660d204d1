"""The chain rules: which transactions and blocks are valid, and what they do to the state.

One function per rule. ``apply_tx`` and ``apply_block`` either apply whole or raise and
leave the state as it was (they work on a draft copy). The clock is an argument
(``timestamp_ms``), keys are arguments (``Signer``); nothing here does IO.

Consensus is proof of authority with finality (``chain.consensus``): the genesis names the
validators, a block is final when a quorum of them precommitted it (its commit
certificate, ``validate_commit``), and the proposer of a height and round is
``chain.validators.get_proposer``. Each block carries its parent's certificate
(``last_commit``, hashed into the header as ``parent_commit``), so the chain itself proves
every block but the head final. With the default single validator (the creator) the
quorum is one signature. A ``validators`` transaction changes the set two heights on.
Auction deadlines are heights, never wall-clock times.

Allocation bookkeeping kept here because it is part of the replicated state:
``last_change`` is the height of the last block that changed the mission, membership or
bid book; a robot's ``agree`` counts only when its ``basis`` equals it; any change clears
the agreements. On a ``bundles`` chain an ``agree`` naming a ``search`` quote is a pass
(``passed``): the robot has nothing to add to that node of the proposers' search for a
whole allocation, which goes on; once every robot has passed, the block's proposer may
quote the next node although the market did not change. Winner of a leaf: the highest
bid, ties to the smaller robot name.

Robots lost and regained, decided by the chain alone: a validator that loses sight of a
robot (liveliness, in the daemon) posts ``liveness(robot, alive=false)``; once a quorum
of the validators has, with no transaction from the robot in between, the robot is
``lost``: its bids, its place in the standing allocation and the work assigned to it are
released, and the allocation no longer waits for it. Any transaction the robot sends
brings it back. When every robot not lost has agreed, the allocation is final and its
whole roots become ``assigned``: later re-planning (new tasks, new robots, a better
proposal) keeps them with their robots, unless the robot is lost, reports the task
``failed``, withdraws, or can no longer hold it (its capacity or utilities changed); then
the whole root is released and planned again.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Collection, Iterable, Mapping
from dataclasses import dataclass, field, replace
from enum import Enum
from typing import Any

from chain.crypto import Signer, is_public_key, verify
from chain.encoding import (
    MAX_INT,
    TAG_VOTE,
    from_milli,
    hash_value,
    merkle_root,
    sha256_hex,
    sign_input,
)
from chain.exceptions import EncodingError, InvalidBlock, InvalidSignature, InvalidTransaction
from chain.model import (
    BLOCK_VERSIONS,
    BUNDLE_EPSILON_MILLI,
    GENESIS_VERSION,
    KIND_ORGANISATION,
    KIND_ROBOT,
    PROTOCOL_VERSION,
    STRATEGIES,
    ZERO_HASH,
    Best,
    Block,
    BlockHeader,
    ChainState,
    Commit,
    CommittedBlock,
    Declaration,
    Genesis,
    Leaf,
    Member,
    Quote,
    TaskNode,
    Tx,
    Unit,
    vote_body,
)
from chain.payloads import (
    ORG_KINDS,
    ROBOT_KINDS,
    ROBOT_OR_VALIDATOR_KINDS,
    STRATEGY_KINDS,
    VALIDATOR_KINDS,
    parse_task,
    validate_payload_shape,
)
from chain.structure import Fixed, check_fixed, complete_roots, evaluate_proposal, get_units
from chain.validators import compute_validators_hash, get_proposer, quorum
from chain.votes import Evidence, check_evidence
from chain.wire import MAX_BLOCK_BYTES

MAX_TXS_PER_BLOCK = 1000
BLOCK_TX_BYTES = MAX_BLOCK_BYTES - 256 * 1024  # room for the header and two certificates
# A validator holds at most this many of a sender's transactions beyond its last committed
# one (a block's worth), and a sender sends no further ahead (``chain.outbox``).
MAX_SEQ_AHEAD = MAX_TXS_PER_BLOCK
ADVICE_SEQ = 0  # the sequence number of a proposer's quote in its own block (_check_advice)
MAX_BUNDLES_PER_ROBOT = 2000  # a robot's standing bundles on one chain


VALIDATOR_CHANGE_DELAY = 2  # a set named in block h signs from block h + 2 on


def get_winner(bids: Mapping[str, int]) -> tuple[str, int] | None:
    """The winning (robot, value) of one leaf's bids: highest value, then smaller name."""
    if not bids:
        return None
    robot = min(bids, key=lambda r: (-bids[r], r))
    return robot, bids[robot]


# --- genesis ---------------------------------------------------------------------------


def make_genesis(
    signer: Signer,
    name: str,
    *,
    created_ms: int,
    nonce: str,
    strategy: str = "propose",
    validators: tuple[str, ...] | None = None,
    members: tuple[Member, ...] = (),
) -> CommittedBlock:
    """The height-0 block of a new chain, signed by its creator (an organisation).

    ``validators`` defaults to the creator; robots among them must be in ``members``
    (named with their keys, since they are members from the first block on)."""
    if strategy not in STRATEGIES:
        raise InvalidTransaction(f"strategy must be one of {list(STRATEGIES)}")
    creator = Member(signer.name, signer.public_key, KIND_ORGANISATION)
    genesis = Genesis(
        name, creator, validators or (signer.name,), created_ms, nonce, strategy, members
    )
    validate_genesis_info(genesis)
    return seal(signer, Block(compute_genesis_header(genesis), (), genesis))


def validate_genesis_info(genesis: Genesis) -> None:
    """The genesis names an organisation as creator, robots with well-formed keys as
    members, and validators among them."""
    if genesis.creator.kind != KIND_ORGANISATION:
        raise InvalidTransaction("the creator of a chain is an organisation")
    names = [genesis.creator.name, *(m.name for m in genesis.members)]
    if len(set(names)) != len(names):
        raise InvalidTransaction("a genesis names a member twice")
    for m in genesis.members:
        if m.kind != KIND_ROBOT or not is_public_key(m.key):
            raise InvalidTransaction(f"genesis member {m.name} must be a robot with a key")
    if len(set(genesis.validators)) != len(genesis.validators):
        raise InvalidTransaction("a genesis names a validator twice")
    unknown = [v for v in genesis.validators if v not in names]
    if unknown:
        raise InvalidTransaction(f"validator {unknown[0]} is not a member of the chain")


def compute_genesis_header(genesis: Genesis) -> BlockHeader:
    """The one header a genesis can have: everything in it follows from the genesis."""
    state = _empty_state(genesis)
    return BlockHeader(
        version=GENESIS_VERSION,
        chain_id=genesis.chain_id,
        height=0,
        round=0,
        parent=ZERO_HASH,
        timestamp_ms=genesis.created_ms,
        proposer=genesis.creator.name,
        validators_hash=compute_validators_hash(state.members, (genesis.creator.name,)),
        tx_root=hash_value(genesis.to_json()),
        state_root=state.state_root,
        parent_commit=ZERO_HASH,
    )


_NO_COMMIT = Commit(0, 0, ZERO_HASH, {})


def _empty_state(genesis: Genesis) -> ChainState:
    creator = genesis.creator
    return ChainState(
        chain_id=genesis.chain_id,
        genesis=genesis,
        height=0,
        head_hash=ZERO_HASH,
        head_timestamp_ms=genesis.created_ms,
        head_commit=_NO_COMMIT,
        members={creator.name: creator, **{m.name: m for m in genesis.members}},
        seqs={},
        validators=genesis.validators,
        last_validators=(creator.name,),  # the creator alone signs the genesis block
    )


def validate_genesis(cblock: CommittedBlock, chain_id: str) -> None:
    block = cblock.block
    genesis = block.genesis
    if genesis is None or block.height != 0 or block.txs or block.last_commit is not None:
        raise InvalidBlock("a genesis block has height 0, a genesis and no transactions")
    if genesis.chain_id != chain_id:
        raise InvalidBlock("genesis does not match the chain id")
    try:
        validate_genesis_info(genesis)
    except InvalidTransaction as exc:
        raise InvalidBlock(str(exc)) from exc
    if block.header != compute_genesis_header(genesis):
        raise InvalidBlock("genesis header does not match its genesis")
    state = _empty_state(genesis)
    validate_commit(
        state.members, state.last_validators, chain_id, 0, block.block_hash, cblock.commit
    )
    if cblock.commit.round != 0:
        raise InvalidBlock("a genesis block is signed in round 0")


def genesis_state(cblock: CommittedBlock) -> ChainState:
    """The state after a verified genesis block."""
    if cblock.block.genesis is None:
        raise InvalidBlock("not a genesis block")
    validate_genesis(cblock, cblock.block.genesis.chain_id)
    state = _empty_state(cblock.block.genesis)
    return replace(state, head_hash=cblock.block.block_hash, head_commit=cblock.commit)


# --- transactions ----------------------------------------------------------------------


def sign_tx(signer: Signer, chain_id: str, seq: int, payload: dict[str, Any]) -> Tx:
    unsigned = Tx(chain_id, signer.name, seq, payload, "")
    return unsigned.signed(signer.sign(unsigned.sign_input()))


class Admission(Enum):
    ACCEPT = "accept"
    IGNORE = "ignore"  # duplicate or stale: not the sender's fault
    FUTURE = "future"  # a sequence gap: hold until its predecessors arrive
    REJECT = "reject"  # the sender misbehaved


@dataclass(frozen=True, slots=True)
class Verdict:
    admission: Admission
    reason: str = ""


def admit_tx(state: ChainState, tx: Tx) -> Verdict:
    """Gossip admission of a transaction against the committed state (no side effects)."""
    if tx.chain_id != state.chain_id:
        return Verdict(Admission.REJECT, "wrong chain id")
    member = state.members.get(tx.sender)
    if member is None:
        return Verdict(Admission.REJECT, f"{tx.sender} is not a member")
    try:
        verify(member.key, tx.signature, tx.sign_input())
    except (InvalidSignature, EncodingError) as exc:
        return Verdict(Admission.REJECT, f"signature: {exc}")
    if tx.seq == ADVICE_SEQ:
        return Verdict(Admission.REJECT, "a proposer's quote travels only in its own block")
    last = state.seqs.get(tx.sender, 0)
    if tx.seq <= last:
        return Verdict(Admission.IGNORE, f"seq {tx.seq} already committed (last {last})")
    if tx.seq > last + MAX_SEQ_AHEAD:
        return Verdict(Admission.REJECT, f"seq {tx.seq} too far ahead of {last}")
    if tx.seq > last + 1:
        return Verdict(Admission.FUTURE, f"seq {tx.seq} waits for {last + 1}")
    try:
        apply_tx(state, tx, state.height + 1)
    except InvalidTransaction as exc:
        return Verdict(Admission.REJECT, str(exc))
    return Verdict(Admission.ACCEPT)


@dataclass(slots=True)
class _Draft:
    """Mutable copies of a state's mappings, used while applying one block."""

    base: ChainState
    height: int
    members: dict[str, Member] = field(default_factory=dict)
    seqs: dict[str, int] = field(default_factory=dict)
    regions: dict[str, tuple[int, int]] = field(default_factory=dict)
    roles: dict[str, tuple[str, ...]] = field(default_factory=dict)
    tasks: dict[str, TaskNode] = field(default_factory=dict)
    leaves: dict[str, Leaf] = field(default_factory=dict)
    units: dict[str, Unit] = field(default_factory=dict)
    bids: dict[str, dict[str, int]] = field(default_factory=dict)
    done: dict[str, str] = field(default_factory=dict)
    declarations: dict[str, Declaration] = field(default_factory=dict)
    bundles: dict[str, Mapping[tuple[str, ...], int]] = field(default_factory=dict)
    best: Best | None = None
    last_change: int = 0
    problem_height: int = 0
    agreed: set[str] = field(default_factory=set)
    tx_count: int = 0
    pending_validators: tuple[int, tuple[str, ...]] | None = None
    evidence: set[tuple[str, int, int, str]] = field(default_factory=set)
    lost: set[str] = field(default_factory=set)
    suspicions: dict[str, frozenset[str]] = field(default_factory=dict)
    assigned: dict[str, str] = field(default_factory=dict)
    failed: dict[str, frozenset[str]] = field(default_factory=dict)
    key_epoch: int = 0
    rekey_due: bool = False
    market_height: int = 0
    quotes: dict[str, Quote] = field(default_factory=dict)
    cancelled: dict[str, TaskNode] = field(default_factory=dict)
    paused: dict[str, str] = field(default_factory=dict)  # robot -> who paused it
    passed: dict[str, int] = field(default_factory=dict)  # robot -> search quote it passed
    proposer: str | None = None  # the block's (None: a transaction applied alone)
    advised: bool = False  # the block's proposer quoted its market (``ADVICE_SEQ``)
    # The checks that only refuse (the shape of a payload of ``CERTIFIED_SHAPES``, a
    # bundle's units) are made for the transaction being applied; a follower takes them
    # on a block's certificate for the others' transactions (``apply_block``).
    checks: bool = True

    @classmethod
    def of(cls, s: ChainState, height: int) -> _Draft:
        return cls(
            s,
            height,
            dict(s.members),
            dict(s.seqs),
            dict(s.regions),
            dict(s.roles),
            dict(s.tasks),
            dict(s.leaves),
            dict(s.units),
            {k: dict(v) for k, v in s.bids.items()},
            dict(s.done),
            dict(s.declarations),
            dict(s.bundles),  # a robot's book is replaced, never changed in place
            s.best,
            s.last_change,
            s.problem_height,
            set(s.agreed),
            s.tx_count,
            s.pending_validators,
            set(s.evidence),
            set(s.lost),
            dict(s.suspicions),
            dict(s.assigned),
            dict(s.failed),
            s.key_epoch,
            s.rekey_due,
            s.market_height,
            dict(s.quotes),
            dict(s.cancelled),
            dict(s.paused),
            dict(s.passed),
        )

    def fork(self) -> _Draft:
        """A copy to go on applying to, this one left as it is: its mappings and sets
        copied (the market's bids one level deeper, as ``of`` copies them; every other
        value in them is replaced when it changes, never changed in place)."""
        copy = replace(self)
        for name in self.__slots__:
            value = getattr(self, name)
            if type(value) is dict:
                setattr(copy, name, dict(value))
            elif type(value) is set:
                setattr(copy, name, set(value))
        copy.bids = {k: dict(v) for k, v in self.bids.items()}
        return copy

    def node_ids(self) -> set[str]:
        """Every task id used on the chain, a cancelled task's too (never used again)."""
        ids: set[str] = set()
        for task in (*self.tasks.values(), *self.cancelled.values()):
            ids.update(n.id for n in task.walk())
        return ids

    def changed(self, *, problem: bool = False) -> None:
        """The allocation may change: agreements are void. ``problem``: what a solver reads
        (tasks, declarations, done work) changed too."""
        self.last_change = self.height
        self.agreed.clear()
        self.passed.clear()
        if problem:
            self.problem_height = self.height

    def freeze(
        self, head_hash: str, timestamp_ms: int, head_commit: Commit, *, block: bool
    ) -> ChainState:
        """The state after the draft: after a block at ``self.height`` when ``block`` (the
        validator set moves on), else a projection that keeps the head."""
        validators, last = self.base.validators, self.base.last_validators
        pending = self.pending_validators
        if block:
            last = validators
            if pending is not None and pending[0] == self.height + 1:
                validators, pending = pending[1], None
        return replace(
            self.base,
            validators=validators,
            last_validators=last,
            pending_validators=pending,
            evidence=frozenset(self.evidence),
            height=self.height,
            head_hash=head_hash,
            head_timestamp_ms=timestamp_ms,
            head_commit=head_commit,
            members=self.members,
            seqs=self.seqs,
            regions=self.regions,
            roles=self.roles,
            tasks=self.tasks,
            leaves=self.leaves,
            units=self.units,
            bids={k: v for k, v in self.bids.items() if v},
            done=self.done,
            declarations=self.declarations,
            bundles={k: v for k, v in self.bundles.items() if v},
            best=self.best,
            last_change=self.last_change,
            problem_height=self.problem_height,
            agreed=frozenset(self.agreed),
            tx_count=self.tx_count,
            lost=frozenset(self.lost),
            suspicions={r: v for r, v in self.suspicions.items() if v},
            assigned=self.assigned,
            failed=self.failed,
            key_epoch=self.key_epoch,
            rekey_due=self.rekey_due,
            market_height=self.market_height,
            quotes=self.quotes,
            cancelled=self.cancelled,
            paused=self.paused,
            passed=self.passed,
        )

    def fixed(self) -> Fixed:
        pinned = {leaf: r for leaf, r in self.assigned.items() if leaf not in self.done}
        return Fixed(self.done, pinned, frozenset(self.lost | set(self.paused)), self.failed)


def apply_tx(state: ChainState, tx: Tx, height: int) -> ChainState:
    """Apply one transaction as if in a block at ``height``; raise and change nothing if invalid.

    The signature is not checked here (``admit_tx`` and ``apply_block`` do it)."""
    draft = _Draft.of(state, height)
    _apply_tx(draft, tx)
    return draft.freeze(state.head_hash, state.head_timestamp_ms, state.head_commit, block=False)


def _check_advice(d: _Draft, sender: str, p: dict[str, Any]) -> None:
    """A transaction without a sequence number (``ADVICE_SEQ``) is the block's proposer's
    quote of the market its block leaves: one a block, its basis the block's height, in
    a block that changed the market before it and does not after it (``_set_book``). Bound
    to its height and proposer, it cannot be replayed, and it takes no number from the
    proposer's own transactions (which an outbox hands out before the block is decided)."""
    if p["kind"] != "quote":
        raise InvalidTransaction("only a proposer's quote goes without a sequence number")
    if d.proposer is None or sender != d.proposer:
        raise InvalidTransaction(
            f"a quote without a sequence number is the block's proposer's, not {sender}'s"
        )
    if d.advised:
        raise InvalidTransaction("a block carries at most one quote of its proposer's")
    if p["basis"] != d.market_height:
        raise InvalidTransaction("a proposer's quote prices the market as its block leaves it")
    if d.market_height != d.height and not _all_passed(d):
        raise InvalidTransaction(
            "a proposer's quote prices the market its block changed, or the next node of "
            "a search every robot passed on"
        )


def _all_passed(d: _Draft) -> bool:
    return search_passed(d.base.validators, d.quotes, d.passed, _active_robots(d))


def search_passed(
    validators: Iterable[str],
    quotes: Mapping[str, Quote],
    passed: Mapping[str, int],
    active: Iterable[str],
) -> bool:
    """Whether every robot of ``active`` has passed on the search node of the latest
    proposer's quote (of the quotes that name one): its next node may be quoted (the
    rules' check of a proposer's quote, and the proposer's own, ``alloc.bundles``)."""
    last = max(
        (q.height for v in validators if (q := quotes.get(v)) is not None and q.search),
        default=None,
    )
    return last is not None and all(passed.get(r) == last for r in active)


def _apply_signed(d: _Draft, tx: Tx, *, signature: bool = True) -> None:
    """``tx`` from a member, (with ``signature``) signed by its sender's key as the
    draft has it now (a ``rekey`` earlier in the block counts), then applied."""
    member = d.members.get(tx.sender)
    if member is None:
        raise InvalidTransaction(f"transaction from non-member {tx.sender}")
    if signature:
        try:
            verify(member.key, tx.signature, tx.sign_input())
        except InvalidSignature as exc:
            raise InvalidTransaction(str(exc)) from exc
    _apply_tx(d, tx)


def _apply_tx(d: _Draft, tx: Tx) -> None:
    # Every rule checks before it writes, so a failing transaction leaves the draft as it was.
    if tx.chain_id != d.base.chain_id:
        raise InvalidTransaction("wrong chain id")
    sender = d.members.get(tx.sender)
    if sender is None:
        raise InvalidTransaction(f"{tx.sender} is not a member of the chain")
    expected = d.seqs.get(tx.sender, 0) + 1
    if tx.seq != expected and tx.seq != ADVICE_SEQ:
        raise InvalidTransaction(f"seq {tx.seq} from {tx.sender}, expected {expected}")
    payload = dict(tx.payload)
    kind = payload.get("kind")
    if d.checks or not isinstance(kind, str) or kind not in CERTIFIED_SHAPES:
        validate_payload_shape(payload)
    if tx.seq == ADVICE_SEQ:
        _check_advice(d, tx.sender, payload)
    elif "search" in payload and kind == "quote":
        raise InvalidTransaction("a quote names a search node only as its block's proposer's")
    if kind in ORG_KINDS and tx.sender != d.base.creator:
        raise InvalidTransaction(f"only the organisation {d.base.creator} may post {kind}")
    for strategy, kinds in STRATEGY_KINDS.items():
        if kind in kinds and d.base.strategy != strategy:
            raise InvalidTransaction(
                f"{kind} belongs to the {strategy} strategy; this chain uses {d.base.strategy}"
            )
    if kind in ROBOT_KINDS:
        if sender.kind != KIND_ROBOT:
            raise InvalidTransaction(f"only robots may post {kind}")
        if "robot" in payload and payload["robot"] != tx.sender:
            raise InvalidTransaction(f"{tx.sender} may {kind} only as itself")
    if kind in VALIDATOR_KINDS and tx.sender not in d.base.validators:
        raise InvalidTransaction(f"only validators may post {kind}")
    if (
        kind in ROBOT_OR_VALIDATOR_KINDS
        and sender.kind != KIND_ROBOT
        and tx.sender not in d.base.validators
    ):
        raise InvalidTransaction(f"only robots and validators may post {kind}")
    if kind in BIDDING_KINDS:
        _not_paused(d, tx.sender)
    _APPLY[str(kind)](d, tx.sender, payload)
    if tx.seq == ADVICE_SEQ:
        d.advised = True
    else:
        d.seqs[tx.sender] = tx.seq
    d.tx_count += 1
    # A transaction is a sign of life: suspicions lapse, a lost robot is back.
    d.suspicions.pop(tx.sender, None)
    if tx.sender in d.lost:
        d.lost.discard(tx.sender)
        d.changed(problem=True)


def _apply_share(d: _Draft, sender: str, p: dict[str, Any]) -> None:
    for m in p["members"]:
        if m["name"] in d.members:
            raise InvalidTransaction(f"{m['name']} is already a member")
    for m in p["members"]:
        caps = tuple(m["capabilities"]) if "capabilities" in m else None
        d.members[m["name"]] = Member(m["name"], m["key"], m["kind"], caps)
    d.changed()


def _attested(d: _Draft, robot: str, leaf: str) -> None:
    """``robot`` may play ``leaf``'s role by what the organisation attests of it."""
    role = d.leaves[leaf].role
    needs = d.roles[role]  # a task names only defined roles, and roles stay
    if not d.members[robot].attested_for(needs):
        caps = d.members[robot].capabilities or ()
        missing = ", ".join(sorted(set(needs) - set(caps)))
        raise InvalidTransaction(f"{robot} is not attested for {leaf}: role {role} needs {missing}")


def _apply_region(d: _Draft, sender: str, p: dict[str, Any]) -> None:
    if p["name"] in d.regions:
        raise InvalidTransaction(f"region {p['name']} already defined")
    x, y = p["position_milli"]
    d.regions[p["name"]] = (x, y)
    d.changed()


def _apply_role(d: _Draft, sender: str, p: dict[str, Any]) -> None:
    if p["name"] in d.roles:
        raise InvalidTransaction(f"role {p['name']} already defined")
    d.roles[p["name"]] = tuple(p["capabilities"])
    d.changed()


def _apply_task(d: _Draft, sender: str, p: dict[str, Any]) -> None:
    task = parse_task(p["task"])
    validate_task_refs(task, d.roles, d.regions, d.node_ids())
    d.tasks[task.id] = task
    for leaf in task.leaves():
        d.leaves[leaf.id] = Leaf(
            leaf.id, leaf.name, str(leaf.region), str(leaf.role), leaf.reward_milli, task.id
        )
    for unit in get_units(task):
        d.units[unit.id] = unit
    d.changed(problem=True)


def _apply_cancel(d: _Draft, sender: str, p: dict[str, Any]) -> None:
    """The organisation cancels a task it posted (a root, none of it done yet): its
    holders let go of it everywhere (its bids, the bundles and the assignments that hold
    it, its place in the standing proposal or offer), and no strategy sees it again. Its
    ids stay taken."""
    root = p["task"]
    task = d.tasks.get(root)
    if task is None:
        if root in d.cancelled:
            raise InvalidTransaction(f"task {root} is cancelled already")
        for top in d.tasks.values():
            if any(node.id == root for node in top.walk()):
                raise InvalidTransaction(
                    f"{root} is part of task {top.id}: cancel {top.id} as a whole"
                )
        raise InvalidTransaction(f"no task {root} in this chain")
    leaves = [leaf.id for leaf in task.leaves()]
    done = [leaf for leaf in leaves if leaf in d.done]
    if done:
        raise InvalidTransaction(
            f"task {root} has work done ({', '.join(done)}): only a task none of which is "
            "done can be cancelled"
        )
    units = {unit.id for unit in get_units(task)}
    books = {
        robot: {b: v for b, v in book.items() if not units.intersection(b)}
        for robot, book in d.bundles.items()
        if any(units.intersection(b) for b in book)
    }
    if books and d.advised:  # (checked before anything is written)
        raise InvalidTransaction("the market changes after its proposer's quote of it")
    for unit_id in units:
        d.bids.pop(unit_id, None)
    for robot, kept in books.items():
        _set_book(d, robot, kept)
    _release(d, leaves)
    if d.best is not None:
        d.best = _reduced(d, d.best, set(leaves))
    for name, declaration in list(d.declarations.items()):
        if any(leaf in declaration.utilities for leaf in leaves):
            utilities = {x: v for x, v in declaration.utilities.items() if x not in leaves}
            d.declarations[name] = replace(declaration, utilities=utilities)
    for leaf in leaves:
        del d.leaves[leaf]
        d.failed.pop(leaf, None)
    for unit_id in units:
        del d.units[unit_id]
    del d.tasks[root]
    d.cancelled[root] = task
    d.changed(problem=True)


BIDDING_KINDS = frozenset({"bid", "declare", "bundle"})  # what a paused robot may not post


def _not_paused(d: _Draft, robot: str) -> None:
    if robot in d.paused:
        raise InvalidTransaction(f"{robot} is paused: it bids again once resumed")


def _apply_pause(d: _Draft, sender: str, p: dict[str, Any]) -> None:
    """The organisation, or the robot itself, pauses a robot: it gives up its bids,
    bundles and assigned work (as a removed robot does), takes no task and bids no more,
    and the allocation is final without it; resumed, it bids again. The organisation
    resumes any robot, a robot only a pause of its own."""
    robot = p["robot"]
    _robot(d, robot)
    if sender not in (d.base.creator, robot):
        raise InvalidTransaction(
            f"only the organisation {d.base.creator} or {robot} pauses {robot}"
        )
    if p["paused"]:
        if robot in d.paused:
            raise InvalidTransaction(f"{robot} is paused already")
        _give_back(d, robot)
        d.paused[robot] = sender
    else:
        if robot not in d.paused:
            raise InvalidTransaction(f"{robot} is not paused")
        if sender != d.base.creator and d.paused[robot] != sender:
            raise InvalidTransaction(
                f"{robot} was paused by the organisation {d.base.creator}: only it resumes {robot}"
            )
        del d.paused[robot]
        d.changed(problem=True)


def validate_task_refs(
    task: TaskNode,
    roles: Mapping[str, object],
    regions: Mapping[str, object],
    existing_ids: set[str],
) -> None:
    """A task tree may be posted when its ids are new and its roles and regions exist."""
    for node in task.walk():
        if node.id in existing_ids:
            raise InvalidTransaction(f"task id {node.id} is already used in this chain")
        if node.type == "AT":
            if node.role not in roles:
                raise InvalidTransaction(f"task {node.id}: unknown role {node.role}")
            if node.region not in regions:
                raise InvalidTransaction(f"task {node.id}: unknown region {node.region}")


def _leaf_open(d: _Draft, leaf: str) -> None:
    if leaf not in d.leaves:
        raise InvalidTransaction(f"no atomic task {leaf} in this chain")
    if leaf in d.done:
        raise InvalidTransaction(f"task {leaf} is already done")


def _apply_bid(d: _Draft, sender: str, p: dict[str, Any]) -> None:
    unit = d.units.get(p["task"])
    if unit is None:
        hint = " (bid for the DS task that contains it)" if p["task"] in d.leaves else ""
        raise InvalidTransaction(f"{p['task']} is not a task one robot can bid for{hint}")
    for leaf in unit.leaves:
        _leaf_open(d, leaf)
        holder = d.assigned.get(leaf)
        if holder is not None and holder != sender:
            raise InvalidTransaction(f"{leaf} is assigned to {holder}")
        if sender in d.failed.get(leaf, frozenset()):
            raise InvalidTransaction(f"{sender} failed {leaf}: it is not given it again")
        _attested(d, sender, leaf)
    d.bids.setdefault(p["task"], {})[sender] = p["value_milli"]
    d.changed()


def _apply_withdraw(d: _Draft, sender: str, p: dict[str, Any]) -> None:
    book = d.bids.get(p["task"], {})
    if sender not in book:
        raise InvalidTransaction(f"{sender} has no bid on {p['task']} to withdraw")
    del book[sender]
    unit = d.units.get(p["task"])
    if unit is not None and any(d.assigned.get(leaf) == sender for leaf in unit.leaves):
        _release(d, unit.leaves)  # it gives up work assigned to it
    d.changed()


def _apply_agree(d: _Draft, sender: str, p: dict[str, Any]) -> None:
    if p["basis"] > d.height:
        raise InvalidTransaction(f"agree basis {p['basis']} is in the future")
    if "search" in p:  # a pass: nothing to add to that search node; no final yet
        if d.base.strategy != "bundles":
            raise InvalidTransaction(
                f"a pass on a search node belongs to the bundles strategy; this chain uses "
                f"{d.base.strategy}"
            )
        if p["search"] > d.height:
            raise InvalidTransaction(f"agree search {p['search']} is in the future")
        if p["basis"] == d.last_change:
            d.passed[sender] = p["search"]
        return
    if p["basis"] == d.last_change:
        d.agreed.add(sender)
        if d.tasks and set(_active_robots(d)) <= d.agreed:
            _settle(d)
    # An older basis is stale, not wrong: the robot had not yet seen the latest change.


def _holder(d: _Draft, leaf: str) -> str | None:
    """Who holds ``leaf`` now: the robot it is assigned to, else the standing proposal's,
    else its unit's winning bidder."""
    if leaf in d.assigned:
        return d.assigned[leaf]
    if d.base.strategy != "market":
        return d.best.assignments.get(leaf) if d.best is not None else None
    unit = _unit_of(d, leaf)
    winner = get_winner(d.bids.get(unit.id, {})) if unit is not None else None
    return winner[0] if winner is not None else None


def _unit_of(d: _Draft, leaf: str) -> Unit | None:
    return next((u for u in d.units.values() if leaf in u.leaves), None)


def _apply_progress(d: _Draft, sender: str, p: dict[str, Any]) -> None:
    """The robot a final allocation assigned an open leaf to reports it underway, with how
    much is done (in percent): a record on the chain for every peer's task lifecycle; the
    allocation is unchanged. (Before final, what a robot holds may still change.)"""
    leaf = p["task"]
    _leaf_open(d, leaf)
    if d.assigned.get(leaf) != sender:
        raise InvalidTransaction(f"{leaf} is not assigned to {sender}: work starts once final")


def _apply_done(d: _Draft, sender: str, p: dict[str, Any]) -> None:
    leaf = p["task"]
    _leaf_open(d, leaf)
    if _holder(d, leaf) != sender:
        raise InvalidTransaction(f"{sender} does not hold {leaf}")
    d.done[leaf] = sender
    d.changed(problem=True)


def _apply_failed(d: _Draft, sender: str, p: dict[str, Any]) -> None:
    """The holder cannot do the leaf: the whole root is planned again, without it."""
    leaf = p["task"]
    _leaf_open(d, leaf)
    if _holder(d, leaf) != sender:
        raise InvalidTransaction(f"{sender} does not hold {leaf}")
    d.failed[leaf] = d.failed.get(leaf, frozenset()) | {sender}
    unit = _unit_of(d, leaf)
    if unit is not None:
        d.bids.get(unit.id, {}).pop(sender, None)
        book = d.bundles.get(sender, {})
        _set_book(d, sender, {units: v for units, v in book.items() if unit.id not in units})
    _release(d, [leaf])
    if d.best is not None:
        d.best = _reduced(d, d.best, {leaf})
    d.changed(problem=True)


def _apply_liveness(d: _Draft, sender: str, p: dict[str, Any]) -> None:
    """A validator lost sight of a robot (or sees it again); a quorum of the validators
    makes it lost. A report that is out of date by the time it is ordered (the robot came
    back, or is lost already) changes nothing: reports are sent without waiting for one
    another, so a stale one is no fault of the sender's."""
    robot = p["robot"]
    _robot(d, robot)
    if robot == sender:
        raise InvalidTransaction("a validator does not report on itself")
    seen = d.suspicions.get(robot, frozenset())
    if p["alive"]:
        d.suspicions[robot] = seen - {sender}
        return
    if robot in d.lost or sender in seen:
        return
    seen = seen | {sender}
    validators = d.base.validators
    if len(seen & set(validators)) >= quorum(len(validators)):
        _lose(d, robot)
    else:
        d.suspicions[robot] = seen


def _lose(d: _Draft, robot: str) -> None:
    """``robot`` is gone: its work goes back to the others (``_give_back``)."""
    d.lost.add(robot)
    d.suspicions.pop(robot, None)
    _give_back(d, robot)


def _give_back(d: _Draft, robot: str) -> None:
    """``robot``'s bids, its open place in the allocation and its assigned work go back to
    the others (done work stays its own)."""
    for book in d.bids.values():
        book.pop(robot, None)
    _set_book(d, robot, {})
    _release(d, [leaf for leaf, r in d.assigned.items() if r == robot and leaf not in d.done])
    if d.best is not None:
        held = {leaf for leaf, r in d.best.assignments.items() if r == robot}
        d.best = _reduced(d, d.best, held - set(d.done))
    d.changed(problem=True)


def _release(d: _Draft, leaves: Iterable[str]) -> None:
    """The roots of ``leaves`` are no longer assigned: they may be planned again whole."""
    roots = {d.leaves[leaf].root for leaf in leaves if leaf in d.leaves}
    for leaf in [x for x in d.assigned if d.leaves[x].root in roots]:
        del d.assigned[leaf]


def _reduced(d: _Draft, best: Best, leaves: set[str]) -> Best | None:
    """``best`` without the roots of ``leaves``, valued under the draft as it is now; None
    when that is not a valid allocation any more."""
    if best.bids is not None:
        return _reduced_offer(d, best, leaves)
    roots = {d.leaves[leaf].root for leaf in leaves if leaf in d.leaves}
    kept = {
        leaf: r
        for leaf, r in best.assignments.items()
        if d.leaves[leaf].root not in roots or leaf in d.done
    }
    try:
        value = evaluate_proposal(d.tasks, d.declarations, d.fixed(), kept)
    except InvalidTransaction:
        return None
    return replace(best, assignments=kept, value_milli=value)


def _active_robots(d: _Draft) -> list[str]:
    return sorted(
        n
        for n, m in d.members.items()
        if m.kind == KIND_ROBOT and n not in d.lost and n not in d.paused
    )


def _settle(d: _Draft) -> None:
    """Every robot not lost agreed: the allocation is final, its whole roots assigned (on
    top of what was assigned before and not released since). In a market, the losing bids
    on assigned units are void: the holder keeps the unit whatever it bids later."""
    if d.base.strategy != "market":
        holders = dict(d.best.assignments) if d.best is not None else {}
    else:
        holders = {}
        for unit_id, book in d.bids.items():
            winner = get_winner(book)
            if winner is not None and unit_id in d.units:
                holders.update(dict.fromkeys(d.units[unit_id].leaves, winner[0]))
    d.assigned = {**complete_roots(d.tasks, holders), **d.assigned}
    _prune_bundles(d)
    d.quotes.clear()  # the market they priced is over
    d.passed.clear()
    for unit_id, book in d.bids.items():
        unit = d.units.get(unit_id)
        owner = d.assigned.get(unit.leaves[0]) if unit is not None else None
        if owner is not None:
            for robot in [r for r in book if r != owner]:
                del book[robot]


def _apply_declare(d: _Draft, sender: str, p: dict[str, Any]) -> None:
    unknown = sorted(set(p["utilities"]) - set(d.leaves))
    if unknown:
        raise InvalidTransaction(f"declared utility for unknown task {unknown[0]}")
    for leaf, value in sorted(p["utilities"].items()):
        if value > 0:
            _attested(d, sender, leaf)
    declaration = Declaration(p["max_tasks"], dict(p["utilities"]))
    d.declarations[sender] = declaration
    # Assigned work it can no longer do, is worth nothing to it now, or it has no room for
    # is released (the roots worth least to it first): the robot gives it up.
    mine = [leaf for leaf, r in d.assigned.items() if r == sender and leaf not in d.done]
    release = [leaf for leaf in mine if declaration.utilities.get(leaf, 0) <= 0]
    roots: dict[str, list[str]] = {}
    for leaf in mine:
        if leaf not in release:
            roots.setdefault(d.leaves[leaf].root, []).append(leaf)
    load = sum(len(v) for v in roots.values())
    for _root, leaves in sorted(
        roots.items(), key=lambda kv: (sum(declaration.utilities[x] for x in kv[1]), kv[0])
    ):
        if load <= declaration.max_tasks:
            break
        release.extend(leaves)
        load -= len(leaves)
    _release(d, release)
    # The standing allocation is re-valued under the new declaration, or shrinks: by what
    # was released, else by that and the rest of the sender's work that is not assigned.
    if d.best is not None:
        held = {x for x, r in d.best.assignments.items() if r == sender and x not in d.assigned}
        d.best = (
            _reduced(d, d.best, set())
            or _reduced(d, d.best, set(release))
            or _reduced(d, d.best, set(release) | held)
        )
    d.changed(problem=True)


def _apply_propose(d: _Draft, sender: str, p: dict[str, Any]) -> None:
    value = evaluate_proposal(d.tasks, d.declarations, d.fixed(), p["assignments"])
    standing = d.best.value_milli if d.best is not None else 0
    if value <= standing:
        raise InvalidTransaction(
            f"proposal worth {from_milli(value)} does not beat the standing allocation worth "
            f"{from_milli(standing)}"
        )
    d.best = Best(dict(p["assignments"]), value, sender, d.height)
    d.changed()


# --- bundles: bids on bundles of units, and offers made of them -----------------------


def _check_bundle(
    d: _Draft, robot: str, units: tuple[str, ...], takes: set[str] | None = None
) -> None:
    """``robot`` may take ``units`` together: each is a unit of this chain with open work,
    none of it done by or assigned to another robot, none of it a leaf the robot failed,
    every role attested, and no two units under different children of one CN task (one
    robot plays one of them). ``takes``: the units already found that ``robot`` may take
    on this draft as it is (the bundles of one transaction share most of their units),
    added to."""
    if not d.checks:
        return
    under: dict[str, tuple[str, str]] = {}
    for unit_id in units:
        unit = d.units.get(unit_id)
        if unit is None:
            hint = " (bid for the DS task that contains it)" if unit_id in d.leaves else ""
            raise InvalidTransaction(f"{unit_id} is not a task one robot can take whole{hint}")
        if takes is None or unit_id not in takes:
            _check_unit(d, robot, unit_id, unit)
            if takes is not None:
                takes.add(unit_id)
        for cn, child in unit.groups:
            first_child, first_unit = under.setdefault(cn, (child, unit_id))
            if first_child != child:
                raise InvalidTransaction(
                    f"{first_unit} and {unit_id} lie under different children of CN task "
                    f"{cn}: one robot plays only one of them"
                )


def _check_unit(d: _Draft, robot: str, unit_id: str, unit: Unit) -> None:
    if all(leaf in d.done for leaf in unit.leaves):
        raise InvalidTransaction(f"{unit_id} is done")
    for leaf in unit.leaves:
        _check_owner(d, robot, leaf)
        if leaf not in d.done:
            if robot in d.failed.get(leaf, frozenset()):
                raise InvalidTransaction(f"{robot} failed {leaf}: it is not given it again")
            _attested(d, robot, leaf)


def _check_book_size(robot: str, book: Mapping[tuple[str, ...], int]) -> None:
    if len(book) > MAX_BUNDLES_PER_ROBOT:
        raise InvalidTransaction(
            f"{robot} would have {len(book)} bundles on this chain, at most "
            f"{MAX_BUNDLES_PER_ROBOT}: withdraw some first"
        )


def _set_book(d: _Draft, robot: str, book: Mapping[tuple[str, ...], int]) -> None:
    """The robot's bundles are now ``book``: the market changed at this height (not after
    the proposer quoted it)."""
    if book != d.bundles.get(robot, {}):
        if d.advised:
            raise InvalidTransaction("the market changes after its proposer's quote of it")
        d.bundles[robot] = book
        d.market_height = d.height


def _check_owner(d: _Draft, robot: str, leaf: str) -> None:
    if leaf in d.done and d.done[leaf] != robot:
        raise InvalidTransaction(f"{leaf} was done by {d.done[leaf]}")
    if leaf not in d.done and d.assigned.get(leaf, robot) != robot:
        raise InvalidTransaction(f"{leaf} is assigned to {d.assigned[leaf]}")


def _apply_bundle(d: _Draft, sender: str, p: dict[str, Any]) -> None:
    """The sender's bundles, each with its value to it; a bundle bid again takes its new
    value, and a value of null withdraws it. Assigned work no bundle of its holds any
    more it gives up (``_unbundled``). The standing offer is valued anew when it names
    one of the sender's bundles, and shrinks by what was withdrawn or given up."""
    book = dict(d.bundles.get(sender, {}))
    takes: set[str] = set()
    for b in p["bundles"]:
        units = tuple(b["units"])
        if b["value_milli"] is None:
            if book.pop(units, None) is None:
                raise InvalidTransaction(f"{sender} has no bundle {list(units)} to withdraw")
            continue
        _check_bundle(d, sender, units, takes)
        book[units] = b["value_milli"]
    _check_book_size(sender, book)
    _set_book(d, sender, book)
    released = _unbundled(d, sender, book)
    _release(d, released)
    if d.best is not None and d.best.bids is not None and (released or sender in d.best.bids):
        d.best = _reduced(d, d.best, set(released))
    d.changed(problem=bool(released))


def _unbundled(d: _Draft, robot: str, book: Mapping[tuple[str, ...], int]) -> list[str]:
    """The robot's assigned work that no bundle of its holds any more: it keeps what its
    bundle holding the most of that work holds (the dearer one, then the first, on a tie)
    and gives up the rest (its position or capacity changed)."""
    mine = {leaf for leaf, r in d.assigned.items() if r == robot and leaf not in d.done}
    if not mine:
        return []

    def held(units: tuple[str, ...]) -> set[str]:
        return {leaf for u in units for leaf in d.units[u].leaves} & mine

    keep = min(book.items(), key=lambda kv: (-len(held(kv[0])), -kv[1], kv[0]), default=None)
    return sorted(mine - (held(keep[0]) if keep is not None else set()))


def _offer_leaves(d: _Draft, bids: Mapping[str, tuple[str, ...]]) -> tuple[dict[str, str], int]:
    """The leaves an offer gives each robot, and what the offer is worth: the sum of the
    values of the bundles it names, one of each robot, none sharing a unit, each holding
    all the work assigned to its robot."""
    leaves: dict[str, str] = {}
    value = 0
    kept: dict[str, list[str]] = {}
    for leaf, robot in sorted(d.assigned.items()):
        if leaf not in d.done:
            kept.setdefault(robot, []).append(leaf)
    for robot, units in bids.items():
        book = d.bundles.get(robot, {})
        if units not in book:
            raise InvalidTransaction(f"{robot} has no bundle {list(units)}")
        value += book[units]
        for unit_id in units:
            for leaf in d.units[unit_id].leaves:
                if leaf in leaves:
                    raise InvalidTransaction(
                        f"{unit_id} is in the bundles of both {leaves[leaf]} and {robot}"
                    )
                _check_owner(d, robot, leaf)
                leaves[leaf] = robot
        # Its bundle's value (and the capacity it took) counts all it will hold.
        for leaf in kept.get(robot, []):
            if leaves.get(leaf) != robot:
                raise InvalidTransaction(
                    f"{robot}'s bundle {list(units)} does not hold {leaf}, assigned to it"
                )
    return leaves, value


def _apply_offer(d: _Draft, sender: str, p: dict[str, Any]) -> None:
    """A whole allocation made of bundles on the chain (and the sender's own bundle bid
    with it), one of each robot named, with the work assigned before kept where it is;
    it stands when it is worth at least ``BUNDLE_EPSILON_MILLI`` more than the standing
    offer."""
    book = d.bundles.get(sender)
    if "bundle" in p:
        _offer_bundle(d, sender, p["bundle"])
    try:
        bids = {robot: tuple(units) for robot, units in sorted(p["bids"].items())}
        leaves, value = _offer_leaves(d, bids)
        fixed = d.fixed()
        assignments = {**fixed.pinned, **fixed.done, **leaves}
        check_fixed(d.tasks, fixed, assignments)
        standing = d.best.value_milli if d.best is not None else 0
        if value < standing + BUNDLE_EPSILON_MILLI:
            raise InvalidTransaction(
                f"offer worth {from_milli(value)} does not beat the standing offer worth "
                f"{from_milli(standing)} by {from_milli(BUNDLE_EPSILON_MILLI)}"
            )
    except InvalidTransaction:  # the bundle goes with the offer it came with
        if book is None:
            d.bundles.pop(sender, None)
        else:
            d.bundles[sender] = book
        raise
    d.best = Best(dict(sorted(assignments.items())), value, sender, d.height, bids)
    d.changed()


def _offer_bundle(d: _Draft, sender: str, b: dict[str, Any]) -> None:
    """An offer's own bundle, bid with it: checked as a bundle bid is, but part of the
    offer, not of the bidding (the market's height stays: robots reading it know that
    the bidding is over and offers are being made)."""
    if d.members[sender].kind != KIND_ROBOT:
        raise InvalidTransaction("only a robot bids a bundle with its offer")
    _not_paused(d, sender)
    units = tuple(b["units"])
    _check_bundle(d, sender, units)
    book = {**d.bundles.get(sender, {}), units: b["value_milli"]}
    _check_book_size(sender, book)
    d.bundles[sender] = book


def _reduced_offer(d: _Draft, best: Best, leaves: set[str]) -> Best | None:
    """The standing offer without the roots of ``leaves`` and without every robot whose
    bundle is gone or touches a root that is no longer whole (a bundle is worth its value
    only whole), until what is left is whole; valued at the bundles' values now."""
    fixed = d.fixed()
    gone = {d.leaves[leaf].root for leaf in leaves if leaf in d.leaves}
    bids = {r: u for r, u in (best.bids or {}).items() if u in d.bundles.get(r, {})}
    while True:
        held: dict[str, str] = {}
        out: set[str] = set()
        for robot, units in bids.items():
            for unit_id in units:
                unit = d.units[unit_id]
                if unit.root in gone:
                    out.add(robot)
                for leaf in unit.leaves:
                    held[leaf] = robot
                    owner = fixed.done.get(leaf) or fixed.pinned.get(leaf)
                    if owner is not None and owner != robot:
                        out.add(robot)
        whole = complete_roots(d.tasks, {**fixed.pinned, **fixed.done, **held})
        out |= {robot for leaf, robot in held.items() if leaf not in whole}
        if not out:
            break
        bids = {r: u for r, u in bids.items() if r not in out}
    if not bids:
        return None
    value = sum(d.bundles[r][u] for r, u in bids.items())
    assignments = {**fixed.pinned, **fixed.done, **held}
    return replace(
        best, assignments=dict(sorted(assignments.items())), value_milli=value, bids=bids
    )


def _prune_bundles(d: _Draft) -> None:
    """Once an offer is final, the bundles it does not name are void (the robots bid again
    on the next change; so no robot's book grows mission after mission)."""
    named = d.best.bids if d.best is not None and d.best.bids is not None else {}
    for robot, book in list(d.bundles.items()):
        units = named.get(robot)
        _set_book(d, robot, {units: book[units]} if units is not None and units in book else {})


def _apply_quote(d: _Draft, sender: str, p: dict[str, Any]) -> None:
    """The sender's prices for the market as it was at height ``basis`` (none to come),
    kept as its quote (replacing its last) with this height: advice for the robots
    (``alloc.bundles``), read by no rule, so not a change that voids agreements. It prices
    units of this chain and robot members. A robot quotes, or a validator: the proposer of
    a block that changes the market may quote it in that block, after the bundles."""
    if p["basis"] > d.market_height:
        raise InvalidTransaction(
            f"quote basis {p['basis']} is after the market's last change at {d.market_height}"
        )
    unknown = sorted(set(p["units"]) - set(d.units))
    if unknown:
        raise InvalidTransaction(f"quote prices {unknown[0]}, not a unit of this chain")
    for robot in sorted(p["robots"]):
        _robot(d, robot)
    d.quotes[sender] = Quote(
        d.height, p["basis"], dict(p["units"]), dict(p["robots"]), p.get("search")
    )


def _apply_note(d: _Draft, sender: str, p: dict[str, Any]) -> None:
    return None


def _apply_validators(d: _Draft, sender: str, p: dict[str, Any]) -> None:
    """The set that signs from ``VALIDATOR_CHANGE_DELAY`` heights on (a later change
    before then replaces it)."""
    names = tuple(p["validators"])
    unknown = [n for n in names if n not in d.members]
    if unknown:
        raise InvalidTransaction(f"validator {unknown[0]} is not a member of the chain")
    d.pending_validators = (d.height + VALIDATOR_CHANGE_DELAY, names)


def _robot(d: _Draft, name: str) -> Member:
    """The robot member ``name``, or the reason there is none."""
    member = d.members.get(name)
    if member is None or member.kind != KIND_ROBOT:
        raise InvalidTransaction(f"{name} is not a robot of this chain")
    return member


def _robot_not_validator(d: _Draft, name: str, kind: str) -> None:
    _robot(d, name)
    pending = d.pending_validators[1] if d.pending_validators is not None else ()
    if name in d.base.validators or name in pending:
        raise InvalidTransaction(f"{name} is a validator: change the validators before {kind}")


def _apply_remove(d: _Draft, sender: str, p: dict[str, Any]) -> None:
    """The organisation takes a robot off the chain: its work goes back to the others and
    the allocation no longer waits for it. Its sequence number stays, so its old
    transactions cannot be replayed if it is shared again."""
    robot = p["member"]
    _robot_not_validator(d, robot, "remove")
    d.declarations.pop(robot, None)  # first: what is left of the allocation is valued without it
    _give_back(d, robot)
    del d.members[robot]
    d.suspicions.pop(robot, None)
    d.quotes.pop(robot, None)
    d.lost.discard(robot)  # (and no agreement stands: _give_back voided them all)
    d.paused.pop(robot, None)  # (shared again, it starts unpaused)
    _next_key(d, p)  # it holds the chain key: the chain needs a new one


def _apply_rekey(d: _Draft, sender: str, p: dict[str, Any]) -> None:
    """The organisation replaces a robot's key (it lost its disk, or its key is known to
    others): from this block on only the new key signs for the name, the old one for
    nothing. What the robot holds stays its own; it numbers its transactions on."""
    robot, key = p["member"], p["key"]
    _robot_not_validator(d, robot, "rekey")
    if d.members[robot].key == key:
        raise InvalidTransaction(f"{robot} has that key already")
    owner = next((m.name for m in d.members.values() if m.key == key), None)
    if owner is not None:
        raise InvalidTransaction(f"that key is {owner}'s")
    d.members[robot] = replace(d.members[robot], key=key)
    d.suspicions.pop(robot, None)
    _next_key(d, p)  # the old key could open the chain key


def _apply_attest(d: _Draft, sender: str, p: dict[str, Any]) -> None:
    """The organisation states what a robot can do: from this block on it bids, declares
    and is proposed only for roles within that; what it held or bid outside it goes back."""
    robot = p["member"]
    member = d.members[robot] = replace(_robot(d, robot), capabilities=tuple(p["capabilities"]))
    out = {x for x, leaf in d.leaves.items() if not member.attested_for(d.roles[leaf.role])}
    for unit_id, book in d.bids.items():
        if robot in book and set(d.units[unit_id].leaves) & out:
            del book[robot]
    if robot in d.bundles:
        _set_book(d, robot, {
            units: v
            for units, v in d.bundles[robot].items()
            if not any(set(d.units[u].leaves) & out for u in units)
        })  # fmt: skip
    declaration = d.declarations.get(robot)
    if declaration is not None:
        kept = {x: v for x, v in declaration.utilities.items() if x not in out}
        d.declarations[robot] = replace(declaration, utilities=kept)
    _release(d, [x for x, r in d.assigned.items() if r == robot and x in out and x not in d.done])
    if d.best is not None:
        held = {x for x, r in d.best.assignments.items() if r == robot and x in out}
        d.best = _reduced(d, d.best, held - set(d.done))
    d.changed(problem=True)


def _next_key(d: _Draft, p: dict[str, Any]) -> None:
    """After a remove or rekey: the next chain key, in the same transaction (so not one
    block passes under the old key), or else one is due."""
    d.rekey_due = True
    if "chain_key" in p:
        _new_epoch(d, p["chain_key"])


def _apply_chainkey(d: _Draft, sender: str, p: dict[str, Any]) -> None:
    _new_epoch(d, p)


def _new_epoch(d: _Draft, p: dict[str, Any]) -> None:
    """The chain's next key epoch (``chain.privacy``): the new key sealed to every member,
    and to nobody else, so a removed member or a replaced key reads nothing sealed from
    here on. The rules cannot open the entries: who they are for is what they check."""
    if p["epoch"] != d.key_epoch + 1:
        raise InvalidTransaction(f"chainkey epoch must be {d.key_epoch + 1}, not {p['epoch']}")
    missing = sorted(set(d.members) - set(p["keys"]))
    strangers = sorted(set(p["keys"]) - set(d.members))
    if missing or strangers:
        raise InvalidTransaction(
            f"a chain key is sealed to every member and only to them (missing {missing}, "
            f"not members {strangers})"
        )
    d.key_epoch += 1
    d.rekey_due = False


def _apply_evidence(d: _Draft, sender: str, p: dict[str, Any]) -> None:
    """Two conflicting votes signed by one validator, recorded once (several validators
    may report the same: the later reports are accepted and change nothing)."""
    evidence = Evidence.from_json(p["votes"])
    member = d.members.get(evidence.validator)
    if member is None:
        raise InvalidTransaction(f"evidence against {evidence.validator}, not a member")
    if evidence.first.height > d.height:
        raise InvalidTransaction("evidence from a height not reached yet")
    try:
        check_evidence(evidence, d.base.chain_id, member.key)
    except (EncodingError, InvalidSignature) as exc:
        raise InvalidTransaction(f"evidence: {exc}") from exc
    d.evidence.add((evidence.validator, *evidence.first.slot))


_APPLY = {
    "share": _apply_share,
    "region": _apply_region,
    "role": _apply_role,
    "task": _apply_task,
    "cancel": _apply_cancel,
    "pause": _apply_pause,
    "bid": _apply_bid,
    "withdraw": _apply_withdraw,
    "declare": _apply_declare,
    "propose": _apply_propose,
    "bundle": _apply_bundle,
    "offer": _apply_offer,
    "quote": _apply_quote,
    "agree": _apply_agree,
    "done": _apply_done,
    "progress": _apply_progress,
    "note": _apply_note,
    "validators": _apply_validators,
    "evidence": _apply_evidence,
    "liveness": _apply_liveness,
    "failed": _apply_failed,
    "remove": _apply_remove,
    "rekey": _apply_rekey,
    "attest": _apply_attest,
    "chainkey": _apply_chainkey,
}


# --- blocks ----------------------------------------------------------------------------


def compute_tx_root(txs: Iterable[Tx], version: int = PROTOCOL_VERSION) -> str:
    """The Merkle root of a block's transactions: of their signed encodings, with their
    count (version 3: the certificate of the block then vouches for each signature), or
    of their ids (version 2, whose blocks' signatures every peer checks)."""
    if version >= 3:  # (the count too: a Merkle tree pairs an odd level's last with
        # itself, so that without it [a, b, c] and [a, b, c, c] would share a root)
        leaves = [sha256_hex(tx.encoded()) for tx in txs]
        return sha256_hex(b"%d:%s" % (len(leaves), merkle_root(leaves).encode()))
    return merkle_root([tx.tx_id for tx in txs])


def seal(signer: Signer, block: Block, round_: int | None = None) -> CommittedBlock:
    """``block`` with a certificate of one precommit, by ``signer`` (enough when it is
    the only validator: the genesis, single-validator chains, the in-memory log)."""
    h = block.header
    r = h.round if round_ is None else round_
    vote = sign_input(TAG_VOTE, vote_body(h.chain_id, h.height, r, block.block_hash))
    return CommittedBlock(
        block, Commit(h.height, r, block.block_hash, {signer.name: signer.sign(vote)})
    )


@dataclass(frozen=True, slots=True)
class Assembled:
    """A block ready to be proposed, the state after it, and what was left out; with the
    draft of its transactions and their size, so that its proposer's advice goes on
    from it (``with_advice``) rather than applying the block again (None: made again)."""

    block: Block
    state: ChainState
    rejected: tuple[tuple[Tx, str], ...]
    draft: _Draft | None = field(default=None, repr=False, compare=False)
    size: int = field(default=0, repr=False, compare=False)


def assemble_block(
    state: ChainState,
    candidates: Iterable[Tx],
    proposer: str,
    *,
    timestamp_ms: int,
    round_: int = 0,
) -> Assembled:
    """Order valid candidates into the next block, as ``proposer`` in ``round_``.

    Candidates are applied in order; one that fails is left out and reported; the block
    stops short of ``MAX_TXS_PER_BLOCK`` transactions and ``BLOCK_TX_BYTES`` bytes (the rest
    waits for the next). The block carries the head's certificate as its ``last_commit``
    and a timestamp at least the parent's plus one."""
    height = state.height + 1
    if get_proposer(state.validators, height, round_) != proposer:
        raise InvalidBlock(f"{proposer} is not the proposer at height {height}, round {round_}")
    candidates = list(candidates)
    ts = max(timestamp_ms, state.head_timestamp_ms + 1)

    def made(
        guarded: bool, txs: list[Tx]
    ) -> tuple[_Draft, ChainState, list[Tx], list[tuple[Tx, str]], int]:
        draft, included, rejected, size = _fill(state, height, proposer, txs, guarded=guarded)
        after = draft.freeze(ZERO_HASH, ts, state.head_commit, block=True)
        return draft, after, included, rejected, size

    draft, after, included, rejected, size = made(False, candidates)
    root = _root(after)
    if not isinstance(root, EncodingError):  # (the advice, if any, goes on from its draft)
        made_at = _assembled(state, round_, proposer, ts, included, after, root, tuple(rejected))
        return replace(made_at, draft=draft, size=size)
    # Each utility or bid may be 2^53-1 thousandths, and an allocation's worth is their
    # sum: past that, the state cannot be encoded. The proposer leaves out each
    # transaction after which the standing allocation is worth more (the rules, which
    # every peer checks, ask only that the state after the block encodes).
    _, after, included, rejected, _ = made(True, candidates)
    root = _root(after)
    if isinstance(root, EncodingError):  # (another cause, unknown: a block without them)
        reason = f"the state after them cannot be encoded: {root}"
        rejected = [(tx, reason) for tx in candidates]
        _, after, included, _, _ = made(False, [])
        root = after.state_root
    return _assembled(state, round_, proposer, ts, included, after, root, tuple(rejected))


def _assembled(
    state: ChainState,
    round_: int,
    proposer: str,
    ts: int,
    included: list[Tx],
    after: ChainState,
    root: str,
    rejected: tuple[tuple[Tx, str], ...],
) -> Assembled:
    """The block of ``included`` on ``state``, the state ``after`` it with its root."""
    header = BlockHeader(
        version=PROTOCOL_VERSION,
        chain_id=state.chain_id,
        height=state.height + 1,
        round=round_,
        parent=state.head_hash,
        timestamp_ms=ts,
        proposer=proposer,
        validators_hash=compute_validators_hash(state.members, state.validators),
        tx_root=compute_tx_root(included),
        state_root=root,
        parent_commit=state.head_commit.commit_hash,
    )
    block = Block(header, tuple(included), last_commit=state.head_commit)
    return Assembled(block, replace(after, head_hash=block.block_hash), rejected)


def _root(state: ChainState) -> str | EncodingError:
    """The state root, or why the state cannot be encoded."""
    try:
        return state.state_root
    except EncodingError as exc:
        return exc


def _fill(
    state: ChainState, height: int, proposer: str, candidates: list[Tx], *, guarded: bool
) -> tuple[_Draft, list[Tx], list[tuple[Tx, str]], int]:
    """The draft of the next block with what of ``candidates`` applies, in order, within
    the block's limits, and the bytes of those included; ``guarded``: without each
    transaction after which the standing allocation is worth more than the state can
    hold (the draft made again without it)."""
    left_out: dict[int, str] = {}
    while True:
        draft = _Draft.of(state, height)
        draft.proposer = proposer
        included: list[Tx] = []
        rejected: list[tuple[Tx, str]] = []
        size = 0
        again = False
        for i, tx in enumerate(candidates):
            if len(included) >= MAX_TXS_PER_BLOCK:
                break
            if i in left_out:
                rejected.append((tx, left_out[i]))
                continue
            tx_bytes = len(tx.encoded())
            if size + tx_bytes > BLOCK_TX_BYTES:
                break  # the rest waits for the next block: a block no peer accepts helps nobody
            try:
                _apply_signed(draft, tx)
            except InvalidTransaction as exc:
                rejected.append((tx, str(exc)))
                continue
            if guarded and draft.best is not None and abs(draft.best.value_milli) > MAX_INT:
                worth = draft.best.value_milli
                left_out[i] = f"the allocation after it is worth {worth} thousandths (past 2^53-1)"
                again = True  # (the draft holds it: made again without it)
                break
            included.append(tx)
            size += tx_bytes
        if not again:
            return draft, included, rejected, size


def with_advice(state: ChainState, made: Assembled, advice: Tx) -> Assembled | None:
    """The block ``made`` on ``state`` with its proposer's ``advice`` (``ADVICE_SEQ``)
    after its transactions, as the same proposer in the same round; None when the rules
    refuse it or the block has no room left. What ``made`` left out stays reported.

    The advice is applied to a copy of the draft ``made`` kept, as ``_fill`` would apply
    it after the others: the block is not applied a second time (the proposer's own
    block, on the way to the next round: half of building it, at 35 robots). Without a
    draft, or if the state after it cannot be encoded, the block is made again
    (``_with_advice_again``), which is the same block."""
    h = made.block.header
    draft = made.draft
    if draft is None:
        return _with_advice_again(state, made, advice)
    size = made.size + len(advice.encoded())
    if len(made.block.txs) >= MAX_TXS_PER_BLOCK or size > BLOCK_TX_BYTES:
        return None
    draft = draft.fork()
    try:
        _apply_signed(draft, advice)
    except InvalidTransaction:
        return None
    after = draft.freeze(ZERO_HASH, h.timestamp_ms, state.head_commit, block=True)
    root = _root(after)
    if isinstance(root, EncodingError):
        return _with_advice_again(state, made, advice)
    included = [*made.block.txs, advice]
    advised = _assembled(state, h.round, h.proposer, h.timestamp_ms, included, after, root, ())
    return replace(advised, rejected=made.rejected, draft=draft, size=size)


def _with_advice_again(state: ChainState, made: Assembled, advice: Tx) -> Assembled | None:
    """``with_advice``, the block made again with the advice after its transactions."""
    h = made.block.header
    advised = assemble_block(
        state, [*made.block.txs, advice], h.proposer, timestamp_ms=h.timestamp_ms, round_=h.round
    )
    if advised.rejected or len(advised.block.txs) != len(made.block.txs) + 1:
        return None
    return replace(advised, rejected=made.rejected)


@dataclass(frozen=True, slots=True)
class Sealed:
    """A block with its one-signature certificate, the state after it, what was left out."""

    block: CommittedBlock
    state: ChainState
    rejected: tuple[tuple[Tx, str], ...]


def build_block(
    state: ChainState, candidates: Iterable[Tx], signer: Signer, *, timestamp_ms: int
) -> Sealed:
    """A next block sealed by ``signer`` alone: for chains where it is the only validator
    (the in-memory log, tests). Chains with several validators decide by consensus."""
    made = assemble_block(state, candidates, signer.name, timestamp_ms=timestamp_ms)
    sealed = seal(signer, made.block)
    return Sealed(sealed, with_commit(made.state, sealed.commit), made.rejected)


def with_commit(state: ChainState, commit: Commit) -> ChainState:
    """``state`` as a peer holds it once it has ``commit`` for its head."""
    return replace(state, head_commit=commit)


def validate_commit(
    members: Mapping[str, Member],
    validators: tuple[str, ...],
    chain_id: str,
    height: int,
    block_hash: str,
    commit: Commit,
    *,
    min_round: int = 0,
) -> None:
    """``commit`` certifies the block ``block_hash`` at ``height``: precommits of a quorum
    of ``validators`` for it, in the round it was proposed (``min_round``) or later."""
    if (commit.height, commit.block_hash) != (height, block_hash):
        raise InvalidBlock("commit certificate is for another block")
    if not min_round <= commit.round <= 2**53:
        raise InvalidBlock("commit round comes before the block's")
    vote = sign_input(TAG_VOTE, vote_body(chain_id, height, commit.round, block_hash))
    for name, signature in commit.signatures.items():
        member = members.get(name)
        if name not in validators:
            raise InvalidBlock(f"{name} is not a validator")
        if member is None:  # (a validator of an earlier set, removed since: a fork check)
            raise InvalidBlock(f"{name} is no longer a member")
        try:
            verify(member.key, signature, vote)
        except InvalidSignature as exc:
            raise InvalidBlock(f"bad vote signature from {name}") from exc
    needed = quorum(len(validators))
    if len(commit.signatures) < needed:
        raise InvalidBlock(f"{len(commit.signatures)} votes, quorum is {needed}")


def validate_block(state: ChainState, block: Block) -> ChainState:
    """Everything about a proposed block but its own certificate: header (of this
    version), parent certificate, transactions and their signatures, state root. Returns
    the state after it (holding the parent's certificate until the block's own is known:
    ``with_commit``).

    Raises ``InvalidBlock`` and changes nothing when any of it is wrong."""
    if block.genesis is None and block.header.version != PROTOCOL_VERSION:
        raise InvalidBlock("wrong version or chain id")
    return _validate(state, block, None)


def _validate(state: ChainState, block: Block, signed_by: Collection[str] | None) -> ChainState:
    """``validate_block``, checking only the signatures, and the checks that only refuse,
    of ``signed_by``'s transactions unless that is None (or the block is of version 2).
    ``apply_block`` passes the senders it checks of a certified block."""
    h = block.header
    if block.genesis is not None:
        raise InvalidBlock("a genesis block can only start a chain")
    if h.version not in BLOCK_VERSIONS or h.chain_id != state.chain_id:
        raise InvalidBlock("wrong version or chain id")
    if h.height != state.height + 1:
        raise InvalidBlock(f"height {h.height} does not follow {state.height}")
    if h.parent != state.head_hash:
        raise InvalidBlock("parent hash does not match the head")
    last = block.last_commit
    if last is None or last.block_hash != state.head_hash or last.height != state.height:
        raise InvalidBlock("the block does not carry its parent's certificate")
    if h.parent_commit != last.commit_hash:
        raise InvalidBlock("parent commit does not match the certificate the block carries")
    validate_commit(
        state.members, state.last_validators, state.chain_id, state.height, state.head_hash, last
    )
    if h.timestamp_ms <= state.head_timestamp_ms:
        raise InvalidBlock("timestamp not after the parent's")
    if h.proposer != get_proposer(state.validators, h.height, h.round):
        raise InvalidBlock(f"{h.proposer} is not the proposer at height {h.height}")
    if h.validators_hash != compute_validators_hash(state.members, state.validators):
        raise InvalidBlock("validators hash mismatch")
    if len(block.txs) > MAX_TXS_PER_BLOCK:
        raise InvalidBlock("too many transactions")
    if h.tx_root != compute_tx_root(block.txs, h.version):
        raise InvalidBlock("transaction root mismatch")
    checked = None if h.version < 3 else signed_by
    if checked is None:
        return _run(state, block, None, every_check=True)
    try:
        return _run(state, block, checked, every_check=False)
    except Exception as exc:  # a certified block that fails with the others' refusing
        # checks left to its certificate (where a payload of the wrong shape may fail as
        # a KeyError or a TypeError) is applied again with them, which names its fault
        first = exc
    try:
        after = _run(state, block, checked, every_check=True)
    except InvalidBlock:
        raise
    except Exception as exc:  # what a faulty quorum's block left in the state before
        raise InvalidBlock(f"the block cannot be applied: {exc!r}") from exc
    # Taken only with every check: skipping one changed what a transaction did, a fault
    # of these rules, never of the block (``RECHECKED``; ``Node`` logs it).
    RECHECKED[type(first).__name__] += 1
    return after


# Certified blocks a follower took only once every check was made (see ``_validate``),
# by what the first run raised: each a fault of the rules' fast path. A count, not
# state: the tests hold it at nought.
RECHECKED: Counter[str] = Counter()
# The kinds whose shapes a follower leaves to a block's certificate: a ``bundles``
# market's own (nearly all of a mission's transactions). Every other kind keeps them.
CERTIFIED_SHAPES = STRATEGY_KINDS["bundles"]


def _run(
    state: ChainState, block: Block, checked: Collection[str] | None, *, every_check: bool
) -> ChainState:
    """Apply the transactions of a block whose header is checked, then check the state
    root. Signatures are checked for the transactions of ``checked``'s senders (for all
    when that is None), and so are the checks that only refuse (``_Draft.checks``),
    unless ``every_check`` has them made for all."""
    h = block.header
    draft = _Draft.of(state, h.height)
    draft.proposer = h.proposer
    for tx in block.txs:
        full = checked is None or tx.sender in checked
        draft.checks = full or every_check
        try:
            _apply_signed(draft, tx, signature=full)
        except InvalidTransaction as exc:
            raise InvalidBlock(f"transaction {tx.tx_id[:12]}: {exc}") from exc
    after = draft.freeze(block.block_hash, h.timestamp_ms, state.head_commit, block=True)
    root = _root(after)
    if isinstance(root, EncodingError):  # (a rule let in what the state cannot hold)
        raise InvalidBlock(f"the state after it cannot be encoded: {root}") from root
    if root != h.state_root:
        raise InvalidBlock("state root mismatch: this peer derives a different state")
    return after


def apply_block(
    state: ChainState, cblock: CommittedBlock, *, own: Collection[str] = ()
) -> ChainState:
    """Verify a committed block on top of ``state`` and return the state after it: its
    certificate first, then all of ``validate_block`` but, for the transactions of others
    than ``own`` (a peer's own: it knows what it signed), their signatures and the checks
    that only refuse of the bundles market's bidding (the shapes of ``CERTIFIED_SHAPES``'
    payloads, a bundle's units: ``_Draft.checks``), nearly all of a mission's
    transactions. Every rule that decides what a transaction does is applied, every
    other kind's shape checked, and the state root compared.

    The certificate vouches for the others (blocks of version 3; of version 2 every
    signature and check is made): a quorum of the validators precommitted the block, so,
    with fewer than a third of them faulty (the consensus's fault model), a correct
    validator among them checked every signature and rule before it did, and they are
    the transactions it checked, for the transaction root the certificate signs holds
    them. Beyond that model (a sole validator gone rogue: the organisation, by default),
    a block may so carry a transaction in a robot's name that it did not sign, or a bid
    of another's that the rules refuse, and its followers take it when its state root
    is what it did; the robot in whose name it is refuses it, for its own are checked in
    full. A certified block that fails so is applied again with every check, which names
    its fault (``InvalidBlock``); one it then passes is counted in ``RECHECKED``.
    (Every peer checking every signature of every block was the largest part of what a
    block cost a follower: 35 robots, each checking the others' bundles; then the shapes
    and units of those bundles.)

    Raises ``InvalidBlock`` (and changes nothing) when any header field, the certificate,
    a checked signature or rule, or the state root is wrong."""
    block, h = cblock.block, cblock.block.header
    if block.genesis is not None:
        raise InvalidBlock("a genesis block can only start a chain")
    if h.version not in BLOCK_VERSIONS or h.chain_id != state.chain_id:
        raise InvalidBlock("wrong version or chain id")
    if h.height != state.height + 1:
        raise InvalidBlock(f"height {h.height} does not follow {state.height}")
    # Authenticate first: an unsigned block is not worth examining further.
    validate_commit(
        state.members,
        state.validators,
        state.chain_id,
        h.height,
        block.block_hash,
        cblock.commit,
        min_round=h.round,
    )
    return with_commit(_validate(state, block, own), cblock.commit)
