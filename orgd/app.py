"""orgd's app: the common controller API plus the mission routes.

A mission (SPEC §3) arrives as JSON (regions, roles, tasks of any structure: AT, DS, CN,
CM, nested) or as the paper's terms and becomes one batch of transactions
(``chain.mission``): regions, then roles, then tasks. The batch is checked
whole against the chain rules before anything is signed, so a bad mission is a 422 with
the reason and nothing reaches the chain. Regions and roles already on the chain with the
same definition are skipped, so posting a mission twice is harmless.
"""

from __future__ import annotations

import asyncio
from typing import Any, Literal

from fastapi import APIRouter, FastAPI
from pydantic import Field

from alloc.optimum import load_solver
from chain.enrol import new_code
from chain.exceptions import InvalidTransaction
from chain.mission import mission_payloads as chain_mission_payloads
from chain.model import KIND_ORGANISATION, KIND_ROBOT, ChainState
from chain.node import Node
from chain.payloads import parse_task
from chain.terms import parse_term
from flotilla.aio import TaskSet
from flotilla.api import Auth, FleetDep, NodeDep, Strict
from flotilla.config import OrgConfig
from flotilla.daemon import create_app
from flotilla.fleet import Fleet

MAX_MISSION_ITEMS = 1000


class TaskIn(Strict):
    id: str
    name: str | None = None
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


def mission_payloads(node: Node, chain_id: str, mission: MissionIn) -> list[dict[str, Any]]:
    state = node.projected(node.writable(chain_id))
    body = mission.model_dump(exclude_none=True, exclude={"terms"})
    payloads = []
    for payload in chain_mission_payloads(body):
        kind = payload["kind"]
        if kind == "region" and state.regions.get(payload["name"]) == tuple(
            payload["position_milli"]
        ):
            continue
        if kind == "role" and state.roles.get(payload["name"]) == tuple(payload["capabilities"]):
            continue
        payloads.append(payload)
    payloads.extend(parse_term(term) for term in mission.terms)
    if not payloads:
        raise InvalidTransaction("the mission is empty or already on the chain")
    if len(payloads) > MAX_MISSION_ITEMS:
        raise InvalidTransaction(f"a mission posts at most {MAX_MISSION_ITEMS} items")
    return payloads


def unplayable(
    state: ChainState, payloads: list[dict[str, Any]], statuses: dict[str, dict[str, Any]]
) -> list[str]:
    """A warning for each posted atomic task whose role no robot of the chain is known to
    be able to play: a robot plays a role with the capabilities it published (its last
    status) and, where the organisation attested some, within those; a robot known by
    neither may still play it (it is counted apart)."""
    roles = {name: set(caps) for name, caps in state.roles.items()}
    for p in payloads:
        if p["kind"] == "role":
            roles[p["name"]] = set(p["capabilities"])
    known: dict[str, set[str]] = {}
    unknown = 0
    for member in state.members.values():
        if member.kind != KIND_ROBOT:
            continue
        published = statuses.get(member.name, {}).get("capabilities")
        attested = member.capabilities
        if published is not None:
            caps = set(published)
            known[member.name] = caps if attested is None else caps & set(attested)
        elif attested is not None:
            known[member.name] = set(attested)
        else:
            unknown += 1
    warnings = []
    leaves = [
        leaf for p in payloads if p["kind"] == "task" for leaf in parse_task(p["task"]).leaves()
    ]
    for leaf in leaves:
        needs = roles.get(leaf.role or "", set())
        if any(needs <= caps for caps in known.values()):
            continue
        near = {r: sorted(needs - caps) for r, caps in sorted(known.items())}
        said = "; ".join(f"{r} lacks {', '.join(m)}" for r, m in near.items())
        warnings.append(
            f"task {leaf.id}: no robot of this chain is known to play role {leaf.role}"
            f" (needs {', '.join(sorted(needs))})"
            + (f": {said}" if said else ": the chain has no robot yet")
            + (f"; {unknown} robot(s) told no capabilities" if unknown else "")
        )
    return warnings


class EnrolmentIn(Strict):
    robot: str = Field(pattern=r"^[A-Za-z0-9_-]{1,64}$", examples=["UAV1"])
    key: str | None = Field(
        default=None,
        pattern="^[0-9a-f]{64}$",
        description="pin this key to the robot's name at once (no code)",
    )
    ttl_s: float = Field(default=600, gt=0, le=7 * 24 * 3600, description="the code's life")


