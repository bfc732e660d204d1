"""The chain's values: transactions, blocks, commit certificates and the ledger state.

All values are frozen. Their wire form is canonical JSON (``chain.encoding``); each class
has ``to_json`` and a ``from_json`` that checks shape only (signatures and chain rules are
checked by ``chain.rules``). ``ChainState`` is the state every peer derives from the same
blocks: membership, per-sender sequence numbers, the mission (regions, roles, tasks) and the
bid book. Its mappings are never mutated once built; ``chain.rules`` builds new ones.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from functools import lru_cache, partial
from typing import Any, Generic, NewType, TypeVar

from chain.encoding import (
    MAX_INT,
    TAG_TX,
    JsonValue,
    compose,
    compose_list,
    encode,
    hash_value,
    sha256_hex,
    tagged,
)
from chain.exceptions import EncodingError

ChainId = NewType("ChainId", str)
TxId = NewType("TxId", str)
BlockHash = NewType("BlockHash", str)

# Matched whole (``fullmatch``): with ``match``, ``$`` also matched before a final newline.
NAME_RE = re.compile(r"[A-Za-z0-9_-]{1,64}")
ID_RE = re.compile(r"[A-Za-z0-9_.:-]{1,64}")
IDS_RE = re.compile(r"[A-Za-z0-9_.:-]{1,64}(?:,[A-Za-z0-9_.:-]{1,64})*")  # (joined by commas)
ZERO_HASH = "0" * 64
# The version of the blocks a peer makes: 2, blocks carry the certificate of their parent
# (last_commit); 3, their transaction root holds the transactions' signatures too (so a
# block's certificate vouches for them). Blocks of version 2 still verify (chains stored
# before), their signatures checked one by one; a genesis header stays at 2 (it holds no
# transaction: its form never changed, nor may the one header a genesis can have).
PROTOCOL_VERSION = 3
BLOCK_VERSIONS = (2, 3)
GENESIS_VERSION = 2
KIND_ORGANISATION = "organisation"
KIND_ROBOT = "robot"
# How a chain allocates (fixed at genesis, so every peer applies the same rules):
#   propose  robots declare utilities and capacity; any member proposes a whole allocation;
#            every peer verifies it; the best valid one stands (the default)
#   market   the paper's auction: bids on units (a leaf, or a DS bundle), outbid -> withdraw
#   bundles  robots bid bundles of units, each with its value to them (never their
#            utilities or capacity); any member offers a whole allocation made of bundles; the best
#            offer stands, and a new one must beat it by ``BUNDLE_EPSILON_MILLI``
STRATEGIES = ("propose", "market", "bundles")
BUNDLE_EPSILON_MILLI = 100


def is_name(text: object) -> bool:
    return isinstance(text, str) and NAME_RE.fullmatch(text) is not None


def is_id(text: object) -> bool:
    return isinstance(text, str) and ID_RE.fullmatch(text) is not None


def is_int(value: object) -> bool:
    """An integer signed data may hold (within ±2^53-1; not a bool)."""
    return isinstance(value, int) and not isinstance(value, bool) and abs(value) <= MAX_INT


def is_count(value: object) -> bool:
    """A non-negative integer the chain can hold (not a bool)."""
    return type(value) is int and 0 <= value <= MAX_INT


def _want(obj: object, keys: set[str], what: str) -> dict[str, Any]:
    if not isinstance(obj, dict):
        raise EncodingError(f"{what} must be an object")
    if set(obj) != keys:
        raise EncodingError(f"{what} must have exactly the fields {sorted(keys)}")
    return obj


@dataclass(frozen=True, slots=True)
class Member:
    """A name with a key. ``capabilities``: what the organisation attests the robot can do
    (``share`` or ``attest``); None: not attested, the robot's own claim stands."""

    name: str
    key: str
    kind: str
    capabilities: tuple[str, ...] | None = None

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"name": self.name, "key": self.key, "kind": self.kind}
        if self.capabilities is not None:
            out["capabilities"] = list(self.capabilities)
        return out

    def attested_for(self, needs: tuple[str, ...]) -> bool:
        """Whether the organisation lets this member play a role that ``needs`` these."""
        return self.capabilities is None or set(needs) <= set(self.capabilities)


