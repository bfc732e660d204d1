"""Task structure rules (paper §2.1, SPEC §3): what makes an allocation valid.

    AT  an atomic leaf, played by one robot that can play its role
    DS  every leaf below it by one robot (its subtasks are AT or DS)
    CN  each direct child by different robots (the children's robot sets are disjoint)
    CM  children to one up to M robots, no constraint
A root task counts only when every leaf in it is allocated (all or nothing), and a robot
holds at most ``max_tasks`` leaves at once (leaves it has done no longer count). Work is
never torn up: done leaves and leaves a final allocation assigned stay with their robots
(``Fixed``), unless the robot is lost, fails the leaf or gives it up (``chain.rules``
releases the whole root then, so it can be planned again as a whole).

``get_units`` cuts a root into the pieces one robot takes whole; ``validate_assignment``
checks the structure of a whole allocation; ``evaluate_proposal`` adds capacity and the
robots' declared utilities, and returns the value every peer computes the same way.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import cast

from chain.exceptions import InvalidTransaction
from chain.model import ByIdentity, Declaration, TaskNode, Unit

_UNITS: ByIdentity[tuple[Unit, ...]] = ByIdentity(16_384)


def get_units(root: TaskNode) -> list[Unit]:
    """The units of ``root``: its AT and DS nodes, each with the CN choices above it.
    Remembered while ``root`` is the same object (a task is never changed in place, and
    states share their tasks: every plan and rule would cut the same trees again)."""
    return list(_UNITS.get(root, _cut_units))


def _cut_units(root: TaskNode) -> tuple[Unit, ...]:
    units: list[Unit] = []

    def walk(node: TaskNode, groups: tuple[tuple[str, str], ...]) -> None:
        if node.type in ("AT", "DS"):
            leaves = tuple(n.id for n in node.leaves())
            units.append(Unit(node.id, root.id, leaves, groups))
            return
        for child in node.subtasks:
            inner = (*groups, (node.id, child.id)) if node.type == "CN" else groups
            walk(child, inner)

    walk(root, ())
    return tuple(units)


@dataclass(frozen=True, slots=True)
class Fixed:
    """What a proposal may not change: leaves done (with whoever did them), leaves a final
    allocation assigned (``pinned``, with their robot), robots ``lost`` (they take no open
    leaf) and, per leaf, the robots that failed it (``banned`` from it)."""

    done: Mapping[str, str] = field(default_factory=dict)
    pinned: Mapping[str, str] = field(default_factory=dict)
    lost: frozenset[str] = frozenset()
    banned: Mapping[str, frozenset[str]] = field(default_factory=dict)


def validate_assignment(
    tasks: Mapping[str, TaskNode],
    assignments: Mapping[str, str],
    done: Mapping[str, str] | None = None,
) -> None:
    """Raise ``InvalidTransaction`` unless ``assignments`` (leaf -> robot) respects every
    root's structure: all or nothing, DS one robot, CN disjoint children. A root of which
    only done leaves are given is work left unfinished, not an allocation: it passes."""
    leaf_root: dict[str, TaskNode] = {}
    for task in tasks.values():
        for leaf in task.leaves():
            leaf_root[leaf.id] = task
    unknown = sorted(set(assignments) - set(leaf_root))
    if unknown:
        raise InvalidTransaction(f"no atomic task {unknown[0]} in this chain")
    touched = {leaf_root[leaf].id: leaf_root[leaf] for leaf in assignments}
    for root in touched.values():
        missing = [leaf.id for leaf in root.leaves() if leaf.id not in assignments]
        given = [leaf.id for leaf in root.leaves() if leaf.id in assignments]
        if missing and done is not None and all(leaf in done for leaf in given):
            continue
        if missing:
            raise InvalidTransaction(
                f"task {root.id} is allocated in part (all or nothing): {missing[0]} has no robot"
            )
        _check_node(root, assignments)


def _robots_of(node: TaskNode, assignments: Mapping[str, str]) -> set[str]:
    return {assignments[leaf.id] for leaf in node.leaves()}


def _check_node(node: TaskNode, assignments: Mapping[str, str]) -> None:
    if node.type == "DS" and len(_robots_of(node, assignments)) != 1:
        raise InvalidTransaction(f"DS task {node.id} must be done by one robot")
    if node.type == "CN":
        seen: dict[str, str] = {}
        for child in node.subtasks:
            for robot in _robots_of(child, assignments):
                if robot in seen:
                    raise InvalidTransaction(
                        f"CN task {node.id}: {robot} plays both {seen[robot]} and {child.id}"
                    )
                seen[robot] = child.id
    if node.type != "DS":
        for child in node.subtasks:
            _check_node(child, assignments)


def check_fixed(
    tasks: Mapping[str, TaskNode], fixed: Fixed, assignments: Mapping[str, str]
) -> None:
    """Raise ``InvalidTransaction`` unless the structure holds, done and pinned leaves stay
    with their robots, no lost robot gets an open leaf and no robot a leaf it failed."""
    done = fixed.done
    validate_assignment(tasks, assignments, done)
    for leaf, robot in done.items():
        if assignments.get(leaf) != robot:
            raise InvalidTransaction(f"task {leaf} was done by {robot} and stays with it")
    for leaf, robot in fixed.pinned.items():
        if leaf not in done and assignments.get(leaf) != robot:
            raise InvalidTransaction(f"task {leaf} is assigned to {robot} and stays with it")
    for leaf, robot in assignments.items():
        if leaf in done:
            continue
        if robot in fixed.lost:
            raise InvalidTransaction(f"{robot} is lost: it takes no task")
        if robot in fixed.banned.get(leaf, frozenset()):
            raise InvalidTransaction(f"{robot} failed {leaf}: it is not given it again")


def evaluate_proposal(
    tasks: Mapping[str, TaskNode],
    declarations: Mapping[str, Declaration],
    fixed: Fixed,
    assignments: Mapping[str, str],
) -> int:
    """The value (thousandths) of a proposed allocation, or ``InvalidTransaction``.

    Valid when ``check_fixed`` passes, every robot declared a utility for each leaf it
    gets (so it can play it) and no robot exceeds its declared capacity."""
    check_fixed(tasks, fixed, assignments)
    done = fixed.done
    load: dict[str, int] = defaultdict(int)
    value = 0
    for leaf, robot in assignments.items():
        declaration = declarations.get(robot)
        if leaf in done:  # work done: worth what its robot says now, if it says anything
            value += declaration.utilities.get(leaf, 0) if declaration is not None else 0
            continue
        if declaration is None or leaf not in declaration.utilities:
            raise InvalidTransaction(f"{robot} has not declared a utility for {leaf}")
        value += declaration.utilities[leaf]
        load[robot] += 1
    for robot, held in sorted(load.items()):
        if held > declarations[robot].max_tasks:
            raise InvalidTransaction(
                f"{robot} would hold {held} tasks, its capacity is {declarations[robot].max_tasks}"
            )
    return value


def complete_roots(tasks: Mapping[str, TaskNode], assignments: Mapping[str, str]) -> dict[str, str]:
    """The part of a leaf -> robot map whose roots are whole and valid (the rest dropped)."""
    out: dict[str, str] = {}
    for root in tasks.values():
        leaves, verdicts = _WHOLE.get(root, _no_verdicts)
        if verdicts is None:
            continue  # (two leaves of one id: never whole)
        got = tuple(map(assignments.get, leaves))
        if None in got and not all(leaf in assignments for leaf in leaves):
            continue  # (not whole; a leaf given None is given, as before)
        robots = cast(tuple[str, ...], got)
        try:
            valid, keep = verdicts.get(robots), True
        except TypeError:  # (a robot that is no name: worked out, not remembered)
            valid, keep = None, False
        if valid is None:
            valid = _valid(root, dict(zip(leaves, robots, strict=True)))
            if keep:
                if len(verdicts) >= 1024:
                    verdicts.clear()
                verdicts[robots] = valid
        if valid:
            out.update(zip(leaves, robots, strict=True))
    return out


def _valid(root: TaskNode, part: Mapping[str, str]) -> bool:
    try:
        _check_node(root, part)
    except InvalidTransaction:
        return False
    return True


def _no_verdicts(root: TaskNode) -> tuple[tuple[str, ...], dict[tuple[str, ...], bool] | None]:
    leaves = tuple(leaf.id for leaf in root.leaves())
    return leaves, ({} if len(set(leaves)) == len(leaves) else None)


# Each root's leaf ids, and whether it is valid with each robot for its leaves found so
# far: the rules and the allocation ask of the same roots, with the same robots, at every
# block and for every offer. A pure cache: the same answer either way.
_WHOLE: ByIdentity[tuple[tuple[str, ...], dict[tuple[str, ...], bool] | None]] = ByIdentity(4096)
