"""The optimum of SPEC §4 as a mixed-integer linear programme, solved by HiGHS (highspy).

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

HiGHS runs with a time limit; if it stops early its best incumbent is used, and if it has
none the sequential greedy answer is. highspy (and numpy under it, some 20 MB) is imported
at the first solve, not with this module: most daemons never solve (``alloc.propose``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from alloc.greedy import solve_greedy
from alloc.problem import Problem
from chain.exceptions import InvalidTransaction


@dataclass(frozen=True, slots=True)
class Solution:
    assignments: dict[str, str]
    value_milli: int
    optimal: bool


class _Rows:
    """Sparse constraint rows (compressed by row), built one at a time."""

    def __init__(self) -> None:
        self.starts: list[int] = []
        self.cols: list[int] = []
        self.vals: list[float] = []
        self.lo: list[float] = []
        self.hi: list[float] = []

    def add(self, terms: list[tuple[int, float]], lo: float, hi: float) -> None:
        self.starts.append(len(self.cols))
        for col, val in terms:
            self.cols.append(col)
            self.vals.append(val)
        self.lo.append(lo)
        self.hi.append(hi)

    def add_ones(
        self, cols: list[int], lo: float, hi: float, last: tuple[int, float] | None = None
    ) -> None:
        """``add`` of a row whose terms are ``cols`` at 1 (and then ``last``): the same
        row, without a term at a time (the master's rows: hundreds of bids at every
        block)."""
        self.starts.append(len(self.cols))
        self.cols.extend(cols)
        self.vals.extend([1.0] * len(cols))
        if last is not None:
            self.cols.append(last[0])
            self.vals.append(last[1])
        self.lo.append(lo)
        self.hi.append(hi)


def load_solver() -> None:
    """Import HiGHS ahead of the first solve (a robot that will solve, while the others
    declare: tenths of a second on a loaded machine)."""
    import highspy  # noqa: F401  (its import is the point)


def _highs(
    cost: list[float],
    lower: list[float],
    upper: list[float],
    n_int: int,
    rows: _Rows,
    time_limit: float,
    options: dict[str, Any] | None = None,
) -> Any:
    """A HiGHS instance holding ``maximise cost · x`` (the first ``n_int`` variables
    integer), solved (with these HiGHS ``options`` besides ours)."""
    import highspy

    lp = highspy.HighsLp()
    lp.num_col_ = len(cost)
    lp.num_row_ = len(rows.lo)
    lp.sense_ = highspy.ObjSense.kMaximize
    lp.col_cost_ = cost
    lp.col_lower_ = lower
    lp.col_upper_ = upper
    lp.row_lower_ = rows.lo  # math.inf is HiGHS's infinity
    lp.row_upper_ = rows.hi
    if n_int:
        kinds = highspy.HighsVarType
        lp.integrality_ = [kinds.kInteger] * n_int + [kinds.kContinuous] * (len(cost) - n_int)
    lp.a_matrix_.format_ = highspy.MatrixFormat.kRowwise
    lp.a_matrix_.num_col_ = len(cost)
    lp.a_matrix_.num_row_ = len(rows.lo)
    lp.a_matrix_.start_ = [*rows.starts, len(rows.cols)]
    lp.a_matrix_.index_ = rows.cols
    lp.a_matrix_.value_ = rows.vals
    h = highspy.Highs()  # type: ignore[no-untyped-call]
    settings: dict[str, Any] = {
        "output_flag": False, "time_limit": time_limit, "mip_rel_gap": 0.0, "threads": 1,
        **(options or {}),
    }  # fmt: skip
    for key, value in settings.items():
        h.setOptionValue(key, value)
    h.passModel(lp)
    h.run()
    return h


def _milp(
    cost: list[float],
    lower: list[float],
    upper: list[float],
    n_int: int,
    rows: _Rows,
    time_limit: float,
) -> tuple[list[float] | None, bool]:
    """Maximise ``cost · x`` (the first ``n_int`` variables integer): HiGHS's best solution,
    if it has one, and whether it is proven optimal."""
    import highspy

    h = _highs(cost, lower, upper, n_int, rows, time_limit)
    if h.getInfo().primal_solution_status != highspy.SolutionStatus.kSolutionStatusFeasible:
        return None, False  # not even a feasible point
    optimal = h.getModelStatus() == highspy.HighsModelStatus.kOptimal
    return list(h.getSolution().col_value), optimal


def _lp(
    cost: list[float],
    lower: list[float],
    upper: list[float],
    rows: _Rows,
    time_limit: float,
    *,
    interior: bool = False,
) -> tuple[list[float], float, list[float]] | None:
    """Maximise ``cost · x`` over the reals: the rows' dual values (how much the objective
    gains per unit of each row's bound), the optimum and the columns' values; None if
    HiGHS proves none. ``interior``: by the interior point method without crossover,
    whose duals lie inside the optimal face rather than at a vertex of it (prices that
    guide column generation in fewer rounds); the simplex method if that does not end
    optimal."""
    import highspy

    optimal = highspy.HighsModelStatus.kOptimal
    h = None
    if interior:
        h = _highs(
            cost, lower, upper, 0, rows, time_limit, {"solver": "ipm", "run_crossover": "off"}
        )
    if h is None or h.getModelStatus() != optimal:
        h = _highs(cost, lower, upper, 0, rows, time_limit)
    if h.getModelStatus() != optimal:
        return None
    solution = h.getSolution()
    objective = float(h.getInfo().objective_function_value)
    return list(solution.row_dual), objective, list(solution.col_value)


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
            rows.add([(col, 1.0), (group_col[(robot, cn, child)], -1.0)], -math.inf, 0.0)
    for gcols in per_cn.values():
        rows.add([(g, 1.0) for g in gcols], -math.inf, 1.0)

    lower = [0.0] * n_total
    upper = [1.0] * n_total
    pinned = problem.fixed.pinned
    for col, (robot, ui) in enumerate(columns):
        if any(pinned.get(leaf) == robot for leaf in units[ui].leaves):
            lower[col] = 1.0  # assigned work stays
    cost = [float(v) for v in values] + [0.0] * (n_total - len(columns))
    x, optimal = _milp(cost, lower, upper, n, rows, time_limit)
    if x is None:
        return _checked(problem, solve_greedy(problem), False)
    assignments = dict(finished)
    for col, (robot, ui) in enumerate(columns):
        if x[col] > 0.5:
            for leaf in units[ui].leaves:
                assignments[leaf] = robot
    return _checked(problem, assignments, optimal)


def _checked(problem: Problem, assignments: dict[str, str], optimal: bool) -> Solution:
    """The answer if the chain's rules accept it, else the greedy one (numerical trouble
    must never yield an invalid allocation), valued at 0 if that is refused too (worth
    more than a block may hold: a proposer values an answer again before it proposes)."""
    try:
        return Solution(dict(sorted(assignments.items())), problem.value(assignments), optimal)
    except InvalidTransaction:
        greedy = solve_greedy(problem)
        try:
            return Solution(greedy, problem.value(greedy), False)
        except InvalidTransaction:  # (worth more than the chain holds: it is not proposed)
            return Solution(greedy, 0, False)