def _member(obj: object, what: str) -> Member:
    m = _want(obj, {"name", "key", "kind"}, what)
    if not is_name(m["name"]) or not isinstance(m["key"], str) or not isinstance(m["kind"], str):
        raise EncodingError(f"{what} malformed")
    return Member(m["name"], m["key"], m["kind"])


@dataclass(frozen=True, slots=True)
class Tx:
    """A signed transaction. Its id is the hash of the unsigned body (signatures are not
    unique in Ed25519), and replays are caught by ``(sender, seq)``."""

    chain_id: str
    sender: str
    seq: int
    payload: Mapping[str, JsonValue]
    signature: str
    # The canonical encoding of the body, made once: the id, the sign input and the
    # transaction's own encoding are all made of it (a pure cache, not compared).
    _body: bytes | None = field(default=None, init=False, repr=False, compare=False)

    def body(self) -> dict[str, JsonValue]:
        return {
            "chain": self.chain_id,
            "sender": self.sender,
            "seq": self.seq,
            "payload": dict(self.payload),
        }

    def body_bytes(self) -> bytes:
        enc = self._body
        if enc is None:
            enc = encode(self.body())
            object.__setattr__(self, "_body", enc)
        return enc

    @property
    def tx_id(self) -> str:
        return sha256_hex(self.body_bytes())

    @property
    def kind(self) -> str:
        return str(self.payload.get("kind"))

    def sign_input(self) -> bytes:
        return tagged(TAG_TX, self.body_bytes())

    def signed(self, signature: str) -> Tx:
        """This transaction with ``signature`` (its body already encoded)."""
        tx = Tx(self.chain_id, self.sender, self.seq, self.payload, signature)
        object.__setattr__(tx, "_body", self._body)
        return tx

    def to_json(self) -> dict[str, JsonValue]:
        return {"body": self.body(), "signature": self.signature}

    def encoded(self) -> bytes:
        """``encode(self.to_json())``, from the body's encoding."""
        return compose({"body": self.body_bytes(), "signature": _string(self.signature)})

    @classmethod
    def from_json(cls, obj: object) -> Tx:
        top = _want(obj, {"body", "signature"}, "transaction")
        body = _want(top["body"], {"chain", "sender", "seq", "payload"}, "transaction body")
        if not isinstance(body["chain"], str) or not is_name(body["sender"]):
            raise EncodingError("transaction chain or sender malformed")
        seq = body["seq"]
        if not isinstance(seq, int) or isinstance(seq, bool) or seq < 0:
            raise EncodingError("transaction seq must be a non-negative integer")
        if not isinstance(body["payload"], dict):
            raise EncodingError("transaction payload must be an object")
        if not isinstance(top["signature"], str):
            raise EncodingError("transaction signature must be a string")
        return cls(body["chain"], body["sender"], seq, body["payload"], top["signature"])


