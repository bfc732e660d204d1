"""Price-guided bundle bids (``alloc.bundles``): every allocation is valid by the chain's
rules and never above the optimum; robots' bids are honest, feasible for them and carry
nothing but a bundle and its value; where a greedy or CBBA stops short, it reaches the
optimum; on generated missions with scarce robots it comes close to the MILP. On a chain
(strategy ``bundles``, the real rules and allocators over the in-memory log): nothing but
bundles, offers and agreements is sent, whatever order blocks take it ends final on a
valid allocation, and every peer derives the same."""

from __future__ import annotations

import dataclasses
import itertools
import math
import random
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import alloc.bundles as bundles_module
from alloc.allocation import compute_allocation
from alloc.bundles import (
    EPSILON_MILLI,
    PASS_PATIENCE,
    QUOTE_PATIENCE,
    Bid,
    Bidder,
    Branch,
    Market,
    Prices,
    Search,
    Think,
    Thought,
    Trader,
    _pick,
    auction,
    plan,
)
from alloc.market import Committed, ProfileChanged, SubmitTxs
from alloc.optimum import solve_optimum
from alloc.problem import Problem
from alloc.propose import Prepare, Tick, get_rank
from alloc.simulation import Simulation, run_agent, setup_chain, simulate
from bench.generators import GENERATORS, reference
from chain.model import ChainState, Declaration, Quote, TaskNode
from chain.rules import apply_block, genesis_state
from chain.structure import Fixed, validate_assignment
from flotilla.instances import parse_instance
from tests.scenario import (
    CASE_STUDY_MISSION,
    CASE_STUDY_PROFILES,
    ORG,
    UAV1,
    UAV2,
    USV1,
    case_study,
)
from tests.strategies import (
    brute_force,
    enumerable,
    instances,
    problems,
    shuffled_split,
    swap_problem,
)


def test_it_finds_the_swap_that_a_greedy_misses() -> None:
    problem = swap_problem()
    outcome = auction(problem)
    assert outcome.assignments == {"a": "R2", "b": "R1"}  # 17, where the greedy gets 11
    assert outcome.value_milli == 17_000


def test_a_coalition_task_needs_two_robots_and_gets_them() -> None:
    """A CN task worth more than the two robots' own atomic tasks together: each gives
    its own up and they play the CN task's two children between them."""
    cn = TaskNode("c", "c", "CN", subtasks=(TaskNode("c.1", "x", "AT"), TaskNode("c.2", "y", "AT")))
    tasks = {"c": cn, "a": TaskNode("a", "a", "AT"), "b": TaskNode("b", "b", "AT")}
    problem = Problem(
        tasks,
        {
            "R1": Declaration(1, {"c.1": 5_000, "c.2": 5_000, "a": 4_000}),
            "R2": Declaration(1, {"c.1": 5_000, "c.2": 5_000, "b": 4_000}),
        },
    )
    outcome = auction(problem)
    assert outcome.value_milli == 10_000 == solve_optimum(problem).value_milli
    assert {outcome.assignments["c.1"], outcome.assignments["c.2"]} == {"R1", "R2"}


def test_assigned_work_stays_with_its_robot() -> None:
    problem = swap_problem(Fixed(pinned={"b": "R2"}))
    outcome = auction(problem)
    assert outcome.assignments == {"a": "R1", "b": "R2"}
    assert outcome.value_milli == problem.value(outcome.assignments)


@settings(max_examples=60, deadline=None)
@given(problems())
def test_every_allocation_is_valid_and_never_above_the_optimum(instance: tuple) -> None:
    tasks, declarations = instance
    problem = Problem(tasks, declarations)
    outcome = auction(problem)
    assert outcome.value_milli == problem.value(outcome.assignments)  # valid by the rules
    assert auction(problem).bids == outcome.bids  # deterministic
    if enumerable(problem):
        assert outcome.value_milli <= brute_force(problem)


@settings(max_examples=40, deadline=None)
@given(problems())
def test_bids_are_honest_feasible_and_carry_only_a_bundle_and_its_value(
    instance: tuple,
) -> None:
    tasks, declarations = instance
    problem = Problem(tasks, declarations)
    units = {u.id: u for u in problem.units}
    assert [f.name for f in dataclasses.fields(Bid)] == ["robot", "units", "value_milli"]
    for bid in auction(problem).bids:
        own = declarations[bid.robot]
        bundle = [units[u] for u in bid.units]
        assert bid.value_milli == sum(problem.unit_value(bid.robot, u) or 0 for u in bundle)
        assert sum(problem.open_size(u) for u in bundle) <= own.max_tasks
        cn_children: dict[str, str] = {}
        for unit in bundle:
            for cn, child in unit.groups:
                assert cn_children.setdefault(cn, child) == child


def _four_tasks(fixed: Fixed | None = None) -> tuple[Market, Bidder]:
    tasks = {t: TaskNode(t, t, "AT") for t in "abcd"}
    own = Declaration(2, {"a": 5_000, "b": 4_000, "c": 3_000, "d": 2_000})
    return Market(Problem(tasks, {}, fixed or Fixed())), Bidder("R1", own)


