"""The robot's embedded allocator, wired to its node.

After every committed block on a chain the robot is a member of, the chain's allocator
(``market.Allocator`` or ``propose.Proposer``, as the chain's genesis says) gets
``Committed(state, in_flight)`` and answers with effects: transactions to submit, or a
problem to solve. Solving runs in a worker thread (HiGHS releases the event loop) and its
answer comes back as ``Solved``.

Whenever the robot's own tasks (or the allocation's status) change, the robot's control
software is told without polling: an event on ``GET /robot/events`` (SSE) and, if
configured, the ``[hook]`` command (the event as JSON on stdin) or webhook (POSTed).

``PATCH /robot`` feeds ``ProfileChanged`` to every allocator, which re-plans: a market
robot whose capacity shrank withdraws its worst tasks, a proposing robot publishes its
new capacity and the allocation is re-solved.
"""

from __future__ import annotations

import asyncio
import json
import logging
import shlex
from dataclasses import replace
from typing import Any

import httpx

from alloc.allocation import compute_allocation, get_provisional
from alloc.greedy import solve_greedy
from alloc.market import Allocator, Committed, ProfileChanged, SubmitTxs
from alloc.optimum import solve_optimum
from alloc.problem import Problem
from alloc.propose import Proposer, Solve, Solved
from alloc.utility import RobotProfile, get_playable_roles
from chain.encoding import to_milli
from chain.exceptions import ChainError
from chain.model import CommittedBlock
from chain.node import Node, PeerLog
from chain.replica import Replica
from flotilla.aio import TaskSet
from flotilla.config import HookConfig
from flotilla.fleet import Fleet

_log = logging.getLogger("flotilla.robot")