@dataclass(frozen=True, slots=True)
class Genesis:
    """What a chain is: its name, creator, first members, validators and allocation
    strategy. The chain id is derived from it. ``members`` are the robots named when the
    chain is created (those among its first validators), with their keys."""

    name: str
    creator: Member
    validators: tuple[str, ...]
    created_ms: int
    nonce: str
    strategy: str = "propose"
    members: tuple[Member, ...] = ()

    def to_json(self) -> dict[str, JsonValue]:
        return {
            "name": self.name,
            "creator": self.creator.to_json(),
            "members": [m.to_json() for m in self.members],
            "validators": list(self.validators),
            "created_ms": self.created_ms,
            "nonce": self.nonce,
            "strategy": self.strategy,
        }

    @property
    def chain_id(self) -> str:
        return f"{self.name}-{hash_value(self.to_json())[:24]}"

    @classmethod
    def from_json(cls, obj: object) -> Genesis:
        g = _want(
            obj,
            {"name", "creator", "members", "validators", "created_ms", "nonce", "strategy"},
            "genesis",
        )
        creator = _member(g["creator"], "genesis creator")
        if not is_name(g["name"]):
            raise EncodingError("genesis name malformed")
        if not isinstance(g["members"], list):
            raise EncodingError("genesis members must be a list")
        members = tuple(_member(m, "genesis member") for m in g["members"])
        vals = g["validators"]
        if not isinstance(vals, list) or not vals or not all(is_name(v) for v in vals):
            raise EncodingError("genesis validators malformed")
        if not is_count(g["created_ms"]) or not isinstance(g["nonce"], str):
            raise EncodingError("genesis created_ms or nonce malformed")
        if g["strategy"] not in STRATEGIES:
            raise EncodingError(f"genesis strategy must be one of {list(STRATEGIES)}")
        return cls(
            g["name"],
            creator,
            tuple(vals),
            g["created_ms"],
            g["nonce"],
            g["strategy"],
            members,
        )


HEADER_FIELDS = {
    "version",
    "chain",
    "height",
    "round",
    "parent",
    "timestamp_ms",
    "proposer",
    "validators_hash",
    "tx_root",
    "state_root",
    "parent_commit",
}


@dataclass(frozen=True, slots=True)
class BlockHeader:
    version: int
    chain_id: str
    height: int
    round: int
    parent: str
    timestamp_ms: int
    proposer: str
    validators_hash: str
    tx_root: str
    state_root: str
    parent_commit: str

    def to_json(self) -> dict[str, JsonValue]:
        return {
            "version": self.version,
            "chain": self.chain_id,
            "height": self.height,
            "round": self.round,
            "parent": self.parent,
            "timestamp_ms": self.timestamp_ms,
            "proposer": self.proposer,
            "validators_hash": self.validators_hash,
            "tx_root": self.tx_root,
            "state_root": self.state_root,
            "parent_commit": self.parent_commit,
        }

    @property
    def block_hash(self) -> str:
        return _header_hash(self)

    def encoded(self) -> bytes:
        return _header_bytes(self)

    @classmethod
    def from_json(cls, obj: object) -> BlockHeader:
        h = _want(obj, HEADER_FIELDS, "block header")
        for key in ("version", "height", "round", "timestamp_ms"):
            if not isinstance(h[key], int) or isinstance(h[key], bool) or h[key] < 0:
                raise EncodingError(f"header {key} must be a non-negative integer")
        for key in ("chain", "parent", "proposer", "validators_hash", "tx_root", "state_root"):
            if not isinstance(h[key], str):
                raise EncodingError(f"header {key} must be a string")
        if not isinstance(h["parent_commit"], str):
            raise EncodingError("header parent_commit must be a string")
        return cls(
            h["version"],
            h["chain"],
            h["height"],
            h["round"],
            h["parent"],
            h["timestamp_ms"],
            h["proposer"],
            h["validators_hash"],
            h["tx_root"],
            h["state_root"],
            h["parent_commit"],
        )


def _string(text: str) -> bytes:
    """RFC 8785 of a string; a hex signature needs no escape."""
    if text.isascii() and text.isalnum():
        return b'"' + text.encode() + b'"'
    return encode(text)


@lru_cache(maxsize=4096)
def _header_bytes(header: BlockHeader) -> bytes:
    # Headers are frozen values of strings and integers: their encoding never changes.
    return encode(header.to_json())


@lru_cache(maxsize=4096)
def _header_hash(header: BlockHeader) -> str:
    return sha256_hex(_header_bytes(header))


