"""Winner determination: the allocation as a pure function of the chain state.

Every peer computes this from its own copy of the chain, so once the status is ``final``
every peer reports the same assignments at the same height.

- A leaf's holder is its highest bidder, ties to the smaller robot name
  (``chain.rules.get_winner``).
- ``idle``: no tasks yet. ``final``: every robot member has agreed on the latest change
  (``ChainState.agreed`` holds them all). Otherwise ``bidding``.
- Task status: while bidding every open task is ``bidding``; once final a task is
  ``allocated`` when it has a holder (or is done) and ``unallocated`` otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass

from chain.model import ChainState
from chain.rules import get_winner


@dataclass(frozen=True, slots=True)
class TaskStatus:
    status: str
    robots: tuple[str, ...]
    done: bool = False


@dataclass(frozen=True, slots=True)
class Allocation:
    status: str
    height: int
    assignments: dict[str, str]
    tasks: dict[str, TaskStatus]
    values_milli: dict[str, int]

    @property
    def value_milli(self) -> int:
        return sum(self.values_milli.values())


def is_final(state: ChainState) -> bool:
    robots = state.robots()
    return bool(state.tasks) and bool(robots) and set(robots) <= state.agreed


def get_holders(state: ChainState) -> dict[str, tuple[str, int]]:
    """Current holder and bid of every leaf that has one (done leaves keep their holder)."""
    holders: dict[str, tuple[str, int]] = {}
    for leaf in state.leaves:
        winner = get_winner(state.bids.get(leaf, {}))
        if winner is not None:
            holders[leaf] = winner
    return holders


def compute_allocation(state: ChainState) -> Allocation:
    holders = get_holders(state)
    if not state.tasks:
        status = "idle"
    elif is_final(state):
        status = "final"
    else:
        status = "bidding"
    assignments = {leaf: holders[leaf][0] for leaf in sorted(holders)}
    tasks: dict[str, TaskStatus] = {}
    for task in state.tasks.values():
        for node in task.walk():
            leaves = [n.id for n in node.leaves()]
            robots = tuple(sorted({assignments[x] for x in leaves if x in assignments}))
            done = all(x in state.done for x in leaves)
            whole = all(x in assignments for x in leaves)
            if status != "final":
                node_status = "allocated" if done else "bidding"
            else:
                node_status = "allocated" if whole else "unallocated"
            tasks[node.id] = TaskStatus(node_status, robots, done)
    values = {leaf: holders[leaf][1] for leaf in sorted(holders)}
    return Allocation(status, state.height, assignments, tasks, values)