def test_a_robot_bids_its_best_bundle_its_variants_and_then_what_else_it_could_do() -> None:
    """Its best pair, the best without each of its units, and then the best of the units
    none of those holds: what the master has of it when the best is priced out."""
    market, bidder = _four_tasks()
    bids = bidder.bids_at(market, Prices({}, {}))
    assert [(b.units, b.value_milli) for b in bids] == [
        (("a", "b"), 9_000),  # the best
        (("b", "c"), 7_000),  # the best without a
        (("a", "c"), 8_000),  # the best without b
        (("c", "d"), 5_000),  # the best of what neither a nor b is in
    ]
    assert bidder.bids_at(market, Prices({}, {}), disjoint=1) == bids[:3]
    # A bundle of what is left is bid only while its margin is worth it: c and d priced
    # at nearly what they are worth to it leave it 50 thousandths, less than ε.
    priced = Prices({"c": 3_000.0, "d": 1_950.0}, {})
    assert [b.units for b in bidder.bids_at(market, priced)] == [("a", "b"), ("b", "d"), ("a", "d")]


def test_a_robot_of_a_small_fleet_bids_more_bundles_a_round() -> None:
    """With few robots few bundles combine into whole allocations: each bids more, so that
    a round brings the master about as many as a fleet of ten's; from ten on, as many."""
    assert bundles_module.columns(5) == (12, 20)
    assert bundles_module.columns(10) == bundles_module.columns(35) == (6, 10)
    assert bundles_module.columns(0) == bundles_module.columns(1) == (60, 100)
    tasks = {f"t{i}": TaskNode(f"t{i}", "job", "AT") for i in range(30)}
    own = Declaration(1, {t: 1_000 + 10 * i for i, t in enumerate(tasks)})
    market, bidder = Market(Problem(tasks, {}, Fixed())), Bidder("R1", own)
    alone = bidder.bids_at(market, Prices({}, {}), EPSILON_MILLI, *bundles_module.columns(1))
    many = bidder.bids_at(market, Prices({}, {}), EPSILON_MILLI, *bundles_module.columns(35))
    assert (len(alone), len(many)) == (30, 10)  # capacity 1: each task is a bundle


def test_work_assigned_to_a_robot_is_in_each_bundle_of_what_else_it_could_do() -> None:
    market, bidder = _four_tasks(Fixed(pinned={"d": "R1"}))
    bids = bidder.bids_at(market, Prices({}, {}))
    assert all("d" in b.units for b in bids)
    assert [b.units for b in bids] == [("a", "d"), ("b", "d"), ("c", "d"), ("d",)]


def test_a_search_nodes_decisions_bind_the_bids_it_allows_and_those_robots_bid() -> None:
    """A root done whole or not at all, a unit a robot takes or does not: a node allows
    only the bids that keep its decisions, and a robot bids within them (what it must
    take in every bundle, what it may not in none), its best first."""
    cn = TaskNode("c", "c", "CN", subtasks=(TaskNode("c.1", "x", "AT"), TaskNode("c.2", "y", "AT")))
    tasks = {"c": cn, **{t: TaskNode(t, t, "AT") for t in "abd"}}
    market = Market(Problem(tasks, {}, Fixed()), (
        Bid("R1", ("a", "b"), 9_000), Bid("R1", ("b", "c.1"), 7_000),
        Bid("R2", ("b",), 3_000), Bid("R2", ("c.2",), 2_000),
    ))  # fmt: skip
    off = Search(0, (Branch("off", "c"),))
    assert [b.units for b in off.market(market).bids] == [("a", "b"), ("b",)]
    has = Search(0, (Branch("has", "b", "R2"),))
    assert [(b.robot, b.units) for b in has.market(market).bids] == [("R2", ("b",))]
    assert has.restrictions("R1", market) == (frozenset({"b"}), frozenset())
    assert has.restrictions("R2", market) == (frozenset(), frozenset({"b"}))
    both = Search(0, (Branch("on", "c"), Branch("not", "b", "R1")))
    assert [b.units for b in both.market(market).bids] == [("b",), ("c.2",)]  # (R2's b stays)
    own = Declaration(2, {"a": 5_000, "b": 4_000, "c.1": 3_000, "d": 2_000})
    bidder, empty = Bidder("R1", own), Market(market.public)
    assert bidder.bids_at(empty, Prices({}, {}))[0].units == ("a", "b")
    within = bidder.bids_at(empty, Prices({}, {}), search=both)
    assert within and all("b" not in b.units for b in within)
    assert within[0].units == ("a", "c.1")
    forced = bidder.bids_at(empty, Prices({}, {}), search=Search(0, (Branch("has", "d", "R1"),)))
    assert forced and all("d" in b.units for b in forced)
    assert forced[0].units == ("a", "d")


def test_a_search_node_that_does_a_root_whole_has_it_whole_in_its_master() -> None:
    """A CM root X done whole at a node is whole in its master (its column at 1), with
    the node's value its bound; while the bids cannot do it whole, the bound is -inf and
    the prices ask the robots for the unit none bids (its price a subsidy above any bid). (Weighing X above any allocation
    instead, its master had stopped at two thirds of X and called the node not whole.)"""
    x = TaskNode("X", "X", "CM", subtasks=tuple(TaskNode(f"X.{i}", "x", "AT") for i in range(3)))
    tasks = {"X": x, **{f"t{i}": TaskNode(f"t{i}", "t", "AT") for i in range(4)}}
    bids = (
        Bid("R0", ("X.1",), 10_000), Bid("R0", ("X.0",), 20_000), Bid("R0", ("X.0", "X.2"), 1_000),
        Bid("R0", ("t1",), 15_000), Bid("R1", ("X.0", "t1"), 5_000), Bid("R1", ("X.2",), 19_000),
        Bid("R1", ("t0",), 2_000), Bid("R1", ("X.1", "t1", "t2"), 19_000),
    )  # fmt: skip
    market = Market(Problem(tasks, {}, Fixed()), bids)
    for interior in (True, False):
        on = market.node(10.0, Search(0, (Branch("on", "X"),)), interior=interior)
        assert on is not None and round(on[0].bound) == 20_000 and on[3]["X"] > 1 - 1e-6
        off = market.node(10.0, Search(0, (Branch("off", "X"),)), interior=interior)
        assert off is not None and round(off[0].bound) == 17_000
    short = Market(market.public, tuple(b for b in bids if "X.2" not in b.units))
    solved = short.node(10.0, Search(0, (Branch("on", "X"),)), interior=False)
    assert solved is not None and solved[0].bound == -math.inf
    assert solved[0].units["X.2"] < -sum(b.value_milli for b in bids)  # (a subsidy)


