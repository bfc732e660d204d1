"""The vote log: what a validator signed, on disk before it is sent.

A validator that crashed after sending a vote and signed a different one after its restart
would equivocate, and enough such validators break safety (the Aura bug of Parity
#10871). So every proposal and vote the consensus machine signs is appended here, durably,
before its ``Broadcast`` is carried out (``chain.consensus.Persist``), and a restarted
validator resumes its height from it (``chain.consensus.new_height(records=...)``). What
was signed for heights below the head is of no use once the height is decided, and is
pruned now and then.
"""

from __future__ import annotations

from chain.consensus import Record
from chain.encoding import decode, encode
from chain.exceptions import ChainError, StorageError
from chain.store import BlockStore
from chain.wire import MAX_CONSENSUS_BYTES

PRUNE_EVERY = 16


class VoteLog:
    def __init__(self, store: BlockStore, local_id: str) -> None:
        self.store = store
        self.local_id = local_id

    def append(self, height: int, records: list[Record]) -> None:
        """Durable when it returns; ``StorageError`` when it is not."""
        if records:
            self.store.append_wal(self.local_id, height, [encode(r.to_json()) for r in records])

    def load(self, height: int) -> list[Record]:
        """What was signed at ``height``; ``StorageError`` when a record is unreadable (the
        validator must then not sign at that height: it cannot know what it signed)."""
        out = []
        for data in self.store.wal(self.local_id, height):
            try:
                out.append(Record.from_json(decode(data, max_size=MAX_CONSENSUS_BYTES)))
            except ChainError as exc:
                raise StorageError(
                    f"vote log of {self.local_id}@{height} unreadable: {exc}"
                ) from exc
        return out

    def decided(self, height: int) -> None:
        """``height`` is decided: now and then forget the heights below the next one."""
        if height % PRUNE_EVERY == 0:
            self.store.prune_wal(self.local_id, height + 1)
