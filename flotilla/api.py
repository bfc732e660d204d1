"""The REST API every daemon serves (SPEC §5): the blockchain controller and the allocation.

Routes carry the paper's action names in their summaries (createBlockchain,
shareBlockchain, ...), so ``/docs`` reads like Fig. 4. Mutating calls need
``Authorization: Bearer <token>``. Domain errors become HTTP codes in one handler
(``install_error_handlers``): unknown chain 404, clash 409, broken rule or bad term 422.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
from collections.abc import AsyncIterator, Callable
from dataclasses import replace
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, FastAPI, HTTPException, Path, Query, Request
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field, StrictBool, model_validator
from sse_starlette.sse import EventSourceResponse

from chain.encoding import MAX_INT, from_milli
from chain.exceptions import (
    ChainError,
    Conflict,
    EncodingError,
    InvalidBlock,
    InvalidTransaction,
    NotFound,
    StorageError,
    TermSyntaxError,
    UnknownChain,
)
from chain.model import KIND_ROBOT, Member, is_name
from chain.node import Node
from chain.replica import Replica
from chain.terms import parse_term
from flotilla.aio import until_done
from flotilla.fleet import Fleet
from flotilla.guard import UNAUTHORIZED, token_matches
from flotilla.percepts import History, Percepts, allocation_of

MAX_BATCH = 1000
FLEET_WAIT_S = 2.5  # the longest a first read of /fleet waits for the robots' answers


# --- errors and auth -------------------------------------------------------------------

_STATUS: list[tuple[type[ChainError], int]] = [
    (UnknownChain, 404),
    (NotFound, 404),
    (Conflict, 409),
    (TermSyntaxError, 422),
    (InvalidTransaction, 422),
    (InvalidBlock, 422),
    (EncodingError, 422),
    (StorageError, 503),
]


def install_error_handlers(app: FastAPI) -> None:
    async def on_chain_error(request: Request, exc: Exception) -> JSONResponse:
        status = next((code for cls, code in _STATUS if isinstance(exc, cls)), 400)
        return JSONResponse({"detail": str(exc)}, status_code=status)

    app.add_exception_handler(ChainError, on_chain_error)


def get_node(request: Request) -> Node:
    node: Node = request.app.state.node
    return node


def require_token(request: Request) -> None:
    """Checked by ``RequestGuard`` before the body is read, and here again, so a route is
    never reached without it (and ``/docs`` shows which calls need it)."""
    expected: str = request.app.state.api_token
    header = request.headers.get("authorization", "").encode("latin-1")
    if not token_matches(header, expected):
        raise HTTPException(
            status_code=401,
            detail=UNAUTHORIZED,
            headers={"WWW-Authenticate": "Bearer"},
        )


def get_percepts(request: Request) -> Percepts:
    percepts: Percepts = request.app.state.percepts
    return percepts


def get_history(request: Request) -> History:
    history: History = request.app.state.history
    return history


def get_fleet(request: Request) -> Fleet:
    fleet: Fleet = request.app.state.fleet
    return fleet


NodeDep = Annotated[Node, Depends(get_node)]
PerceptsDep = Annotated[Percepts, Depends(get_percepts)]
HistoryDep = Annotated[History, Depends(get_history)]
FleetDep = Annotated[Fleet, Depends(get_fleet)]
Auth = [Depends(require_token)]


# --- schemas ---------------------------------------------------------------------------


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class CreateChain(Strict):
    name: str = Field(examples=["bcTaskAlloc1"])
    validators: list[str] | None = Field(
        default=None,
        max_length=100,
        description="member names that order and certify blocks (default: the creator); "
        "robots named here become members at once",
        examples=[["org", "UAV1", "UAV2"]],
    )
    strategy: Literal["propose", "market", "bundles"] = Field(
        default="propose",
        description="propose: robots declare utilities, verified proposals, best wins "
        "(default); market: the paper's auction; bundles: robots bid bundles (never their "
        "utilities), the best offer made of them wins",
    )


class MemberIn(Strict):
    name: str
    key: str | None = Field(default=None, description="omitted: the key pinned at enrolment")
    capabilities: list[str] | None = Field(
        default=None,
        max_length=64,
        description="what the organisation attests the robot can do (omitted: not attested)",
        examples=[["fly", "camera"]],
    )


class AttestRequest(Strict):
    capabilities: list[str] = Field(max_length=64, examples=[["fly", "camera"]])


class PauseRequest(Strict):
    paused: StrictBool = Field(examples=[True])


class ShareRequest(Strict):
    members: list[str | MemberIn] = Field(min_length=1, max_length=1000)


class RekeyRequest(Strict):
    key: str | None = Field(
        default=None,
        description="the robot's new public key; omitted: the key pinned when it last enrolled",
        pattern="^[0-9a-f]{64}$",
    )


class PerceivingRequest(Strict):
    perceiving: bool


class DuplicateRequest(Strict):
    name: str


class TxItem(Strict):
    payload: dict[str, Any] | None = None
    term: str | None = Field(default=None, examples=["bid(t1, 5, USV1)"])

    @model_validator(mode="after")
    def _one(self) -> TxItem:
        if (self.payload is None) == (self.term is None):
            raise ValueError("give exactly one of payload or term")
        return self

    def to_payload(self) -> dict[str, Any]:
        return parse_term(self.term) if self.term is not None else dict(self.payload or {})


def chain_summary(node: Node, rep: Replica) -> dict[str, Any]:
    s = rep.state
    return {
        "chain_id": rep.local_id,
        "name": s.genesis.name,
        "creator": s.creator,
        "joined": True,
        "perceiving": rep.perceiving,
        "private": rep.private,
        "source": rep.source,
        "height": s.height,
        "head_hash": s.head_hash,
        "member": node.is_member(rep),
    }


def chain_detail(node: Node, rep: Replica) -> dict[str, Any]:
    s = rep.state
    out = chain_summary(node, rep)
    out.update(
        {
            "chain": s.chain_id,
            "strategy": s.strategy,
            "members": [m.to_json() for m in sorted(s.members.values(), key=lambda m: m.name)],
            "validators": list(s.validators),
            "key_epoch": s.key_epoch,  # the chain key epoch (chain.privacy) and the newest held
            "key_held": max(rep.keys) if rep.keys else None,
            "pending_validators": None
            if s.pending_validators is None
            else {"height": s.pending_validators[0], "validators": list(s.pending_validators[1])},
            "consensus": node.consensus(rep),
            "state_root": s.state_root,
            "timestamp_ms": s.head_timestamp_ms,
            "transactions": s.tx_count,
            "pending": len(rep.outbox),
            "regions": {k: [from_milli(c) for c in v] for k, v in s.regions.items()},
            "roles": {k: list(v) for k, v in s.roles.items()},
            "tasks": [t.to_json() for t in s.tasks.values()],
            "cancelled": [t.to_json() for _, t in sorted(s.cancelled.items())],
            "paused": sorted(s.paused),
        }
    )
    return out


def fleet_json(node: Node, fleet: Fleet) -> list[dict[str, Any]]:
    names = set(fleet.statuses)
    chains: dict[str, list[str]] = {}
    for local_id, rep in node.replicas.items():
        for member in rep.state.members.values():
            if member.kind == KIND_ROBOT:
                names.add(member.name)
                chains.setdefault(member.name, []).append(local_id)
    out = []
    for name in sorted(names):
        status = fleet.statuses.get(name, {})
        position = status.get("position_milli")
        cost = status.get("cost_per_unit_milli")
        out.append(
            {
                "name": name,
                "online": name in node.peers_alive or name == node.name,
                "key": status.get("key") or node.known_key(name),
                "capabilities": status.get("capabilities"),
                "max_tasks": status.get("max_tasks"),
                "position": [from_milli(c) for c in position] if position else None,
                "cost_per_unit": from_milli(cost) if cost is not None else None,
                "chains": sorted(chains.get(name, [])),
                # When its last status arrived here, and when it last came or went (its
                # Zenoh liveliness, as this daemon saw it): epoch ms, or None.
                "status_ms": fleet.heard_ms.get(name),
                "since_ms": fleet.since_ms.get(name),
            }
        )
    return out


def allocation_json(rep: Replica) -> dict[str, Any]:
    a = allocation_of(rep)
    return {
        "chain_id": rep.local_id,
        "status": a.status,
        "height": a.height,
        "head_hash": rep.state.head_hash,
        "assignments": a.assignments,
        "values": {leaf: from_milli(v) for leaf, v in a.values_milli.items()},
        "value": from_milli(a.value_milli),
        "tasks": {
            tid: {"status": t.status, "robots": list(t.robots), "done": t.done}
            for tid, t in a.tasks.items()
        },
        "lost": sorted(rep.state.lost),
        "paused": sorted(rep.state.paused),
        # Whom `final` waits for: the robots not lost that have not agreed on the latest
        # change (a stopped robot holds the allocation open until it is reported lost).
        "waiting_for": sorted(set(rep.state.active_robots()) - rep.state.agreed)
        if a.status == "bidding"
        else [],
        "assigned": dict(sorted(rep.state.assigned.items())),
        "failed": {leaf: sorted(r) for leaf, r in sorted(rep.state.failed.items())},
        # The standing bids by task (market chains: what each holder won against).
        "bids": {
            unit: {robot: from_milli(v) for robot, v in sorted(book.items())}
            for unit, book in sorted(rep.state.bids.items())
        },
    }


# --- the blockchain controller ---------------------------------------------------------


def controller_router() -> APIRouter:
    r = APIRouter(tags=["blockchain controller"])

    @r.get("/health", summary="Liveness, identity and counters (no token needed)")
    async def health(node: NodeDep) -> dict[str, Any]:
        problems = [] if node.store.failing is None else [f"storage: {node.store.failing}"]
        return {
            "status": "degraded" if problems else "ok",
            "problems": problems,
            "name": node.name,
            "kind": node.kind,
            "public_key": node.signer.public_key,
            "chains": len(node.replicas),
            "peers": sorted(node.peers_alive),
            "metrics": {**dict(node.metrics), **getattr(node.transport, "stats", {})},
            "cpu_ms": node.meter.snapshot(),
        }

    @r.post("/chains", status_code=201, dependencies=Auth, summary="createBlockchain")
    async def create(body: CreateChain, node: NodeDep) -> dict[str, Any]:
        robots = [await resolve_member(node, v) for v in body.validators or [] if v != node.name]
        rep = node.create_chain(body.name, body.validators, body.strategy, robots)
        return chain_detail(node, rep)

    @r.get("/chains", summary="List joined and invited chains")
    async def list_chains(node: NodeDep) -> list[dict[str, Any]]:
        out = [chain_summary(node, rep) for rep in node.replicas.values()]
        for chain_id, inv in node.invites.items():
            if chain_id not in node.replicas:
                out.append(
                    {
                        "chain_id": chain_id,
                        "name": inv.genesis.block.genesis.name if inv.genesis.block.genesis else "",
                        "creator": inv.org.name,
                        "joined": False,
                        "perceiving": False,
                        "private": False,
                    }
                )
        return out

    @r.get("/chains/{chain_id}", summary="Chain state: height, head, members, validators")
    async def get_chain(chain_id: str, node: NodeDep) -> dict[str, Any]:
        return chain_detail(node, node.replica(chain_id))

    @r.post("/chains/{chain_id}/share", dependencies=Auth, summary="shareBlockchain")
    async def share(chain_id: str, body: ShareRequest, node: NodeDep) -> dict[str, Any]:
        rep = node.writable(chain_id)
        members = []
        for item in body.members:
            if isinstance(item, MemberIn):
                member = (
                    Member(item.name, item.key, KIND_ROBOT)
                    if item.key is not None
                    else await resolve_member(node, item.name)
                )
                caps = tuple(item.capabilities) if item.capabilities is not None else None
                members.append(replace(member, capabilities=caps))
                continue
            known = rep.state.members.get(item)
            if known is not None and node.enrolments.pinned(item) is None:
                members.append(known)  # on the chain already: the chain knows its key
            else:
                members.append(await resolve_member(node, item))
        tx_ids = node.share(chain_id, members)
        already = sorted(m.name for m in members if m.name in rep.state.members)
        return {
            "chain_id": chain_id,
            "tx_ids": tx_ids,
            "members": [m.name for m in members],
            "already_members": already,
        }

    @r.delete(
        "/chains/{chain_id}/members/{name}",
        status_code=202,
        dependencies=Auth,
        summary="Remove a robot from the chain (its work goes back to the others)",
    )
    async def remove_member(chain_id: str, name: str, node: NodeDep) -> dict[str, Any]:
        return {"chain_id": chain_id, "tx_ids": node.remove_member(chain_id, name)}

    @r.put(
        "/chains/{chain_id}/members/{name}",
        status_code=202,
        dependencies=Auth,
        summary="Give a robot a new key (given, or the one pinned when it last enrolled)",
    )
    async def rekey_member(
        chain_id: str, name: str, body: RekeyRequest, node: NodeDep
    ) -> dict[str, Any]:
        rep = node.writable(chain_id)
        member = (
            Member(name, body.key, KIND_ROBOT)
            if body.key is not None
            else await resolve_member(node, name)
        )
        current = rep.state.members.get(name)
        if body.key is None and current is not None and current.key == member.key:
            raise Conflict(
                f"{name}'s enrolled key is the one on the chain already: enrol it again "
                f"(flotilla enrol code {name}) to pin its new key, then re-key it"
            )
        return {
            "chain_id": chain_id,
            "key": member.key,
            "tx_ids": node.rekey_member(chain_id, member),
        }

    @r.put(
        "/chains/{chain_id}/members/{name}/capabilities",
        status_code=202,
        dependencies=Auth,
        summary="Attest what a robot can do: it bids and is allocated only within that",
    )
    async def attest_member(
        chain_id: str, name: str, body: AttestRequest, node: NodeDep
    ) -> dict[str, Any]:
        return {
            "chain_id": chain_id,
            "tx_ids": node.attest_member(chain_id, name, body.capabilities),
        }

    @r.put(
        "/chains/{chain_id}/members/{name}/paused",
        status_code=202,
        dependencies=Auth,
        summary="Pause a robot (it gives up its work and bids no more) or resume it",
    )
    async def pause_member(
        chain_id: str, name: str, body: PauseRequest, node: NodeDep
    ) -> dict[str, Any]:
        payload = {"kind": "pause", "robot": name, "paused": body.paused}
        return {"chain_id": chain_id, "tx_ids": node.submit(chain_id, [payload])}

    @r.post("/chains/{chain_id}/join", dependencies=Auth, summary="joinBlockchain")
    async def join(chain_id: str, node: NodeDep) -> dict[str, Any]:
        if chain_id not in node.replicas:

            def start(done: Callable[[int], None]) -> None:
                node.join(chain_id, done)

            await until_done(start)
        return chain_detail(node, node.replica(chain_id))

    @r.post(
        "/chains/{chain_id}/perceiving",
        dependencies=Auth,
        summary="stopPerceivingBlockchain (false) / resume (true)",
    )
    async def perceiving(chain_id: str, body: PerceivingRequest, node: NodeDep) -> dict[str, Any]:
        def start(done: Callable[[int], None]) -> None:
            node.set_perceiving(chain_id, body.perceiving, done)

        await until_done(start)
        return chain_summary(node, node.replica(chain_id))

    @r.delete("/chains/{chain_id}", dependencies=Auth, summary="deleteBlockchain")
    async def delete(chain_id: str, node: NodeDep) -> dict[str, Any]:
        node.delete(chain_id)
        return {"chain_id": chain_id, "deleted": True}

    @r.post(
        "/chains/{chain_id}/duplicate",
        status_code=201,
        dependencies=Auth,
        summary="duplicateBlockchain",
    )
    async def duplicate(chain_id: str, body: DuplicateRequest, node: NodeDep) -> dict[str, Any]:
        return chain_detail(node, node.duplicate(chain_id, body.name))

    @r.post(
        "/chains/{chain_id}/transactions",
        status_code=202,
        dependencies=Auth,
        summary="insertTransaction (JSON payload or the paper's term; one or a list)",
    )
    async def insert(chain_id: str, body: TxItem | list[TxItem], node: NodeDep) -> dict[str, Any]:
        items = body if isinstance(body, list) else [body]
        if not items or len(items) > MAX_BATCH:
            raise HTTPException(422, detail=f"give 1 to {MAX_BATCH} transactions")
        payloads = []
        for i, item in enumerate(items):
            try:
                payloads.append(item.to_payload())
            except TermSyntaxError as exc:
                where = f"term {i + 1} of {len(items)}: " if len(items) > 1 else ""
                raise HTTPException(422, detail=f"{where}{exc}") from exc
        return {"chain_id": chain_id, "tx_ids": node.submit(chain_id, payloads)}

    @r.get("/chains/{chain_id}/blocks", summary="Read blocks by height")
    async def blocks(
        chain_id: str,
        node: NodeDep,
        start: Annotated[int, Query(alias="from", ge=0, le=MAX_INT)] = 0,
        limit: Annotated[int, Query(ge=1, le=500)] = 100,
    ) -> list[dict[str, Any]]:
        return node.read_blocks(node.replica(chain_id), start, limit)

    @r.get("/chains/{chain_id}/blocks/{height}", summary="Read one block")
    async def block(
        chain_id: str, height: Annotated[int, Path(ge=0, le=MAX_INT)], node: NodeDep
    ) -> dict[str, Any]:
        return node.read_block(node.replica(chain_id), height)

    @r.get("/chains/{chain_id}/transactions/{tx_id}", summary="Read one transaction")
    async def transaction(chain_id: str, tx_id: str, node: NodeDep) -> dict[str, Any]:
        return node.find_tx(node.replica(chain_id), tx_id)

    @r.get("/chains/{chain_id}/events", summary="perceive: Server-Sent Events")
    async def events(
        chain_id: str,
        request: Request,
        node: NodeDep,
        percepts: PerceptsDep,
        start: Annotated[int | None, Query(alias="from", ge=0, le=MAX_INT)] = None,
    ) -> EventSourceResponse:
        """One event per committed transaction and block. With ``from=<height>`` the stream
        first replays the committed blocks from that height, so a client that reconnects
        misses nothing."""
        node.replica(chain_id)
        # A comment line every second lets clients notice a dead stream quickly.
        return EventSourceResponse(
            stream_percepts(node, percepts, request, chain_id, start), ping=1
        )

    @r.get("/chains/{chain_id}/history", summary="How the allocation changed, block by block")
    async def history(chain_id: str, node: NodeDep, history: HistoryDep) -> list[dict[str, Any]]:
        return [
            {**entry, "value": from_milli(entry["value_milli"])}
            for entry in history.of(node.replica(chain_id))
        ]

    @r.get(
        "/chains/{chain_id}/lifecycle",
        summary="Each task's lifecycle: posted, bidding, assigned, underway, done, failed, "
        "cancelled, with times",
    )
    async def lifecycle(
        chain_id: str, node: NodeDep, history: HistoryDep
    ) -> dict[str, dict[str, Any]]:
        return history.lifecycle(node.replica(chain_id))

    @r.get("/fleet", summary="Robots this daemon knows: online, capabilities, capacity, position")
    async def fleet(node: NodeDep, fleet: FleetDep) -> list[dict[str, Any]]:
        # A robot follows the others' statuses only while its fleet is read: the first
        # read asks them (a few milliseconds), later ones find them kept.
        ready = asyncio.get_running_loop().create_future()
        fleet.watch(lambda: None if ready.done() else ready.set_result(None))
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(ready, FLEET_WAIT_S)
        return fleet_json(node, fleet)

    @r.get("/chains/{chain_id}/allocation", summary="The allocation computed from this copy")
    async def allocation(chain_id: str, node: NodeDep) -> dict[str, Any]:
        return allocation_json(node.replica(chain_id))

    return r


async def queued_events(
    queue: asyncio.Queue[dict[str, Any]], request: Request
) -> AsyncIterator[dict[str, Any]]:
    """Events from a listener's queue until the client goes away (checked when idle)."""
    while True:
        try:
            event = await asyncio.wait_for(queue.get(), timeout=15)
        except TimeoutError:
            if await request.is_disconnected():
                return
            continue
        yield event


