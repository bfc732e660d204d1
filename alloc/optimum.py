"""The optimum of SPEC §4 as a mixed-integer linear programme, solved by HiGHS (scipy).

Variables
    w[r, u] ∈ {0, 1}   robot r takes unit u whole (an AT leaf, or a DS subtree)
    y[t]    ∈ {0, 1}   root task t is allocated (all or nothing)
    g[r, c, k] ∈ [0, 1] robot r works under child k of CN task c
Constraints
    Σ_r w[r, u] = y[root(u)]                       every unit of an allocated root, once
    Σ_u open(u) · w[r, u] ≤ max_tasks(r)           capacity in leaves not yet done
    w[r, u] ≤ g[r, c, k]  for (c, k) ∈ groups(u)   and  Σ_k g[r, c, k] ≤ 1   (CN)
    w[r, u] = 1 where u is assigned to r            assigned work stays
Objective: maximise Σ value(r, u) · w[r, u], value the sum of r's declared utilities.
Only robots that declared a utility for every leaf of a unit, and may take it (not lost,
not banned from it, no other robot's done or assigned work in it), get a variable for it,
so roles and capabilities are respected by construction. Units done entirely are not
variables: they stay with who did them, whether or not their root is completed. The
answer is checked with the chain's own rules before it is returned.

HiGHS runs single-threaded with a time limit; if it stops early its best incumbent is
used, and if it has none the sequential greedy answer is.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import Bounds, LinearConstraint, milp
from scipy.sparse import coo_array

from alloc.greedy import solve_greedy
from alloc.problem import Problem
from chain.exceptions import InvalidTransaction


@dataclass(frozen=True, slots=True)
class Solution:
    assignments: dict[str, str]
    value_milli: int
    optimal: bool


class _Rows:
    """Sparse constraint rows, built one at a time."""

    def __init__(self) -> None:
        self.rows: list[int] = []
        self.cols: list[int] = []
        self.vals: list[float] = []
        self.lo: list[float] = []
        self.hi: list[float] = []

    def add(self, terms: list[tuple[int, float]], lo: float, hi: float) -> None:
        row = len(self.lo)
        for col, val in terms:
            self.rows.append(row)
            self.cols.append(col)
            self.vals.append(val)
        self.lo.append(lo)
        self.hi.append(hi)

    def constraint(self, n: int) -> LinearConstraint:
        matrix = coo_array((self.vals, (self.rows, self.cols)), shape=(len(self.lo), n))
        return LinearConstraint(matrix.tocsr(), np.array(self.lo), np.array(self.hi))


def solve_optimum(problem: Problem, *, time_limit: float = 30.0) -> Solution:
    robots = sorted(problem.declarations)
    done = problem.done
    units = [u for u in problem.units if not all(leaf in done for leaf in u.leaves)]
    finished = {leaf: robot for leaf, robot in done.items()}  # part of every answer
    columns: list[tuple[str, int]] = []  # (robot, unit index) for each w
    values: list[int] = []
    for ui, unit in enumerate(units):
        for robot in robots:
            v = problem.unit_value(robot, unit)
            if v is not None and problem.may_take(robot, unit):
                columns.append((robot, ui))
                values.append(v)
    roots = list(problem.tasks)
    root_col = {root: len(columns) + i for i, root in enumerate(roots)}
    n = len(columns) + len(roots)
    group_col: dict[tuple[str, str, str], int] = {}
    for robot, ui in columns:
        for cn, child in units[ui].groups:
            key = (robot, cn, child)
            if key not in group_col:
                group_col[key] = n + len(group_col)
    n_total = n + len(group_col)
    if not columns:
        return _checked(problem, dict(finished), True)

    rows = _Rows()
    by_unit: dict[int, list[int]] = {}
    by_robot: dict[str, list[int]] = {}
    for col, (robot, ui) in enumerate(columns):
        by_unit.setdefault(ui, []).append(col)
        by_robot.setdefault(robot, []).append(col)
    for ui, unit in enumerate(units):
        terms = [(col, 1.0) for col in by_unit.get(ui, [])]
        rows.add([*terms, (root_col[unit.root], -1.0)], 0.0, 0.0)
    for robot, cols in by_robot.items():
        capacity = problem.declarations[robot].max_tasks
        rows.add([(c, float(problem.open_size(units[columns[c][1]]))) for c in cols], 0, capacity)
    per_cn: dict[tuple[str, str], list[int]] = {}
    for (robot, cn, _child), gcol in group_col.items():
        per_cn.setdefault((robot, cn), []).append(gcol)
    for col, (robot, ui) in enumerate(columns):
        for cn, child in units[ui].groups:
            rows.add([(col, 1.0), (group_col[(robot, cn, child)], -1.0)], -np.inf, 0.0)
    for gcols in per_cn.values():
        rows.add([(g, 1.0) for g in gcols], -np.inf, 1.0)

    lower = np.zeros(n_total)
    upper = np.ones(n_total)
    pinned = problem.fixed.pinned
    for col, (robot, ui) in enumerate(columns):
        if any(pinned.get(leaf) == robot for leaf in units[ui].leaves):
            lower[col] = 1.0  # assigned work stays
    cost = np.zeros(n_total)
    cost[: len(columns)] = -np.array(values, dtype=float)
    integrality = np.zeros(n_total)
    integrality[:n] = 1
    result = milp(
        cost,
        constraints=rows.constraint(n_total),
        integrality=integrality,
        bounds=Bounds(lower, upper),
        options={"time_limit": time_limit, "mip_rel_gap": 0.0, "disp": False},
    )
    if result.x is None:
        return _checked(problem, solve_greedy(problem), False)
    assignments = dict(finished)
    for col, (robot, ui) in enumerate(columns):
        if result.x[col] > 0.5:
            for leaf in units[ui].leaves:
                assignments[leaf] = robot
    return _checked(problem, assignments, bool(result.status == 0))


def _checked(problem: Problem, assignments: dict[str, str], optimal: bool) -> Solution:
    """The answer if the chain's rules accept it, else the greedy one (numerical trouble
    must never yield an invalid allocation)."""
    try:
        return Solution(dict(sorted(assignments.items())), problem.value(assignments), optimal)
    except InvalidTransaction:
        greedy = solve_greedy(problem)
        return Solution(greedy, problem.value(greedy), False)