def test_a_robot_bids_nothing_under_another_child_of_a_cn_task_it_did_work_in() -> None:
    """Work done under one child of a CN task keeps its robot from the others (the rules
    refuse an offer giving it both): it bids no unit there, and the market knows it."""
    cn = TaskNode("c", "c", "CN", subtasks=(TaskNode("c.1", "x", "AT"), TaskNode("c.2", "y", "AT")))
    tasks = {"c": cn, "a": TaskNode("a", "a", "AT")}
    market = Market(Problem(tasks, {}, Fixed(done={"c.1": "R1"})))
    units = {u.id: u for u in market.units}
    assert market.clashes("R1", units["c.2"]) and not market.clashes("R2", units["c.2"])
    assert not market.clashes("R1", units["a"])
    own = Declaration(2, {"c.1": 5_000, "c.2": 4_000, "a": 1_000})
    bids = Bidder("R1", own).bids_at(market, Prices({}, {}))
    assert bids and all("c.2" not in b.units for b in bids)
    assert Bidder("R2", own).bids_at(market, Prices({}, {}))[0].units == ("a", "c.2")


def test_a_search_goes_on_while_a_node_or_a_side_left_may_beat_the_standing_offer() -> None:
    """A node worth more than the standing offer by more than the gap, or a side still to
    visit whose parent was, keeps the search open; closed, or past its nodes, it is not."""
    assert Search(0, bound=10_000).open(9_000)
    assert not Search(0, bound=10_000).open(9_950)  # within 1 % and ε
    assert Search(0, bound=None).open(9_950)  # (its roots not yet whole: it goes on)
    side = Branch("off", "c", None, sibling=True, parent=12_000)
    assert Search(0, (side,), bound=9_000).open(9_950)
    assert not Search(0, (side,), bound=9_000).open(11_900)
    assert not Search(0, bound=10_000, closed=True).open(0)
    assert not Search(0, bound=10_000, nodes=bundles_module.SEARCH_NODES).open(0)
    data = Search(3, (side, Branch("has", "b", "R2", False, 11_000)), 4, 10_500).to_json()
    assert Search.of_json(data) == Search(
        3, (side, Branch("has", "b", "R2", False, 11_000)), 4, 10_500
    )


def test_on_a_chain_a_small_fleet_searches_past_the_bids_best_fractional_allocation() -> None:
    """Five robots (reference generator, mission 1): the bids' best fractional allocation
    is worth 108 against the optimum's 102, and the offers of the bids end at 100 (98 %);
    the proposers' search, node by node, reaches the optimum: robots pass on a node with
    nothing to add, the next node comes in the block of the last pass, and the robots agree
    once no node left may beat the standing offer."""
    mission, robots = parse_instance(GENERATORS["reference"](24, 5, 1))
    sim = Simulation(mission, robots, "bundles")
    sim.run(max_rounds=400)
    result = sim.result()
    assert result.status == "final"
    problem = Problem.from_profiles(result.state, {r.name: r for r in robots})
    assert result.value_milli == solve_optimum(problem).value_milli == 102_000
    quotes = [
        tx.payload for b in sim.log.blocks for tx in b.block.txs if tx.payload["kind"] == "quote"
    ]
    paths = [q["search"]["path"] for q in quotes]
    assert any(paths) and all(q["search"]["since"] == quotes[0]["search"]["since"] for q in quotes)
    for block in sim.log.blocks:
        txs = block.block.txs
        if any(
            t.payload["kind"] == "quote" and t.payload["basis"] < block.block.header.height
            for t in txs
        ):
            passes = {
                t.sender for t in txs if t.payload["kind"] == "agree" and "search" in t.payload
            }
            assert passes  # the last pass (or passes) of the node before
    assert not Search.of_json(quotes[-1]["search"]).open(result.value_milli)  # (so all agreed)
    assert _replayed(sim).state_root == result.state.state_root


def test_a_robot_that_passed_agrees_when_no_next_node_comes() -> None:
    """A proposer that quotes no next node (slow, or of an older version) holds nothing
    back for long: PASS_PATIENCE ticks on, each robot plans on the whole market and
    agrees, and the allocation is final."""
    mission, robots = parse_instance(GENERATORS["reference"](24, 5, 1))
    sim = Simulation(mission, robots, "bundles")

    def no_next_node(state: ChainState) -> dict | None:
        return bundles_module.block_quote(state) if state.market_height == state.height else None

    sim.log.advise = no_next_node
    sim.run(max_rounds=400)
    state = sim.log.state
    assert compute_allocation(state).status != "final"
    assert set(state.passed) == set(state.active_robots())
    for _ in range(PASS_PATIENCE):
        for name, agent in sorted(sim.agents.items()):
            payloads = run_agent(agent, Tick(), sim.solve)
            assert not payloads or all(p["kind"] == "agree" and "search" not in p for p in payloads)
            if payloads:
                sim.log.commit([sim.log.tx(sim.signers[name], p) for p in payloads], strict=False)
    sim.run(max_rounds=50)
    assert sim.result().status == "final"