@dataclass(frozen=True, slots=True)
class Commit:
    """A quorum certificate: validators' signatures over (chain, height, round, block)."""

    height: int
    round: int
    block_hash: str
    signatures: Mapping[str, str]

    def to_json(self) -> dict[str, JsonValue]:
        return {
            "height": self.height,
            "round": self.round,
            "block": self.block_hash,
            "signatures": dict(sorted(self.signatures.items())),
        }

    @property
    def commit_hash(self) -> str:
        return hash_value(self.to_json())

    @classmethod
    def from_json(cls, obj: object) -> Commit:
        c = _want(obj, {"height", "round", "block", "signatures"}, "commit")
        # Not True for 1: the signatures cover the height asked for, not this field, so
        # a bool would be a second byte form of the same certificate.
        if not is_count(c["height"]) or not is_count(c["round"]):
            raise EncodingError("commit height and round must be non-negative integers")
        sigs = c["signatures"]
        if not isinstance(c["block"], str) or not isinstance(sigs, dict):
            raise EncodingError("commit block or signatures malformed")
        if not all(isinstance(k, str) and isinstance(v, str) for k, v in sigs.items()):
            raise EncodingError("commit signatures malformed")
        return cls(c["height"], c["round"], c["block"], dict(sigs))


def vote_body(
    chain_id: str, height: int, round_: int, block_hash: str | None
) -> dict[str, JsonValue]:
    return {"chain": chain_id, "height": height, "round": round_, "block": block_hash}


@dataclass(frozen=True, slots=True)
class Block:
    """A header, its transactions, and the certificate of its parent (``last_commit``,
    whose hash the header holds as ``parent_commit``); the genesis block has a genesis
    instead."""

    header: BlockHeader
    txs: tuple[Tx, ...]
    genesis: Genesis | None = None
    last_commit: Commit | None = None

    @property
    def height(self) -> int:
        return self.header.height

    @property
    def block_hash(self) -> str:
        return self.header.block_hash

    def to_json(self) -> dict[str, JsonValue]:
        out: dict[str, JsonValue] = {
            "header": self.header.to_json(),
            "txs": [tx.to_json() for tx in self.txs],
        }
        if self.genesis is not None:
            out["genesis"] = self.genesis.to_json()
        if self.last_commit is not None:
            out["last_commit"] = self.last_commit.to_json()
        return out

    def encoded(self) -> bytes:
        """``encode(self.to_json())``, from the transactions' encodings."""
        parts = {
            "header": self.header.encoded(),
            "txs": compose_list([tx.encoded() for tx in self.txs]),
        }
        if self.genesis is not None:
            parts["genesis"] = encode(self.genesis.to_json())
        if self.last_commit is not None:
            parts["last_commit"] = encode(self.last_commit.to_json())
        return compose(parts)

    @classmethod
    def from_json(cls, obj: object) -> Block:
        if not isinstance(obj, dict) or set(obj) not in (
            {"header", "txs", "genesis"},
            {"header", "txs", "last_commit"},
        ):
            raise EncodingError("block must have header, txs and a genesis or a last_commit")
        if not isinstance(obj["txs"], list):
            raise EncodingError("block txs must be a list")
        genesis = Genesis.from_json(obj["genesis"]) if "genesis" in obj else None
        last = Commit.from_json(obj["last_commit"]) if "last_commit" in obj else None
        txs = tuple(Tx.from_json(t) for t in obj["txs"])
        return cls(BlockHeader.from_json(obj["header"]), txs, genesis, last)


@dataclass(frozen=True, slots=True)
class CommittedBlock:
    """A block with the certificate that makes it final."""

    block: Block
    commit: Commit
    # Its canonical encoding, made once: a peer checks it on decoding a block, then
    # stores it (a pure cache, not compared).
    _encoded: bytes | None = field(default=None, init=False, repr=False, compare=False)

    def to_json(self) -> dict[str, JsonValue]:
        return {"block": self.block.to_json(), "commit": self.commit.to_json()}

    def encoded(self) -> bytes:
        """``encode(self.to_json())``, from the block's encoding."""
        enc = self._encoded
        if enc is None:
            enc = compose({"block": self.block.encoded(), "commit": encode(self.commit.to_json())})
            object.__setattr__(self, "_encoded", enc)
        return enc

    @classmethod
    def from_json(cls, obj: object) -> CommittedBlock:
        top = _want(obj, {"block", "commit"}, "committed block")
        return cls(Block.from_json(top["block"]), Commit.from_json(top["commit"]))


