"""The MILP optimum against brute force, and the greedy baseline against both."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from alloc.greedy import solve_greedy
from alloc.optimum import solve_optimum
from alloc.problem import Problem
from alloc.simulation import setup_chain
from flotilla.cli import main as flotilla_main
from flotilla.cluster import EXAMPLES
from flotilla.instances import load_instance
from tests.strategies import brute_force, enumerable, problems


@settings(max_examples=80, deadline=None)
@given(problems())
def test_the_milp_finds_the_brute_force_optimum(instance: tuple) -> None:
    tasks, declarations = instance
    problem = Problem(tasks, declarations)
    assume(enumerable(problem))
    solution = solve_optimum(problem)
    assert solution.optimal
    assert solution.value_milli == problem.value(solution.assignments)  # valid by the chain's rules
    assert solution.value_milli == brute_force(problem)
    greedy = solve_greedy(problem)
    assert problem.value(greedy) <= solution.value_milli


def test_optimum_cli_prints_the_simulate_shape(capsys: pytest.CaptureFixture[str]) -> None:
    assert flotilla_main(["optimum", str(EXAMPLES / "instance.json")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) >= {"assignments", "value", "rounds", "transactions", "status"}
    assert out["status"] == "optimal"
    assert out["assignments"]["t4.1"] != out["assignments"]["t4.2"]  # CN
    assert out["assignments"]["t5.1"] == out["assignments"]["t5.2"]  # DS


@pytest.mark.parametrize(
    ("content", "needle"),
    [
        ("{not json", "not JSON"),
        ('{"robots": [{"name": "bad name"}]}', "robots.0.name"),
        ('{"robots": [{"name": "A"}, {"name": "A"}]}', "unique"),
        (
            '{"roles": {"m": ["fly"]}, "tasks": [{"id": "t1", "region": "nowhere", "role": "m"}], "robots": []}',
            "unknown region",
        ),
        ('{"tasks": [{"id": "t1", "type": "CN", "subtasks": []}]}', "needs subtasks"),
    ],
)
def test_bad_instance_files_exit_2(
    tmp_path: Path, content: str, needle: str, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "bad.json"
    path.write_text(content)
    for command in ("optimum", "simulate"):
        assert flotilla_main([command, str(path)]) == 2
        assert needle in capsys.readouterr().err


def example_problem() -> Problem:
    mission, robots = load_instance(EXAMPLES / "instance.json")
    state = setup_chain(mission, robots, "propose").state
    return Problem.from_profiles(state, {r.name: r for r in robots})


def test_the_example_optimum_is_the_brute_force_one(capsys: pytest.CaptureFixture[str]) -> None:
    best = brute_force(example_problem())
    assert best > 0
    assert flotilla_main(["optimum", str(EXAMPLES / "instance.json")]) == 0
    assert round(json.loads(capsys.readouterr().out)["value"] * 1000) == best


@pytest.mark.parametrize("strategy", ["propose", "market", "bundles"])
def test_simulate_cli_prints_the_contract_shape(
    strategy: str, capsys: pytest.CaptureFixture[str]
) -> None:
    """Both strategies end on an allocation valid by the chain's rules, worth what the
    command says; ``propose`` on the optimum, found here by enumeration."""
    assert flotilla_main(["simulate", str(EXAMPLES / "instance.json"), "--strategy", strategy]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["status"] == "final"
    assert isinstance(out["rounds"], int) and out["rounds"] >= 1
    assert out["transactions"] > 0
    problem = example_problem()
    value = problem.value(out["assignments"])  # raises unless valid
    assert round(out["value"] * 1000) == value
    best = brute_force(problem)
    if strategy == "propose":
        assert value == best
    else:  # the market is not optimal (issue 11), but it allocates
        assert 0 < value <= best
        assert len(out["assignments"]) >= 3


@settings(max_examples=100, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.lists(st.integers(min_value=0, max_value=50), max_size=6),
            st.none() | st.tuples(st.integers(min_value=0, max_value=50), st.just(-1.0)),
        ),
        max_size=6,
    )
)
def test_a_row_of_ones_is_the_row_of_its_terms(rows: list) -> None:
    # _Rows.add_ones writes the rows the master's cover rows wrote term by term.
    from alloc.optimum import _Rows

    by_terms, by_ones = _Rows(), _Rows()
    for cols, last in rows:
        by_terms.add([(c, 1.0) for c in cols] + ([last] if last else []), 0.0, 1.0)
        by_ones.add_ones(cols, 0.0, 1.0, last)
    for name in ("starts", "cols", "vals", "lo", "hi"):
        assert getattr(by_terms, name) == getattr(by_ones, name)
