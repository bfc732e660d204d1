"""The robot's daemon side of its allocator: its control software hears of its tasks.

``RobotAgent`` is the ``robotd.bidder.Bidder`` (the embedded allocator driven by the
chain) with the solver and the bundle planner in worker threads (HiGHS releases the event
loop), and the robot's integration: whenever its own tasks (or the allocation's status) change, the
robot's control software is told without polling: an event on ``GET /robot/events`` (SSE)
and, if configured, the ``[hook]`` command (the event as JSON on stdin) or webhook
(POSTed). Its status (capabilities, capacity, position) goes to the fleet page.
"""

from __future__ import annotations

import asyncio
import json
import logging
import shlex
from collections.abc import Callable
from typing import Any

from alloc.allocation import get_provisional
from alloc.bundles import Think, Thought, plan
from alloc.greedy import solve_greedy
from alloc.optimum import load_solver, solve_optimum
from alloc.problem import Problem
from alloc.utility import RobotProfile
from chain.encoding import from_milli, to_milli
from chain.meter import timed
from chain.node import Node
from chain.replica import Replica
from flotilla.aio import TaskSet
from flotilla.config import HookConfig
from flotilla.fleet import Fleet
from flotilla.percepts import outline_of
from robotd.bidder import Bidder

_log = logging.getLogger("flotilla.robot")


class RobotAgent(Bidder):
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
        super().__init__(
            node, profile, self._solve_in_thread, self._load_solver, self._think_in_thread
        )
        self.tasks = tasks
        self.fleet = fleet
        self.hook = hook or HookConfig()
        self.listeners: set[asyncio.Queue[dict[str, Any]]] = set()
        self.desires: dict[str, tuple[str, tuple[str, ...]]] = {}  # chain -> (status, tasks)
        self._hook_queue: asyncio.Queue[dict[str, Any]] | None = None
        if publish_status:
            fleet.provider = self.status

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

    def after_commit(self, rep: Replica) -> None:
        self._check_desires(rep)

    def _check_desires(self, rep: Replica) -> None:
        """Tell the robot's control software when its allocated tasks change."""
        allocation = outline_of(rep)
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
            import httpx  # 5 MB: imported by the robots that have a webhook only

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

    def update(self, **changes: Any) -> RobotProfile:
        profile = super().update(**changes)
        self.fleet.publish()
        return profile

    def _load_solver(self) -> None:
        self.tasks.spawn(asyncio.to_thread(load_solver))

    def _think_in_thread(self, think: Think, done: Callable[[Thought], None]) -> None:
        self.tasks.spawn(self._think(think, done))

    async def _think(self, think: Think, done: Callable[[Thought], None]) -> None:
        try:
            thought = await asyncio.to_thread(timed(self.node.meter, "plan", plan), think)
        except Exception:  # the solver failed: agree, never leave the allocator waiting
            self.log.exception("planning failed at %d; agreeing instead", think.basis)
            thought = Thought(think.basis, ({"kind": "agree", "basis": think.basis},))
        done(thought)

    def _solve_in_thread(self, problem: Problem, done: Callable[[dict[str, str]], None]) -> None:
        self.tasks.spawn(self._solve(problem, done))

    async def _solve(self, problem: Problem, done: Callable[[dict[str, str]], None]) -> None:
        try:
            solution = await asyncio.to_thread(
                timed(self.node.meter, "solve", solve_optimum), problem
            )
            assignments = solution.assignments
            self.log.info(
                "solved %s: value %s (%s)", problem.key, from_milli(solution.value_milli),
                "optimal" if solution.optimal else "best found",
            )  # fmt: skip
        except Exception:  # the solver failed: fall back, never leave the allocator waiting
            self.log.exception("solver failed on %s; using the greedy allocation", problem.key)
            assignments = solve_greedy(problem)
        done(assignments)
