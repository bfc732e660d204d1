"""Robots lost and regained, tasks failed and done, new work: the chain's rules and both
strategies, in memory. Work a final allocation assigned is never torn up by re-planning;
it goes back to the pool only when its robot is lost, fails it or gives it up."""

from __future__ import annotations

from typing import Any

import pytest

from alloc.allocation import compute_allocation, get_provisional
from alloc.case_study import CASE_STUDY_MISSION, CASE_STUDY_PROFILES
from alloc.simulation import Simulation
from alloc.utility import RobotProfile
from chain.exceptions import InvalidTransaction
from chain.memory import actor
from chain.mission import mission_payloads
from chain.rules import apply_block, apply_tx, genesis_state, sign_tx
from chain.validators import quorum

PAPER = {"t1": "USV1", "t2": "UAV1", "t3": "UAV2"}
SPARE = RobotProfile("UAV3", frozenset({"fly", "camera"}), 1, utilities={"t2": 3, "t3": 1})
MORE = {
    "tasks": [
        {"id": "t4", "name": "takeImage", "region": "regionB", "role": "mapper", "reward": 60}
    ]
}


def case_study(strategy: str, spare: bool = False) -> Simulation:
    robots = [*CASE_STUDY_PROFILES.values(), *([SPARE] if spare else [])]
    sim = Simulation(CASE_STUDY_MISSION, robots, strategy)
    sim.run()
    assert sim.result().assignments == PAPER
    return sim


def holders_at_every_block(sim: Simulation) -> list[dict[str, str]]:
    state = genesis_state(sim.log.genesis)
    out = []
    for block in sim.log.blocks:
        state = apply_block(state, block)
        out.append(get_provisional(state))
    return out


def robot_tx(sim: Simulation, name: str, payload: dict[str, Any]) -> None:
    sim.log.commit([sim.log.tx(sim.signers[name], payload)])


def lose(sim: Simulation, robot: str) -> None:
    """Every validator (here the organisation, alone) reports the robot gone."""
    sim.log.post([{"kind": "liveness", "robot": robot, "alive": False}])


@pytest.mark.parametrize("strategy", ["propose", "market"])
def test_a_second_mission_after_final_moves_no_assigned_work(strategy: str) -> None:
    sim = case_study(strategy)
    assert dict(sim.log.state.assigned) == PAPER
    first = len(sim.log.blocks)
    sim.log.post(mission_payloads(MORE))  # t4 is worth more to UAV1 and UAV2 than theirs
    sim.run()
    result = sim.result()
    assert result.status == "final"
    assert result.assignments == PAPER  # nobody has room for t4: it waits
    assert compute_allocation(sim.log.state).tasks["t4"].status == "unallocated"
    for holders in holders_at_every_block(sim)[first:]:
        assert {k: holders.get(k) for k in PAPER} == PAPER, "assigned work moved"


@pytest.mark.parametrize("strategy", ["propose", "market"])
def test_a_lost_robot_s_task_goes_to_another_and_final_does_not_wait(strategy: str) -> None:
    sim = case_study(strategy, spare=True)
    lose(sim, "UAV1")
    state = sim.log.state
    assert state.lost == frozenset({"UAV1"}) and "t2" not in state.assigned
    del sim.agents["UAV1"]  # it is gone: it does not bid or agree
    sim.run()
    result = sim.result()
    assert result.status == "final"
    assert result.assignments == {"t1": "USV1", "t2": "UAV3", "t3": "UAV2"}


@pytest.mark.parametrize("strategy", ["propose", "market"])
def test_a_robot_back_from_lost_takes_part_again(strategy: str) -> None:
    sim = case_study(strategy)
    lose(sim, "UAV2")
    agent = sim.agents.pop("UAV2")
    sim.run()
    assert sim.result().assignments == {"t1": "USV1", "t2": "UAV1"}  # t3: nobody else can
    sim.agents["UAV2"] = agent  # it comes back: any transaction of its own says so
    sim.run()
    assert sim.log.state.lost == frozenset()
    assert sim.result().assignments == PAPER


@pytest.mark.parametrize("strategy", ["propose", "market"])
def test_a_failed_task_is_released_and_never_given_back(strategy: str) -> None:
    sim = case_study(strategy, spare=True)
    robot_tx(sim, "UAV1", {"kind": "failed", "task": "t2", "robot": "UAV1"})
    state = sim.log.state
    assert state.failed == {"t2": frozenset({"UAV1"})} and "t2" not in state.assigned
    if strategy == "market":
        back = {"kind": "bid", "task": "t2", "value_milli": 9000, "robot": "UAV1"}
    else:
        back = {"kind": "propose", "assignments": {**PAPER, "t2": "UAV1"}}
    tx = sign_tx(actor("UAV1"), state.chain_id, state.seqs["UAV1"] + 1, back)
    with pytest.raises(InvalidTransaction, match="UAV1 failed t2"):
        apply_tx(state, tx, state.height + 1)
    sim.run()
    result = sim.result()
    assert result.assignments == {"t1": "USV1", "t2": "UAV3", "t3": "UAV2"}


def test_a_task_done_frees_capacity_for_the_next() -> None:
    sim = case_study("propose")
    sim.log.post(mission_payloads(MORE))
    sim.run()
    assert "t4" not in sim.result().assignments
    robot_tx(sim, "UAV2", {"kind": "done", "task": "t3", "robot": "UAV2"})
    sim.run()
    result = sim.result()
    assert result.assignments["t3"] == "UAV2" and result.assignments["t4"] == "UAV2"