def enrolment_router() -> APIRouter:
    r = APIRouter(tags=["enrolment"])

    @r.post("/enrolments", status_code=201, dependencies=Auth)
    async def enrol_robot(body: EnrolmentIn, node: NodeDep) -> dict[str, Any]:
        """A one-time code the robot enrols with (``flotilla enrol join``), or, with
        ``key``, the robot's key pinned to its name at once."""
        if body.key is not None:
            node.enrolments.pin(body.robot, body.key)
            return {"robot": body.robot, "key": body.key}
        code = new_code(node.random_bytes)
        node.enrolments.issue(body.robot, code, int(body.ttl_s * 1000))
        return {
            "robot": body.robot,
            "code": code,
            "organisation": node.name,
            "key": node.signer.public_key,
            "expires_in_s": body.ttl_s,
        }

    @r.get("/enrolments/{robot}", summary="The key pinned to a robot's name, if any")
    async def enrolment(robot: str, node: NodeDep) -> dict[str, Any]:
        return {
            "robot": robot,
            "key": node.enrolments.pinned(robot),
            "code_pending": node.enrolments.code_pending(robot),
        }

    return r


def mission_router() -> APIRouter:
    r = APIRouter(tags=["mission"])

    def posted(node: Node, fleet: Fleet, chain_id: str, mission: MissionIn) -> dict[str, Any]:
        payloads = mission_payloads(node, chain_id, mission)
        state = node.projected(node.writable(chain_id))  # (the robots and roles before)
        tx_ids = node.submit(chain_id, payloads)  # (checked: the tasks parse)
        warnings = unplayable(state, payloads, fleet.statuses)
        for warning in warnings:
            node.log.warning("%s: %s", chain_id, warning)
        return {"chain_id": chain_id, "tx_ids": tx_ids, "warnings": warnings}

    @r.post("/chains/{chain_id}/mission", status_code=202, dependencies=Auth)
    async def post_mission(
        chain_id: str, body: MissionIn, node: NodeDep, fleet: FleetDep
    ) -> dict[str, Any]:
        """Post regions, roles and tasks in one call (JSON or the paper's terms).
        ``warnings`` names each task no robot of the chain is known to be able to play."""
        return posted(node, fleet, chain_id, body)

    @r.post("/chains/{chain_id}/roles", status_code=202, dependencies=Auth)
    async def post_roles(
        chain_id: str, body: RolesIn, node: NodeDep, fleet: FleetDep
    ) -> dict[str, Any]:
        return posted(node, fleet, chain_id, MissionIn(roles=body.roles))

    @r.delete("/chains/{chain_id}/tasks/{task_id}", status_code=202, dependencies=Auth)
    async def cancel_task(chain_id: str, task_id: str, node: NodeDep) -> dict[str, Any]:
        """Cancel a task posted on the chain (a root task, none of it done yet): its holders
        let go of it everywhere and the allocation goes on without it."""
        return {
            "chain_id": chain_id,
            "tx_ids": node.submit(chain_id, [{"kind": "cancel", "task": task_id}]),
        }

    @r.post("/chains/{chain_id}/tasks", status_code=202, dependencies=Auth)
    async def post_tasks(
        chain_id: str, body: TasksIn, node: NodeDep, fleet: FleetDep
    ) -> dict[str, Any]:
        return posted(node, fleet, chain_id, MissionIn(tasks=body.tasks))

    return r


def _load_solver_ahead(app: FastAPI, node: Node, tasks: TaskSet) -> None:
    """The organisation proposes its chains' blocks, and on a bundles chain each block
    that moves the market quotes it (the master LP, ``alloc.bundles.block_quote``):
    HiGHS and numpy take a fifth of a second of CPU to import, which the first quote of
    a mission would otherwise pay while every robot waits for it."""
    tasks.spawn(asyncio.to_thread(load_solver))


def create_org_app(config: OrgConfig) -> FastAPI:
    return create_app(
        config,
        KIND_ORGANISATION,
        routers=(mission_router(), enrolment_router()),
        setup=_load_solver_ahead,
    )
