"""Named actors and scenario builders for the pure-logic tests (no sockets, no disk).

``Scenario`` plays the validator's part in memory: it signs transactions for the named
actors with the right sequence numbers and commits them into blocks with the real rules.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import Any

from alloc.utility import RobotProfile
from chain.crypto import Signer
from chain.model import ChainState, CommittedBlock, Tx
from chain.rules import apply_block, build_block, genesis_state, make_genesis, sign_tx
from chain.terms import parse_term


def actor(name: str) -> Signer:
    return Signer.from_seed(name, hashlib.sha256(f"flotilla-test/{name}".encode()).digest())


ORG = actor("org")
USV1 = actor("USV1")
UAV1 = actor("UAV1")
UAV2 = actor("UAV2")
ROBOTS = {s.name: s for s in (USV1, UAV1, UAV2)}

CASE_STUDY_SETUP = [
    "region(regionA, [0, 0])",
    "region(regionB, [40, 10])",
    "role(mapper, [fly, camera])",
    "role(collector, [sail, waterCollector])",
]
CASE_STUDY_TASKS = [
    "task(t1, collectWater, regionA, collector)",
    "task(t2, takeImage, regionA, mapper)",
    "task(t3, takeImage, regionB, mapper)",
]
CASE_STUDY_PROFILES = {
    "USV1": RobotProfile("USV1", frozenset({"sail", "waterCollector"}), 1, utilities={"t1": 5}),
    "UAV1": RobotProfile("UAV1", frozenset({"fly", "camera"}), 1, utilities={"t2": 5, "t3": 2}),
    "UAV2": RobotProfile("UAV2", frozenset({"fly", "camera"}), 1, utilities={"t2": 4, "t3": 3}),
}


@dataclass
class Scenario:
    genesis: CommittedBlock
    state: ChainState
    blocks: list[CommittedBlock] = field(default_factory=list)
    seqs: dict[str, int] = field(default_factory=dict)
    clock: int = 1_000

    @classmethod
    def new(cls, name: str = "bcTaskAlloc1") -> Scenario:
        genesis = make_genesis(ORG, name, created_ms=1_000, nonce="00")
        return cls(genesis, genesis_state(genesis))

    def tx(self, signer: Signer, payload: dict[str, Any]) -> Tx:
        seq = self.seqs.get(signer.name, 0) + 1
        self.seqs[signer.name] = seq
        return sign_tx(signer, self.state.chain_id, seq, payload)

    def commit(self, txs: list[Tx]) -> CommittedBlock:
        self.clock += 10
        proposal = build_block(self.state, txs, ORG, timestamp_ms=self.clock)
        if proposal.rejected:
            raise AssertionError(f"rejected: {[(t.payload, r) for t, r in proposal.rejected]}")
        self.state = apply_block(self.state, proposal.block)
        self.blocks.append(proposal.block)
        return proposal.block

    def share(self, *robots: Signer) -> None:
        members = [{"name": r.name, "key": r.public_key, "kind": "robot"} for r in robots]
        self.commit([self.tx(ORG, {"kind": "share", "members": members})])

    def post_terms(self, terms: list[str]) -> None:
        self.commit([self.tx(ORG, parse_term(t)) for t in terms])


def case_study(*, shared: tuple[Signer, ...] = (USV1, UAV1, UAV2)) -> Scenario:
    """The paper's chain after share, roles and tasks (blocks 1 to 3)."""
    sc = Scenario.new()
    sc.share(*shared)
    sc.post_terms(CASE_STUDY_SETUP)
    sc.post_terms(CASE_STUDY_TASKS)
    return sc