def test_losing_a_robot_takes_a_quorum_of_the_validators_and_any_sign_of_life_clears_it() -> None:
    sim = case_study("market")
    usv1 = actor("USV1")
    state = sim.log.state
    # Make USV1 a second validator, so one report is not enough (quorum of 2 is 2).
    sim.log.post([{"kind": "validators", "validators": ["org", "USV1"]}])
    sim.log.post([{"kind": "note", "data": "the new set signs from now on"}])
    state = sim.log.state
    assert state.validators == ("org", "USV1") and quorum(2) == 2
    lose(sim, "UAV2")
    assert sim.log.state.suspicions == {"UAV2": frozenset({"org"})}
    assert "UAV2" not in sim.log.state.lost
    robot_tx(sim, "UAV2", {"kind": "agree", "basis": sim.log.state.last_change})
    assert sim.log.state.suspicions == {}  # it spoke: the report lapses
    lose(sim, "UAV2")
    sim.log.commit([sim.log.tx(usv1, {"kind": "liveness", "robot": "UAV2", "alive": False})])
    assert sim.log.state.lost == frozenset({"UAV2"})
    now = sim.log.state
    by_robot = sign_tx(actor("UAV1"), now.chain_id, now.seqs["UAV1"] + 1,
                       {"kind": "liveness", "robot": "UAV2", "alive": False})  # fmt: skip
    with pytest.raises(InvalidTransaction, match="only validators may post liveness"):
        apply_tx(now, by_robot, now.height + 1)
    on_itself = sign_tx(usv1, now.chain_id, now.seqs["USV1"] + 1,
                        {"kind": "liveness", "robot": "USV1", "alive": False})  # fmt: skip
    with pytest.raises(InvalidTransaction, match="does not report on itself"):
        apply_tx(now, on_itself, now.height + 1)


TWO = {
    "regions": {"A": [0, 0]},
    "roles": {"r": ["c"]},
    "tasks": [
        {"id": "a", "name": "n", "region": "A", "role": "r"},
        {"id": "b", "name": "n", "region": "A", "role": "r"},
    ],
}


def two_robots(strategy: str) -> tuple[Any, Any, Any]:
    from chain.memory import MemoryLog

    log = MemoryLog.new(actor("org"), strategy=strategy)
    x, y = actor("X"), actor("Y")
    log.share(x, y)
    log.post(mission_payloads(TWO))
    return log, x, y


def all_agree(log: Any, *robots: Any) -> None:
    basis = log.state.last_change
    log.commit([log.tx(r, {"kind": "agree", "basis": basis}) for r in robots])


def test_a_market_holder_keeps_assigned_work_whatever_it_bids_later() -> None:
    log, x, y = two_robots("market")
    log.commit([
        log.tx(x, {"kind": "bid", "task": "a", "value_milli": 10, "robot": "X"}),
        log.tx(y, {"kind": "bid", "task": "a", "value_milli": 8, "robot": "Y"}),
    ])  # fmt: skip
    all_agree(log, x, y)
    assert log.state.assigned == {"a": "X"}
    assert dict(log.state.bids["a"]) == {"X": 10}  # the losing bid is void once final
    log.commit([log.tx(x, {"kind": "bid", "task": "a", "value_milli": 1, "robot": "X"})])
    assert get_provisional(log.state)["a"] == "X"
    late = log.tx(y, {"kind": "done", "task": "a", "robot": "Y"})
    with pytest.raises(InvalidTransaction, match="Y does not hold a"):
        apply_tx(log.state, late, log.state.height + 1)


def test_a_capacity_drop_releases_only_what_no_longer_fits_and_final_keeps_the_rest() -> None:
    log, x, y = two_robots("propose")
    log.commit([
        log.tx(x, {"kind": "declare", "max_tasks": 2, "utilities": {"a": 5000, "b": 4000}}),
        log.tx(y, {"kind": "declare", "max_tasks": 2, "utilities": {"a": 1000, "b": 1000}}),
    ])  # fmt: skip
    log.commit([log.tx(x, {"kind": "propose", "assignments": {"a": "X", "b": "X"}})])
    all_agree(log, x, y)
    assert log.state.assigned == {"a": "X", "b": "X"}
    log.commit(
        [log.tx(x, {"kind": "declare", "max_tasks": 1, "utilities": {"a": 5000, "b": 4000}})]
    )
    state = log.state
    assert state.assigned == {"a": "X"}  # b was worth less to X: released
    assert state.best is not None and dict(state.best.assignments) == {"a": "X"}
    all_agree(log, x, y)
    assert log.state.assigned == {"a": "X"}  # a later final does not wipe it


def test_work_done_by_a_robot_that_can_no_longer_declare_it_blocks_no_proposal() -> None:
    log, x, y = two_robots("propose")
    log.commit([
        log.tx(x, {"kind": "declare", "max_tasks": 2, "utilities": {"a": 5000, "b": 5000}}),
        log.tx(y, {"kind": "declare", "max_tasks": 2, "utilities": {"a": 1000, "b": 1000}}),
    ])  # fmt: skip
    log.commit([log.tx(x, {"kind": "propose", "assignments": {"a": "X", "b": "X"}})])
    log.commit([log.tx(x, {"kind": "done", "task": "a", "robot": "X"})])
    log.commit([log.tx(x, {"kind": "declare", "max_tasks": 2, "utilities": {"b": 5000}})])
    state = log.state
    assert state.best is not None and dict(state.best.assignments) == {"a": "X", "b": "X"}
    from alloc.problem import fixed_of
    from chain.structure import evaluate_proposal

    # a stays with X, worth nothing now; any allocation of b around it is valid
    assert (
        evaluate_proposal(state.tasks, state.declarations, fixed_of(state), {"a": "X", "b": "Y"})
        == 1000
    )
