"""The default strategy: declarations, verified proposals, and the optimum it reaches."""

from __future__ import annotations

import random
from dataclasses import replace

import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from alloc.allocation import compute_allocation
from alloc.market import Committed, SubmitTxs
from alloc.optimum import solve_optimum
from alloc.problem import Problem
from alloc.propose import Proposer, Solve, Solved, get_rank
from alloc.simulation import Simulation, simulate, true_value
from alloc.utility import RobotProfile
from chain.exceptions import InvalidTransaction
from chain.rules import apply_block, apply_tx, genesis_state
from chain.structure import validate_assignment
from tests.scenario import (
    CASE_STUDY_MISSION,
    CASE_STUDY_PROFILES,
    ROBOTS,
    UAV1,
    UAV2,
    case_study,
)
from tests.strategies import ROLES, brute_force, enumerable, instances, shuffled_split

DECLARED = {
    "USV1": {"t1": 5000},
    "UAV1": {"t2": 5000, "t3": 2000},
    "UAV2": {"t2": 4000, "t3": 3000},
}


def declared_case_study():
    sc = case_study(strategy="propose")
    sc.commit([
        sc.tx(ROBOTS[r], {"kind": "declare", "max_tasks": 1, "utilities": u}) for r, u in DECLARED.items()
    ])  # fmt: skip
    return sc


def test_a_better_proposal_stands_and_an_equal_one_is_refused() -> None:
    sc = declared_case_study()
    first = {"t1": "USV1", "t2": "UAV2", "t3": "UAV1"}  # worth 5 + 4 + 2 = 11
    sc.commit([sc.tx(UAV2, {"kind": "propose", "assignments": first})])
    assert sc.state.best is not None
    assert sc.state.best.value_milli == 11000
    assert sc.state.best.proposer == "UAV2"
    better = {"t1": "USV1", "t2": "UAV1", "t3": "UAV2"}  # 13
    again = sc.tx(UAV1, {"kind": "propose", "assignments": first})
    with pytest.raises(InvalidTransaction, match="does not beat"):
        apply_tx(sc.state, again, sc.state.height + 1)
    sc.seqs["UAV1"] -= 1
    sc.commit([sc.tx(UAV1, {"kind": "propose", "assignments": better})])
    assert sc.state.best.value_milli == 13000
    assert compute_allocation(sc.state).assignments == better


@pytest.mark.parametrize(
    ("assignments", "needle"),
    [
        ({"t1": "UAV1"}, "has not declared"),
        ({"t2": "UAV1", "t3": "UAV1"}, "capacity is 1"),
        ({"t9": "UAV1"}, "no atomic task"),
        ({"t2": "org"}, "has not declared"),
    ],
)
def test_invalid_proposals_never_enter_a_block(assignments: dict, needle: str) -> None:
    sc = declared_case_study()
    tx = sc.tx(UAV1, {"kind": "propose", "assignments": assignments})
    with pytest.raises(InvalidTransaction, match=needle):
        apply_tx(sc.state, tx, sc.state.height + 1)


def test_market_moves_are_refused_on_a_propose_chain() -> None:
    sc = declared_case_study()
    tx = sc.tx(UAV1, {"kind": "bid", "task": "t2", "value_milli": 1, "robot": "UAV1"})
    with pytest.raises(InvalidTransaction, match="market strategy"):
        apply_tx(sc.state, tx, sc.state.height + 1)


def test_a_new_declaration_revalues_or_shrinks_the_standing_allocation() -> None:
    sc = declared_case_study()
    sc.commit(
        [
            sc.tx(
                UAV1, {"kind": "propose", "assignments": {"t1": "USV1", "t2": "UAV1", "t3": "UAV2"}}
            )
        ]
    )
    sc.commit(
        [sc.tx(UAV2, {"kind": "declare", "max_tasks": 1, "utilities": {"t2": 4000, "t3": 1000}})]
    )
    assert sc.state.best is not None
    assert sc.state.best.value_milli == 11000  # re-valued
    sc.commit(
        [sc.tx(UAV2, {"kind": "declare", "max_tasks": 0, "utilities": {"t2": 4000, "t3": 1000}})]
    )
    # UAV2 can no longer hold t3: the standing allocation keeps the rest, without it
    assert sc.state.best is not None
    assert dict(sc.state.best.assignments) == {"t1": "USV1", "t2": "UAV1"}
    assert sc.state.best.value_milli == 10000


