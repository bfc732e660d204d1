"""Percepts (paper section 3.3): one event per committed transaction and block.

``Percepts`` watches the node (it is one of its observers) and hands every percept of a
perceived chain to the listeners' queues (the SSE streams of ``GET /chains/{id}/events``).
A listener that falls 1000 events behind is told it lagged (and the height to resume
from) and dropped, never waited for; what it was given before has no gap.
``past`` rebuilds the percepts of stored blocks, so a client that resumes from a height
misses nothing. ``History`` keeps how each chain's allocation changed, block by block, and
logs each change of its status as it happens ("bcTaskAlloc1: allocation final at height
12, value 13").
"""

from __future__ import annotations

import asyncio
from collections import Counter
from typing import Any

from alloc.allocation import Allocation, Outline, compute_allocation, outline_allocation
from chain.encoding import from_milli
from chain.model import ChainState, CommittedBlock
from chain.node import Node
from chain.replica import Replica
from chain.terms import format_payload

QUEUE_SIZE = 1000


def percepts_of(local_id: str, cblock: CommittedBlock) -> list[dict[str, Any]]:
    """The percepts of one committed block: one per transaction, then the block."""
    block = cblock.block
    events: list[dict[str, Any]] = []
    for tx in block.txs:
        payload = dict(tx.payload)
        events.append(
            {
                "type": "transaction",
                "chain": local_id,
                "height": block.height,
                "tx_id": tx.tx_id,
                "sender": tx.sender,
                "seq": tx.seq,
                "payload": payload,
                "term": format_payload(payload),
            }
        )
    events.append(
        {
            "type": "block",
            "chain": local_id,
            "height": block.height,
            "hash": block.block_hash,
            "proposer": block.header.proposer,
            "timestamp_ms": block.header.timestamp_ms,
            "txs": len(block.txs),
        }
    )
    return events


class Percepts:
    def __init__(self, node: Node, metrics: Counter[str]) -> None:
        self.node = node
        self.metrics = metrics
        self.listeners: dict[asyncio.Queue[dict[str, Any]], str | None] = {}
        node.observers.append(self.on_block)

    def listen(self, local_id: str | None) -> asyncio.Queue[dict[str, Any]]:
        # One place more than a listener may fall behind: room for the lagged notice.
        queue: asyncio.Queue[dict[str, Any]] = asyncio.Queue(maxsize=QUEUE_SIZE + 1)
        self.listeners[queue] = local_id
        return queue

    def unlisten(self, queue: asyncio.Queue[dict[str, Any]]) -> None:
        self.listeners.pop(queue, None)

    def on_block(self, rep: Replica, cblock: CommittedBlock, live: bool) -> None:
        if live and self.listeners:  # (no one listening: nothing to make)
            for event in percepts_of(rep.local_id, cblock):
                self._emit(rep.local_id, event)

    def _emit(self, local_id: str, event: dict[str, Any]) -> None:
        for queue, chain in list(self.listeners.items()):
            if chain not in (None, local_id):
                continue
            if queue.qsize() < QUEUE_SIZE:
                queue.put_nowait(event)
                continue
            # Everything before this event was queued, nothing after it will be: the
            # client resumes with ?from=<resume_from> (and may see that block's first
            # transactions twice: they carry their tx_id).
            self.metrics["percepts-dropped"] += 1
            self.listeners.pop(queue, None)
            queue.put_nowait({"type": "lagged", "chain": local_id, "resume_from": event["height"]})

    def past(self, rep: Replica, start: int, stop: int) -> list[dict[str, Any]]:
        """Percepts of the stored blocks ``start..stop`` (for a client that resumes)."""
        out: list[dict[str, Any]] = []
        for cblock in self.node.stored_blocks(rep, start, max(stop - start + 1, 0)):
            out.extend(percepts_of(rep.local_id, cblock))
        return out


def allocation_of(rep: Replica) -> Allocation:
    """The allocation of the replica's current state, computed once for all who ask (do
    not change what it returns: they share it)."""
    kept = rep.allocation
    if kept is None or kept[0] is not rep.state:
        kept = rep.allocation = (rep.state, compute_allocation(rep.state))
    allocation: Allocation = kept[1]
    return allocation


def outline_of(rep: Replica) -> Outline:
    """``allocation_of`` but for each task's status (``outline_allocation``): what is
    followed at every block, likewise computed once and shared."""
    kept = rep.outline
    if kept is None or kept[0] is not rep.state:
        kept = rep.outline = (rep.state, outline_allocation(rep.state))
    outline: Outline = kept[1]
    return outline


TERMINAL = ("done", "cancelled")


