"""orgd's app: the common controller API plus the mission routes.

A mission (SPEC §3) arrives as JSON (regions, roles, tasks) or as the paper's terms and
becomes one batch of transactions: regions, then roles, then tasks. The batch is checked
whole against the chain rules before anything is signed, so a bad mission is a 422 with
the reason and nothing reaches the chain. Regions and roles already on the chain with the
same definition are skipped, so posting a mission twice is harmless.
"""

from __future__ import annotations

from typing import Any, Literal

from fastapi import APIRouter, FastAPI
from pydantic import Field

from chain.encoding import to_milli
from chain.exceptions import InvalidTransaction
from chain.model import KIND_ORGANISATION
from chain.node import Node
from chain.terms import parse_term
from flotilla.api import Auth, NodeDep, Strict
from flotilla.config import OrgConfig
from flotilla.daemon import create_app

MAX_MISSION_ITEMS = 1000


class TaskIn(Strict):
    id: str
    name: str
    type: Literal["AT", "DS", "CN", "CM"] = "AT"
    region: str | None = None
    role: str | None = None
    reward: float = 0
    subtasks: list[TaskIn] | None = None


class MissionIn(Strict):
    regions: dict[str, tuple[float, float]] = Field(default_factory=dict)
    roles: dict[str, list[str]] = Field(default_factory=dict)
    tasks: list[TaskIn] = Field(default_factory=list)
    terms: list[str] = Field(default_factory=list)


class RolesIn(Strict):
    roles: dict[str, list[str]]


class TasksIn(Strict):
    tasks: list[TaskIn]


def task_payload(task: TaskIn) -> dict[str, Any]:
    if task.type == "AT":
        if task.region is None or task.role is None:
            raise InvalidTransaction(f"task {task.id}: an AT task needs a region and a role")
        if task.subtasks:
            raise InvalidTransaction(f"task {task.id}: an AT task has no subtasks")
        return {
            "id": task.id,
            "name": task.name,
            "type": "AT",
            "region": task.region,
            "role": task.role,
            "reward_milli": to_milli(task.reward),
        }
    if not task.subtasks:
        raise InvalidTransaction(f"task {task.id}: a {task.type} task needs subtasks")
    if task.region is not None or task.role is not None:
        raise InvalidTransaction(f"task {task.id}: region and role belong on its AT subtasks")
    return {
        "id": task.id,
        "name": task.name,
        "type": task.type,
        "subtasks": [task_payload(s) for s in task.subtasks],
    }


def mission_payloads(node: Node, chain_id: str, mission: MissionIn) -> list[dict[str, Any]]:
    state = node.projected(node.writable(chain_id))
    payloads: list[dict[str, Any]] = []
    for name, (x, y) in mission.regions.items():
        position = [to_milli(x), to_milli(y)]
        if state.regions.get(name) == tuple(position):
            continue
        payloads.append({"kind": "region", "name": name, "position_milli": position})
    for name, caps in mission.roles.items():
        if state.roles.get(name) == tuple(caps):
            continue
        payloads.append({"kind": "role", "name": name, "capabilities": caps})
    payloads.extend({"kind": "task", "task": task_payload(t)} for t in mission.tasks)
    payloads.extend(parse_term(term) for term in mission.terms)
    if not payloads:
        raise InvalidTransaction("the mission is empty or already on the chain")
    if len(payloads) > MAX_MISSION_ITEMS:
        raise InvalidTransaction(f"a mission posts at most {MAX_MISSION_ITEMS} items")
    return payloads


def mission_router() -> APIRouter:
    r = APIRouter(tags=["mission"])

    @r.post("/chains/{chain_id}/mission", status_code=202, dependencies=Auth)
    async def post_mission(chain_id: str, body: MissionIn, node: NodeDep) -> dict[str, Any]:
        """Post regions, roles and tasks in one call (JSON or the paper's terms)."""
        payloads = mission_payloads(node, chain_id, body)
        return {"chain_id": chain_id, "tx_ids": node.submit(chain_id, payloads)}

    @r.post("/chains/{chain_id}/roles", status_code=202, dependencies=Auth)
    async def post_roles(chain_id: str, body: RolesIn, node: NodeDep) -> dict[str, Any]:
        payloads = mission_payloads(node, chain_id, MissionIn(roles=body.roles))
        return {"chain_id": chain_id, "tx_ids": node.submit(chain_id, payloads)}

    @r.post("/chains/{chain_id}/tasks", status_code=202, dependencies=Auth)
    async def post_tasks(chain_id: str, body: TasksIn, node: NodeDep) -> dict[str, Any]:
        payloads = mission_payloads(node, chain_id, MissionIn(tasks=body.tasks))
        return {"chain_id": chain_id, "tx_ids": node.submit(chain_id, payloads)}

    return r


def create_org_app(config: OrgConfig) -> FastAPI:
    return create_app(config, KIND_ORGANISATION, routers=(mission_router(),))
