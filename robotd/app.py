"""robotd's app: the common controller API plus ``/robot``."""

from __future__ import annotations

import json
import math
from collections.abc import AsyncIterator, Callable
from typing import Any

from fastapi import APIRouter, FastAPI, HTTPException, Request
from pydantic import Field, field_validator
from sse_starlette.sse import EventSourceResponse

from alloc.allocation import get_provisional
from alloc.utility import RobotProfile
from chain.enrol import Enrolled, enrol
from chain.exceptions import NotFound
from chain.invites import trusted_keys
from chain.model import KIND_ROBOT
from chain.node import Node
from flotilla.aio import TaskSet, until_done
from flotilla.api import Auth, NodeDep, Strict, queued_events
from flotilla.config import RobotConfig
from flotilla.daemon import create_app
from robotd.agent import RobotAgent


class RobotPatch(Strict):
    max_tasks: int | None = Field(default=None, ge=0, le=10_000)
    position: tuple[float, float] | None = None

    @field_validator("position")
    @classmethod
    def _finite(cls, value: tuple[float, float] | None) -> tuple[float, float] | None:
        if value is not None and not all(math.isfinite(v) for v in value):
            raise ValueError("position must be finite")
        return value


class EnrolIn(Strict):
    organisation: str = Field(pattern=r"^[A-Za-z0-9_-]{1,64}$", examples=["org"])
    code: str = Field(min_length=8, max_length=100, examples=["ABCD-EFGH-..."])


def get_agent(request: Request) -> RobotAgent:
    agent: RobotAgent = request.app.state.agent
    return agent


def robot_router() -> APIRouter:
    r = APIRouter(tags=["robot"])

    @r.get("/robot", summary="Capabilities, playable roles, capacity and held tasks")
    async def get_robot(request: Request) -> dict[str, Any]:
        return get_agent(request).describe()

    @r.get("/robot/events", summary="The robot's allocated tasks as they change (SSE)")
    async def robot_events(request: Request) -> EventSourceResponse:
        """One ``tasks`` event per change of this robot's tasks or of the allocation's
        status (bidding, final), starting with the current state of every chain."""
        agent = get_agent(request)
        return EventSourceResponse(stream_desires(agent, request), ping=1)

    @r.patch("/robot", dependencies=Auth, summary="Change capacity or position at run time")
    async def patch_robot(body: RobotPatch, request: Request) -> dict[str, Any]:
        agent = get_agent(request)
        changes = body.model_dump(exclude_none=True)
        if changes:
            agent.update(**changes)
        return agent.describe()

    @r.post("/enrol", dependencies=Auth, summary="Enrol with an organisation by its one-time code")
    async def enrol_with(body: EnrolIn, node: NodeDep) -> dict[str, Any]:
        """Prove the code to the organisation over Zenoh; from then on this robot takes
        invitations from that organisation's key (and from its configured ones) only."""

        def start(done: Callable[[Enrolled | Exception], None]) -> None:
            enrol(node, body.organisation, body.code, done)

        try:
            result = await until_done(start, timeout=10)
        except TimeoutError:
            raise HTTPException(504, f"no answer from {body.organisation} in 10 s") from None
        if isinstance(result, Exception):
            raise result
        org = result.organisation
        return {
            "organisation": org.name,
            "key": org.key,
            "trusted": sorted(trusted_keys(node.trusted_orgs, node.store)),
        }

    @r.post("/robot/tasks/{leaf}/done", status_code=202, dependencies=Auth)
    async def task_done(leaf: str, node: NodeDep) -> dict[str, Any]:
        """Report an allocated atomic task as carried out (it frees capacity)."""
        return report_task(node, leaf, "done")

    @r.post("/robot/tasks/{leaf}/progress", status_code=202, dependencies=Auth)
    async def task_progress(leaf: str, body: ProgressIn, node: NodeDep) -> dict[str, Any]:
        """Report a task this robot holds as underway, with how much of it is done (0 to
        100 %): every peer's lifecycle of the task shows it."""
        return report_task(node, leaf, "progress", percent=body.percent)

    @r.post("/robot/tasks/{leaf}/failed", status_code=202, dependencies=Auth)
    async def task_failed(leaf: str, node: NodeDep) -> dict[str, Any]:
        """Report that this robot cannot carry out a task it holds: the task goes back to
        the others (its whole root is planned again) and never to this robot again."""
        return report_task(node, leaf, "failed")

    return r


class ProgressIn(Strict):
    percent: int = Field(default=0, ge=0, le=100, strict=True)


def report_task(node: Node, leaf: str, kind: str, **extra: Any) -> dict[str, Any]:
    for local_id, rep in node.replicas.items():
        if rep.private:
            continue
        holder = get_provisional(rep.state).get(leaf)
        if holder == node.name and leaf not in rep.state.done:
            payload = {"kind": kind, "task": leaf, "robot": node.name, **extra}
            return {"chain_id": local_id, "tx_ids": node.submit(local_id, [payload])}
    raise NotFound(f"{node.name} holds no open task {leaf}")


async def stream_desires(agent: RobotAgent, request: Request) -> AsyncIterator[dict[str, str]]:
    queue = agent.listen()
    try:
        yield {
            "event": "hello",
            "data": json.dumps({"robot": agent.node.name, "now": agent.current_desires()}),
        }
        async for event in queued_events(queue, request):
            yield {"event": event["type"], "data": json.dumps(event)}
    finally:
        agent.listeners.discard(queue)


def profile_of(config: RobotConfig) -> RobotProfile:
    return RobotProfile(
        name=config.name,
        capabilities=frozenset(config.capabilities),
        max_tasks=config.max_tasks,
        position=config.position,
        cost_per_unit=config.cost_per_unit,
        utilities=dict(config.utilities),
    )


def create_robot_app(config: RobotConfig) -> FastAPI:
    def setup(app: FastAPI, node: Node, tasks: TaskSet) -> None:
        agent = RobotAgent(
            node,
            profile_of(config),
            tasks,
            app.state.fleet,
            hook=config.hook,
            publish_status=config.publish_status,
        )
        app.state.agent = agent
        agent.kick()

    return create_app(
        config,
        KIND_ROBOT,
        routers=(robot_router(),),
        setup=setup,
        trusted_orgs=tuple(config.organisations),
        auto_join=config.auto_join,
    )
