"""Consensus messages: proposals and votes, signed; and the evidence of a double vote.

A ``Proposal`` is the round's proposer offering a block for (height, round); it carries
the block and, when the block won a polka in an earlier round, that round
(``valid_round``, else -1) with the prevotes of the polka (``pol``: its proof of lock,
outside the signed body since each vote is signed). A validator that counted an
equivocator's other vote can then still see the polka, and give up a stale lock. A
``Vote`` is a validator's prevote or precommit for a block hash, or for nothing (``block``
None: nil). A precommit's sign input is the one a commit
certificate holds (``flotilla/v1/vote`` over chain, height, round, block), so a quorum of
precommits *is* a certificate; a prevote signs the same body under its own tag, so one can
never pass for the other.

Two votes of one validator for the same (height, round, type) and different blocks are
``Evidence`` of equivocation: every peer can check it from the two signatures alone, and a
member records it on the chain (an ``evidence`` transaction).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

from chain.crypto import Signer, verify
from chain.encoding import (
    TAG_PREVOTE,
    TAG_PROPOSAL,
    TAG_VOTE,
    JsonValue,
    compose,
    compose_list,
    encode,
    sign_input,
)
from chain.exceptions import EncodingError, InvalidSignature
from chain.model import Block, Commit, is_name, vote_body

PREVOTE = "prevote"
PRECOMMIT = "precommit"
VOTE_TYPES = (PREVOTE, PRECOMMIT)
MAX_ROUND = 1_000_000
_HASH = re.compile(r"[0-9a-f]{64}\Z")


def _int(value: object, what: str, low: int = 0) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or not low <= value <= 2**53:
        raise EncodingError(f"{what} must be an integer from {low}")
    return value


def _block_hash(value: object) -> str | None:
    if value is None:
        return None
    if not isinstance(value, str) or not _HASH.match(value):
        raise EncodingError("block must be a hash of 64 hex digits or null")
    return value


@dataclass(frozen=True, slots=True)
class Vote:
    type: str
    chain_id: str
    height: int
    round: int
    block: str | None
    validator: str
    signature: str

    def sign_input(self) -> bytes:
        tag = TAG_PREVOTE if self.type == PREVOTE else TAG_VOTE
        return sign_input(tag, vote_body(self.chain_id, self.height, self.round, self.block))

    def to_json(self) -> dict[str, JsonValue]:
        return {
            "vote": {
                "type": self.type,
                "chain": self.chain_id,
                "height": self.height,
                "round": self.round,
                "block": self.block,
                "validator": self.validator,
            },
            "signature": self.signature,
        }

    def encoded(self) -> bytes:
        return encode(self.to_json())

    @classmethod
    def from_json(cls, obj: object) -> Vote:
        if not isinstance(obj, dict) or set(obj) != {"vote", "signature"}:
            raise EncodingError("a vote is {vote, signature}")
        v = obj["vote"]
        if not isinstance(v, dict) or set(v) != {
            "type",
            "chain",
            "height",
            "round",
            "block",
            "validator",
        }:
            raise EncodingError("vote body malformed")
        if v["type"] not in VOTE_TYPES or not isinstance(v["chain"], str):
            raise EncodingError("vote type or chain malformed")
        if not is_name(v["validator"]) or not isinstance(obj["signature"], str):
            raise EncodingError("vote validator or signature malformed")
        return cls(
            v["type"],
            v["chain"],
            _int(v["height"], "vote height", 1),
            _int(v["round"], "vote round"),
            _block_hash(v["block"]),
            v["validator"],
            obj["signature"],
        )

    @property
    def slot(self) -> tuple[int, int, str]:
        """What a validator may sign only once: (height, round, type)."""
        return (self.height, self.round, self.type)


def sign_vote(
    signer: Signer, type_: str, chain_id: str, height: int, round_: int, block: str | None
) -> Vote:
    unsigned = Vote(type_, chain_id, height, round_, block, signer.name, "")
    return Vote(
        type_, chain_id, height, round_, block, signer.name, signer.sign(unsigned.sign_input())
    )


def verify_vote(vote: Vote, key: str) -> None:
    """Raise ``InvalidSignature`` unless ``key`` signed ``vote``."""
    verify(key, vote.signature, vote.sign_input())


def make_commit(precommits: list[Vote]) -> Commit:
    """A certificate from precommits for one block at one (height, round)."""
    first = precommits[0]
    if first.block is None:
        raise ValueError("a commit certifies a block, not nil")
    return Commit(
        first.height, first.round, first.block, {v.validator: v.signature for v in precommits}
    )


@dataclass(frozen=True, slots=True)
class Proposal:
    chain_id: str
    height: int
    round: int
    valid_round: int
    block: Block
    proposer: str
    signature: str
    pol: tuple[Vote, ...] = ()

    def body(self) -> dict[str, JsonValue]:
        return {
            "chain": self.chain_id,
            "height": self.height,
            "round": self.round,
            "valid_round": self.valid_round,
            "block": self.block.block_hash,
            "proposer": self.proposer,
        }

    def sign_input(self) -> bytes:
        return sign_input(TAG_PROPOSAL, self.body())

    def to_json(self) -> dict[str, JsonValue]:
        return {
            "proposal": self.body(),
            "block": self.block.to_json(),
            "pol": [v.to_json() for v in self.pol],
            "signature": self.signature,
        }

    def encoded(self) -> bytes:
        """``encode(self.to_json())``, from the block's encoding."""
        return compose(
            {
                "proposal": encode(self.body()),
                "block": self.block.encoded(),
                "pol": compose_list([v.encoded() for v in self.pol]),
                "signature": encode(self.signature),
            }
        )

    @classmethod
    def from_json(cls, obj: object) -> Proposal:
        if not isinstance(obj, dict) or set(obj) != {"proposal", "block", "pol", "signature"}:
            raise EncodingError("a proposal is {proposal, block, pol, signature}")
        p = obj["proposal"]
        if not isinstance(p, dict) or set(p) != {
            "chain",
            "height",
            "round",
            "valid_round",
            "block",
            "proposer",
        }:
            raise EncodingError("proposal body malformed")
        block = Block.from_json(obj["block"])
        if p["block"] != block.block_hash:
            raise EncodingError("proposal names another block than it carries")
        if not isinstance(p["chain"], str) or not is_name(p["proposer"]):
            raise EncodingError("proposal chain or proposer malformed")
        if not isinstance(obj["signature"], str):
            raise EncodingError("proposal signature malformed")
        round_ = _int(p["round"], "proposal round")
        valid_round = _int(p["valid_round"], "proposal valid_round", -1)
        if valid_round >= round_:
            raise EncodingError("a proposal's valid_round comes before its round")
        height = _int(p["height"], "proposal height", 1)
        if not isinstance(obj["pol"], list) or len(obj["pol"]) > 1000:
            raise EncodingError("a proposal's pol is a list of prevotes")
        pol = tuple(Vote.from_json(v) for v in obj["pol"])
        want = (PREVOTE, p["chain"], height, valid_round, block.block_hash)
        if any((v.type, v.chain_id, v.height, v.round, v.block) != want for v in pol):
            raise EncodingError("a proposal's pol holds prevotes for its block at its valid_round")
        if len({v.validator for v in pol}) != len(pol):
            raise EncodingError("a proposal's pol names a validator twice")
        return cls(
            p["chain"], height, round_, valid_round, block, p["proposer"], obj["signature"], pol
        )