def test_proposer_declares_solves_proposes_in_turn_then_agrees() -> None:
    sc = case_study(strategy="propose")
    agents = {name: Proposer(p) for name, p in CASE_STUDY_PROFILES.items()}
    (effect,) = agents["UAV1"].on_event(Committed(sc.state))
    assert isinstance(effect, SubmitTxs)
    assert effect.payloads[0]["kind"] == "declare"
    sc.commit(
        [
            sc.tx(ROBOTS[r], {"kind": "declare", "max_tasks": 1, "utilities": u})
            for r, u in DECLARED.items()
        ]
    )
    first, second = get_rank(sc.state)[:2]
    solve_effect = agents[second].on_event(Committed(sc.state))
    assert isinstance(solve_effect[0], Solve)
    problem = solve_effect[0].problem
    answer = solve_optimum(problem).assignments
    assert agents[second].on_event(Solved(problem.key, answer)) == []  # not its turn yet
    agents[first].on_event(Committed(sc.state))
    (proposal,) = agents[first].on_event(Solved(problem.key, answer))
    assert proposal.payloads[0] == {"kind": "propose", "assignments": answer}
    sc.commit([sc.tx(ROBOTS[first], proposal.payloads[0])])
    # the problem is unchanged, so it knows it cannot do better: it agrees
    (agree,) = agents[second].on_event(Committed(sc.state))
    assert agree.payloads[0] == {"kind": "agree", "basis": sc.state.last_change}


@pytest.mark.parametrize("strategy", ["propose", "market", "bundles"])
def test_a_capacity_change_makes_the_allocation_adapt(strategy: str) -> None:
    mission = {
        "regions": {"a": [0, 0]},
        "roles": ROLES,
        "tasks": [
            {"id": f"t{i}", "name": "job", "region": "a", "role": "mapper", "reward": 10}
            for i in range(3)
        ],
    }
    a = RobotProfile("A", frozenset({"fly", "camera"}), 3, utilities={"t0": 9, "t1": 8, "t2": 7})
    b = RobotProfile("B", frozenset({"fly", "camera"}), 3, utilities={"t0": 1, "t1": 1, "t2": 1})
    sim = Simulation(mission, [a, b], strategy)
    sim.run()
    assert sim.result().assignments == {"t0": "A", "t1": "A", "t2": "A"}
    sim.change(replace(a, max_tasks=1))  # A's battery runs low
    assert sim.result().status == "bidding"
    sim.run()
    result = sim.result()
    assert result.status == "final"
    assert result.assignments == {"t0": "A", "t1": "B", "t2": "B"}


@pytest.mark.parametrize("strategy", ["propose", "market", "bundles"])
def test_a_capacity_change_mid_auction(strategy: str) -> None:
    """A's capacity drops from 3 to 1 after the first round, before anything is final: A
    keeps its best task (t0, worth 9 to it), B takes the others (worth 1 each to B): 11,
    the best there is (A on t1 instead would give 8 + 2)."""
    mission = {
        "regions": {"a": [0, 0]},
        "roles": ROLES,
        "tasks": [
            {"id": f"t{i}", "name": "job", "region": "a", "role": "mapper"} for i in range(3)
        ],
    }
    a = RobotProfile("A", frozenset({"fly", "camera"}), 3, utilities={"t0": 9, "t1": 8, "t2": 7})
    b = RobotProfile("B", frozenset({"fly", "camera"}), 3, utilities={"t0": 1, "t1": 1, "t2": 1})
    sim = Simulation(mission, [a, b], strategy)
    assert sim.step()
    assert sim.result().status == "bidding"
    sim.change(replace(a, max_tasks=1))
    sim.run()
    result = sim.result()
    assert result.status == "final"
    assert result.assignments == {"t0": "A", "t1": "B", "t2": "B"}
    assert result.value_milli == 11_000


@settings(max_examples=40, deadline=None)
@given(instances())
def test_propose_reaches_the_optimum_and_every_peer_agrees(instance: tuple) -> None:
    mission, robots = instance
    result = simulate(mission, robots, "propose")
    assert result.status == "final"
    state = result.state
    profiles = {r.name: r for r in robots}
    problem = Problem.from_profiles(state, profiles)
    assume(enumerable(problem))
    assert result.value_milli == brute_force(problem)
    validate_assignment(state.tasks, result.assignments)
    assert result.rejected == 0  # turn-taking: no wasted proposals