@dataclass(frozen=True, slots=True)
class Leaf:
    """An atomic task as the allocation sees it."""

    id: str
    name: str
    region: str
    role: str
    reward_milli: int
    root: str


@dataclass(frozen=True, slots=True)
class Unit:
    """What one robot takes whole: an AT leaf outside any DS task, or a maximal DS subtree.

    ``groups`` names, for every CN ancestor, the child the unit lies under: a robot may not
    hold two units with the same CN node and different children."""

    id: str
    root: str
    leaves: tuple[str, ...]
    groups: tuple[tuple[str, str], ...]


@dataclass(frozen=True, slots=True)
class Declaration:
    """A robot's published capacity and utilities (strategy ``propose``)."""

    max_tasks: int
    utilities: Mapping[str, int]


@dataclass(frozen=True, slots=True)
class Best:
    """The best valid allocation proposed so far (strategies ``propose`` and ``bundles``;
    on ``bundles`` chains ``bids`` names the bundle each robot of the offer gets)."""

    assignments: Mapping[str, str]
    value_milli: int
    proposer: str
    height: int
    bids: Mapping[str, tuple[str, ...]] | None = None


@dataclass(frozen=True, slots=True)
class Quote:
    """A robot's prices for a ``bundles`` market as it was at height ``basis`` (its
    ``market_height``), sent in the block at ``height``: the master's dual values in
    thousandths, for units and for robots (absent: 0). Advice, not a rule: no rule reads
    them; robots plan at the quote of the first robot of the rank instead of each
    solving the same linear programme (``alloc.bundles``)."""

    height: int
    basis: int
    units: Mapping[str, int]
    robots: Mapping[str, int]
    search: Mapping[str, Any] | None = None  # the search node they price (a validator's)

    def to_json(self) -> JsonValue:
        out: dict[str, JsonValue] = {
            "height": self.height,
            "basis": self.basis,
            "units": dict(sorted(self.units.items())),
            "robots": dict(sorted(self.robots.items())),
        }
        if self.search is not None:
            out["search"] = self.search
        return out


