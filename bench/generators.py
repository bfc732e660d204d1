"""Random allocation instances for the quality benchmark, each from a seed.

``reference`` follows the manner of the paper's reference [1]: integer payoffs 1 to 6 per
robot and subtask, capacity 6, four roles over four capabilities, tasks of every
structure (AT, DS, CN, CM). ``spatial`` derives utilities from positions instead: regions
and robots on a 100 × 100 map, utility = reward − cost × distance, so far tasks are worth
less and some are worth nothing to some robots.
"""

from __future__ import annotations

import random
from typing import Any

CAPABILITIES = ["c0", "c1", "c2", "c3"]
ROLES = {f"role{i}": [CAPABILITIES[i], CAPABILITIES[(i + 1) % 4]] for i in range(4)}


def _tree(rng: random.Random, tid: str, leaf: Any) -> dict[str, Any]:
    ttype = rng.choice(["AT", "DS", "CN", "CM"])
    if ttype == "AT":
        return leaf(tid)
    n = rng.randint(2, 3)
    subtasks = []
    for i in range(n):
        child = f"{tid}.{i + 1}"
        if ttype != "DS" and rng.random() < 0.15:  # now and then a nested DS
            subtasks.append({"id": child, "name": "part", "type": "DS",
                             "subtasks": [leaf(f"{child}.1"), leaf(f"{child}.2")]})  # fmt: skip
        else:
            subtasks.append(leaf(child))
    return {"id": tid, "name": "job", "type": ttype, "subtasks": subtasks}


def _leaves(task: dict[str, Any]) -> list[dict[str, Any]]:
    if task["type"] == "AT":
        return [task]
    return [leaf for sub in task["subtasks"] for leaf in _leaves(sub)]


def _capabilities(rng: random.Random) -> list[str]:
    return sorted(rng.sample(CAPABILITIES, rng.randint(2, 4)))


def reference(n_tasks: int, n_robots: int, seed: int) -> dict[str, Any]:
    rng = random.Random(f"reference/{n_tasks}/{n_robots}/{seed}")

    def leaf(tid: str) -> dict[str, Any]:
        return {"id": tid, "name": "job", "type": "AT", "region": "base",
                "role": rng.choice(sorted(ROLES)), "reward": 0}  # fmt: skip

    tasks = [_tree(rng, f"t{i}", leaf) for i in range(n_tasks)]
    leaves = [leaf["id"] for task in tasks for leaf in _leaves(task)]
    robots = [
        {
            "name": f"R{r:03d}",
            "capabilities": _capabilities(rng),
            "max_tasks": 6,
            "utilities": {leaf: rng.randint(1, 6) for leaf in leaves},
        }
        for r in range(n_robots)
    ]
    return {"regions": {"base": [0, 0]}, "roles": ROLES, "tasks": tasks, "robots": robots}


def spatial(n_tasks: int, n_robots: int, seed: int) -> dict[str, Any]:
    rng = random.Random(f"spatial/{n_tasks}/{n_robots}/{seed}")
    regions = {f"z{i}": [rng.randint(0, 100), rng.randint(0, 100)] for i in range(8)}

    def leaf(tid: str) -> dict[str, Any]:
        return {"id": tid, "name": "job", "type": "AT", "region": rng.choice(sorted(regions)),
                "role": rng.choice(sorted(ROLES)), "reward": rng.randint(20, 60)}  # fmt: skip

    tasks = [_tree(rng, f"t{i}", leaf) for i in range(n_tasks)]
    robots = [
        {
            "name": f"R{r:03d}",
            "capabilities": _capabilities(rng),
            "max_tasks": rng.randint(3, 6),
            "position": [rng.uniform(0, 100), rng.uniform(0, 100)],
            "cost_per_unit": 0.5,
        }
        for r in range(n_robots)
    ]
    return {"regions": regions, "roles": ROLES, "tasks": tasks, "robots": robots}


def atomic(generate: Any) -> Any:
    """The same instances with every task's leaves as tasks of their own (no DS, CN or CM:
    the assignment problem with capacities, where CBBA and a sequential greedy agree)."""

    def flat(n_tasks: int, n_robots: int, seed: int) -> dict[str, Any]:
        data = generate(n_tasks, n_robots, seed)
        data["tasks"] = [leaf for task in data["tasks"] for leaf in _leaves(task)]
        return data

    return flat


GENERATORS = {"reference": reference, "spatial": spatial}
ATOMIC = {f"{name}-atomic": atomic(generate) for name, generate in GENERATORS.items()}
