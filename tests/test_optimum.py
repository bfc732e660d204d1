"""The MILP optimum against brute force, and the greedy baseline against both."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import pytest
from hypothesis import given, settings

from alloc.greedy import solve_greedy
from alloc.optimum import solve_optimum
from alloc.problem import Problem
from chain.exceptions import InvalidTransaction
from flotilla.cli import main as flotilla_main
from flotilla.cluster import EXAMPLES
from tests.strategies import problems


def brute_force(problem: Problem) -> int:
    units, robots = problem.units, [None, *sorted(problem.declarations)]
    best = 0
    for choice in itertools.product(robots, repeat=len(units)):
        assignments = {
            leaf: robot
            for unit, robot in zip(units, choice, strict=True)
            if robot
            for leaf in unit.leaves
        }
        try:
            best = max(best, problem.value(assignments))
        except InvalidTransaction:
            continue
    return best


@settings(max_examples=80, deadline=None)
@given(problems())
def test_the_milp_finds_the_brute_force_optimum(instance: tuple) -> None:
    tasks, declarations = instance
    problem = Problem(tasks, declarations)
    if (len(problem.declarations) + 1) ** len(problem.units) > 50_000:
        return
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


@pytest.mark.parametrize("strategy", ["propose", "market"])
def test_simulate_cli_prints_the_contract_shape(
    strategy: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert flotilla_main(["simulate", str(EXAMPLES / "instance.json"), "--strategy", strategy]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["status"] == "final"
    assert isinstance(out["rounds"], int)
    assert out["transactions"] > 0
    assert set(out["assignments"]) <= {"t1", "t2", "t3", "t4.1", "t4.2", "t5.1", "t5.2"}
    assert flotilla_main(["optimum", str(EXAMPLES / "instance.json")]) == 0
    optimum = json.loads(capsys.readouterr().out)
    assert out["value"] <= optimum["value"]
    if strategy == "propose":
        assert out["value"] == optimum["value"]