@dataclass(frozen=True, slots=True)
class TaskNode:
    """A task of the mission tree (paper §2.1): AT, DS, CN or CM."""

    id: str
    name: str
    type: str
    region: str | None = None
    role: str | None = None
    reward_milli: int = 0
    subtasks: tuple[TaskNode, ...] = ()
    # The leaves below it, gathered once (the rules and the allocation ask for them at every
    # block); not itself, so that no node refers to itself.
    _below: tuple[TaskNode, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        below = tuple(leaf for sub in self.subtasks for leaf in sub.leaves())
        object.__setattr__(self, "_below", below)

    def to_json(self) -> dict[str, JsonValue]:
        out: dict[str, JsonValue] = {"id": self.id, "name": self.name, "type": self.type}
        if self.type == "AT":
            out["region"] = self.region
            out["role"] = self.role
            out["reward_milli"] = self.reward_milli
        else:
            out["subtasks"] = [s.to_json() for s in self.subtasks]
        return out

    def walk(self) -> list[TaskNode]:
        nodes = [self]
        for sub in self.subtasks:
            nodes.extend(sub.walk())
        return nodes

    def leaves(self) -> list[TaskNode]:
        return [self, *self._below] if self.type == "AT" else list(self._below)


@dataclass(frozen=True, slots=True)
class ChainState:
    """The ledger state after a block: what every honest peer derives from the same chain.

    Robots come and go: ``suspicions`` names, for each robot, the validators that lost
    sight of it since its last transaction; a quorum of them makes it ``lost`` (its work
    goes back to the others) until it sends a transaction again. ``assigned`` is the work a
    final allocation gave each robot, which later re-planning keeps with it; ``failed``
    names, per leaf, the robots that reported they could not do it.

    ``validators`` sign the next block, ``last_validators`` signed the head;
    ``pending_validators`` is a change of the set and the height it takes effect at.
    ``head_commit`` is the certificate this peer holds for the head: any quorum of
    precommits will do, so peers may hold different ones, and it is not part of the state
    root (the next block carries the one its proposer held).

    ``key_epoch`` is the chain key's epoch (``chain.privacy``: each ``chainkey`` starts the
    next); ``rekey_due`` says a member was removed or re-keyed since (derived like the rest,
    but no rule reads it and it is not in the state root)."""

    chain_id: str
    genesis: Genesis
    height: int
    head_hash: str
    head_timestamp_ms: int
    head_commit: Commit
    members: Mapping[str, Member]
    seqs: Mapping[str, int]
    validators: tuple[str, ...] = ()
    last_validators: tuple[str, ...] = ()
    pending_validators: tuple[int, tuple[str, ...]] | None = None
    evidence: frozenset[tuple[str, int, int, str]] = frozenset()
    regions: Mapping[str, tuple[int, int]] = field(default_factory=dict)
    roles: Mapping[str, tuple[str, ...]] = field(default_factory=dict)
    tasks: Mapping[str, TaskNode] = field(default_factory=dict)
    leaves: Mapping[str, Leaf] = field(default_factory=dict)
    units: Mapping[str, Unit] = field(default_factory=dict)
    bids: Mapping[str, Mapping[str, int]] = field(default_factory=dict)
    done: Mapping[str, str] = field(default_factory=dict)
    declarations: Mapping[str, Declaration] = field(default_factory=dict)
    bundles: Mapping[str, Mapping[tuple[str, ...], int]] = field(default_factory=dict)
    best: Best | None = None
    last_change: int = 0
    problem_height: int = 0
    agreed: frozenset[str] = frozenset()
    tx_count: int = 0
    lost: frozenset[str] = frozenset()
    suspicions: Mapping[str, frozenset[str]] = field(default_factory=dict)
    assigned: Mapping[str, str] = field(default_factory=dict)
    failed: Mapping[str, frozenset[str]] = field(default_factory=dict)
    key_epoch: int = 0
    rekey_due: bool = False
    market_height: int = 0  # bundles chains: the height of the last change to the bundles
    quotes: Mapping[str, Quote] = field(default_factory=dict)  # bundles chains: by sender
    cancelled: Mapping[str, TaskNode] = field(default_factory=dict)  # root tasks, by id
    paused: Mapping[str, str] = field(default_factory=dict)  # robot -> who paused it
    passed: Mapping[str, int] = field(default_factory=dict)  # bundles chains: robot -> the
    # height of the search quote it passed on (since the last change)

    @property
    def creator(self) -> str:
        return self.genesis.creator.name

    @property
    def strategy(self) -> str:
        return self.genesis.strategy

    def robots(self) -> list[str]:
        return sorted(n for n, m in self.members.items() if m.kind == KIND_ROBOT)

    @property
    def voters(self) -> tuple[str, ...]:
        """The validators, and those of a pending change: who signs now or soon."""
        pending = self.pending_validators
        return self.validators + (pending[1] if pending else ())

    def active_robots(self) -> list[str]:
        """The robots the allocation waits for: members neither lost nor paused."""
        return [r for r in self.robots() if r not in self.lost and r not in self.paused]

    def to_json(self) -> dict[str, JsonValue]:
        """Everything the state root commits to (the head hash excepted: it names the block
        whose header carries the root)."""
        out = self._small_fields()
        for key, (_, make) in _MEMO_FIELDS.items():
            out[key] = make(self)
        if self.bundles:
            out["bundles"] = {r: _book_json(book) for r, book in sorted(self.bundles.items())}
        if self.quotes:
            out["quotes"] = {r: q.to_json() for r, q in sorted(self.quotes.items())}
        return out

    def _small_fields(self) -> dict[str, JsonValue]:
        """``to_json`` but for the large fields (``_MEMO_FIELDS``)."""
        return {
            "chain": self.chain_id,
            "height": self.height,
            "seqs": dict(sorted(self.seqs.items())),
            "validators": list(self.validators),
            "last_validators": list(self.last_validators),
            "pending_validators": None
            if self.pending_validators is None
            else [self.pending_validators[0], list(self.pending_validators[1])],
            "evidence": [list(e) for e in sorted(self.evidence)],
            "regions": {k: list(v) for k, v in sorted(self.regions.items())},
            "roles": {k: list(v) for k, v in sorted(self.roles.items())},
            "bids": {k: dict(sorted(v.items())) for k, v in sorted(self.bids.items()) if v},
            "done": dict(sorted(self.done.items())),
            "best": None
            if self.best is None
            else {
                "assignments": dict(sorted(self.best.assignments.items())),
                "value_milli": self.best.value_milli,
                "proposer": self.best.proposer,
                "height": self.best.height,
                **(
                    {}
                    if self.best.bids is None
                    else {"bids": {r: list(u) for r, u in sorted(self.best.bids.items())}}
                ),
            },
            "last_change": self.last_change,
            "problem_height": self.problem_height,
            "agreed": sorted(self.agreed),
            "lost": sorted(self.lost),
            "suspicions": {r: sorted(v) for r, v in sorted(self.suspicions.items()) if v},
            "assigned": dict(sorted(self.assigned.items())),
            "failed": {leaf: sorted(v) for leaf, v in sorted(self.failed.items())},
            # Only once a chain has one, so chains stored before keep their roots; and not
            # rekey_due (no rule reads it: the organisation's reminder, derived like the rest,
            # but chains stored before with a remove in them would not verify).
            **({"key_epoch": self.key_epoch} if self.key_epoch else {}),
            # Only on bundles chains (the others' roots stay as they were).
            **({"market_height": self.market_height} if self.market_height else {}),
            # Only once a robot is paused, a task cancelled (chains stored before keep
            # their roots).
            **({"paused": dict(sorted(self.paused.items()))} if self.paused else {}),
            **({"passed": dict(sorted(self.passed.items()))} if self.passed else {}),
            **(
                {"cancelled": [t.to_json() for _, t in sorted(self.cancelled.items())]}
                if self.cancelled
                else {}
            ),
        }

    def _market_fields(self) -> dict[str, bytes]:
        """The encodings of a ``bundles`` market's bundles and quotes, each robot's book
        and quote encoded once while it stays the same object (a book is replaced when it
        changes, never changed in place): hundreds of bundles, at every block."""
        out = {}
        if self.bundles:
            books = {r: _ENCODED.get(book, _book_bytes) for r, book in self.bundles.items()}
            out["bundles"] = compose(books)
        if self.quotes:
            quotes = {r: _ENCODED.get(q, _quote_bytes) for r, q in self.quotes.items()}
            out["quotes"] = compose(quotes)
        return out

    @property
    def state_root(self) -> str:
        """``hash_value(self.to_json())``, computed field by field: RFC 8785 is
        compositional (``compose``), so the large fields that rarely change (members,
        tasks, declarations) are encoded once and reused while they stay the same objects
        (``_FIELD_MEMO``), and not even put in JSON form again."""
        parts = {key: encode(value) for key, value in self._small_fields().items()}
        for key, (made_of, make) in _MEMO_FIELDS.items():
            parts[key] = _memo_encode(key, made_of(self), partial(make, self))
        parts.update(self._market_fields())
        return sha256_hex(compose(parts))


# The last encoding of each large field, with what it was made from: states follow one
# another, so nearly every block reuses it. A pure cache: the same value either way.
_MEMO_FIELDS: dict[
    str,
    tuple[Callable[[ChainState], tuple[object, ...]], Callable[[ChainState], JsonValue]],
] = {
    "members": (
        lambda s: tuple(s.members.values()),
        lambda s: [m.to_json() for m in sorted(s.members.values(), key=_by_name)],
    ),
    "tasks": (
        lambda s: tuple(s.tasks.values()),
        lambda s: [t.to_json() for t in s.tasks.values()],
    ),
    "declarations": (
        lambda s: tuple(sorted(s.declarations.items())),
        lambda s: {
            r: {"max_tasks": d.max_tasks, "utilities": dict(sorted(d.utilities.items()))}
            for r, d in sorted(s.declarations.items())
        },
    ),
}
_FIELD_MEMO: dict[str, tuple[tuple[object, ...], bytes]] = {}


def _memo_encode(key: str, made_of: tuple[object, ...], make: Callable[[], JsonValue]) -> bytes:
    cached = _FIELD_MEMO.get(key)
    if cached is not None and cached[0] == made_of:  # `is` first: shared objects are cheap
        return cached[1]
    enc = encode(make())
    _FIELD_MEMO[key] = (made_of, enc)
    return enc


def _book_json(book: Mapping[tuple[str, ...], int]) -> JsonValue:
    return [{"units": list(units), "value_milli": v} for units, v in sorted(book.items())]


def _book_bytes(book: Mapping[tuple[str, ...], int]) -> bytes:
    """``encode(_book_json(book))``, each bid encoded once: a robot's book grows by a
    few bids a round and is replaced whole, so without this every round would encode
    all its bids again. A pure cache: the same bytes either way."""
    return compose_list([_bid_bytes(units, value) for units, value in sorted(book.items())])


@lru_cache(maxsize=65_536, typed=True)  # (typed: a value of true is not one of 1)
def _bid_bytes(units: tuple[str, ...], value_milli: int) -> bytes:
    """``encode({"units": list(units), "value_milli": value_milli})``: written out when the
    units are task ids and the value an integer in range (what the rules let into a
    book), which JSON spells as they are; by ``encode`` otherwise."""
    if (
        type(value_milli) is int
        and -MAX_INT <= value_milli <= MAX_INT
        and all(type(u) is str for u in units)
        and (joined := ",".join(units)).count(",") == len(units) - 1  # (no comma in one)
        and IDS_RE.fullmatch(joined)
    ):
        units_text = joined.replace(",", '","').encode()
        return b'{"units":["%s"],"value_milli":%d}' % (units_text, value_milli)
    return encode({"units": list(units), "value_milli": value_milli})


Made = TypeVar("Made")


class ByIdentity(Generic[Made]):
    """What was made of an object, remembered while it is the same object:
    ``get(value, make)`` is ``make(value)``, made once while ``value`` is held here (so
    its id is not reused). For values never changed in place, which states share (tasks,
    books, quotes: a change replaces them). Bounded: all forgotten at once when full. A
    pure cache: the same answer either way."""

    def __init__(self, size: int) -> None:
        self.size = size
        self._memo: dict[int, tuple[object, Made]] = {}

    def get(self, value: Any, make: Callable[[Any], Made]) -> Made:
        hit = self._memo.get(id(value))
        if hit is not None and hit[0] is value:
            return hit[1]
        if len(self._memo) >= self.size:
            self._memo.clear()
        made = make(value)
        self._memo[id(value)] = (value, made)
        return made

    def clear(self) -> None:
        self._memo.clear()


_ENCODED: ByIdentity[bytes] = ByIdentity(8192)  # the books' and quotes' encodings


def _quote_bytes(quote: Quote) -> bytes:
    return encode(quote.to_json())


def _by_name(member: Member) -> str:
    return member.name
