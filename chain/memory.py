"""An in-memory ordered log: the chain rules without network or disk.

``MemoryLog`` plays the validator: it signs transactions for named actors with their next
sequence numbers and orders them into blocks with the real ``build_block`` and
``apply_block``. Keys are derived from the actors' names (``actor``), so a run is exactly
reproducible. The simulator and the pure-logic tests drive the allocation mechanism over
it; the daemons run the same rules over Zenoh and SQLite.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import Any

from chain.crypto import Signer
from chain.model import ChainState, CommittedBlock, Tx
from chain.rules import apply_block, build_block, genesis_state, make_genesis, sign_tx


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
        proposal = build_block(self.state, txs, self.org, timestamp_ms=self.clock)
        if proposal.rejected and strict:
            reasons = [(t.sender, t.payload.get("kind"), r) for t, r in proposal.rejected]
            raise ValueError(f"transactions rejected: {reasons}")
        self.rejected.extend(proposal.rejected)
        self.state = apply_block(self.state, proposal.block)
        self.blocks.append(proposal.block)
        for sender in {t.sender for t, _ in proposal.rejected}:
            self.seqs[sender] = self.state.seqs.get(sender, 0)
        return proposal.block

    def share(self, *robots: Signer) -> None:
        members = [{"name": r.name, "key": r.public_key, "kind": "robot"} for r in robots]
        self.commit([self.tx(self.org, {"kind": "share", "members": members})])

    def post(self, payloads: list[dict[str, Any]]) -> None:
        self.commit([self.tx(self.org, p) for p in payloads])
