"""A mission (SPEC §3) as JSON, turned into the transactions that post it.

    {"regions": {"regionA": [0, 0]},
     "roles": {"mapper": ["fly", "camera"]},
     "tasks": [{"id": "t1", "name": "collectWater", "type": "AT", "region": "regionA",
                "role": "collector", "reward": 10},
               {"id": "t4", "type": "CN", "subtasks": [...]}]}

Regions come first, then roles, then tasks. Numbers become thousandths. Anything
malformed is an ``InvalidTransaction`` naming the task; the chain rules then check ids,
roles and regions against the chain (``chain.rules.validate_task_refs``).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from chain.encoding import to_milli
from chain.exceptions import EncodingError, InvalidTransaction

TASK_FIELDS = {"id", "name", "type", "region", "role", "reward", "subtasks"}


def task_payload(task: Any, depth: int = 0) -> dict[str, Any]:
    """The chain's form of one task tree (``reward`` becomes ``reward_milli``)."""
    if not isinstance(task, Mapping):
        raise InvalidTransaction("a task must be an object")
    tid = task.get("id")
    extra = set(task) - TASK_FIELDS
    if extra:
        raise InvalidTransaction(f"task {tid}: unknown field(s) {sorted(extra)}")
    if depth > 16:
        raise InvalidTransaction(f"task {tid}: nested deeper than 16 levels")
    ttype = task.get("type", "AT")
    name = task.get("name", tid)
    if ttype == "AT":
        if task.get("region") is None or task.get("role") is None:
            raise InvalidTransaction(f"task {tid}: an AT task needs a region and a role")
        if task.get("subtasks"):
            raise InvalidTransaction(f"task {tid}: an AT task has no subtasks")
        try:
            reward = to_milli(task.get("reward", 0))
        except EncodingError as exc:
            raise InvalidTransaction(f"task {tid}: reward: {exc}") from exc
        return {
            "id": tid,
            "name": name,
            "type": "AT",
            "region": task["region"],
            "role": task["role"],
            "reward_milli": reward,
        }
    if ttype not in ("DS", "CN", "CM"):
        raise InvalidTransaction(f"task {tid}: type {ttype!r} is not AT, DS, CN or CM")
    subtasks = task.get("subtasks")
    if not isinstance(subtasks, list) or not subtasks:
        raise InvalidTransaction(f"task {tid}: a {ttype} task needs subtasks")
    if task.get("region") is not None or task.get("role") is not None:
        raise InvalidTransaction(f"task {tid}: region and role belong on its AT subtasks")
    return {
        "id": tid,
        "name": name,
        "type": ttype,
        "subtasks": [task_payload(s, depth + 1) for s in subtasks],
    }


def mission_payloads(mission: Mapping[str, Any]) -> list[dict[str, Any]]:
    extra = set(mission) - {"regions", "roles", "tasks"}
    if extra:
        raise InvalidTransaction(f"unknown mission field(s) {sorted(extra)}")
    payloads: list[dict[str, Any]] = []
    regions = mission.get("regions", {})
    roles = mission.get("roles", {})
    tasks = mission.get("tasks", [])
    if not isinstance(regions, Mapping) or not isinstance(roles, Mapping):
        raise InvalidTransaction("regions and roles are objects")
    if not isinstance(tasks, list):
        raise InvalidTransaction("tasks is a list")
    for name, position in regions.items():
        if not isinstance(position, list | tuple) or len(position) != 2:
            raise InvalidTransaction(f"region {name}: position must be [x, y]")
        try:
            milli = [to_milli(c) for c in position]
        except EncodingError as exc:
            raise InvalidTransaction(f"region {name}: {exc}") from exc
        payloads.append({"kind": "region", "name": name, "position_milli": milli})
    for name, caps in roles.items():
        payloads.append({"kind": "role", "name": name, "capabilities": list(caps)})
    payloads.extend({"kind": "task", "task": task_payload(t)} for t in tasks)
    return payloads