class RobotAgent:
    def __init__(
        self,
        node: Node,
        profile: RobotProfile,
        tasks: TaskSet,
        fleet: Fleet,
        *,
        hook: HookConfig | None = None,
        publish_status: bool = True,
    ) -> None:
        self.node = node
        self.tasks = tasks
        self.fleet = fleet
        self.profile = profile
        self.allocators: dict[str, Allocator | Proposer] = {}
        self.log = PeerLog(_log, {"peer": node.name})
        self.hook = hook or HookConfig()
        self.listeners: set[asyncio.Queue[dict[str, Any]]] = set()
        self.desires: dict[str, tuple[str, tuple[str, ...]]] = {}  # chain -> (status, tasks)
        self._hook_queue: asyncio.Queue[dict[str, Any]] | None = None
        node.observers.append(self.on_block)
        if publish_status:
            fleet.provider = self.status

    def _allocator(self, rep: Replica) -> Allocator | Proposer:
        alloc = self.allocators.get(rep.local_id)
        if alloc is None:
            kind = Proposer if rep.state.strategy == "propose" else Allocator
            alloc = self.allocators[rep.local_id] = kind(self.profile)
        return alloc

    def on_block(self, rep: Replica, cblock: CommittedBlock, live: bool) -> None:
        if live:
            self.on_commit(rep)

    def on_commit(self, rep: Replica) -> None:
        if rep.private or self.node.name not in rep.state.members:
            return
        event = Committed(rep.state, in_flight=self.node.has_outbox(rep.local_id))
        self._execute(rep, self._allocator(rep).on_event(event))
        self._check_desires(rep)

    # --- the robot's tasks, for its control software ----------------------------------

    def status(self) -> dict[str, Any]:
        """What the robot tells the operators' page (signed by the node)."""
        p = self.profile
        return {
            "kind": "robot",
            "capabilities": sorted(p.capabilities),
            "max_tasks": p.max_tasks,
            "position_milli": [to_milli(c) for c in p.position],
            "cost_per_unit_milli": to_milli(p.cost_per_unit),
        }

    def _check_desires(self, rep: Replica) -> None:
        """Tell the robot's control software when its allocated tasks change."""
        allocation = compute_allocation(rep.state)
        mine = tuple(
            sorted(
                leaf
                for leaf, robot in get_provisional(rep.state).items()
                if robot == self.node.name
            )
        )
        now = (allocation.status, mine)
        before = self.desires.get(rep.local_id, ("idle", ()))
        if now == before:
            return
        self.desires[rep.local_id] = now
        event = {
            "type": "tasks",
            "robot": self.node.name,
            "chain": rep.local_id,
            "height": rep.state.height,
            "status": allocation.status,
            "tasks": [
                {
                    "id": leaf,
                    "name": rep.state.leaves[leaf].name,
                    "region": rep.state.leaves[leaf].region,
                    "position": [
                        c / 1000
                        for c in rep.state.regions.get(rep.state.leaves[leaf].region, (0, 0))
                    ],
                    "role": rep.state.leaves[leaf].role,
                    "done": leaf in rep.state.done,
                }
                for leaf in mine
            ],
            "added": sorted(set(mine) - set(before[1])),
            "removed": sorted(set(before[1]) - set(mine)),
        }
        for queue in list(self.listeners):
            try:
                queue.put_nowait(event)
            except asyncio.QueueFull:
                self.listeners.discard(queue)
        if self.hook.command or self.hook.url:
            if self._hook_queue is None:
                self._hook_queue = asyncio.Queue(maxsize=1000)
                self.tasks.spawn(self._hook_worker(self._hook_queue))
            try:
                self._hook_queue.put_nowait(event)
            except asyncio.QueueFull:
                self.log.warning("hook is %d changes behind; dropping one", 1000)

    async def _hook_worker(self, queue: asyncio.Queue[dict[str, Any]]) -> None:
        # One change at a time, in order: the robot's software sees the last state last.
        while True:
            event = await queue.get()
            try:
                await self._run_hook(event)
            except Exception:  # a broken hook must not stop the next ones
                self.log.exception("hook failed")

    async def _run_hook(self, event: dict[str, Any]) -> None:
        data = json.dumps(event).encode()
        if self.hook.command:
            try:
                proc = await asyncio.create_subprocess_exec(
                    *shlex.split(self.hook.command),
                    stdin=asyncio.subprocess.PIPE,
                    stdout=asyncio.subprocess.DEVNULL,
                    stderr=asyncio.subprocess.PIPE,
                )
            except OSError as exc:
                self.log.warning("hook command %r failed to start: %s", self.hook.command, exc)
            else:
                try:
                    _, err = await asyncio.wait_for(proc.communicate(data), self.hook.timeout)
                    if proc.returncode:
                        self.log.warning("hook command exited %d: %s", proc.returncode, err[-500:])
                except TimeoutError:
                    proc.kill()
                    await proc.wait()
                    self.log.warning("hook command timed out after %ss", self.hook.timeout)
        if self.hook.url:
            try:
                async with httpx.AsyncClient(timeout=self.hook.timeout) as client:
                    response = await client.post(
                        self.hook.url, content=data, headers={"content-type": "application/json"}
                    )
                if response.status_code >= 400:
                    self.log.warning("hook url answered %d", response.status_code)
            except httpx.HTTPError as exc:
                self.log.warning("hook url %s failed: %s", self.hook.url, exc)

    def listen(self) -> asyncio.Queue[dict[str, Any]]:
        queue: asyncio.Queue[dict[str, Any]] = asyncio.Queue(maxsize=1000)
        self.listeners.add(queue)
        return queue

    def current_desires(self) -> list[dict[str, Any]]:
        return [
            {"chain": chain, "status": status, "tasks": list(tasks)}
            for chain, (status, tasks) in sorted(self.desires.items())
        ]

    def kick(self) -> None:
        """Plan on every chain as it is now (at start-up, after a reload)."""
        for rep in list(self.node.replicas.values()):
            self.on_commit(rep)

    def update(self, **changes: Any) -> RobotProfile:
        self.profile = replace(self.profile, **changes)
        self.fleet.publish()
        for local_id, alloc in list(self.allocators.items()):
            rep = self.node.replicas.get(local_id)
            if rep is None:
                del self.allocators[local_id]
                continue
            event = Committed(rep.state, in_flight=self.node.has_outbox(local_id))
            self._execute(rep, alloc.on_event(event))
            self._execute(rep, alloc.on_event(ProfileChanged(self.profile)))
        return self.profile

    def _execute(self, rep: Replica, effects: list[Any]) -> None:
        for effect in effects:
            if isinstance(effect, SubmitTxs):
                try:
                    self.node.submit(rep.local_id, list(effect.payloads))
                except ChainError as exc:
                    # The state moved under the plan; the next commit re-plans.
                    self.log.warning("allocator move refused on %s: %s", rep.local_id, exc)
                    self._allocator(rep).in_flight = False
            elif isinstance(effect, Solve):
                self.tasks.spawn(self._solve(rep.local_id, effect.problem))

    async def _solve(self, local_id: str, problem: Problem) -> None:
        try:
            solution = await asyncio.to_thread(solve_optimum, problem)
            assignments = solution.assignments
            self.log.info(
                "solved %s: value %d (%s)", local_id, solution.value_milli,
                "optimal" if solution.optimal else "best found",
            )  # fmt: skip
        except Exception:  # the solver failed: fall back, never leave the allocator waiting
            self.log.exception("solver failed on %s; using the greedy allocation", local_id)
            assignments = solve_greedy(problem)
        rep = self.node.replicas.get(local_id)
        alloc = self.allocators.get(local_id)
        if rep is None or alloc is None:
            return
        self._execute(rep, alloc.on_event(Solved(problem.key, assignments)))

    def held(self) -> dict[str, list[str]]:
        out: dict[str, list[str]] = {}
        for local_id, rep in self.node.replicas.items():
            holders = get_provisional(rep.state)
            mine = [leaf for leaf, robot in holders.items() if robot == self.node.name]
            if mine:
                out[local_id] = sorted(mine)
        return out

    def describe(self) -> dict[str, Any]:
        p = self.profile
        return {
            "name": p.name,
            "capabilities": sorted(p.capabilities),
            "max_tasks": p.max_tasks,
            "position": list(p.position),
            "cost_per_unit": p.cost_per_unit,
            "roles": {
                local_id: get_playable_roles(p, rep.state.roles)
                for local_id, rep in self.node.replicas.items()
            },
            "tasks": self.held(),
            "done": {
                local_id: sorted(leaf for leaf, r in rep.state.done.items() if r == p.name)
                for local_id, rep in self.node.replicas.items()
                if any(r == p.name for r in rep.state.done.values())
            },
        }