def lifecycle_step(
    tasks: dict[str, dict[str, Any]],
    state: ChainState,
    cblock: CommittedBlock,
    allocation: Allocation | Outline,
) -> None:
    """Advance each atomic task's lifecycle by one committed block, ``state`` and
    ``allocation`` being what follows it: posted → bidding → assigned → underway → done,
    or failed (then bidding again), or cancelled; unallocated when a final allocation
    leaves it out. Each change is an event with the block's time and height; ``waited_ms``
    is how long the task waited from posted to first assigned; ``bids`` the standing bids
    on it (thousandths) until it was assigned (what its robot won against). Derived from
    the chain alone, so every peer shows the same."""
    at, height = cblock.block.header.timestamp_ms, cblock.block.height

    def move(leaf: str, stage: str, **info: Any) -> None:
        entry = tasks[leaf]
        entry["stage"] = stage
        entry.update(info)
        entry["events"].append({"stage": stage, "at_ms": at, "height": height, **info})

    for tx in cblock.block.txs:
        p = tx.payload
        kind = p.get("kind")
        if kind == "task":  # (its id is new: the chain holds it, or cancelled it since)
            tid = p["task"]["id"]
            task = state.tasks.get(tid) or state.cancelled[tid]
            for node in task.leaves():
                tasks[node.id] = {
                    "stage": "posted", "root": task.id, "robot": None, "progress": None,
                    "posted_ms": at, "waited_ms": None, "bids": {},
                    "events": [{"stage": "posted", "at_ms": at, "height": height}],
                }  # fmt: skip
        elif kind == "progress" and p["task"] in tasks:
            entry = tasks[p["task"]]
            if (entry["stage"], entry["progress"]) != ("underway", p["percent"]):
                move(p["task"], "underway", robot=tx.sender, progress=p["percent"])
        elif kind in ("done", "failed") and p["task"] in tasks:
            move(p["task"], kind, robot=tx.sender)
        elif kind == "cancel":
            for leaf, entry in tasks.items():
                if entry["root"] == p["task"] and entry["stage"] not in TERMINAL:
                    move(leaf, "cancelled")
    open_stages = ("posted", "bidding", "failed", "unallocated")
    unit_of = {x: unit.id for unit in state.units.values() for x in unit.leaves}
    for leaf, entry in tasks.items():
        stage = entry["stage"]
        if stage in TERMINAL:
            continue
        holder = state.assigned.get(leaf)
        if holder is not None:
            if entry["waited_ms"] is None:
                entry["waited_ms"] = at - entry["posted_ms"]
            if stage in open_stages or entry["robot"] != holder:
                move(leaf, "assigned", robot=holder, progress=None)
            continue
        # The standing bids on its unit (market chains): what its robot wins against.
        entry["bids"] = dict(sorted(state.bids.get(unit_of.get(leaf, ""), {}).items()))
        if allocation.status == "bidding" and stage != "bidding":
            move(leaf, "bidding", robot=None, progress=None)
        elif allocation.status == "final" and stage != "unallocated":
            move(leaf, "unallocated", robot=None, progress=None)


class History:
    """How each chain's allocation changed: an entry whenever its status or assignments
    differ from the last one (kept in memory, rebuilt when the store is reloaded)."""

    def __init__(self, node: Node) -> None:
        self.entries: dict[str, list[dict[str, Any]]] = {}
        self.lifecycles: dict[str, dict[str, dict[str, Any]]] = {}
        self.log = node.log
        node.observers.append(self.on_block)

    def on_block(self, rep: Replica, cblock: CommittedBlock, live: bool) -> None:
        a = outline_of(rep)
        lifecycle_step(self.lifecycles.setdefault(rep.local_id, {}), rep.state, cblock, a)
        entries = self.entries.setdefault(rep.local_id, [])
        last = entries[-1] if entries else None
        if live and (last["status"] if last else "idle") != a.status:
            self.log.info(
                "%s: allocation %s at height %d, value %s",
                rep.local_id, a.status, a.height, from_milli(a.value_milli),
            )  # fmt: skip
        if last is None or (last["status"], last["assignments"]) != (a.status, a.assignments):
            entries.append(
                {
                    "height": a.height,
                    "status": a.status,
                    "assignments": a.assignments,
                    "value_milli": a.value_milli,
                }
            )

    def of(self, rep: Replica) -> list[dict[str, Any]]:
        return list(self.entries.get(rep.local_id, []))

    def lifecycle(self, rep: Replica) -> dict[str, dict[str, Any]]:
        """Each atomic task's stage, holder, progress and events (``lifecycle_step``)."""
        return {
            leaf: {**entry, "events": list(entry["events"])}
            for leaf, entry in self.lifecycles.get(rep.local_id, {}).items()
        }
