"""Instance files for ``flotilla simulate`` and ``flotilla optimum``.

    {"regions": {...}, "roles": {...}, "tasks": [...],          (a mission, SPEC §3)
     "robots": [{"name": "UAV1", "capabilities": ["fly", "camera"], "max_tasks": 2,
                 "position": [0, 5], "cost_per_unit": 1.0, "utilities": {"t2": 5}}]}

Robots are described as in a robotd config (SPEC §2). A bad file raises ``InstanceError``
with the reason.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from alloc.greedy import solve_greedy
from alloc.optimum import solve_optimum
from alloc.problem import Problem
from alloc.simulation import MemoSolver, setup_chain, simulate, true_value
from alloc.utility import RobotProfile
from chain.exceptions import ChainError
from flotilla.config import NAME_PATTERN


class InstanceError(Exception):
    pass


class RobotIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = Field(pattern=NAME_PATTERN)
    capabilities: list[str] = Field(default_factory=list)
    max_tasks: int = Field(default=1, ge=0, le=10_000)
    position: tuple[float, float] = (0.0, 0.0)
    cost_per_unit: float = Field(default=1.0, ge=0)
    utilities: dict[str, float] = Field(default_factory=dict)

    def profile(self) -> RobotProfile:
        return RobotProfile(
            self.name,
            frozenset(self.capabilities),
            self.max_tasks,
            self.position,
            self.cost_per_unit,
            dict(self.utilities),
        )


def load_instance(path: Path) -> tuple[dict[str, Any], list[RobotProfile]]:
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError as exc:
        raise InstanceError(f"{path} not found") from exc
    except json.JSONDecodeError as exc:
        raise InstanceError(f"{path} is not JSON: {exc}") from exc
    return parse_instance(data)


def parse_instance(data: Any) -> tuple[dict[str, Any], list[RobotProfile]]:
    if not isinstance(data, dict):
        raise InstanceError("an instance is a JSON object with regions, roles, tasks, robots")
    robots_raw = data.get("robots", [])
    if not isinstance(robots_raw, list):
        raise InstanceError("robots must be a list")
    robots = []
    for i, raw in enumerate(robots_raw):
        try:
            robots.append(RobotIn.model_validate(raw).profile())
        except ValidationError as exc:
            problems = "; ".join(
                f"robots.{i}.{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors()
            )
            raise InstanceError(problems) from exc
    names = [r.name for r in robots]
    if len(set(names)) != len(names):
        raise InstanceError("robot names must be unique")
    if "org" in names:
        raise InstanceError("'org' is the organisation's name in a simulation; rename the robot")
    mission = {k: v for k, v in data.items() if k != "robots"}
    return mission, robots


def run_simulation(path: Path, strategy: str) -> dict[str, Any]:
    mission, robots = load_instance(path)
    start = time.perf_counter()
    try:
        result = simulate(mission, robots, strategy, solver=MemoSolver())
    except (ChainError, ValueError) as exc:
        raise InstanceError(str(exc)) from exc
    out = result.to_json()
    out["seconds"] = round(time.perf_counter() - start, 4)
    return out


def run_optimum(path: Path, *, greedy: bool = False, time_limit: float = 60.0) -> dict[str, Any]:
    mission, robots = load_instance(path)
    start = time.perf_counter()
    try:
        state = setup_chain(mission, robots, "propose").state
    except (ChainError, ValueError) as exc:
        raise InstanceError(str(exc)) from exc
    problem = Problem.from_profiles(state, {r.name: r for r in robots})
    if greedy:
        assignments, status = solve_greedy(problem), "greedy"
    else:
        solution = solve_optimum(problem, time_limit=time_limit)
        assignments, status = solution.assignments, "optimal" if solution.optimal else "feasible"
    value = true_value(state, {r.name: r for r in robots}, assignments)
    return {
        "assignments": assignments,
        "value": value / 1000,
        "rounds": 0,
        "transactions": 0,
        "status": status,
        "seconds": round(time.perf_counter() - start, 4),
    }
