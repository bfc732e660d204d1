"""Hypothesis strategies for random missions and robots, and the optimum by enumeration."""

from __future__ import annotations

import itertools
import random
from collections.abc import Callable
from typing import Any

from hypothesis import strategies as st

from alloc.problem import Problem
from alloc.utility import RobotProfile
from chain.exceptions import InvalidTransaction
from chain.model import Declaration, TaskNode
from chain.payloads import parse_task
from chain.structure import Fixed

ROLES = {"mapper": ["fly", "camera"], "collector": ["sail", "waterCollector"]}


@st.composite
def task_trees(draw: st.DrawFn, prefix: str, depth: int = 0, parent: str = "") -> dict[str, Any]:
    """A random task tree in payload form (ids ``prefix``, ``prefix.1``, ...)."""
    leaf = {"id": prefix, "name": "job", "type": "AT", "region": "regionA",
            "role": draw(st.sampled_from(sorted(ROLES))), "reward_milli": draw(st.integers(0, 9)) * 1000}  # fmt: skip
    if depth >= 2:
        return leaf
    kinds = ["AT", "DS", "CN", "CM"] if parent != "DS" else ["AT", "DS"]
    ttype = draw(st.sampled_from(kinds))
    if ttype == "AT":
        return leaf
    n = draw(st.integers(1, 3))
    children = [draw(task_trees(f"{prefix}.{i + 1}", depth + 1, ttype)) for i in range(n)]
    return {"id": prefix, "name": "job", "type": ttype, "subtasks": children}


@st.composite
def problems(
    draw: st.DrawFn, max_roots: int = 3, max_robots: int = 3
) -> tuple[dict[str, TaskNode], dict[str, Declaration]]:
    roots = [draw(task_trees(f"t{i}")) for i in range(draw(st.integers(1, max_roots)))]
    tasks = {r["id"]: parse_task(r) for r in roots}
    leaves = [leaf.id for t in tasks.values() for leaf in t.leaves()]
    declarations = {}
    for r in range(draw(st.integers(1, max_robots))):
        playable = draw(st.lists(st.sampled_from(leaves), unique=True)) if leaves else []
        utilities = {leaf: draw(st.integers(-3, 6)) * 1000 for leaf in playable}
        declarations[f"R{r}"] = Declaration(draw(st.integers(0, 4)), utilities)
    return tasks, declarations


def enumerable(problem: Problem, limit: int = 50_000) -> bool:
    """Small enough for ``brute_force``."""
    return (len(problem.declarations) + 1) ** len(problem.units) <= limit


def brute_force(problem: Problem) -> int:
    """The best value of any valid allocation, by trying every robot (or none) for every
    unit: independent of the solvers it checks."""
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


def swap_problem(fixed: Fixed | None = None) -> Problem:
    """Two atomic tasks and two robots of capacity 1: R1 is the best at both, yet the
    optimum (17) gives it b and R2 a, where taking the best pair first gives 11."""
    tasks = {t: TaskNode(t, t, "AT") for t in ("a", "b")}
    declarations = {
        "R1": Declaration(1, {"a": 10_000, "b": 9_000}),
        "R2": Declaration(1, {"a": 8_000, "b": 1_000}),
    }
    return Problem(tasks, declarations, fixed if fixed is not None else Fixed())


@st.composite
def instances(draw: st.DrawFn) -> tuple[dict, list[RobotProfile]]:
    """A mission of 1 to 4 random task trees in one region, and 1 to 4 robots with random
    capabilities, capacities (0 to 3) and utilities (-2 to 6)."""
    tasks = [draw(task_trees(f"t{i}")) for i in range(draw(st.integers(1, 4)))]

    def plain(node: dict) -> dict:
        if node["type"] == "AT":
            return {
                "id": node["id"],
                "name": "job",
                "region": "regionA",
                "role": node["role"],
                "reward": 0,
            }
        return {
            "id": node["id"],
            "name": "job",
            "type": node["type"],
            "subtasks": [plain(c) for c in node["subtasks"]],
        }

    mission = {"regions": {"regionA": [0, 0]}, "roles": ROLES, "tasks": [plain(t) for t in tasks]}
    leaves = []

    def collect(node: dict) -> None:
        if node["type"] == "AT":
            leaves.append(node["id"])
        for c in node.get("subtasks", []):
            collect(c)

    for t in tasks:
        collect(t)
    robots = []
    for r in range(draw(st.integers(1, 4))):
        caps = draw(
            st.sampled_from(
                [ROLES["mapper"], ROLES["collector"], ROLES["mapper"] + ROLES["collector"]]
            )
        )
        utilities = {leaf: draw(st.integers(-2, 6)) for leaf in leaves}
        robots.append(
            RobotProfile(f"R{r}", frozenset(caps), draw(st.integers(0, 3)), utilities=utilities)
        )
    return mission, robots


def shuffled_split(rng: random.Random) -> Callable[[list[list[Any]]], list[list[Any]]]:
    """A simulator ``reorder``: a round's batches of transactions shuffled and split in two
    blocks at a random point (the order a network and a proposer may give them)."""

    def reorder(batches: list[list[Any]]) -> list[list[Any]]:
        rng.shuffle(batches)
        cut = rng.randint(1, len(batches))
        return [[t for b in batches[:cut] for t in b], [t for b in batches[cut:] for t in b]]

    return reorder
