"""Price-guided bundle bids (``alloc.bundles``): every allocation is valid by the chain's
rules and never above the optimum; robots' bids are honest, feasible for them and carry
nothing but a bundle and its value; where a greedy or CBBA stops short, it reaches the
optimum; on generated missions with scarce robots it comes close to the MILP."""

from __future__ import annotations

import dataclasses

from hypothesis import given, settings

from alloc.bundles import Bid, auction
from alloc.optimum import solve_optimum
from alloc.problem import Problem
from alloc.simulation import setup_chain
from bench.generators import GENERATORS
from chain.model import Declaration, TaskNode
from chain.structure import Fixed
from flotilla.instances import parse_instance
from tests.strategies import brute_force, enumerable, problems, swap_problem


def test_it_finds_the_swap_that_a_greedy_misses() -> None:
    problem = swap_problem()
    outcome = auction(problem)
    assert outcome.assignments == {"a": "R2", "b": "R1"}  # 17, where the greedy gets 11
    assert outcome.value_milli == 17_000


def test_a_coalition_task_needs_two_robots_and_gets_them() -> None:
    """A CN task worth more than the two robots' own atomic tasks together: each gives
    its own up and they play the CN task's two children between them."""
    cn = TaskNode("c", "c", "CN", subtasks=(TaskNode("c.1", "x", "AT"), TaskNode("c.2", "y", "AT")))
    tasks = {"c": cn, "a": TaskNode("a", "a", "AT"), "b": TaskNode("b", "b", "AT")}
    problem = Problem(
        tasks,
        {
            "R1": Declaration(1, {"c.1": 5_000, "c.2": 5_000, "a": 4_000}),
            "R2": Declaration(1, {"c.1": 5_000, "c.2": 5_000, "b": 4_000}),
        },
    )
    outcome = auction(problem)
    assert outcome.value_milli == 10_000 == solve_optimum(problem).value_milli
    assert {outcome.assignments["c.1"], outcome.assignments["c.2"]} == {"R1", "R2"}


def test_assigned_work_stays_with_its_robot() -> None:
    problem = swap_problem(Fixed(pinned={"b": "R2"}))
    outcome = auction(problem)
    assert outcome.assignments == {"a": "R1", "b": "R2"}
    assert outcome.value_milli == problem.value(outcome.assignments)


@settings(max_examples=60, deadline=None)
@given(problems())
def test_every_allocation_is_valid_and_never_above_the_optimum(instance: tuple) -> None:
    tasks, declarations = instance
    problem = Problem(tasks, declarations)
    outcome = auction(problem)
    assert outcome.value_milli == problem.value(outcome.assignments)  # valid by the rules
    assert auction(problem).bids == outcome.bids  # deterministic
    if enumerable(problem):
        assert outcome.value_milli <= brute_force(problem)


@settings(max_examples=40, deadline=None)
@given(problems())
def test_bids_are_honest_feasible_and_carry_only_a_bundle_and_its_value(
    instance: tuple,
) -> None:
    tasks, declarations = instance
    problem = Problem(tasks, declarations)
    units = {u.id: u for u in problem.units}
    assert [f.name for f in dataclasses.fields(Bid)] == ["robot", "units", "value_milli"]
    for bid in auction(problem).bids:
        own = declarations[bid.robot]
        bundle = [units[u] for u in bid.units]
        assert bid.value_milli == sum(problem.unit_value(bid.robot, u) or 0 for u in bundle)
        assert sum(problem.open_size(u) for u in bundle) <= own.max_tasks
        cn_children: dict[str, str] = {}
        for unit in bundle:
            for cn, child in unit.groups:
                assert cn_children.setdefault(cn, child) == child


def test_on_generated_missions_with_few_robots_it_comes_close_to_the_optimum() -> None:
    """Five robots for 24 tasks, where the greedy gets 87 % and CBBA half (the benchmark
    measures many more instances; this is a generous floor)."""
    for generate in GENERATORS.values():
        for seed in range(2):
            mission, robots = parse_instance(generate(24, 5, seed))
            state = setup_chain(mission, robots, "propose").state
            problem = Problem.from_profiles(state, {r.name: r for r in robots})
            best = solve_optimum(problem).value_milli
            assert auction(problem).value_milli >= 0.95 * best