async def resolve_member(node: Node, name: str) -> Member:
    """A robot by its name: the key pinned to it when it enrolled (``chain.enrol``)."""
    if not is_name(name):
        raise InvalidTransaction(f"member name {name!r} is not a valid name")
    pinned = node.enrolments.pinned(name)
    if pinned is None:  # no trust on first use: whoever answers to a name is not believed
        raise Conflict(
            f"robot {name} is not enrolled with {node.name}: enrol it (flotilla enrol code "
            f'{name}) or name it with its key ({{"name": "{name}", "key": ...}})'
        )
    return Member(name, pinned, KIND_ROBOT)


async def stream_percepts(
    node: Node, percepts: Percepts, request: Request, chain_id: str, start: int | None
) -> AsyncIterator[dict[str, str]]:
    queue = percepts.listen(chain_id)  # listen first, so nothing falls between replay and live
    try:
        yield {"event": "hello", "data": json.dumps({"peer": node.name, "chain": chain_id})}
        replayed = -1
        if start is not None:
            rep = node.replica(chain_id)
            replayed = rep.state.height
            for batch in range(start, replayed + 1, 100):
                for event in percepts.past(rep, batch, min(batch + 99, replayed)):
                    yield {"event": event["type"], "data": json.dumps(event)}
        async for event in queued_events(queue, request):
            if event.get("height", replayed + 1) <= replayed:
                continue  # already sent in the replay
            yield {"event": event["type"], "data": json.dumps(event)}
            if event["type"] == "lagged":
                return
    finally:
        percepts.unlisten(queue)
