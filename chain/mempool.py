"""The transactions a validator holds until a block includes them.

Keyed by (sender, sequence number): a transaction sent twice is kept once, and a
transaction that arrives before its predecessors (a sequence gap) waits for them.
``candidates`` offers each sender's transactions in sequence, starting after the sender's
last committed one, so a block never holds a gap. Bounded: when full, new senders'
transactions are refused (the senders resend until they are committed).
"""

from __future__ import annotations

from chain.model import ChainState, Tx

MAX_MEMPOOL = 10_000


class Mempool:
    def __init__(self, limit: int = MAX_MEMPOOL) -> None:
        self.limit = limit
        self._txs: dict[tuple[str, int], Tx] = {}

    def __len__(self) -> int:
        return len(self._txs)

    def __contains__(self, key: object) -> bool:
        return key in self._txs

    def add(self, tx: Tx) -> bool:
        """Keep ``tx``; False when the pool is full (a transaction already held is kept)."""
        key = (tx.sender, tx.seq)
        if key in self._txs:
            return True
        if len(self._txs) >= self.limit:
            return False
        self._txs[key] = tx
        return True

    def prune(self, state: ChainState) -> None:
        """Forget what ``state`` has committed."""
        for key in [k for k in self._txs if k[1] <= state.seqs.get(k[0], 0)]:
            del self._txs[key]

    def candidates(self, state: ChainState) -> list[Tx]:
        """Transactions that may follow ``state``: each sender's, in sequence, no gap."""
        self.prune(state)
        expected = dict(state.seqs)
        out: list[Tx] = []
        for (sender, seq), tx in sorted(self._txs.items(), key=lambda kv: kv[0][1]):
            if seq == expected.get(sender, 0) + 1:
                out.append(tx)
                expected[sender] = seq
        return out

    def drop_from(self, sender: str, seq: int) -> None:
        """A block left ``sender``'s transaction ``seq`` out: it re-signs from there, so
        this one and its successors are obsolete."""
        for key in [k for k in self._txs if k[0] == sender and k[1] >= seq]:
            del self._txs[key]
