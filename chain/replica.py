"""One chain as one daemon holds it: the committed state and what is on its way.

``state`` is the ledger state after the head block; ``hashes`` the block hashes by height
and ``signers`` the validators that signed each (to check a second certified block at a
height: a safety violation). ``outbox`` holds this daemon's own transactions until a block
includes them (resent meanwhile); ``mempool`` holds everyone's, on validators, and
``machine`` is the consensus machine of the next height there (``chain.engine``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from chain.mempool import Mempool
from chain.model import ChainState, Tx
from chain.sync import Done
from chain.votes import Message

if TYPE_CHECKING:
    from chain.consensus import Height


@dataclass
class Replica:
    local_id: str
    state: ChainState
    hashes: list[str]
    perceiving: bool = True
    private: bool = False
    source: str | None = None
    outbox: dict[int, tuple[Tx, int]] = field(default_factory=dict)  # seq -> (tx, sent at ms)
    # (head, (len, last seq) of the outbox, the head with the outbox applied): ``Outbox``
    projection: tuple[ChainState, tuple[int, int], ChainState] | None = None
    # The allocation of ``state``, kept for the shell (``flotilla.percepts.allocation_of``):
    # the robot's planner, the percepts and the API all ask for it after each block.
    allocation: tuple[ChainState, Any] | None = None
    # Its outline (``flotilla.percepts.outline_of``): what the history and the robot's
    # software follow at every block, without each task's status.
    outline: tuple[ChainState, Any] | None = None
    mempool: Mempool = field(default_factory=Mempool)
    txs: dict[str, int] = field(default_factory=dict)  # tx id -> height
    syncing: bool = False
    sync_adopted: int = 0
    sync_waiters: list[Done] = field(default_factory=list)
    signers: list[tuple[str, ...]] = field(default_factory=list)
    machine: Height | None = None
    future: dict[int, list[Message]] = field(default_factory=dict)
    announced: dict[int, int] = field(default_factory=dict)
    copies: set[int] = field(default_factory=set)  # heights we heard another announce
    waking: bool = False
    woke_ms: int = 0  # when the burst the next block waits out began
    wakes: int = 0  # bursts begun (so a timer of an earlier one knows it is stale)
    last_arrival_ms: int = 0  # when the mempool last took a transaction
    # The robots that said they answered the head (``chain.ready``): name -> their last
    # transaction's sequence number, at ``ready_height``.
    ready: dict[str, int] = field(default_factory=dict)
    ready_height: int = -1
    reported: set[tuple[str, int]] = field(default_factory=set)  # equivocations reported
    keys: dict[int, bytes] = field(default_factory=dict)  # chain key by epoch (chain.privacy)
    caught_up: bool = False  # a catch-up round ended since this daemon started or joined

    @property
    def chain_id(self) -> str:
        return self.state.chain_id

    def holds(self, height: int, block_hash: str) -> bool:
        """Whether the block committed here at ``height`` is the one named."""
        return height < len(self.hashes) and self.hashes[height] == block_hash

    def meta(self) -> dict[str, Any]:
        return {"perceiving": self.perceiving, "private": self.private, "source": self.source}