def sign_proposal(
    signer: Signer,
    chain_id: str,
    height: int,
    round_: int,
    valid_round: int,
    block: Block,
    pol: tuple[Vote, ...] = (),
) -> Proposal:
    unsigned = Proposal(chain_id, height, round_, valid_round, block, signer.name, "")
    signature = signer.sign(unsigned.sign_input())
    return Proposal(chain_id, height, round_, valid_round, block, signer.name, signature, pol)


def verify_proposal(proposal: Proposal, key: str) -> None:
    verify(key, proposal.signature, proposal.sign_input())


Message = Proposal | Vote


def decode_consensus(obj: Any) -> Message:
    """A proposal or a vote from its JSON form (shape only; signatures are checked by who
    knows the validator set)."""
    if isinstance(obj, dict) and "proposal" in obj:
        return Proposal.from_json(obj)
    return Vote.from_json(obj)


@dataclass(frozen=True, slots=True)
class Evidence:
    """Two votes one validator signed for the same slot and different blocks."""

    first: Vote
    second: Vote

    @classmethod
    def of(cls, a: Vote, b: Vote) -> Evidence:
        first, second = sorted((a, b), key=lambda v: encode(v.to_json()))
        return cls(first, second)

    @property
    def validator(self) -> str:
        return self.first.validator

    def to_json(self) -> list[JsonValue]:
        return [self.first.to_json(), self.second.to_json()]

    @classmethod
    def from_json(cls, obj: object) -> Evidence:
        if not isinstance(obj, list) or len(obj) != 2:
            raise EncodingError("evidence is a list of two votes")
        return cls.of(Vote.from_json(obj[0]), Vote.from_json(obj[1]))


def check_evidence(evidence: Evidence, chain_id: str, key: str) -> None:
    """Raise ``InvalidSignature`` or ``EncodingError`` unless the two votes are both
    signed by ``key`` and conflict (same chain and slot, different blocks)."""
    a, b = evidence.first, evidence.second
    if a.validator != b.validator or a.chain_id != chain_id or b.chain_id != chain_id:
        raise EncodingError("evidence votes are not one validator's on this chain")
    if a.slot != b.slot or a.block == b.block:
        raise EncodingError("evidence votes do not conflict")
    for vote in (a, b):
        try:
            verify_vote(vote, key)
        except InvalidSignature as exc:
            raise InvalidSignature(f"evidence vote not signed by {vote.validator}") from exc
