"""The transactions a validator holds until a block includes them.

Keyed by (sender, sequence number): a transaction sent twice is kept once, and a
transaction that arrives before its predecessors (a sequence gap) waits for them.
``candidates`` offers each sender's transactions in sequence, starting after the sender's
last committed one, so a block never holds a gap, and takes the senders in turn (every
sender's first, then every sender's second, ...), so one sender's flood does not keep the
others out of a block. Bounded, in all and per sender: a sender holds at most
``per_sender`` places (more than a whole mission's batch), so a flooding member fills its
own share and not the pool; and in bytes a second per sender (a token bucket on the
caller's clock: ``rate_bytes`` a second, bursts of ``burst_bytes``, far above what a
mission needs), so a member posting notes as fast as it can grows every peer's store by
that much and no more. Refused transactions are resent until they are committed.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping

from chain.model import ChainState, Tx

MAX_MEMPOOL = 10_000
MAX_PER_SENDER = 1_500
RATE_BYTES = 512 * 1024
BURST_BYTES = 4 * 1024 * 1024


class Mempool:
    def __init__(
        self,
        limit: int = MAX_MEMPOOL,
        per_sender: int = MAX_PER_SENDER,
        rate_bytes: int = RATE_BYTES,
        burst_bytes: int = BURST_BYTES,
    ) -> None:
        self.limit = limit
        self.per_sender = per_sender
        self.rate_bytes, self.burst_bytes = rate_bytes, burst_bytes
        self._txs: dict[tuple[str, int], Tx] = {}
        self._held: Counter[str] = Counter()
        self._budget: dict[str, tuple[float, int]] = {}  # sender -> (bytes left, at ms)

    def __len__(self) -> int:
        return len(self._txs)

    def __contains__(self, key: object) -> bool:
        return key in self._txs

    def add(self, tx: Tx, size: int = 0, now_ms: int = 0) -> str | None:
        """Keep ``tx`` (``size`` bytes, arriving at ``now_ms``), or say why not: the pool
        is full, or the sender's share of it, or of the byte rate (a transaction already
        held is kept)."""
        key = (tx.sender, tx.seq)
        if key in self._txs:
            return None
        if self._held[tx.sender] >= self.per_sender:
            return f"{tx.sender} holds its {self.per_sender} places in the mempool"
        if len(self._txs) >= self.limit:
            return "mempool full"
        left, at = self._budget.get(tx.sender, (float(self.burst_bytes), now_ms))
        left = min(float(self.burst_bytes), left + max(0, now_ms - at) * self.rate_bytes / 1000)
        if size > left:
            self._budget[tx.sender] = (left, now_ms)
            return f"{tx.sender} is over its {self.rate_bytes} bytes a second"
        self._budget[tx.sender] = (left - size, now_ms)
        self._txs[key] = tx
        self._held[tx.sender] += 1
        return None

    def get(self, sender: str, seq: int) -> Tx | None:
        return self._txs.get((sender, seq))

    def discard(self, sender: str, seq: int) -> None:
        if (sender, seq) in self._txs:
            self._drop([(sender, seq)])

    def held_by(self, sender: str) -> int:
        return self._held[sender]

    def within(self, last: Mapping[str, int]) -> bool:
        """Whether every transaction held is of a sender in ``last``, at or before the
        sequence number it gives."""
        return all(seq <= last.get(sender, -1) for sender, seq in self._txs)

    def _drop(self, keys: list[tuple[str, int]]) -> None:
        for key in keys:
            del self._txs[key]
            self._held[key[0]] -= 1
            if not self._held[key[0]]:
                del self._held[key[0]]

    def prune(self, state: ChainState) -> None:
        """Forget what ``state`` has committed."""
        self._drop([k for k in self._txs if k[1] <= state.seqs.get(k[0], 0)])

    def candidates(self, state: ChainState) -> list[Tx]:
        """Transactions that may follow ``state``: each sender's in sequence with no gap,
        the senders in turn."""
        self.prune(state)
        committed = state.seqs
        ready: list[tuple[int, str, Tx]] = []
        expected = dict(committed)
        for (sender, seq), tx in sorted(self._txs.items()):
            if seq == expected.get(sender, 0) + 1:
                ready.append((seq - committed.get(sender, 0), sender, tx))
                expected[sender] = seq
        return [tx for _, _, tx in sorted(ready, key=lambda r: (r[0], r[1]))]

    def drop_from(self, sender: str, seq: int) -> None:
        """A block left ``sender``'s transaction ``seq`` out: it re-signs from there, so
        this one and its successors are obsolete."""
        self._drop([k for k in self._txs if k[0] == sender and k[1] >= seq])
