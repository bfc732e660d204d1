"""Catch-up: a peer that missed blocks fetches them by height from the others.

Every daemon serves the blocks it holds on ``flotilla/v1/chain/<id>/blocks/<name>``
(``?from=<h>;limit=<n>;for=<member>``, at most ``CATCH_UP_BATCH`` a reply), each block
sealed to the member who asks (``chain.privacy``): to anyone else, nothing. A daemon
behind asks the chain's validators (they hold every block; one honest answer is enough,
since each block carries its certificate) for the blocks after its head, and everyone
at once only when no validator answered, adopts what extends its chain (each block is
verified with its commit certificate before it is stored, by ``adopt``), and asks again
while it makes progress. It does so when it joins, when a message shows it is behind,
when a validator appears, and every few seconds; one round runs at a time per chain, and
whoever asked while it ran is told when it ends. Asking the validators first keeps a
fleet's catch-up linear in its size: N followers asking N peers each would cost N².
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

from chain.encoding import MAX_INT
from chain.exceptions import EncodingError
from chain.model import CommittedBlock
from chain.privacy import Boxes
from chain.store import BlockStore
from chain.transport import Transport
from chain.wire import (
    CATCH_UP_BATCH,
    MAX_BLOCK_BYTES,
    Kind,
    blocks_selector,
    decode_message,
    key_chain,
)

if TYPE_CHECKING:
    from chain.replica import Replica

QUERY_TIMEOUT_MS = 3000
NOTHING_NEWER = b""  # the answer of a daemon that holds no block from the height asked

Adopt = Callable[["Replica", CommittedBlock], bool]
Reject = Callable[[str, str], None]
Done = Callable[[int], None]


def _decimal(text: str) -> bool:
    """ASCII digits alone, a few of them (``int`` also reads "+1_2", " 12" and "١٢")."""
    return text.isascii() and text.isdecimal() and len(text) <= 20


class Syncer:
    def __init__(
        self,
        name: str,
        boxes: Boxes,
        store: BlockStore,
        transport: Transport,
        *,
        lookup: Callable[[str], Replica | None],
        adopt: Adopt,
        reject: Reject,
        on_round: Callable[[Replica, int, bool], None] | None = None,
    ) -> None:
        self.name = name
        self.boxes = boxes
        self.store = store
        self.transport = transport
        self.lookup = lookup
        self.adopt = adopt
        self.reject = reject
        self.on_round = on_round

    def serve(self, key: str, params: dict[str, str]) -> list[tuple[str, bytes]]:
        """Answer a catch-up query with the stored blocks it asks for, sealed to the member
        it names (a query for nobody, or for someone not a member, gets none)."""
        parts = key.split("/")
        rep = self.lookup(parts[3]) if len(parts) > 3 else None
        if rep is None or rep.private:
            return []
        member = rep.state.members.get(params.get("for", ""))
        if member is None:
            self.reject("query", f"catch-up of {rep.local_id} for a non-member")
            return []
        start_text = params.get("from", "0")
        limit_text = params.get("limit", str(CATCH_UP_BATCH))
        if not all(_decimal(t) for t in (start_text, limit_text)):
            self.reject("query", f"bad catch-up parameters {params}")
            return []
        start = min(int(start_text), MAX_INT)  # (a height past that is none SQLite holds)
        limit = min(max(int(limit_text), 1), CATCH_UP_BATCH)
        reply_key = key_chain(rep.chain_id, f"blocks/{self.name}")
        rows = self.store.blocks(rep.local_id, start, limit)
        if not rows:  # "nothing after that here": an answer, unlike silence
            return [(reply_key, NOTHING_NEWER)]
        return [(reply_key, self.boxes.seal_to(member.key, row)) for row in rows]

    def sync(self, rep: Replica, done: Done | None = None) -> None:
        """Fetch and adopt the blocks ``rep`` is missing; ``done(adopted)`` at the end."""
        if done is not None:
            rep.sync_waiters.append(done)
        if rep.syncing:
            return
        if rep.private or not rep.perceiving:
            self._finish(rep)
            return
        rep.syncing = True
        rep.sync_adopted = 0
        self._ask(rep)

    def _ask(self, rep: Replica) -> None:
        state = rep.state
        sources = sorted({*state.validators, *state.last_validators} - {self.name})
        if not sources:
            self._ask_everyone(rep)
            return
        got: list[tuple[str, bytes]] = []
        waiting = [len(sources)]

        def collect(replies: list[tuple[str, bytes]]) -> None:
            got.extend(replies)
            waiting[0] -= 1
            if waiting[0] == 0:
                if got:  # (an answer with nothing after our head included)
                    self._on_replies(rep, got)
                else:  # no validator answered: whoever holds the blocks may
                    self._ask_everyone(rep)

        for source in sources:
            selector = blocks_selector(rep.chain_id, state.height + 1, self.name, source=source)
            self.transport.query(selector, collect, timeout_ms=QUERY_TIMEOUT_MS)

    def _ask_everyone(self, rep: Replica) -> None:
        selector = blocks_selector(rep.chain_id, rep.state.height + 1, self.name)
        self.transport.query(
            selector, lambda replies: self._on_replies(rep, replies), timeout_ms=QUERY_TIMEOUT_MS
        )

    def _on_replies(self, rep: Replica, replies: list[tuple[str, bytes]]) -> None:
        if self.lookup(rep.local_id) is not rep or not rep.perceiving:
            self._finish(rep)
            return
        by_height: dict[int, list[CommittedBlock]] = {}
        for _key, data in replies:
            if data == NOTHING_NEWER:
                continue
            try:
                plain = self.boxes.open(data, max_size=MAX_BLOCK_BYTES)
                cblock = decode_message(Kind.BLOCK, plain)
            except EncodingError as exc:
                self.reject("block", f"catch-up reply undecodable: {exc}")
                continue
            by_height.setdefault(cblock.block.height, []).append(cblock)
        progressed = False
        while rep.state.height + 1 in by_height:
            options = by_height.pop(rep.state.height + 1)
            if not any(self.adopt(rep, c) for c in options):
                break
            progressed = True
            rep.sync_adopted += 1
        if progressed:
            self._ask(rep)
        else:
            self._finish(rep)

    def _finish(self, rep: Replica) -> None:
        rep.syncing = False
        first, rep.caught_up = not rep.caught_up, True
        adopted, rep.sync_adopted = rep.sync_adopted, 0
        waiters, rep.sync_waiters = rep.sync_waiters, []
        if self.on_round is not None and (adopted or first):
            self.on_round(rep, adopted, first)
        for done in waiters:
            done(adopted)
