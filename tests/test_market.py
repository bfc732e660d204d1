"""The allocation mechanism: the paper's case study, determinism, and the market's laws."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from alloc.allocation import compute_allocation
from alloc.market import Allocator, Committed, ProfileChanged, SubmitTxs, plan_moves
from alloc.utility import RobotProfile, compute_utility, get_playable_roles
from chain.crypto import Signer
from chain.model import Tx
from tests.scenario import (
    CASE_STUDY_PROFILES,
    CASE_STUDY_SETUP,
    ROBOTS,
    UAV1,
    UAV2,
    USV1,
    Scenario,
    actor,
    case_study,
)


def run_market(
    sc: Scenario,
    profiles: dict[str, RobotProfile],
    signers: dict[str, Signer],
    order: st.DataObject | None = None,
    max_rounds: int = 500,
) -> list[list[str]]:
    """Let every robot act on the same state, commit their moves (in an order drawn by
    ``order``, one block or several), repeat until no robot has anything to do."""
    allocators = {name: Allocator(p) for name, p in profiles.items()}
    log: list[list[str]] = []
    for _ in range(max_rounds):
        batches: list[list[Tx]] = []
        for name, alloc in allocators.items():
            for effect in alloc.on_event(Committed(sc.state, in_flight=False)):
                assert isinstance(effect, SubmitTxs)
                batches.append([sc.tx(signers[name], p) for p in effect.payloads])
        if not batches:
            return log
        if order is not None:
            batches = order.draw(st.permutations(batches))
            cut = order.draw(st.integers(min_value=1, max_value=len(batches)))
        else:
            cut = len(batches)
        round_txs = [tx for batch in batches for tx in batch]
        log.append(
            [f"{tx.sender}:{tx.payload['kind']}:{tx.payload.get('task', '')}" for tx in round_txs]
        )
        first = [tx for batch in batches[:cut] for tx in batch]
        rest = [tx for batch in batches[cut:] for tx in batch]
        sc.commit(first)
        if rest:
            sc.commit(rest)
    raise AssertionError("the market did not settle")


def test_the_paper_case_study_bids_and_allocation() -> None:
    sc = case_study()
    log = run_market(sc, CASE_STUDY_PROFILES, ROBOTS)
    assert log[0] == ["USV1:bid:t1", "UAV1:bid:t2", "UAV2:bid:t2"]
    assert log[1] == ["USV1:agree:", "UAV1:agree:", "UAV2:withdraw:t2", "UAV2:bid:t3"]
    allocation = compute_allocation(sc.state)
    assert allocation.status == "final"
    assert allocation.assignments == {"t1": "USV1", "t2": "UAV1", "t3": "UAV2"}
    assert allocation.values_milli == {"t1": 5000, "t2": 5000, "t3": 3000}
    assert {t: s.status for t, s in allocation.tasks.items()} == dict.fromkeys(
        ("t1", "t2", "t3"), "allocated"
    )


def test_status_moves_from_idle_to_bidding_to_final() -> None:
    sc = Scenario.new()
    sc.share(USV1, UAV1, UAV2)
    assert compute_allocation(sc.state).status == "idle"
    sc.post_terms(CASE_STUDY_SETUP)
    sc.post_terms(["task(t1, collectWater, regionA, collector)"])
    assert compute_allocation(sc.state).status == "bidding"
    run_market(sc, CASE_STUDY_PROFILES, ROBOTS)
    assert compute_allocation(sc.state).status == "final"


def test_a_task_nobody_can_play_ends_unallocated() -> None:
    sc = case_study(shared=(UAV1, UAV2))
    run_market(sc, {k: v for k, v in CASE_STUDY_PROFILES.items() if k != "USV1"}, ROBOTS)
    allocation = compute_allocation(sc.state)
    assert allocation.status == "final"
    assert allocation.tasks["t1"].status == "unallocated"
    assert allocation.assignments == {"t2": "UAV1", "t3": "UAV2"}


def test_a_late_member_resets_agreement_and_takes_part() -> None:
    sc = case_study(shared=(UAV1, UAV2))
    run_market(sc, {k: v for k, v in CASE_STUDY_PROFILES.items() if k != "USV1"}, ROBOTS)
    sc.share(USV1)
    assert compute_allocation(sc.state).status == "bidding"
    run_market(sc, CASE_STUDY_PROFILES, ROBOTS)
    allocation = compute_allocation(sc.state)
    assert allocation.status == "final"
    assert allocation.assignments == {"t1": "USV1", "t2": "UAV1", "t3": "UAV2"}


def test_capacity_shrinking_at_run_time_withdraws_the_worst_task() -> None:
    sc = case_study()
    big = {
        **CASE_STUDY_PROFILES,
        "UAV1": RobotProfile("UAV1", frozenset({"fly", "camera"}), 2, utilities={"t2": 5, "t3": 4}),
    }
    run_market(sc, big, ROBOTS)
    assert compute_allocation(sc.state).assignments == {"t1": "USV1", "t2": "UAV1", "t3": "UAV1"}
    alloc = Allocator(big["UAV1"])
    assert alloc.on_event(Committed(sc.state, in_flight=False)) == []
    (effect,) = alloc.on_event(ProfileChanged(CASE_STUDY_PROFILES["UAV1"]))
    assert effect.payloads == ({"kind": "withdraw", "task": "t3", "robot": "UAV1"},)


def test_utility_formula_and_roles() -> None:
    sc = case_study()
    profile = RobotProfile(
        "UAV2", frozenset({"fly", "camera"}), 1, position=(30.0, 10.0), cost_per_unit=0.5
    )
    leaf = sc.state.leaves["t3"]  # regionB at (40, 10), reward 0
    assert compute_utility(profile, leaf, sc.state) == -5000
    assert compute_utility(profile, sc.state.leaves["t1"], sc.state) is None  # cannot collect
    assert get_playable_roles(profile, sc.state.roles) == ["mapper"]


def test_a_robot_that_is_not_a_member_does_nothing() -> None:
    sc = case_study(shared=(UAV1,))
    assert plan_moves(sc.state, CASE_STUDY_PROFILES["UAV2"]) == []


# --- properties ------------------------------------------------------------------------

bid_values = st.integers(min_value=1, max_value=6)


@settings(max_examples=40, deadline=None)
@given(st.data())
def test_any_order_of_the_same_bids_gives_the_same_allocation(data: st.DataObject) -> None:
    bids = data.draw(
        st.lists(
            st.tuples(st.sampled_from(["USV1", "UAV1", "UAV2"]), st.sampled_from(["t1", "t2", "t3"]), bid_values),
            min_size=1, max_size=9, unique_by=lambda b: (b[0], b[1]),
        )
    )  # fmt: skip
    outcomes = set()
    for _ in range(3):
        sc = case_study()
        shuffled = data.draw(st.permutations(bids))
        txs = [
            sc.tx(
                ROBOTS[robot],
                {"kind": "bid", "task": task, "value_milli": v * 1000, "robot": robot},
            )
            for robot, task, v in shuffled
        ]
        cut = data.draw(st.integers(min_value=1, max_value=len(txs)))
        sc.commit(txs[:cut])
        if txs[cut:]:
            sc.commit(txs[cut:])
        outcomes.add(tuple(sorted(compute_allocation(sc.state).assignments.items())))
    assert len(outcomes) == 1
    (assignments,) = outcomes
    for task, robot in assignments:
        best = max(v for r, t, v in bids if t == task)
        assert (robot, task, best) in bids
        assert robot == min(r for r, t, v in bids if t == task and v == best)


@st.composite
def missions(draw: st.DrawFn) -> tuple[list[str], dict[str, RobotProfile]]:
    n_tasks = draw(st.integers(min_value=1, max_value=8))
    n_robots = draw(st.integers(min_value=1, max_value=5))
    caps = [["fly", "camera"], ["sail", "waterCollector"]]
    terms = [
        f"task(t{i}, job, regionA, {draw(st.sampled_from(['mapper', 'collector']))})"
        for i in range(n_tasks)
    ]
    profiles = {}
    for r in range(n_robots):
        name = f"R{r}"
        kind = draw(st.sampled_from([*caps, caps[0] + caps[1]]))
        utilities = {f"t{i}": draw(st.integers(min_value=-2, max_value=6)) for i in range(n_tasks)}
        profiles[name] = RobotProfile(
            name, frozenset(kind), draw(st.integers(min_value=0, max_value=3)), utilities=utilities
        )
    return terms, profiles


@settings(max_examples=60, deadline=None)
@given(missions(), st.data())
def test_the_market_settles_on_a_valid_stable_allocation(
    mission: tuple, data: st.DataObject
) -> None:
    terms, profiles = mission
    signers = {name: actor(name) for name in profiles}
    sc = Scenario.new()
    sc.share(*signers.values())
    sc.post_terms(CASE_STUDY_SETUP)
    sc.post_terms(terms)
    run_market(sc, profiles, signers, order=data)
    allocation = compute_allocation(sc.state)
    assert allocation.status == "final"
    held: dict[str, int] = {}
    for leaf, robot in allocation.assignments.items():
        held[robot] = held.get(robot, 0) + 1
        u = compute_utility(profiles[robot], sc.state.leaves[leaf], sc.state)
        assert u is not None and u > 0, "a robot holds a task it cannot play or does not want"
    for robot, count in held.items():
        assert count <= profiles[robot].max_tasks, "capacity exceeded"
    for profile in profiles.values():
        assert plan_moves(sc.state, profile) == [], "final, yet a robot still wants to move"
    # every standing bid is a holder's: the losers withdrew
    for leaf, book in sc.state.bids.items():
        assert list(book) == [allocation.assignments[leaf]]