@settings(max_examples=40, deadline=None)
@given(instances(), st.randoms(use_true_random=False))
def test_market_always_ends_on_a_valid_allocation(instance: tuple, rng: random.Random) -> None:
    mission, robots = instance

    sim = Simulation(mission, robots, "market", reorder=shuffled_split(rng))
    sim.run()
    result = sim.result()
    assert result.status == "final"
    state = result.state
    validate_assignment(state.tasks, result.assignments)
    profiles = {r.name: r for r in robots}
    load: dict[str, int] = {}
    for robot in result.assignments.values():
        load[robot] = load.get(robot, 0) + 1
    assert all(load[r] <= profiles[r].max_tasks for r in load)
    assert result.value_milli == true_value(state, profiles, result.assignments)
    # the same chain, replayed from its genesis as another peer would, gives the same allocation
    replay = genesis_state(sim.log.genesis)
    for block in sim.log.blocks:
        replay = apply_block(replay, block)
    assert replay.state_root == state.state_root
    assert compute_allocation(replay) == compute_allocation(state)


def test_the_case_study_under_the_default_strategy() -> None:
    mission = CASE_STUDY_MISSION
    result = simulate(mission, list(CASE_STUDY_PROFILES.values()))
    assert result.assignments == {"t1": "USV1", "t2": "UAV1", "t3": "UAV2"}
    assert result.value_milli == 13000


@pytest.mark.parametrize("strategy", ["propose", "market", "bundles"])
def test_a_position_change_makes_the_allocation_adapt(strategy: str) -> None:
    mission = {
        "regions": {"north": [0, 100], "south": [0, 0]},
        "roles": ROLES,
        "tasks": [
            {"id": "n1", "name": "photo", "region": "north", "role": "mapper", "reward": 120}
        ],
    }
    a = RobotProfile("A", frozenset({"fly", "camera"}), 1, position=(0.0, 90.0))
    b = RobotProfile("B", frozenset({"fly", "camera"}), 1, position=(0.0, 10.0))
    sim = Simulation(mission, [a, b], strategy)
    sim.run()
    assert sim.result().assignments == {"n1": "A"}
    sim.change(replace(a, position=(0.0, -50.0)))  # A flies away: B is nearer now
    sim.run()
    result = sim.result()
    assert result.status == "final"
    assert result.assignments == {"n1": "B"}


def test_a_declaration_is_worked_out_again_when_what_it_reads_changed() -> None:
    # declaration_of keeps each robot's last declaration while its profile and the
    # leaves, roles, regions and its membership it reads stay equal.
    from alloc.problem import declaration_of
    from alloc.utility import compute_utility
    from chain.model import Declaration, Member

    def by_definition(profile: RobotProfile, state) -> Declaration:  # type: ignore[no-untyped-def]
        utilities = {}
        for leaf in state.leaves.values():
            u = compute_utility(profile, leaf, state)
            if u is not None:
                utilities[leaf.id] = u
        return Declaration(profile.max_tasks, utilities)

    s0 = case_study(strategy="propose").state
    profile = replace(CASE_STUDY_PROFILES["UAV1"], utilities={})  # (by distance)
    region, role = s0.leaves["t2"].region, s0.leaves["t2"].role
    me = s0.members["UAV1"]
    s1 = replace(s0, regions={**s0.regions, region: (99_000, -4_000)})
    s2 = replace(s0, roles={**s0.roles, role: ("teleport",)})
    s3 = replace(s0, members={**s0.members, "UAV1": Member(me.name, me.key, me.kind, ())})
    moved = replace(profile, position=(7.0, 7.0))
    for state, p in [(s0, profile), (s1, profile), (s2, profile), (s3, profile), (s0, profile),
                     (s0, moved), (s0, profile)]:  # fmt: skip
        assert declaration_of(p, state) == by_definition(p, state)
    assert by_definition(profile, s1) != by_definition(profile, s0)  # (each change tells)
    assert by_definition(profile, s2) != by_definition(profile, s0)
    assert by_definition(profile, s3) != by_definition(profile, s0)
    assert by_definition(moved, s0) != by_definition(profile, s0)
