"""A daemon's own transactions, from signing until a block includes them.

``sign`` checks payloads against the committed state plus the daemon's pending
transactions (so a call the chain would refuse fails at once, with the reason), signs
them with the next sequence numbers and keeps them on disk before anything is
acknowledged or sent: a restarted daemon sends them again (``load``) and never signs a
second transaction with a sequence number it used. An allocator's own transactions
(``durable=False``) are kept without waiting for the disk: after a power cut one may be
gone, its number signed again for another, and ``settle`` then signs the displaced one
anew. What is sent is a window: validators
hold at most ``MAX_SEQ_AHEAD`` of a sender's transactions beyond its last committed one,
so the sender sends ``SEND_AHEAD`` (half that: room for a validator a block behind it)
and keeps the rest here, unsent, until a block moves the window (``due``), instead of
having them refused and resent a second later. ``settle`` runs after every block:
what the block included leaves; one left that can no longer be committed gives its
sequence number to a ``note`` saying so, and the rest stay as they were signed (a number
that is never filled would block them all, acknowledged as they were);
a transaction that lost its sequence number to another of ours (a store that forgot) is
signed again with a new one, unless the chain would refuse it now.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from chain.exceptions import ChainError, EncodingError, InvalidTransaction, StorageError
from chain.model import ChainState, Tx
from chain.payloads import parse_task, validate_payload_shape
from chain.rules import MAX_SEQ_AHEAD, apply_tx, sign_tx
from chain.wire import MAX_TX_BYTES, Kind, decode_message

if TYPE_CHECKING:
    from chain.node import Node
    from chain.replica import Replica


UNSENT = -1  # the send time of a transaction not sent yet
SEND_AHEAD = MAX_SEQ_AHEAD // 2


class Outbox:
    def __init__(self, node: Node) -> None:
        self.node = node

    def projected(self, rep: Replica) -> ChainState:
        """The committed state with this daemon's pending transactions applied (kept
        from one call to the next while neither the head nor the outbox moved: a burst
        of calls would otherwise apply the whole outbox again at each)."""
        mark = (len(rep.outbox), max(rep.outbox, default=0))
        kept = rep.projection
        if kept is not None and kept[0] is rep.state and kept[1] == mark:
            return kept[2]
        state = rep.state
        for tx, _ in sorted(rep.outbox.values(), key=lambda item: item[0].seq):
            try:
                state = apply_tx(state, tx, state.height + 1)
            except InvalidTransaction:
                continue
        rep.projection = (rep.state, mark, state)
        return state

    def sign(
        self, rep: Replica, payloads: list[dict[str, Any]], *, durable: bool = True
    ) -> list[Tx]:
        """Sign ``payloads`` in order, all or none, and keep them until they are committed
        (``durable``: on the disk before this returns; else they outlive a crash of the
        daemon, not a power cut, ``chain.store``)."""
        node = self.node
        projected = self.projected(rep)
        seq = rep.state.seqs.get(node.name, 0) + len(rep.outbox)
        txs = []
        ids: set[str] = set()  # one call may not post a task id twice (else the second
        # would read "already used in this chain", as if the chain had it before)
        for i, payload in enumerate(payloads):
            validate_payload_shape(payload)
            if payload["kind"] == "task":
                for node_ in parse_task(payload["task"]).walk():
                    if node_.id in ids:
                        raise InvalidTransaction(
                            f"task id {node_.id} appears twice in what is posted"
                        )
                    ids.add(node_.id)
            tx = sign_tx(node.signer, rep.chain_id, seq + 1 + i, payload)
            size = len(tx.encoded())
            if size > MAX_TX_BYTES:
                raise InvalidTransaction(
                    f"transaction of {size} bytes exceeds the {MAX_TX_BYTES} peers accept"
                )
            try:
                projected = apply_tx(projected, tx, projected.height + 1)
            except InvalidTransaction as exc:
                named = _named(payload, i, len(payloads))
                said = re.search(rf"\b{re.escape(named)}\b", str(exc)) is not None
                where = f" ({named})" if len(payloads) > 1 and not said else ""
                raise InvalidTransaction(f"{exc}{where}") from exc
            txs.append(tx)
        node.store.put_pending(
            rep.local_id, [(tx.seq, tx.encoded()) for tx in txs], durable=durable
        )
        for tx in txs:
            rep.outbox[tx.seq] = (tx, UNSENT)  # sent by ``due``, within the window
        rep.projection = (rep.state, (len(rep.outbox), max(rep.outbox)), projected)
        return txs

    def in_window(self, rep: Replica, seq: int) -> bool:
        """Whether validators take our transaction ``seq`` now."""
        return seq <= rep.state.seqs.get(self.node.name, 0) + SEND_AHEAD

    def load(self, rep: Replica) -> None:
        """Own transactions signed before a restart and not yet committed: kept again."""
        node = self.node
        for data in node.store.pending(rep.local_id):
            try:
                tx = decode_message(Kind.TX, data)
            except EncodingError as exc:
                node.log.error("%s: unreadable pending transaction: %s", rep.local_id, exc)
                continue
            if tx.sender == node.name and tx.chain_id == rep.chain_id:
                rep.outbox[tx.seq] = (tx, 0)
        self.settle(rep)
        if rep.outbox:
            node.log.info(
                "%s: %d transaction(s) pending from before", rep.local_id, len(rep.outbox)
            )

    def due(self, rep: Replica, now: int, after_ms: int | None) -> list[Tx]:
        """Pending transactions in the window to send now (marked sent): those never sent,
        and (``after_ms`` given) those last sent ``after_ms`` ago or more."""
        out = []
        for seq, (tx, sent) in sorted(rep.outbox.items()):
            if not self.in_window(rep, seq):
                break
            if sent == UNSENT or (after_ms is not None and now - sent >= after_ms):
                rep.outbox[seq] = (tx, now)
                out.append(tx)
        return out

    def settle(self, rep: Replica) -> list[dict[str, Any]]:
        """After a block: forget what is committed or can no longer be; returns the payloads
        of transactions another of ours displaced, to be signed again."""
        node = self.node
        committed = rep.state.seqs.get(node.name, 0)
        gone = sorted(s for s in rep.outbox if s <= committed)
        displaced = []
        for seq in gone:
            tx, _ = rep.outbox.pop(seq)
            if tx.tx_id not in rep.txs:  # another of ours took its sequence number
                node.metrics["tx-displaced"] += 1
                if not _is_refusal_note(tx.payload):  # (what it stood in for committed)
                    displaced.append(dict(tx.payload))
        if rep.outbox and min(rep.outbox) != committed + 1:
            node.log.warning(
                "dropping %d pending transaction(s) on %s: seq %d after committed %d",
                len(rep.outbox),
                rep.local_id,
                min(rep.outbox),
                committed,
            )
            node.metrics["tx-dropped"] += len(rep.outbox)
            gone.extend(rep.outbox)
            rep.outbox.clear()
        elif rep.outbox:
            gone.extend(self._fill_refused(rep))
        if gone:
            try:
                node.store.drop_pending(rep.local_id, gone)
            except StorageError as exc:  # they are replaced when their numbers are reused
                node.log.warning("could not forget settled transactions: %s", exc)
        return displaced

    def _fill_refused(self, rep: Replica) -> list[int]:
        """Drop the first pending transactions while the chain now refuses them (the
        state moved under them: a robot the organisation would resume resumed itself),
        and give the number of each that has others after it to a ``note`` saying so,
        signed anew: those
        after it were acknowledged too, and would never be committed with its number
        unfilled. They stay as they were signed (not re-signed with new numbers:
        validators may still hold them under the old ones, and a transaction signed
        twice could be committed twice). Returns the numbers dropped for good: the
        refused ones at the end, or all from the first note that cannot be committed
        either (the daemon is no longer a member)."""
        node, state = self.node, rep.state
        refused: dict[int, Tx] = {}  # seq -> its note
        for seq in sorted(rep.outbox):
            tx, _ = rep.outbox[seq]
            try:
                apply_tx(state, tx, state.height + 1)
                break  # (those after it are checked once they come first: one a block)
            except InvalidTransaction as exc:
                reason = str(exc)
            note = sign_tx(node.signer, rep.chain_id, seq, _refusal_note(tx, reason))
            try:
                state = apply_tx(state, note, state.height + 1)
            except InvalidTransaction as exc:
                after = [s for s in rep.outbox if s >= seq]
                node.log.warning(
                    "dropping %d pending transaction(s) on %s: %s; a note in its place: %s",
                    len(after),
                    rep.local_id,
                    reason,
                    exc,
                )
                refused.update(dict.fromkeys(after, note))
                break
            node.log.warning(
                "%s: pending %s #%d is refused now: %s", rep.local_id, tx.kind, seq, reason
            )
            refused[seq] = note
        node.metrics["tx-dropped"] += len(refused)
        dropped: list[int] = []
        for seq in sorted(rep.outbox, reverse=True):  # the refused ones at the end go
            if seq not in refused:
                break
            dropped.append(rep.outbox.pop(seq)[0].seq)
        filled = [refused[seq] for seq in sorted(refused) if seq in rep.outbox]
        for note in filled:
            rep.outbox[note.seq] = (note, UNSENT)
        if filled:
            node.log.warning(
                "%s: %d note(s) take the numbers of refused transactions, so that the %d "
                "after them stay",
                rep.local_id,
                len(filled),
                len(rep.outbox) - len(filled),
            )
            try:
                node.store.put_pending(rep.local_id, [(t.seq, t.encoded()) for t in filled])
            except StorageError as exc:  # the refused one is loaded again, and filled again
                node.log.warning("could not keep the notes of refused transactions: %s", exc)
        if refused:
            rep.projection = None
        return dropped

    def resign(self, rep: Replica, payloads: list[dict[str, Any]]) -> None:
        """Sign again what another of our transactions displaced, if the chain still
        accepts it; say so either way."""
        for payload in payloads:
            try:
                self.node.submit(rep.local_id, [payload])
                self.node.log.warning(
                    "%s: a displaced %s signed again", rep.local_id, payload["kind"]
                )
            except ChainError as exc:
                self.node.metrics["tx-refused"] += 1
                self.node.log.error(
                    "%s: a displaced %s is refused now: %s", rep.local_id, payload["kind"], exc
                )


def _refusal_note(tx: Tx, reason: str) -> dict[str, Any]:
    """What takes the number of a transaction of ours the chain now refuses."""
    return {
        "kind": "note",
        "data": {"refused": tx.tx_id, "kind": tx.kind, "reason": reason[:500]},
    }


def _is_refusal_note(payload: Mapping[str, Any]) -> bool:
    data = payload.get("data")
    return payload.get("kind") == "note" and isinstance(data, dict) and "refused" in data


def _named(payload: dict[str, Any], i: int, n: int) -> str:
    """Which of a call's payloads failed, as its author knows it: the task by its id, the
    region or role by its name, else by its place (from 1)."""
    kind = payload.get("kind")
    task = payload.get("task")
    if kind == "task" and isinstance(task, dict) and isinstance(task.get("id"), str):
        return f"task {task['id']}"
    if kind in ("region", "role") and isinstance(payload.get("name"), str):
        return f"{kind} {payload['name']}"
    return f"{kind} {i + 1} of {n}"
