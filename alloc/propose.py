"""The default strategy, ``propose``: verifiable allocations instead of an auction.

1. Each robot publishes a ``declare`` transaction: its capacity and its utility for every
   leaf it can play (it republishes when its capacity or position changes).
2. Any member may ``propose`` a whole allocation. Every peer checks it with the chain's
   rules (structure, all or nothing, roles via the declarations, capacity) and computes
   its value; it enters the chain only when it is worth more than the standing one. So a
   faulty or malicious proposer can make the allocation no worse, only better.
3. A robot that cannot beat the standing allocation posts ``agree``; the allocation is
   final when every robot has agreed on the latest change.

Each robot solves the problem itself (``Solve`` effect, answered by ``Solved``: the shell
runs the solver off the event loop, the simulator inline). So that the robots do not all
send the same proposal, they take turns: robots are ranked by a hash of their name and the
height of the last change, and a robot proposes only once every robot ranked before it has
agreed (or when it is first). A better solution is therefore never lost, only delayed.

Events in: ``Committed(state, in_flight)``, ``ProfileChanged(profile)``,
``Solved(key, assignments)``. Effects out: ``SubmitTxs(payloads)``, ``Solve(problem)``.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Any

from alloc.market import Committed, ProfileChanged, SubmitTxs
from alloc.problem import Problem, declaration_of
from alloc.utility import RobotProfile
from chain.exceptions import InvalidTransaction
from chain.model import ChainState


@dataclass(frozen=True, slots=True)
class Solve:
    problem: Problem


@dataclass(frozen=True, slots=True)
class Solved:
    key: str
    assignments: dict[str, str]


Effect = SubmitTxs | Solve


def get_rank(state: ChainState) -> list[str]:
    """The order in which declared robots may propose at the current change."""

    def priority(name: str) -> str:
        return hashlib.sha256(f"{name}|{state.last_change}".encode()).hexdigest()

    return sorted((r for r in state.active_robots() if r in state.declarations), key=priority)


def may_propose(state: ChainState, me: str) -> bool:
    rank = get_rank(state)
    if me not in rank:
        return False
    return all(r in state.agreed for r in rank[: rank.index(me)])


@dataclass(slots=True)
class Proposer:
    """One robot's ``propose`` allocator on one chain."""

    profile: RobotProfile
    state: ChainState | None = None
    in_flight: bool = False
    solving: str | None = None
    solution: tuple[str, dict[str, str]] | None = None

    def on_event(self, event: Committed | ProfileChanged | Solved | Any) -> list[Effect]:
        if isinstance(event, Committed):
            self.state = event.state
            self.in_flight = event.in_flight
        elif isinstance(event, ProfileChanged):
            self.profile = event.profile
        elif isinstance(event, Solved):
            if event.key == self.solving:
                self.solving = None
            self.solution = (event.key, event.assignments)
        return self._step()

    def _submit(self, payloads: list[dict[str, Any]]) -> list[Effect]:
        self.in_flight = True
        return [SubmitTxs(tuple(payloads))]

    def _step(self) -> list[Effect]:
        state, me = self.state, self.profile.name
        if self.in_flight or state is None or me not in state.members or not state.tasks:
            return []
        mine = declaration_of(self.profile, state)
        if state.declarations.get(me) != mine:
            return self._submit(
                [
                    {
                        "kind": "declare",
                        "max_tasks": mine.max_tasks,
                        "utilities": dict(mine.utilities),
                    }
                ]
            )
        problem = Problem.from_state(state)
        if self.solution is None or self.solution[0] != problem.key:
            if self.solving == problem.key:
                return []  # the answer is on its way
            self.solving = problem.key
            return [Solve(problem)]
        assignments = self.solution[1]
        standing = state.best.value_milli if state.best is not None else 0
        try:
            value = problem.value(assignments)
        except InvalidTransaction:
            value = standing  # a solver answer that fails the rules is never proposed
        if value > standing:
            if may_propose(state, me):
                return self._submit([{"kind": "propose", "assignments": assignments}])
            return []  # a robot ranked earlier may still propose
        if me not in state.agreed:
            return self._submit([{"kind": "agree", "basis": state.last_change}])
        return []
