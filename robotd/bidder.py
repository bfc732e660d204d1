"""The robot's embedded allocator, wired to its node: what bids, with no IO of its own.

After every committed block on a chain the robot is a member of, the chain's allocator
(``market.Allocator``, ``propose.Proposer`` or ``bundles.Trader``, as the chain's genesis
says) gets ``Committed(state, in_flight)`` and answers with effects: transactions to
submit, a problem to solve, or a plan to think out. How a problem is solved is given
(``Solver``): robotd runs the MILP in a worker thread, the simulator answers after a
virtual delay. The answer comes back as ``Solved``; a plan (``bundles.Think``) likewise
(``Thinker``), as ``Thought``. ``update`` feeds ``ProfileChanged`` (``PATCH /robot``): a
market robot whose capacity shrank withdraws its worst tasks, a proposing robot publishes
its new capacity and the allocation is re-solved, a bundle bidder re-values its bundles.

The same ``Bidder`` runs in robotd (``robotd.agent.RobotAgent`` adds the robot's hooks)
and in the simulator (``flotilla.chaos``).
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Callable
from dataclasses import replace
from functools import partial
from typing import Any

from alloc.allocation import get_provisional
from alloc.bundles import Think, Thought, plan
from alloc.market import Allocator, Committed, ProfileChanged, SubmitTxs
from alloc.problem import Problem
from alloc.propose import Prepare, Solve, Solved, Tick
from alloc.simulation import Agent, make_agent
from alloc.utility import RobotProfile, get_playable_roles
from chain.exceptions import ChainError
from chain.model import CommittedBlock
from chain.node import Node, PeerLog
from chain.replica import Replica

_log = logging.getLogger("flotilla.robot")
TICK_MS = 1000

Solver = Callable[[Problem, Callable[[dict[str, str]], None]], None]
Thinker = Callable[[Think, Callable[[Thought], None]], None]


def think_inline(think: Think, done: Callable[[Thought], None]) -> None:
    done(plan(think))


class Bidder:
    def __init__(
        self,
        node: Node,
        profile: RobotProfile,
        solver: Solver,
        prepare: Callable[[], None] | None = None,
        thinker: Thinker = think_inline,
    ) -> None:
        self.node = node
        self.profile = profile
        self.solver = solver
        self.prepare = prepare  # load the solver ahead of its first problem
        self.thinker = thinker
        self._ticking = False
        self.allocators: dict[str, Agent] = {}
        # Per chain: plans and problems on their way, the height the allocator last
        # took, the height this robot last said it answered (``chain.ready``).
        self._pending: Counter[str] = Counter()
        self._taken: dict[str, int] = {}
        self._said: dict[str, int] = {}
        self._depth = 0  # (effects within effects: say it once all are carried out)
        self.log = PeerLog(_log, {"peer": node.name})
        node.observers.append(self.on_block)

    def _allocator(self, rep: Replica) -> Agent:
        alloc = self.allocators.get(rep.local_id)
        if alloc is None:
            alloc = self.allocators[rep.local_id] = make_agent(rep.state.strategy, self.profile)
        return alloc

    def on_block(self, rep: Replica, cblock: CommittedBlock, live: bool) -> None:
        if live:
            self.on_commit(rep)

    def on_commit(self, rep: Replica) -> None:
        if rep.private or not self.node.is_member(rep):
            return
        event = Committed(rep.state, in_flight=self.node.has_outbox(rep.local_id))
        self._taken[rep.local_id] = rep.state.height
        self._execute(rep, self._decide(self._allocator(rep), event))
        self.after_commit(rep)

    def after_commit(self, rep: Replica) -> None:
        """What else follows a block (robotd tells the robot's software of its tasks)."""

    def kick(self) -> None:
        """Plan on every chain as it is now (at start-up, after a reload), and tell the
        proposing and bundle allocators every second that time goes by."""
        for rep in list(self.node.replicas.values()):
            self.on_commit(rep)
        if not self._ticking:
            self._ticking = True
            self.node.later(TICK_MS, self._tick)

    def _tick(self) -> None:
        try:
            for local_id, alloc in list(self.allocators.items()):
                rep = self.node.replicas.get(local_id)
                if rep is not None and not isinstance(alloc, Allocator):
                    self._execute(rep, self._decide(alloc, Tick()))
        finally:
            self.node.later(TICK_MS, self._tick)

    def update(self, **changes: Any) -> RobotProfile:
        self.profile = replace(self.profile, **changes)
        for local_id, alloc in list(self.allocators.items()):
            rep = self.node.replicas.get(local_id)
            if rep is None:
                del self.allocators[local_id]
                continue
            event = Committed(rep.state, in_flight=self.node.has_outbox(local_id))
            self._execute(rep, self._decide(alloc, event))
            self._execute(rep, self._decide(alloc, ProfileChanged(self.profile)))
        return self.profile

    def _decide(self, alloc: Agent, event: Any) -> list[Any]:
        """The allocator's answer to ``event`` (timed: ``chain.meter``)."""
        with self.node.meter.stage("allocator"):
            return alloc.on_event(event)

    def _execute(self, rep: Replica, effects: list[Any]) -> None:
        self._depth += 1
        try:
            self._carry_out(rep, effects)
        finally:
            self._depth -= 1
        if not self._depth:
            self._say_ready(rep)

    def _say_ready(self, rep: Replica) -> None:
        """Once the allocator has taken the head and has nothing on its way, the
        validators hear that this robot answered it (``chain.ready``): its
        transactions on it are sent, the next block need not wait for more."""
        local_id, height = rep.local_id, rep.state.height
        if (
            self._pending[local_id]
            or self._taken.get(local_id) != height
            or self._said.get(local_id) == height
        ):
            return
        if self.node.ready(rep):
            self._said[local_id] = height

    def _carry_out(self, rep: Replica, effects: list[Any]) -> None:
        for effect in effects:
            if isinstance(effect, SubmitTxs):
                try:
                    # Made again from the chain after a restart: no wait for the disk.
                    self.node.submit(rep.local_id, list(effect.payloads), durable=False)
                except ChainError as exc:
                    # The state moved under the plan; the next commit re-plans.
                    self.log.warning("allocator move refused on %s: %s", rep.local_id, exc)
                    self._allocator(rep).in_flight = False
            elif isinstance(effect, Solve):
                answer = partial(self._solved, rep.local_id, effect.problem.key)
                self._on_its_way(rep.local_id, partial(self.solver, effect.problem), answer)
            elif isinstance(effect, Think):
                answer = partial(self._answer, rep.local_id)
                self._on_its_way(rep.local_id, partial(self.thinker, effect), answer)
            elif isinstance(effect, Prepare) and self.prepare is not None:
                self.prepare()

    def _on_its_way(
        self,
        local_id: str,
        start: Callable[[Callable[[Any], None]], None],
        answer: Callable[[Any], None],
    ) -> None:
        """Start a plan or a problem that answers by calling back (at once, or later from
        another thread's result): on its way, for ``_say_ready``, until it does or fails
        to start."""
        answered = False

        def done(result: Any) -> None:
            nonlocal answered
            if answered:
                return  # (once: a second answer would count it as never on its way)
            answered = True
            self._pending[local_id] -= 1
            answer(result)

        self._pending[local_id] += 1
        try:
            start(done)
        except BaseException:
            if not answered:
                self._pending[local_id] -= 1
            raise

    def _solved(self, local_id: str, key: str, assignments: dict[str, str]) -> None:
        self._answer(local_id, Solved(key, assignments))

    def _answer(self, local_id: str, answer: Solved | Thought) -> None:
        rep = self.node.replicas.get(local_id)
        alloc = self.allocators.get(local_id)
        if rep is None or alloc is None:
            return
        self._execute(rep, self._decide(alloc, answer))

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
