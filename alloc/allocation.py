"""Winner determination: the allocation as a pure function of the chain state.

Every peer computes this from its own copy of the chain, so once the status is ``final``
every peer reports the same assignments at the same height.

- ``market`` chains: a unit's holder is its highest bidder, ties to the smaller robot name
  (``chain.rules.get_winner``); a root counts only when all its units have holders and
  the CN rule holds (``chain.structure.complete_roots``).
- ``propose`` chains: the best valid proposal on the chain (verified by every peer when
  its transaction was applied); ``bundles`` chains: the best offer, likewise.
- ``idle``: no tasks yet. ``final``: every robot member not lost has agreed on the latest
  change (``ChainState.agreed`` holds them all). Otherwise ``bidding``.
- Task status: while bidding, a task is ``allocated`` once done and ``bidding`` otherwise;
  once final a task is ``allocated`` when all its leaves are, else ``unallocated``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from chain.model import ByIdentity, ChainState, TaskNode
from chain.rules import get_winner
from chain.structure import complete_roots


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
    """Every robot member not lost has agreed on the latest change (a chain whose robots
    are all lost is final too: nobody is left to change it)."""
    return bool(state.tasks) and bool(state.robots()) and set(state.active_robots()) <= state.agreed


def get_unit_holders(state: ChainState) -> dict[str, tuple[str, int]]:
    """Market chains: the current holder and bid of every unit that has one."""
    holders: dict[str, tuple[str, int]] = {}
    for unit_id, book in state.bids.items():
        winner = get_winner(book)
        if winner is not None and unit_id in state.units:
            holders[unit_id] = winner
    return holders


def get_provisional(state: ChainState) -> dict[str, str]:
    """Who holds each leaf now, before all-or-nothing is applied: assigned work, and the
    standing proposal or offer (``propose``, ``bundles``) or the units' winning bidders
    (``market``)."""
    if state.strategy != "market":
        best = dict(state.best.assignments) if state.best is not None else {}
        return {**best, **state.assigned}
    out: dict[str, str] = {}
    for unit_id, (robot, _value) in get_unit_holders(state).items():
        for leaf in state.units[unit_id].leaves:
            out[leaf] = robot
    return {**out, **state.assigned}


def get_leaf_values(state: ChainState, assignments: dict[str, str]) -> dict[str, int]:
    if state.strategy == "propose":
        return {
            leaf: state.declarations[robot].utilities[leaf]
            for leaf, robot in assignments.items()
            if robot in state.declarations and leaf in state.declarations[robot].utilities
        }
    if state.strategy == "bundles":
        return _bundle_values(state, assignments)
    values: dict[str, int] = {}
    for unit_id, (_robot, bid) in get_unit_holders(state).items():
        unit = state.units[unit_id]
        if all(leaf in assignments for leaf in unit.leaves):
            _split(values, bid, unit.leaves)
    return values


def _split(values: dict[str, int], value: int, leaves: Sequence[str]) -> None:
    """A bid on several leaves split over them for display (remainder on the first)."""
    share, rest = divmod(value, len(leaves))
    for i, leaf in enumerate(leaves):
        values[leaf] = share + (rest if i == 0 else 0)


def _bundle_values(state: ChainState, assignments: dict[str, str]) -> dict[str, int]:
    """A bundle's value split over the leaves it gives its robot, for display: the chain
    knows what a bundle is worth, not what each leaf of it is."""
    values: dict[str, int] = {}
    best = state.best
    for robot, units in (best.bids or {}).items() if best is not None else ():
        value = state.bundles.get(robot, {}).get(units)
        leaves = [x for u in units for x in state.units[u].leaves if assignments.get(x) == robot]
        if value is not None and leaves:
            _split(values, value, leaves)
    return values


def _shape(task: TaskNode) -> list[tuple[str, tuple[str, ...]]]:
    """Each node of a task with its leaves' ids."""
    return [(node.id, tuple(n.id for n in node.leaves())) for node in task.walk()]


# A task's shape, while it is the same object (states share their tasks): every peer works
# out the allocation at every block.
_SHAPES: ByIdentity[list[tuple[str, tuple[str, ...]]]] = ByIdentity(4096)


@dataclass(frozen=True, slots=True)
class Outline:
    """The allocation of a state but for each task's status: what a peer's history and
    its robot's software follow at every block (``compute_allocation`` adds the tasks,
    for those who ask)."""

    status: str
    height: int
    assignments: dict[str, str]
    value_milli: int


def outline_allocation(state: ChainState) -> Outline:
    status, _, shown = _shown(state)
    assignments = {leaf: shown[leaf] for leaf in sorted(shown)}
    value = sum(get_leaf_values(state, shown).values())
    return Outline(status, state.height, assignments, value)


def _shown(state: ChainState) -> tuple[str, dict[str, str], dict[str, str]]:
    """The status, the roots whole in the provisional allocation, and what is shown:
    those once final, else the provisional allocation."""
    if not state.tasks:
        status = "idle"
    elif is_final(state):
        status = "final"
    else:
        status = "bidding"
    provisional = get_provisional(state)
    final = complete_roots(state.tasks, provisional)
    return status, final, final if status == "final" else provisional


def compute_allocation(state: ChainState) -> Allocation:
    status, final, shown = _shown(state)
    assignments = {leaf: shown[leaf] for leaf in sorted(shown)}
    tasks: dict[str, TaskStatus] = {}
    for task in state.tasks.values():
        for node_id, leaves in _SHAPES.get(task, _shape):
            robots = tuple(sorted({shown[x] for x in leaves if x in shown}))
            done = all(x in state.done for x in leaves)
            if status != "final":
                node_status = "allocated" if done else "bidding"
            else:
                node_status = "allocated" if all(x in final for x in leaves) else "unallocated"
            tasks[node_id] = TaskStatus(node_status, robots, done)
    values = get_leaf_values(state, shown)
    return Allocation(status, state.height, assignments, tasks, dict(sorted(values.items())))
