"""The allocation mechanism run over an in-memory ordered log: no network, no disk.

``simulate`` posts a mission on a ``MemoryLog`` chain with the real chain rules and lets
the same allocators the daemons run (``market.Allocator``, ``propose.Proposer``,
``bundles.Trader``) play it
out: in each round every robot perceives the same committed state, and what they send
becomes the next block. It stops when a round sends nothing.

The solver of the ``propose`` strategy is a pure function of the problem, so the
simulator computes it once per problem and hands the same answer to every robot that asks
(on real robots each solves it on its own processor, at the same time).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from alloc.allocation import compute_allocation
from alloc.bundles import Think, Trader, block_quote, plan
from alloc.market import Allocator, Committed, ProfileChanged, SubmitTxs
from alloc.optimum import solve_optimum
from alloc.problem import Problem
from alloc.propose import Proposer, Solve, Solved
from alloc.utility import RobotProfile, compute_utility
from chain.memory import MemoryLog, actor
from chain.mission import mission_payloads
from chain.model import ChainState, Tx

Solver = Callable[[Problem], dict[str, str]]
Agent = Allocator | Proposer | Trader


def make_agent(strategy: str, profile: RobotProfile) -> Agent:
    """The allocator a robot runs on a chain of ``strategy``."""
    kinds: dict[str, type[Agent]] = {"propose": Proposer, "market": Allocator, "bundles": Trader}
    return kinds[strategy](profile)


@dataclass
class SimResult:
    assignments: dict[str, str]
    value_milli: int
    rounds: int
    transactions: int
    status: str
    state: ChainState
    rejected: int = 0

    def to_json(self) -> dict[str, Any]:
        return {
            "assignments": self.assignments,
            "value": self.value_milli / 1000,
            "rounds": self.rounds,
            "transactions": self.transactions,
            "status": self.status,
        }


@dataclass
class MemoSolver:
    """``solve_optimum`` once per distinct problem."""

    time_limit: float = 30.0
    cache: dict[str, dict[str, str]] = field(default_factory=dict)

    def __call__(self, problem: Problem) -> dict[str, str]:
        if problem.key not in self.cache:
            self.cache[problem.key] = solve_optimum(problem, time_limit=self.time_limit).assignments
        return self.cache[problem.key]


def true_value(
    state: ChainState, profiles: Mapping[str, RobotProfile], assignments: Mapping[str, str]
) -> int:
    """What an allocation is worth by the robots' own utilities (thousandths)."""
    total = 0
    for leaf, robot in assignments.items():
        u = compute_utility(profiles[robot], state.leaves[leaf], state)
        if u is None:
            raise ValueError(f"{robot} cannot play {leaf}")
        total += u
    return total


def setup_chain(mission: Mapping[str, Any], robots: list[RobotProfile], strategy: str) -> MemoryLog:
    log = MemoryLog.new(actor("org"), strategy=strategy)
    if robots:
        log.share(*(actor(r.name) for r in robots))
    log.post(mission_payloads(mission))
    return log


class Simulation:
    """A mission being allocated in memory; ``run`` plays rounds until nothing is sent."""

    def __init__(
        self,
        mission: Mapping[str, Any],
        robots: list[RobotProfile],
        strategy: str = "propose",
        *,
        solver: Solver | None = None,
        reorder: Callable[[list[list[Tx]]], list[list[Tx]]] | None = None,
    ) -> None:
        self.log = setup_chain(mission, robots, strategy)
        self.log.advise = block_quote  # as daemons' proposers: a bundles market in its block
        self.profiles = {r.name: r for r in robots}
        self.signers = {r.name: actor(r.name) for r in robots}
        self.solve = solver or MemoSolver()
        self.reorder = reorder
        self.agents: dict[str, Agent] = {r.name: make_agent(strategy, r) for r in robots}
        self.start_height = self.log.state.height
        self.start_txs = self.log.state.tx_count

    def _commit(self, batches: list[list[Tx]]) -> None:
        blocks = (
            self.reorder(batches) if self.reorder is not None else [[t for b in batches for t in b]]
        )
        for block in blocks:
            if block:
                self.log.commit(block, strict=False)

    def step(self) -> bool:
        """One round: every robot sees the chain and sends what it would; False when none
        had anything to send."""
        batches: list[list[Tx]] = []
        for name in sorted(self.agents):
            event = Committed(self.log.state, in_flight=False)
            payloads = run_agent(self.agents[name], event, self.solve)
            if payloads:
                batches.append([self.log.tx(self.signers[name], p) for p in payloads])
        if not batches:
            return False
        self._commit(batches)
        return True

    def run(self, max_rounds: int = 10_000) -> None:
        for _ in range(max_rounds):
            if not self.step():
                return
        raise RuntimeError(f"no end after {max_rounds} rounds")

    def change(self, profile: RobotProfile) -> None:
        """A robot's capacity or position changes at run time (``PATCH /robot``)."""
        self.profiles[profile.name] = profile
        agent = self.agents[profile.name]
        payloads = run_agent(agent, Committed(self.log.state, in_flight=False), self.solve)
        payloads += run_agent(agent, ProfileChanged(profile), self.solve)
        if payloads:
            self._commit([[self.log.tx(self.signers[profile.name], p) for p in payloads]])

    def result(self) -> SimResult:
        state = self.log.state
        allocation = compute_allocation(state)
        final = allocation.status == "final"
        return SimResult(
            assignments=allocation.assignments if final else {},
            value_milli=true_value(state, self.profiles, allocation.assignments) if final else 0,
            rounds=state.height - self.start_height,
            transactions=state.tx_count - self.start_txs,
            status=allocation.status,
            state=state,
            rejected=len(self.log.rejected),
        )


def simulate(
    mission: Mapping[str, Any],
    robots: list[RobotProfile],
    strategy: str = "propose",
    *,
    solver: Solver | None = None,
    max_rounds: int = 10_000,
    reorder: Callable[[list[list[Tx]]], list[list[Tx]]] | None = None,
) -> SimResult:
    """Run one mission to the end. ``reorder`` may shuffle and split a round's batches of
    transactions into several blocks (property tests use it)."""
    sim = Simulation(mission, robots, strategy, solver=solver, reorder=reorder)
    sim.run(max_rounds)
    return sim.result()


def run_agent(agent: Agent, event: Any, solve: Solver) -> list[dict[str, Any]]:
    """Feed one event and answer its ``Solve`` and ``Think`` effects inline; the payloads
    it submits."""
    payloads: list[dict[str, Any]] = []
    pending = [event]
    while pending:
        for effect in agent.on_event(pending.pop()):
            if isinstance(effect, Solve):
                pending.append(Solved(effect.problem.key, solve(effect.problem)))
            elif isinstance(effect, Think):
                pending.append(plan(effect))
            elif isinstance(effect, SubmitTxs):
                payloads.extend(effect.payloads)
            # (Prepare: a solver here is always ready)
    return payloads
