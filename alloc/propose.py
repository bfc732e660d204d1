"""The default strategy, ``propose``: verifiable allocations instead of an auction.

1. Each robot publishes a ``declare`` transaction: its capacity and its utility for every
   leaf it can play (it republishes when its capacity or position changes).
2. Any member may ``propose`` a whole allocation. Every peer checks it with the chain's
   rules (structure, all or nothing, roles via the declarations, capacity) and computes
   its value; it enters the chain only when it is worth more than the standing one. So a
   faulty or malicious proposer can make the allocation no worse, only better.
3. A robot posts ``agree`` once it accepts the standing allocation; the allocation is final
   when every robot has agreed on the latest change.

Solving is what costs (a MILP), checking a proposal is linear (the rules do it on every
peer), so not every robot solves. The robots are ranked by a hash of their name, the task
ids and the robots lost (``get_rank``): the rank is known as soon as the tasks are, so the
first ``SOLVERS`` load their solver (``Prepare``) while the others declare. Once every robot
not lost has declared (the problem has settled: solving earlier is wasted work), those
solve it (``Solve`` effect, answered by ``Solved``: the shell runs the solver off the
event loop, the simulator inline): the first proposes, the others audit. A solver proposes
only once every solver ranked before it has agreed (so they do not all send the same
proposal; a better solution is never lost, only delayed) and agrees when it cannot beat
the standing allocation. Every other robot agrees as soon as a proposal made for the
current problem stands, or once all the solvers have agreed (the standing one is still the
best they know). The rank changes with every mission and every robot lost, so no robot is
the solver for good; an allocation is short of the optimum only when all ``SOLVERS``
robots of its problem are faulty (or their solver stopped early). Waiting never blocks for
good (``Tick``, every second): a problem unchanged for ``SETTLE_TICKS`` is solved even if
some robot never declared (one that has not joined, say), and a solver proposes after
``TURN_TICKS`` more for each solver before it that has not agreed (a silent first solver
delays the proposal by seconds; ``final`` waits for it as for any robot that never agrees,
until it is lost or removed). Declarations outlive a mission, so on a chain's later
missions "every robot has declared" is true at once, and the solvers may solve once for
each re-declaration: three solvers' work, not the fleet's.

Events in: ``Committed(state, in_flight)``, ``ProfileChanged(profile)``,
``Solved(key, assignments)``, ``Tick()``. Effects out: ``SubmitTxs(payloads)``, ``Solve(problem)``,
``Prepare()``.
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


@dataclass(frozen=True, slots=True)
class Prepare:
    """This robot will solve the problem once it has settled: load the solver now."""


@dataclass(frozen=True, slots=True)
class Tick:
    """A second went by (the shell's timer; the simulator's clock)."""


Effect = SubmitTxs | Solve | Prepare

SOLVERS = 3  # robots that solve each problem: one proposes, the others audit
SETTLE_TICKS = 2  # a problem unchanged this long is solved, declared by all or not
TURN_TICKS = 2  # and a solver waits this long more for each solver ranked before it


def get_rank(state: ChainState) -> list[str]:
    """The robots not lost, in the order they solve and propose. The order is drawn from
    what the mission and the fleet are (the task ids, the robots lost), not from the
    declarations: it is known from the moment the tasks are, so the solvers can get ready
    while the others declare, and it stays the same through the proposals."""
    basis = f"{','.join(sorted(state.tasks))}|{','.join(sorted(state.lost))}"

    def priority(name: str) -> str:
        return hashlib.sha256(f"{name}|{basis}".encode()).hexdigest()

    return sorted(state.active_robots(), key=priority)


def get_solvers(state: ChainState) -> list[str]:
    return get_rank(state)[:SOLVERS]


def is_settled(state: ChainState) -> bool:
    """Every robot not lost has declared: the problem is worth solving."""
    return all(r in state.declarations for r in state.active_robots())


def may_propose(state: ChainState, me: str, solvers: list[str]) -> bool:
    """Every solver ranked before ``me`` (one of ``get_solvers(state)``) has agreed."""
    return all(r in state.agreed for r in solvers[: solvers.index(me)])


@dataclass(slots=True)
class Proposer:
    """One robot's ``propose`` allocator on one chain."""

    profile: RobotProfile
    state: ChainState | None = None
    in_flight: bool = False
    solving: str | None = None
    solution: tuple[str, dict[str, str]] | None = None
    prepared: bool = False
    quiet: int = 0  # ticks since the problem last changed
    quiet_at: int = -1  # the problem height they are counted from

    def on_event(self, event: Committed | ProfileChanged | Solved | Any) -> list[Effect]:
        if isinstance(event, Committed):
            self.state = event.state
            self.in_flight = event.in_flight
            if event.state.problem_height != self.quiet_at:
                self.quiet, self.quiet_at = 0, event.state.problem_height
        elif isinstance(event, Tick):
            if self.state is None or self.quiet > SETTLE_TICKS + TURN_TICKS * SOLVERS:
                return []  # nothing left to wait for
            self.quiet += 1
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
        if me in state.paused:  # it declares and proposes again once resumed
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
        solvers = get_solvers(state)
        if not is_settled(state) and self.quiet < SETTLE_TICKS:
            if me in solvers and not self.prepared:
                self.prepared = True
                return [Prepare()]
            return []
        if me in state.agreed:
            return []
        if me not in solvers:
            best = state.best
            if (best is not None and best.height >= state.problem_height) or all(
                r in state.agreed for r in solvers
            ):
                return self._submit([{"kind": "agree", "basis": state.last_change}])
            return []  # the solvers have not spoken yet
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
            waited = self.quiet >= SETTLE_TICKS + TURN_TICKS * solvers.index(me)
            if may_propose(state, me, solvers) or waited:
                return self._submit([{"kind": "propose", "assignments": assignments}])
            return []  # a solver ranked earlier may still propose
        return self._submit([{"kind": "agree", "basis": state.last_change}])