@settings(max_examples=60, deadline=None)
@given(problems(), st.integers(-3, 3), st.randoms(use_true_random=False))
def test_a_robot_agrees_by_the_bound_only_when_no_offer_of_its_beats_the_standing_one(
    instance: tuple, step: int, rng: random.Random
) -> None:
    """``cannot_beat`` (LP duality: the bound at the prices plus the robot's best margin)
    lets a robot agree without its MILP. Whenever it says so, at the master's prices or
    at any others it may read (a quote rounded, shifted, stale), the robot's exact best
    offer over every bid does not beat the standing one by ε."""
    tasks, declarations = instance
    problem = Problem(tasks, declarations)
    market = Market(Problem(problem.tasks, {}, problem.fixed), tuple(auction(problem).bids))
    master = market.prices()
    shifted = Prices(
        {u: p + rng.randint(-2, 2) * EPSILON_MILLI for u, p in master.units.items()},
        {r: max(0.0, p + rng.randint(-2, 2) * EPSILON_MILLI) for r, p in master.robots.items()},
    )
    bound = market.bound_at(shifted)
    assert bound is not None  # robot surpluses of at least 0: a bound holds
    for prices in (master, Prices(shifted.units, shifted.robots, bound)):
        for name in sorted(declarations):
            bidder = Bidder(name, declarations[name])
            best = bidder.offer(market)  # every bid, no pruning
            value = best.value_milli if best is not None else 0
            standing = max(1, value + step * EPSILON_MILLI // 2)
            if bidder.cannot_beat(market, prices, standing):
                assert value < standing + EPSILON_MILLI


def test_a_robot_that_may_not_offer_yet_agrees_when_the_bound_settles_it() -> None:
    """On the case study's market at its end, with the best offer standing: a robot that
    is not to look for offers (``offering`` false) agrees at once when the bound proves
    it could not beat it, and waits when there is no standing offer to agree to."""
    sim = Simulation(CASE_STUDY_MISSION, list(CASE_STUDY_PROFILES.values()), "bundles")
    agreed_by_bound = 0
    for _ in range(40):
        state = sim.log.state
        if state.best is not None and compute_allocation(state).status != "final":
            for _name, profile in sorted(CASE_STUDY_PROFILES.items()):
                thought = plan(Think(state, profile, offering=False))
                kinds = [p["kind"] for p in thought.payloads]
                assert "offer" not in kinds
                if kinds == ["agree"]:
                    agreed_by_bound += 1
        if not sim.step():
            break
    assert agreed_by_bound > 0
    first = setup_chain(CASE_STUDY_MISSION, list(CASE_STUDY_PROFILES.values()), "bundles").state
    assert plan(Think(first, CASE_STUDY_PROFILES["UAV1"], offering=False)).payloads[0]["kind"] in (
        "bundle",
    )


def test_on_generated_missions_with_few_robots_it_comes_close_to_the_optimum() -> None:
    """Five robots for 24 tasks, where the greedy gets 87 % and CBBA half (the benchmark
    measures many more instances; this is a generous floor)."""
    for generate in GENERATORS.values():
        for seed in range(2):
            mission, robots = parse_instance(generate(24, 5, seed))
            state = setup_chain(mission, robots, "propose").state
            problem = Problem.from_profiles(state, {r.name: r for r in robots})
            best = solve_optimum(problem).value_milli
            assert auction(problem).value_milli >= 0.95 * best


# --- on a chain: the strategy ``bundles`` -----------------------------------------------

SECRET_FIELDS = {"utilities", "max_tasks", "capacity", "utility", "cost_per_unit", "position"}


def _keys(value: object) -> set[str]:
    """Every key of every object nested in ``value``."""
    if isinstance(value, dict):
        return set(value) | {k for v in value.values() for k in _keys(v)}
    if isinstance(value, list):
        return {k for v in value for k in _keys(v)}
    return set()


def _replayed(sim: Simulation) -> ChainState:
    """The chain replayed from its genesis, as another peer verifies it."""
    state = genesis_state(sim.log.genesis)
    for block in sim.log.blocks:
        state = apply_block(state, block)
    return state


def test_on_a_chain_robots_reveal_bundles_never_utilities_or_capacity() -> None:
    """Every transaction of a whole run, read back from the chain: the robots send only
    bundles, offers and agreements; no payload carries a utility table, a capacity or a
    position, a bundle only names units its robot can play, within its capacity; and the
    proposer quotes each block's market in that block (or the search's next node), last,
    pricing only units and robots."""
    mission, robots = parse_instance(GENERATORS["reference"](24, 5, 0))
    sim = Simulation(mission, robots, "bundles")
    sim.run(max_rounds=200)
    result = sim.result()
    assert result.status == "final"
    profiles = {r.name: r for r in robots}
    state = result.state
    problem = Problem.from_profiles(state, profiles)
    assert result.value_milli >= 0.97 * solve_optimum(problem).value_milli
    kinds: dict[str, int] = {}
    for block in sim.log.blocks:
        txs = block.block.txs
        for tx in txs:
            kind = tx.payload["kind"]
            if kind == "quote":
                assert tx.sender == ORG.name and tx is txs[-1]
                if tx.payload["basis"] == block.block.header.height:  # the market it moved
                    assert any(t.payload["kind"] == "bundle" or "bundle" in t.payload for t in txs)
                else:  # or the search's next node, once every robot passed on the last
                    assert any(t.payload["kind"] == "agree" and "search" in t.payload for t in txs)
                assert set(tx.payload["units"]) <= set(state.units)
                assert set(tx.payload["robots"]) <= set(profiles)
            if tx.sender not in profiles:
                continue
            kinds[kind] = kinds.get(kind, 0) + 1
            assert kind in {"bundle", "offer", "agree"}, kind
            assert not _keys(tx.payload) & SECRET_FIELDS, tx.payload
            if kind == "bundle":
                for b in tx.payload["bundles"]:
                    units = [state.units[u] for u in b["units"]]
                    size = sum(problem.open_size(u) for u in units)
                    assert b["value_milli"] == 0 or size <= profiles[tx.sender].max_tasks
                    for unit in units:
                        assert problem.unit_value(tx.sender, unit) is not None
    assert kinds["bundle"] and kinds["offer"] and kinds["agree"]
    assert any(tx.payload["kind"] == "quote" for b in sim.log.blocks for tx in b.block.txs)
    assert not state.declarations
    assert _replayed(sim).state_root == state.state_root


@settings(max_examples=30, deadline=None)
@given(instances(), st.randoms(use_true_random=False))
def test_on_a_chain_blocks_in_any_order_end_final_on_a_valid_allocation(
    instance: tuple, rng: random.Random
) -> None:
    """Robots' transactions shuffled and split over blocks: the auction still ends final,
    on an allocation valid by the rules and within the robots' capacities, never above
    the optimum, and every peer replaying the chain derives the same winners."""
    mission, robots = instance

    sim = Simulation(mission, robots, "bundles", reorder=shuffled_split(rng))
    sim.run(max_rounds=500)
    result = sim.result()
    assert result.status == "final"
    state = result.state
    validate_assignment(state.tasks, result.assignments)
    profiles = {r.name: r for r in robots}
    problem = Problem.from_profiles(state, profiles)
    assert result.value_milli == problem.value(result.assignments)  # capacities too
    if enumerable(problem):
        assert result.value_milli <= brute_force(problem)
    replay = _replayed(sim)
    assert replay.state_root == state.state_root
    assert compute_allocation(replay) == compute_allocation(state)


def test_on_a_chain_it_reaches_the_optimum_of_the_case_study() -> None:
    result = simulate(CASE_STUDY_MISSION, list(CASE_STUDY_PROFILES.values()), "bundles")
    assert result.status == "final"
    assert result.assignments == {"t1": "USV1", "t2": "UAV1", "t3": "UAV2"}
    assert result.value_milli == 13_000


def test_a_plan_that_comes_after_the_chain_moved_sends_only_its_bundles() -> None:
    """Planning takes time (LPs and MILPs, off the event loop): a plan made on an older
    state still bids its bundles (bids worth making), but neither offers nor agrees on
    what it did not see, and the robot plans again."""
    sc = case_study(strategy="bundles")
    trader = Trader(CASE_STUDY_PROFILES["UAV1"])
    prepare, think = trader.on_event(Committed(sc.state))
    assert isinstance(prepare, Prepare) and isinstance(think, Think)  # HiGHS loads first
    assert trader.on_event(Committed(sc.state)) == []  # one plan at a time
    sc.commit([sc.tx(ORG, {"kind": "note", "data": 1})])
    sc.commit([sc.tx(UAV2, {"kind": "bundle", "robot": "UAV2",
                            "bundles": [{"units": ["t3"], "value_milli": 3000}]})])  # fmt: skip
    assert trader.on_event(Committed(sc.state)) == []
    stale = Thought(
        think.basis,
        (
            {"kind": "bundle", "robot": "UAV1", "bundles": [{"units": ["t2"], "value_milli": 1}]},
            {"kind": "offer", "bids": {"UAV1": ["t2"]}},
            {"kind": "agree", "basis": think.basis},
        ),
    )
    (submit,) = trader.on_event(stale)
    assert isinstance(submit, SubmitTxs)
    assert [p["kind"] for p in submit.payloads] == ["bundle"]
    sc.commit([sc.tx(UAV1, submit.payloads[0])])
    assert get_rank(sc.state)[0] == "UAV2"  # the robot that quotes
    assert trader.on_event(Committed(sc.state)) == []  # it waits for the market's quote
    quote = {"kind": "quote", "basis": sc.state.market_height, "units": {"t2": 50}, "robots": {}}
    sc.commit([sc.tx(UAV2, quote)])
    (again,) = trader.on_event(Committed(sc.state))
    assert isinstance(again, Think) and again.basis == sc.state.last_change
    assert again.prices is not None and again.prices.units == {"t2": 50.0}


def test_a_robot_waits_for_a_quote_only_so_long() -> None:
    """No quote for the market as it is (its robot is slow, or does not quote): after
    ``QUOTE_PATIENCE`` ticks the robot solves the master itself."""
    sc = case_study(strategy="bundles")
    sc.commit([sc.tx(UAV2, {"kind": "bundle", "robot": "UAV2",
                            "bundles": [{"units": ["t3"], "value_milli": 3000}]})])  # fmt: skip
    trader = Trader(CASE_STUDY_PROFILES["UAV1"])
    assert trader.on_event(Committed(sc.state)) == [Prepare()]
    for _ in range(QUOTE_PATIENCE - 1):
        assert trader.on_event(Tick()) == []
    (think,) = trader.on_event(Tick())
    assert isinstance(think, Think) and think.prices is None and not think.quote
    quoter = Trader(CASE_STUDY_PROFILES["UAV2"])  # the first of the rank quotes at once
    _prepare, quoting = quoter.on_event(Committed(sc.state))
    assert isinstance(quoting, Think) and quoting.quote
    (payload,) = plan(quoting).payloads
    assert payload["kind"] == "quote" and payload["basis"] == sc.state.market_height


def test_a_robot_whose_move_was_refused_plans_again_at_the_next_block() -> None:
    """Its offer lost to another's in the same block (or the chain moved under it): the
    next block, which leaves its chain as it was, makes it plan again at once, not at
    its next tick a second later; a robot whose move is still on its way does not."""
    sc = case_study(strategy="bundles")
    sc.commit([sc.tx(UAV2, {"kind": "bundle", "robot": "UAV2",
                            "bundles": [{"units": ["t3"], "value_milli": 3000}]}),
               sc.tx(ORG, {"kind": "quote", "basis": 4, "units": {"t3": 3000}, "robots": {}})])  # fmt: skip
    trader = Trader(CASE_STUDY_PROFILES["UAV1"])
    _prepare, think = trader.on_event(Committed(sc.state))
    assert isinstance(think, Think) and think.prices is not None  # the org's quote
    offer = {"kind": "offer", "bids": {"UAV2": ["t3"]}}
    (submit,) = trader.on_event(Thought(think.basis, (offer,)))
    assert isinstance(submit, SubmitTxs)
    sc.commit([sc.tx(ORG, {"kind": "note", "data": 1})])  # on its way still
    assert trader.on_event(Committed(sc.state, in_flight=True)) == []
    sc.commit([sc.tx(ORG, {"kind": "note", "data": 2})])  # refused: out of its outbox
    (again,) = trader.on_event(Committed(sc.state, in_flight=False))
    assert isinstance(again, Think) and again.basis == think.basis


def test_robots_read_the_proposers_quote_of_a_search_node_before_a_validators_signed_one() -> None:
    """A robot that validates may sign a quote of the same market after a proposer's
    (a plan a block late): robots still plan in the proposer's search node, and the
    search goes on from it."""
    state = dataclasses.replace(
        case_study(strategy="bundles").state, validators=("org", "UAV1"), market_height=5
    )
    node = Search(0, (Branch("off", "t1"),), 2, 9_000).to_json()
    advice, signed = Quote(5, 5, {}, {}, node), Quote(6, 5, {"t2": 1}, {})
    state = dataclasses.replace(state, quotes={"org": advice, "UAV1": signed})
    assert bundles_module.fresh_quote(state, "USV1") is advice
    assert bundles_module.last_search_quote(state) is advice
    alone = dataclasses.replace(state, quotes={"UAV1": signed})
    assert bundles_module.fresh_quote(alone, "USV1") is signed
    assert bundles_module.last_search_quote(alone) is None


def test_a_proposers_quote_is_never_admitted_from_the_network() -> None:
    """A quote without a sequence number travels only in its proposer's block: gossiped
    (or replayed from an old proposal), validators refuse it."""
    from chain.rules import ADVICE_SEQ, Admission, admit_tx, sign_tx

    sc = case_study(strategy="bundles")
    quote = {"kind": "quote", "basis": sc.state.height + 1, "units": {}, "robots": {}}
    verdict = admit_tx(sc.state, sign_tx(ORG, sc.state.chain_id, ADVICE_SEQ, quote))
    assert verdict.admission == Admission.REJECT
    assert verdict.reason == "a proposer's quote travels only in its own block"


def test_an_offer_left_out_of_a_block_leaves_its_own_bundle_out_too() -> None:
    """The proposer applies candidates one by one and leaves out those that fail: a
    refused offer must take the bundle bid with it away again, or the proposer's state
    (and root) would differ from every other peer's."""
    sc = case_study(strategy="bundles")
    bid = {"kind": "bundle", "robot": "UAV1", "bundles": [{"units": ["t2"], "value_milli": 5000}]}
    sc.commit([sc.tx(UAV1, bid), sc.tx(UAV1, {"kind": "offer", "bids": {"UAV1": ["t2"]}})])
    refused = {"kind": "offer", "bids": {"UAV2": ["t2"]},
               "bundle": {"units": ["t2"], "value_milli": 4000}}  # fmt: skip
    sc.commit([sc.tx(UAV2, refused)], strict=False)
    assert "UAV2" not in sc.state.bundles
    assert len(sc.rejected) == 1
    assert sc.state.best is not None and sc.state.best.bids == {"UAV1": ("t2",)}


def _bid(robot: str, units: list[str], value: int | None) -> dict:
    return {"kind": "bundle", "robot": robot, "bundles": [{"units": units, "value_milli": value}]}


def _settled_case_study():  # type: ignore[no-untyped-def]
    """The case study on a bundles chain, final: t1 USV1, t2 UAV1, t3 UAV2."""
    sc = case_study(strategy="bundles")
    sc.commit([sc.tx(USV1, _bid("USV1", ["t1"], 5000)), sc.tx(UAV1, _bid("UAV1", ["t2"], 5000)),
               sc.tx(UAV2, _bid("UAV2", ["t3"], 3000))])  # fmt: skip
    sc.commit(
        [sc.tx(ORG, {"kind": "offer", "bids": {"USV1": ["t1"], "UAV1": ["t2"], "UAV2": ["t3"]}})]
    )
    sc.commit(
        [sc.tx(r, {"kind": "agree", "basis": sc.state.last_change}) for r in (USV1, UAV1, UAV2)]
    )
    assert sc.state.assigned == {"t1": "USV1", "t2": "UAV1", "t3": "UAV2"}
    return sc


def test_work_a_robot_gives_up_leaves_the_standing_offer_too() -> None:
    """A robot the standing offer does not name still holds its assigned work through it;
    when no bundle of its holds that work any more, the work leaves the offer as well, so
    the next final does not hand it back."""
    sc = _settled_case_study()
    better = {"kind": "offer", "bids": {"UAV1": ["t2"], "UAV2": ["t3"]},
              "bundle": {"units": ["t3"], "value_milli": 20_000}}  # fmt: skip
    sc.commit([sc.tx(UAV2, better)])
    assert sc.state.best is not None and sc.state.best.assignments["t1"] == "USV1"
    sc.commit([sc.tx(USV1, _bid("USV1", ["t1"], None))])  # its capacity went: it gives t1 up
    assert "t1" not in sc.state.assigned
    assert sc.state.best is not None and "t1" not in sc.state.best.assignments
    sc.commit(
        [sc.tx(r, {"kind": "agree", "basis": sc.state.last_change}) for r in (USV1, UAV1, UAV2)]
    )
    assert sc.state.assigned == {"t2": "UAV1", "t3": "UAV2"}


def test_after_work_is_done_a_new_task_is_still_allocated() -> None:
    """Bundles of work all done stay on the chain as history: the robots plan around them
    and allocate a task posted later."""
    robots = list(CASE_STUDY_PROFILES.values())
    sim = Simulation(CASE_STUDY_MISSION, robots, "bundles")
    sim.run()
    assert sim.result().assignments == {"t1": "USV1", "t2": "UAV1", "t3": "UAV2"}
    sim.log.commit(
        [sim.log.tx(sim.signers["UAV1"], {"kind": "done", "task": "t2", "robot": "UAV1"})]
    )
    sim.log.post([{"kind": "task", "task": {"id": "t4", "name": "takeImage", "type": "AT",
                   "region": "regionA", "role": "mapper", "reward_milli": 100_000}}])  # fmt: skip
    sim.run()
    result = sim.result()
    assert result.status == "final"
    assert result.assignments["t4"] in {"UAV1", "UAV2"}
    assert result.assignments["t1"] == "USV1" and result.state.done == {"t2": "UAV1"}


def test_a_profile_change_during_a_plan_makes_it_plan_again() -> None:
    """A plan made before the robot's capacity changed is not acted on (but for its
    bundles): the robot plans again with its new profile."""
    sc = case_study(strategy="bundles")
    trader = Trader(CASE_STUDY_PROFILES["UAV1"])
    _prepare, think = trader.on_event(Committed(sc.state))
    assert isinstance(think, Think)
    assert trader.on_event(ProfileChanged(dataclasses.replace(trader.profile, max_tasks=0))) == []
    (again,) = trader.on_event(Thought(think.basis, ({"kind": "agree", "basis": think.basis},)))
    assert isinstance(again, Think) and again.bidder.declaration.max_tasks == 0


_GROUPS = [
    (),
    (("c1", "a"),),
    (("c1", "b"),),
    (("c1", "a"), ("c2", "x")),
    (("c1", "a"), ("c2", "y")),
]


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_a_robots_knapsack_by_branch_and_bound_is_exact(data: st.DataObject) -> None:
    """The best bundle at given prices (``_pick``), against every subset: the greatest
    profit within capacity, holding the forced items, never two children of one CN task
    (nested CNs too); infeasible exactly when the forced items alone break a limit."""
    n = data.draw(st.integers(0, 9))
    profits = [float(p) for p in data.draw(st.lists(st.integers(-50, 100), min_size=n, max_size=n))]
    sizes = data.draw(st.lists(st.integers(1, 3), min_size=n, max_size=n))
    groups = data.draw(st.lists(st.sampled_from(_GROUPS), min_size=n, max_size=n))
    capacity = data.draw(st.integers(0, 8))
    forced = data.draw(st.lists(st.integers(0, n - 1), unique=True, max_size=2)) if n else []

    def feasible(subset: tuple[int, ...]) -> bool:
        under: dict[str, str] = {}
        return sum(sizes[i] for i in subset) <= capacity and all(
            under.setdefault(cn, child) == child for i in subset for cn, child in groups[i]
        )

    best = None
    for size in range(n + 1):
        for subset in itertools.combinations(range(n), size):
            if set(forced) <= set(subset) and feasible(subset):
                value = sum(profits[i] for i in subset)
                best = value if best is None else max(best, value)
    got = _pick(profits, sizes, groups, capacity, forced)
    if best is None:
        assert got is None
    else:
        assert got is not None and set(forced) <= set(got) and feasible(tuple(got))
        assert sum(profits[i] for i in got) == best


def test_a_knapsack_too_long_for_branch_and_bound_goes_to_highs(monkeypatch: Any) -> None:
    """Past its node limit the branch and bound hands the knapsack to HiGHS: the same
    best bundle either way."""
    problem = swap_problem()
    market = Market(Problem(problem.tasks, {}, problem.fixed))
    for name in sorted(problem.declarations):
        bidder = Bidder(name, problem.declarations[name])
        quick = bidder._best_bundle(market, market.prices(), frozenset())
        monkeypatch.setattr(bundles_module, "PICK_NODES", 0)
        slow = bidder._best_bundle(market, market.prices(), frozenset())
        monkeypatch.undo()
        assert quick is not None and slow is not None
        assert slow[1].value_milli == quick[1].value_milli and slow[0] == quick[0]


def test_a_knapsack_highs_did_not_prove_settles_nothing(monkeypatch: Any) -> None:
    """The bound lets a robot agree without its MILP only on its own best margin proven:
    a knapsack handed to HiGHS that stops short (its time limit) proves nothing, so the
    robot does not agree by the bound (and its offer's MILP prunes nothing by it)."""
    problem = swap_problem()
    market = Market(Problem(problem.tasks, {}, problem.fixed), tuple(auction(problem).bids))
    prices = market.prices()
    name = sorted(problem.declarations)[0]
    huge = 10**9  # a standing offer no offer can beat: the bound settles it, if proven
    assert Bidder(name, problem.declarations[name]).cannot_beat(market, prices, huge)
    monkeypatch.setattr(bundles_module, "PICK_NODES", 0)
    real = bundles_module._milp
    monkeypatch.setattr(bundles_module, "_milp", lambda *a: (real(*a)[0], False))
    bidder = Bidder(name, problem.declarations[name])
    assert bidder.own_margin(market, prices) is None
    assert not bidder.cannot_beat(market, prices, huge)


@settings(max_examples=300, deadline=None)
@given(
    st.lists(
        st.lists(
            st.tuples(
                st.sampled_from([("t1",), ("t2",), ("t3.1",), ("t1", "t3.1"), ("t2", "t3.2")]),
                st.none() | st.integers(min_value=-3, max_value=3) | st.booleans(),
            ),
            max_size=4,
        ),
        min_size=1,
        max_size=6,
    )
)
def test_a_book_read_again_is_the_bids_it_holds(steps: list) -> None:
    # Each book is the last one changed as the rules change it (a copy, some bundles bid
    # at a value, some withdrawn: None): its bids are made anew only where it changed,
    # and it still reads as its own bids, in order, a value of true not 1.
    book: dict = {}
    for changes in steps:
        book = dict(book)
        for units, value in changes:
            if value is None:
                book.pop(tuple(units), None)
            else:
                book[tuple(units)] = value
        got = bundles_module._book_bids("R1", book)
        assert got == tuple(Bid("R1", u, v) for u, v in sorted(book.items()))
        assert [type(b.value_milli) for b in got] == [type(v) for _, v in sorted(book.items())]


@pytest.mark.parametrize("seed", [0, 1])
def test_a_proposers_quote_goes_on_from_its_block_as_if_made_again(seed: int) -> None:
    # with_advice applies the quote to a copy of the block's draft instead of making the
    # block again: the same block, byte for byte, and the same state, at every block a
    # proposer quoted in a mission (and the draft it went on from is left as it was).
    from chain.rules import ADVICE_SEQ, _with_advice_again, assemble_block, with_advice

    mission, profiles = parse_instance(reference(12, 8, seed))
    sim = Simulation(mission, profiles, "bundles")
    state, start = sim.log.state, len(sim.log.blocks)
    sim.run()
    quoted = 0
    for cblock in sim.log.blocks[start:]:
        block, h = cblock.block, cblock.block.header
        if block.txs and block.txs[-1].seq == ADVICE_SEQ:
            made = assemble_block(
                state, block.txs[:-1], h.proposer, timestamp_ms=h.timestamp_ms, round_=h.round
            )
            before = made.state.state_root
            fast = with_advice(state, made, block.txs[-1])
            again = _with_advice_again(state, made, block.txs[-1])
            assert fast is not None and again is not None
            assert fast.block.encoded() == again.block.encoded() == block.encoded()
            assert fast.state == again.state
            assert made.state.state_root == before  # (its draft copied, not changed)
            quoted += 1
        state = apply_block(state, cblock)
    assert quoted >= 2


@settings(max_examples=60, deadline=None)
@given(problems(), st.randoms(use_true_random=False))
def test_the_bound_at_prices_is_its_sum_written_out(instance: tuple, rng: random.Random) -> None:
    # Market.bound_at adds only the positive margins: the same float as summing
    # max(0, margin) over every bid in order, at the master's prices and at others.
    tasks, declarations = instance
    problem = Problem(tasks, declarations)
    market = Market(Problem(problem.tasks, {}, problem.fixed), tuple(auction(problem).bids))
    master = market.prices()
    shifted = Prices(  # (lower: the bids the master chose have small margins above 0)
        {u: p - rng.random() * 0.5 for u, p in master.units.items()},
        {r: max(0.0, p - rng.random() * 0.5) for r, p in master.robots.items()},
    )
    unbid = Market(market.public, ())  # (its bound: the prices' part alone)
    for prices in (master, shifted):
        for without in (None, *sorted(declarations)):
            got = market.bound_at(prices, without)
            if got is None:
                continue
            margins = (max(0.0, prices.margin(b)) for b in market.bids if b.robot != without)
            assert got == unbid.bound_at(prices, without) + sum(margins)
