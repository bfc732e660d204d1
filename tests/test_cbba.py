"""The CBBA baseline (``alloc.cbba``): every allocation it makes is valid by the chain's
rules; on atomic tasks with distinct values it ends where a sequential greedy does (the
result of Choi, Brunet and How for scores that add up), which is short of the optimum."""

from __future__ import annotations

import random

from hypothesis import given, settings
from hypothesis import strategies as st

from alloc.cbba import solve_cbba
from alloc.greedy import solve_greedy
from alloc.optimum import solve_optimum
from alloc.problem import Problem
from chain.model import Declaration, TaskNode
from tests.strategies import brute_force, enumerable, problems, swap_problem


def atomic_problem(n_tasks: int, n_robots: int, seed: int) -> Problem:
    """Atomic tasks, every robot able to play every one, each value different."""
    rng = random.Random(seed)
    tasks = {f"t{i}": TaskNode(f"t{i}", "job", "AT") for i in range(n_tasks)}
    values = rng.sample(range(1, 100_000), n_tasks * n_robots)
    declarations = {
        f"R{r}": Declaration(
            rng.randint(1, 3),
            {f"t{i}": values[r * n_tasks + i] for i in range(n_tasks)},
        )
        for r in range(n_robots)
    }
    return Problem(tasks, declarations)


def test_it_takes_the_best_pair_first_where_the_optimum_swaps() -> None:
    problem = swap_problem()
    assert solve_cbba(problem) == {"a": "R1", "b": "R2"}  # 11, as the greedy

    assert solve_optimum(problem).assignments == {"a": "R2", "b": "R1"}  # 17


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 12), st.integers(1, 6), st.integers(0, 10_000))
def test_on_atomic_tasks_it_ends_where_the_sequential_greedy_does(
    n_tasks: int, n_robots: int, seed: int
) -> None:
    problem = atomic_problem(n_tasks, n_robots, seed)
    found = solve_cbba(problem)
    assert found == solve_greedy(problem)
    assert problem.value(found) <= solve_optimum(problem).value_milli


@settings(max_examples=80, deadline=None)
@given(problems())
def test_every_allocation_is_valid_complete_roots_only_and_never_above_the_optimum(
    instance: tuple,
) -> None:
    tasks, declarations = instance
    problem = Problem(tasks, declarations)
    found = solve_cbba(problem)
    value = problem.value(found)  # raises when the chain's rules would refuse it
    assert solve_cbba(problem) == found  # deterministic
    if enumerable(problem):
        assert value <= brute_force(problem)
