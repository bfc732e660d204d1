"""A sequential greedy allocation: the baseline the benchmarks compare against.

Repeatedly: for every root task not yet allocated, complete it greedily (its units from the
largest down, each to the robot that values it most and still has room, never one robot
under two children of a CN task); take the root whose completion is worth most; fix it and
lower the robots' remaining capacities. Stop when no root can be completed at a value
above zero. Roots with assigned work come first and keep it; done work stays with whoever
did it (its root completed or not). Deterministic: ties break by robot name, then task id.
"""

from __future__ import annotations

from alloc.problem import Problem
from chain.model import Unit


def _complete(
    problem: Problem, root: str, units: list[Unit], room: dict[str, int]
) -> tuple[int, dict[str, str]] | None:
    plan: dict[str, str] = {}
    used = dict(room)
    taken_groups: dict[str, dict[str, str]] = {}  # robot -> {cn: child}
    total = 0
    for unit in sorted(units, key=lambda u: (-len(u.leaves), u.id)):
        best: tuple[int, str] | None = None
        for robot in sorted(problem.declarations):
            if not problem.may_take(robot, unit):
                continue  # done or assigned work stays; lost and banned robots take none
            v = problem.unit_value(robot, unit)
            if v is None or used[robot] < problem.open_size(unit):
                continue
            groups = taken_groups.get(robot, {})
            if any(cn in groups and groups[cn] != child for cn, child in unit.groups):
                continue
            if best is None or v > best[0]:
                best = (v, robot)
        if best is None:
            return None
        value, robot = best
        used[robot] -= problem.open_size(unit)
        taken_groups.setdefault(robot, {}).update(dict(unit.groups))
        for leaf in unit.leaves:
            plan[leaf] = robot
        total += value
    return total, plan


def solve_greedy(problem: Problem) -> dict[str, str]:
    room = {r: d.max_tasks for r, d in problem.declarations.items()}
    by_root: dict[str, list[Unit]] = {}
    for unit in problem.units:
        by_root.setdefault(unit.root, []).append(unit)
    assignments: dict[str, str] = dict(problem.done)
    open_roots = set(by_root)
    pinned = problem.fixed.pinned
    forced = {u.root for u in problem.units if any(leaf in pinned for leaf in u.leaves)}
    while open_roots:
        best: tuple[int, str, dict[str, str]] | None = None
        pool = sorted(open_roots & forced) or sorted(open_roots)
        for root in pool:
            done = _complete(problem, root, by_root[root], room)
            if done is not None and (best is None or done[0] > best[0]):
                best = (done[0], root, done[1])
        if best is None and open_roots & forced:
            open_roots -= forced  # assigned work that can no longer be completed
            continue
        if best is None or (best[0] <= 0 and best[1] not in forced):
            break
        _value, root, plan = best
        open_roots.discard(root)
        for unit in by_root[root]:
            room[plan[unit.leaves[0]]] -= problem.open_size(unit)
        assignments.update(plan)
    return dict(sorted(assignments.items()))
