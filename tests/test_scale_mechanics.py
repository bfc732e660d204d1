"""What keeps a large fleet's cost near linear, checked on the real nodes in the simulator:
catch-up asks the validators (everyone only when none answers), a burst of transactions
shares a block, only validators hear transactions and votes, and of the robots only a few
solve."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

from alloc.allocation import compute_allocation
from alloc.bundles import Think, Thought, plan
from alloc.case_study import CASE_STUDY_MISSION
from alloc.market import Committed, SubmitTxs
from alloc.optimum import solve_optimum
from alloc.propose import (
    SETTLE_TICKS,
    SOLVERS,
    TURN_TICKS,
    Prepare,
    Proposer,
    Solve,
    Tick,
    get_solvers,
)
from alloc.simulation import Simulation, run_agent
from bench.generators import reference
from chain.encoding import TAG_READY, encode, sign_input
from chain.engine import MAX_MARKET_BATCH_MS, QUIET_MS, batch_ms, quiet_ms
from chain.memory import MemoryNetwork
from chain.mission import mission_payloads
from chain.model import KIND_ROBOT, Member
from chain.node import RESEND_AFTER_MS, Node
from chain.outbox import SEND_AHEAD, UNSENT
from chain.privacy import open_sealed
from chain.rules import MAX_SEQ_AHEAD
from chain.store import SqliteStore
from chain.validators import get_proposer
from chain.wire import peek_header
from flotilla.chaos import World, make_config
from flotilla.instances import parse_instance
from tests.scenario import case_study

ROBOTS = ("USV1", "UAV1", "UAV2")


def started(validators: tuple[str, ...] = ("org",), strategy: str = "propose") -> tuple[World, str]:
    """The simulator's daemons, no faults, a chain of org and three robots."""
    world = World(make_config(5, faults=False, validators=validators, strategy=strategy))
    for peer in world.peers.values():
        world.start(peer)
    world.scheduler.run_until(200)
    org = node_of(world, "org")
    robots = [Member(n, world.peers[n].signer.public_key, KIND_ROBOT) for n in ROBOTS]
    rep = org.create_chain(
        "c", list(validators), strategy, [m for m in robots if m.name in validators]
    )
    org.share(rep.local_id, [m for m in robots if m.name not in validators])
    world.scheduler.run_until(world.scheduler.now + 3000)
    for name in ROBOTS:
        assert rep.chain_id in node_of(world, name).replicas, name
    return world, rep.chain_id


def node_of(world: World, name: str) -> Node:
    node = world.peers[name].node
    assert node is not None
    return node


def queries(world: World) -> list[tuple[str, str]]:
    """(asker, selector) of every query from here on."""
    asked: list[tuple[str, str]] = []
    query = MemoryNetwork.query
    net = world.net

    def spy(src: Any, selector: str, on_replies: Callable[..., None], timeout_ms: int) -> None:
        asked.append((src.name, selector))
        query(net, src, selector, on_replies, timeout_ms)

    net.query = spy  # type: ignore[method-assign]
    return asked


def test_a_follower_catches_up_from_the_validators_and_from_anyone_when_none_answers() -> None:
    world, chain_id = started()
    usv1 = world.peers["USV1"]
    world.crash(usv1)
    org = node_of(world, "org")
    for i in range(3):
        org.submit(chain_id, [{"kind": "note", "data": f"while USV1 is down {i}"}])
        world.scheduler.run_until(world.scheduler.now + 200)
    head = org.replicas[chain_id].state.height
    asked = queries(world)
    world.start(usv1)
    world.scheduler.run_until(world.scheduler.now + 2000)
    assert node_of(world, "USV1").replicas[chain_id].state.height == head
    catch_up = [s for who, s in asked if who == "USV1" and "/blocks/" in s]
    assert catch_up and all(f"chain/{chain_id}/blocks/org?" in s for s in catch_up), catch_up

    # Now the only validator is gone too: USV1 asks it, hears nothing, and asks everyone.
    world.crash(usv1)
    world.scheduler.run_until(world.scheduler.now + 100)
    org.submit(chain_id, [{"kind": "note", "data": "the last one"}])
    world.scheduler.run_until(world.scheduler.now + 500)
    head = org.replicas[chain_id].state.height
    assert node_of(world, "UAV1").replicas[chain_id].state.height == head
    world.crash(world.peers["org"])
    asked.clear()
    world.start(usv1)
    world.scheduler.run_until(world.scheduler.now + 8000)
    assert node_of(world, "USV1").replicas[chain_id].state.height == head
    mine = [s for who, s in asked if who == "USV1" and "/blocks/" in s]
    assert any(f"chain/{chain_id}/blocks/org?" in s for s in mine)
    assert any(f"chain/{chain_id}/blocks/*?" in s for s in mine)


def test_a_burst_shares_a_block_and_a_lone_transaction_waits_only_the_quiet_time() -> None:
    world, chain_id = started()
    org = node_of(world, "org")
    rep = org.replicas[chain_id]
    world.scheduler.run_until(world.scheduler.now + 1000)
    start = rep.state.height
    for i in range(9):  # one a millisecond, within batch_ms: one burst
        org.submit(chain_id, [{"kind": "note", "data": f"burst {i}"}])
        world.scheduler.run_until(world.scheduler.now + 1)
    world.scheduler.run_until(world.scheduler.now + 500)
    assert rep.state.height == start + 1
    assert rep.state.tx_count >= 9
    longest = batch_ms(rep.state)
    assert longest == 10  # four members: a millisecond each, ten at least
    for i in range(40):  # one every 3 ms for 120 ms: cut every batch_ms
        org.submit(chain_id, [{"kind": "note", "data": f"stream {i}"}])
        world.scheduler.run_until(world.scheduler.now + 3)
    world.scheduler.run_until(world.scheduler.now + 500)
    blocks = rep.state.height - start - 1
    assert 120 // (longest + QUIET_MS) <= blocks <= 120 // longest + 2, blocks
    for cblock in org.stored_blocks(rep, start + 2, blocks):  # none waited much longer
        assert len(cblock.block.txs) <= longest // 3 + 2
    sent = world.scheduler.now
    org.submit(chain_id, [{"kind": "note", "data": "alone"}])
    height = rep.state.height
    while rep.state.height == height:
        world.scheduler.run_until(world.scheduler.now + 1)
    assert world.scheduler.now - sent <= QUIET_MS + 2


def listens(world: World, name: str, chain_id: str) -> set[str]:
    """The channels of ``chain_id`` the daemon ``name`` hears transactions and votes on."""
    transport = world.peers[name].transport
    assert transport is not None
    return {
        expr.rsplit("/", 1)[1]
        for expr, _ in transport.subscriptions
        if expr in (f"flotilla/v1/chain/{chain_id}/tx", f"flotilla/v1/chain/{chain_id}/consensus")
    }


def test_only_validators_hear_transactions_and_votes_and_that_follows_the_set() -> None:
    world, chain_id = started()
    org = node_of(world, "org")
    assert listens(world, "org", chain_id) == {"tx", "consensus"}
    assert all(listens(world, n, chain_id) == set() for n in ROBOTS)
    usv1 = node_of(world, "USV1")
    usv1.submit(chain_id, [{"kind": "note", "data": "a follower's goes to the validator"}])
    world.scheduler.run_until(world.scheduler.now + 500)
    assert usv1.replicas[chain_id].state.tx_count == org.replicas[chain_id].state.tx_count

    org.submit(chain_id, [{"kind": "validators", "validators": ["org", "USV1"]}])
    world.scheduler.run_until(world.scheduler.now + 500)
    assert listens(world, "USV1", chain_id) == {"tx", "consensus"}  # before it signs
    for i in range(3):
        org.submit(chain_id, [{"kind": "note", "data": f"two validators {i}"}])
        world.scheduler.run_until(world.scheduler.now + 300)
    state = org.replicas[chain_id].state
    assert state.validators == ("org", "USV1")
    assert state.last_validators == ("org", "USV1")  # USV1 signed the last block
    assert usv1.replicas[chain_id].state.height == state.height
    assert listens(world, "UAV1", chain_id) == set()

    org.submit(chain_id, [{"kind": "validators", "validators": ["org"]}])
    for i in range(3):
        world.scheduler.run_until(world.scheduler.now + 300)
        org.submit(chain_id, [{"kind": "note", "data": f"org alone again {i}"}])
    world.scheduler.run_until(world.scheduler.now + 500)
    assert org.replicas[chain_id].state.validators == ("org",)
    assert listens(world, "USV1", chain_id) == set()
    assert usv1.replicas[chain_id].state.height == org.replicas[chain_id].state.height


def test_only_the_solvers_solve_and_the_others_agree_to_their_proposal() -> None:
    instance = reference(12, 10, 1)
    mission = {k: instance[k] for k in ("regions", "roles", "tasks")}
    _, profiles = parse_instance(instance)
    sim = Simulation(mission, profiles, "propose")
    before = sim.log.state  # the mission, nothing declared yet
    solvers = get_solvers(before)
    assert len(solvers) == SOLVERS
    agents = {p.name: Proposer(p) for p in profiles}
    declares = {}
    for name, agent in agents.items():
        (effect,) = agent.on_event(Committed(before))
        assert isinstance(effect, SubmitTxs)
        declares[name] = sim.log.tx(sim.signers[name], effect.payloads[0])
    last = sorted(declares)[-1]  # all but one declared: not settled yet
    sim.log.commit([tx for name, tx in declares.items() if name != last])
    for name, agent in agents.items():  # the solvers get ready meanwhile, once
        agent.in_flight = False
        ready = agent.on_event(Committed(sim.log.state))
        if name != last:
            assert ready == ([Prepare()] if name in solvers else []), name
            assert agent.on_event(Committed(sim.log.state)) == []
    sim.log.commit([declares[last]])
    assert sim.log.state.declarations.keys() == declares.keys()
    state = sim.log.state
    assert get_solvers(state) == solvers  # the declarations do not move the rank
    agents = {p.name: Proposer(p) for p in profiles}
    solving = set()
    for name, agent in agents.items():
        effects = agent.on_event(Committed(state))
        if any(isinstance(e, Solve) for e in effects):
            solving.add(name)
        else:
            assert effects == [], name  # nothing to agree to yet
    assert solving == set(solvers)
    sim.run()
    result = sim.result()
    assert result.status == "final"
    proposers = {
        tx.sender for b in sim.log.blocks for tx in b.block.txs if tx.payload["kind"] == "propose"
    }
    assert proposers <= set(solvers)
    agreements = [
        tx.sender for b in sim.log.blocks for tx in b.block.txs if tx.payload["kind"] == "agree"
    ]
    assert sorted(agreements) == sorted(p.name for p in profiles)  # each once


def play(sim: Simulation, agents: dict[str, Proposer], event: Callable[[], Any]) -> bool:
    """Every agent hears ``event``; what they send goes into one block. False: nothing."""
    txs = [
        sim.log.tx(sim.signers[name], payload)
        for name, agent in agents.items()
        for payload in run_agent(agent, event(), sim.solve)
    ]
    if txs:
        sim.log.commit(txs, strict=False)
    return bool(txs)


def settle(sim: Simulation, agents: dict[str, Proposer]) -> None:
    for _ in range(20):
        if not play(sim, agents, lambda: Committed(sim.log.state)):
            return
    raise AssertionError("no end")


def fleet(tasks: int, robots: int, seed: int) -> tuple[Simulation, dict[str, Proposer]]:
    instance = reference(tasks, robots, seed)
    _, profiles = parse_instance(instance)
    sim = Simulation({k: instance[k] for k in ("regions", "roles", "tasks")}, profiles)
    return sim, {p.name: Proposer(p) for p in profiles}


def test_a_member_that_never_declares_delays_the_proposal_only_for_a_few_seconds() -> None:
    sim, agents = fleet(8, 6, 2)
    absent = next(n for n in sorted(agents) if n not in get_solvers(sim.log.state))
    del agents[absent]  # a member whose daemon has not joined: alive, never declares
    settle(sim, agents)
    assert sim.log.state.best is None  # not settled: nobody solved
    for _ in range(SETTLE_TICKS):
        play(sim, agents, Tick)
    settle(sim, agents)
    state = sim.log.state
    assert state.best is not None and state.best.proposer == get_solvers(state)[0]
    assert set(state.active_robots()) - state.agreed == {absent}  # final waits for it only


def test_a_silent_first_solver_delays_the_proposal_by_its_turn_only() -> None:
    sim, agents = fleet(8, 6, 4)
    settle(sim, agents)  # everyone declared, the first solver proposed
    assert sim.log.state.best is not None
    sim, agents = fleet(8, 6, 4)
    first, second = get_solvers(sim.log.state)[:2]
    play(sim, agents, lambda: Committed(sim.log.state))  # every robot declares
    del agents[first]  # then it falls silent (alive: never found lost)
    settle(sim, agents)
    assert sim.log.state.best is None  # the others wait for its turn
    for _ in range(SETTLE_TICKS + TURN_TICKS - 1):
        play(sim, agents, Tick)
    assert sim.log.state.best is None
    play(sim, agents, Tick)
    settle(sim, agents)
    state = sim.log.state
    assert state.best is not None and state.best.proposer == second
    assert set(state.active_robots()) - state.agreed == {first}


def test_a_sender_sends_a_window_ahead_and_the_rest_as_blocks_move_it() -> None:
    """Validators hold at most MAX_SEQ_AHEAD of a sender's transactions beyond its last
    committed one: a follower with more pending sends half that, and the next as soon
    as a block moves the window, so none is refused and none waits for a resend."""
    world, chain_id = started()
    usv1 = node_of(world, "USV1")
    rep = usv1.replicas[chain_id]
    total = 2 * MAX_SEQ_AHEAD + MAX_SEQ_AHEAD // 2
    before = rep.state.tx_count
    for start in range(0, total, 250):
        usv1.submit(chain_id, [{"kind": "note", "data": n} for n in range(start, start + 250)])
    unsent = [seq for seq, (_, sent) in rep.outbox.items() if sent == UNSENT]
    assert len(unsent) == total - SEND_AHEAD  # beyond the window: kept, not yet sent
    t0 = world.scheduler.now
    org = node_of(world, "org")
    while org.replicas[chain_id].state.tx_count < before + total:
        assert world.scheduler.now - t0 < RESEND_AFTER_MS, "waited for a resend"
        world.scheduler.run_until(world.scheduler.now + 5)
    world.scheduler.run_until(world.scheduler.now + 200)
    assert rep.state.tx_count == before + total
    assert not rep.outbox
    for name in ("org", *ROBOTS):
        assert node_of(world, name).metrics["rejected-tx"] == 0, name


def block_announcements(world: World) -> dict[int, list[str]]:
    """Who publishes each block (by height) from here on."""
    seen: dict[int, list[str]] = {}

    def tap(sender: str, key: str, data: bytes) -> None:
        if key.endswith("/block"):
            node = node_of(world, sender)
            rep = node.replicas.get(key.split("/")[3])
            if rep is not None:
                plain = open_sealed(rep.keys, key, data)
                header = peek_header(plain)
                assert header is not None
                seen.setdefault(header.height, []).append(sender)

    world.net.taps.append(tap)
    return seen


def test_a_block_is_announced_by_two_validators_and_by_a_third_when_they_fail(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    four = ("org", *ROBOTS)
    world, chain_id = started(validators=four)
    org = node_of(world, "org")
    for i in range(2):  # (until every validator caught up once, it holds its messages back)
        org.submit(chain_id, [{"kind": "note", "data": f"warm-up {i}"}])
        world.scheduler.run_until(world.scheduler.now + 1000)
    seen = block_announcements(world)
    first = org.replicas[chain_id].state.height + 1
    for i in range(8):
        org.submit(chain_id, [{"kind": "note", "data": f"note {i}"}])
        world.scheduler.run_until(world.scheduler.now + 400)
    heights = sorted(seen)
    assert heights == list(range(first, org.replicas[chain_id].state.height + 1))
    assert len(heights) >= 8
    for height in heights:
        state = org.replicas[chain_id].state
        cblock = org.stored_blocks(org.replicas[chain_id], height, 1)[0]
        expected = {cblock.block.header.proposer, get_proposer(state.validators, height + 1, 0)}
        assert set(seen[height]) == expected, (height, seen[height])
    for name in four:  # each hears the other announcer's copy of a block it has: no decoding
        assert node_of(world, name).metrics["blocks-known"] > 0, name
        assert node_of(world, name).metrics["blocks-backup-announced"] == 0, name

    # The announcers decide and crash before saying anything: the others, who decided
    # too, announce it a moment later.
    height = org.replicas[chain_id].state.height + 1
    state = org.replicas[chain_id].state
    named = {
        get_proposer(state.validators, height, 0),
        get_proposer(state.validators, height + 1, 0),
    }
    silent = [world.peers[name] for name in named]
    commit = Node._commit

    def crash_before_announcing(self: Node, rep: Any, cblock: Any, st: Any, **kw: Any) -> None:
        if self.name in named and kw.get("announce"):
            world.crash(world.peers[self.name])
            return
        commit(self, rep, cblock, st, **kw)

    monkeypatch.setattr(Node, "_commit", crash_before_announcing)
    seen.clear()
    proposer = node_of(world, get_proposer(state.validators, height, 0))
    proposer.submit(chain_id, [{"kind": "note", "data": "the announcers fall silent"}])
    world.scheduler.run_until(world.scheduler.now + 1000)
    others = [n for n in four if n not in named]
    assert seen.get(height), "nobody announced the block"
    assert set(seen[height]) <= set(others)
    assert sum(node_of(world, n).metrics["blocks-backup-announced"] for n in others) >= 1
    assert all(not peer.up for peer in silent)


def test_a_sole_validator_keeps_no_vote_log_and_sends_no_votes_until_it_has_company() -> None:
    world, chain_id = started()
    org = node_of(world, "org")
    rep = org.replicas[chain_id]
    votes: list[str] = []
    world.net.taps.append(
        lambda sender, key, data: votes.append(sender) if key.endswith("/consensus") else None
    )
    for i in range(3):
        org.submit(chain_id, [{"kind": "note", "data": f"alone {i}"}])
        world.scheduler.run_until(world.scheduler.now + 300)
    assert rep.state.tx_count > 3
    assert votes == []
    assert all(not org.store.wal(chain_id, h) for h in range(rep.state.height + 2))

    org.submit(chain_id, [{"kind": "validators", "validators": ["org", "USV1"]}])
    world.scheduler.run_until(world.scheduler.now + 500)
    for i in range(3):
        org.submit(chain_id, [{"kind": "note", "data": f"in company {i}"}])
        world.scheduler.run_until(world.scheduler.now + 300)
    assert set(votes) == {"org", "USV1"}
    assert rep.state.validators == ("org", "USV1")
    assert node_of(world, "USV1").replicas[chain_id].state.height == rep.state.height


def test_a_bundles_chain_waits_for_its_fleet_to_answer_before_a_block() -> None:
    """On a bundles chain every robot answers each quote after a plan of its own, so a
    burst ends after two milliseconds per member without a new transaction, and may last
    eight per member (at most ``MAX_MARKET_BATCH_MS``); other chains keep theirs."""
    state = case_study(strategy="bundles").state
    fleet = {f"R{i:03d}": next(iter(state.members.values())) for i in range(35)}
    large = replace(state, members={**state.members, **fleet})
    assert (quiet_ms(state), batch_ms(state)) == (2 * len(state.members), 8 * len(state.members))
    n = len(large.members)
    assert (quiet_ms(large), batch_ms(large)) == (2 * n, 8 * n)
    huge = replace(large, members={**large.members, **{f"S{i}": fleet["R000"] for i in range(60)}})
    assert batch_ms(huge) == MAX_MARKET_BATCH_MS
    other = case_study(strategy="propose").state
    assert (quiet_ms(other), batch_ms(other)) == (QUIET_MS, 10)


@pytest.mark.parametrize("validators", [("org",), ("org", "USV1", "UAV1", "UAV2")])
def test_a_bundles_block_carries_its_proposers_quote_of_the_market_it_leaves(
    validators: tuple[str, ...],
) -> None:
    """The real nodes in the simulator: a block that moves a bundles market ends with its
    proposer's quote of the market as the block leaves it (a round of prices is one
    block); a quote of a robot's is on the market of an earlier block (the first robot
    of the rank quotes one that came without). The proposer's quote takes no sequence
    number: the org's own transactions, signed while its quoting blocks are on their way,
    each depending on the one before, all commit as acknowledged. Each mission ends final,
    the same on every peer."""
    world, chain_id = started(validators, "bundles")
    org = node_of(world, "org")
    rep = org.replicas[chain_id]

    def final() -> bool:
        return not rep.outbox and all(
            compute_allocation(node_of(world, n).replicas[chain_id].state).status == "final"
            for n in ("org", *ROBOTS)
        )

    def blocks_from(height: int) -> list[Any]:
        return [b.block for b in org.stored_blocks(rep, height, -1)]

    org.submit(chain_id, mission_payloads(CASE_STUDY_MISSION))
    world.scheduler.run_until(world.scheduler.now + 60_000, final)
    assert final()
    assert compute_allocation(rep.state).assignments == {"t1": "USV1", "t2": "UAV1", "t3": "UAV2"}
    assert proposers_quotes(blocks_from(1))

    # A new task, and all the while the robots bid on it the org posts pairs of calls, the
    # second depending on the first (a region, then a task in it), each acknowledged.
    again = rep.state.height + 1
    task = {"id": "t4", "name": "scanArea", "region": "regionA", "role": "mapper",
            "type": "AT", "reward": 2.0}  # fmt: skip
    org.submit(chain_id, mission_payloads({"tasks": [task]}))
    acknowledged: list[str] = []

    def pair(n: int) -> None:
        acknowledged.extend(org.submit(chain_id, mission_payloads({"regions": {f"r{n}": [n, n]}})))
        extra = {"id": f"x{n}", "name": "look", "region": f"r{n}", "role": "mapper"}
        acknowledged.extend(org.submit(chain_id, mission_payloads({"tasks": [extra]})))

    for name in ("UAV1", "UAV2"):  # room for more: the market moves again
        bidder = world.peers[name].bidder
        assert bidder is not None
        bidder.update(max_tasks=12)
    for n in range(15):
        world.scheduler.call_later(7 * n, lambda n=n: pair(n), owner="org")
    world.scheduler.run_until(world.scheduler.now + 60_000, final)
    assert final()
    assert len(acknowledged) == 30
    for tx_id in acknowledged:  # every one committed as signed: none displaced or dropped
        assert org.find_tx(rep, tx_id)["status"] == "committed"
    assert org.metrics["tx-displaced"] == org.metrics["tx-dropped"] == 0
    assert {f"x{n}" for n in range(15)} <= set(rep.state.tasks)
    assert proposers_quotes(blocks_from(again))  # the org's own waiting take nothing from it
    roots = {node_of(world, n).replicas[chain_id].state.state_root for n in ("org", *ROBOTS)}
    assert len(roots) == 1


def proposers_quotes(blocks: list[Any]) -> list[tuple[Any, Any]]:
    """The quotes each block's proposer added to it, checked: the block's last
    transaction, on the market as the block leaves it, in a block that moved it. Every
    other quote is a robot's, on a market of an earlier block."""
    found = []
    for block in blocks:
        moved = any(t.payload["kind"] == "bundle" or "bundle" in t.payload for t in block.txs)
        for tx in block.txs:
            if tx.payload["kind"] != "quote":
                continue
            if tx.payload["basis"] == block.header.height:
                assert tx.sender == block.header.proposer and tx is block.txs[-1] and moved
                found.append((block, tx))
            else:
                assert tx.sender in ROBOTS and tx.payload["basis"] < block.header.height
    return found


COUNTS = ("blocks-cut-answered", "blocks-cut-waited", "rejected-ready", "ready-heard")


def mission_run(
    strategy: str, silent: str | None = None, think_ms: int = 0
) -> tuple[int, int, dict[str, str], dict[str, int], World, str]:
    """The case study on a chain of org and three robots, ``silent`` (if any) never
    saying it answered a block, every robot's plans taking ``think_ms`` (answered later,
    as robotd's worker thread does): the virtual ms from posting to final on every peer,
    the blocks it took, the assignments, what org counted meanwhile (``COUNTS``), the
    world and the chain."""
    world, chain_id = started(strategy=strategy)
    if silent is not None:
        node_of(world, silent).ready = lambda rep: False  # type: ignore[method-assign]
    if think_ms:
        for name in ROBOTS:
            bidder = world.peers[name].bidder
            assert bidder is not None

            def later(think: Think, done: Callable[[Thought], None], name: str = name) -> None:
                answer = plan(think)
                world.scheduler.call_later(think_ms, lambda: done(answer), owner=name)

            def solve_later(
                problem: Any, done: Callable[[dict[str, str]], None], name: str = name
            ) -> None:
                answer = solve_optimum(problem).assignments
                world.scheduler.call_later(think_ms, lambda: done(answer), owner=name)

            bidder.thinker, bidder.solver = later, solve_later
    org = node_of(world, "org")
    rep = org.replicas[chain_id]

    def final() -> bool:
        return all(
            compute_allocation(node_of(world, n).replicas[chain_id].state).status == "final"
            for n in ("org", *ROBOTS)
        )

    start, height = world.scheduler.now, rep.state.height
    before = {k: org.metrics[k] for k in COUNTS}
    org.submit(chain_id, mission_payloads(CASE_STUDY_MISSION))
    world.scheduler.run_until(start + 60_000, final)
    assert final()
    elapsed, blocks = world.scheduler.now - start, rep.state.height - height
    counted = {k: org.metrics[k] - before[k] for k in COUNTS}
    return elapsed, blocks, compute_allocation(rep.state).assignments, counted, world, chain_id


@pytest.mark.parametrize("strategy", ["bundles", "market", "propose"])
def test_the_next_block_comes_once_every_robot_said_it_answered_the_last(strategy: str) -> None:
    """Each robot tells the validators when it has answered a block (``chain.ready``); once
    every robot has and its transactions are in, the next block is cut then, not after
    the quiet time, with the same transactions in it (as many blocks). The mission's own
    block (org's transactions: org says nothing) waits as before, and so does every
    block when one robot never says it answered; the allocation is the same, only later.
    The same when plans and problems take a while (a robot says it once their answer is
    sent)."""
    elapsed, blocks, assignments, org, world, chain_id = mission_run(strategy)
    waited, as_many, same, slow, _, _ = mission_run(strategy, silent="UAV2")
    assert assignments == same == {"t1": "USV1", "t2": "UAV1", "t3": "UAV2"}
    assert blocks == as_many
    cut = org["blocks-cut-answered"]
    assert cut >= 1 and org["blocks-cut-waited"] + cut == blocks
    assert slow["blocks-cut-answered"] == 0 and slow["blocks-cut-waited"] == blocks
    assert org["rejected-ready"] == slow["rejected-ready"] == 0
    assert elapsed < waited
    _, blocks_then, same_then, patient, _, _ = mission_run(strategy, think_ms=30)
    assert same_then == assignments and blocks_then == blocks
    assert patient["blocks-cut-answered"] == cut

    # Every robot said it answered the head; a burst of org's still shares one block.
    node = node_of(world, "org")
    rep = node.replicas[chain_id]
    world.scheduler.run_until(world.scheduler.now + 100)
    assert set(rep.ready) == set(ROBOTS) and rep.ready_height == rep.state.height
    height = rep.state.height
    for i in range(3):
        node.submit(chain_id, [{"kind": "note", "data": f"burst {i}"}])
        world.scheduler.run_until(world.scheduler.now + 2)
    world.scheduler.run_until(world.scheduler.now + 500)
    assert rep.state.height == height + 1


def test_a_ready_that_is_not_a_robots_own_word_on_the_head_counts_for_nothing() -> None:
    """What the validators make of ``ready`` messages (sealed with the chain's key, as
    only members can): garbage, one signed by another key, one for another chain, one
    of the organisation's (not a robot) are refused and counted; a robot's word on an
    older block is ignored; only a robot's own word on the head counts, and a burst
    still waits for the robots that did not give theirs."""
    world, chain_id = started()
    org = node_of(world, "org")
    rep = org.replicas[chain_id]
    world.scheduler.run_until(world.scheduler.now + 1000)
    height = rep.state.height

    def deliver(data: bytes) -> None:
        sealed = org.sealing.seal(rep, "ready", data)
        assert sealed is not None
        org._on_ready_message(*sealed)

    def word(name: str, *, signer: str | None = None, chain: str = chain_id, at: int = height,
             seq: int = 0) -> bytes:  # fmt: skip
        key = world.peers[signer or name].signer
        body = {"chain": chain, "height": at, "robot": name, "seq": seq}
        return encode({"ready": body, "signature": key.sign(sign_input(TAG_READY, body))})

    rep.ready.clear()
    heard = org.metrics["ready-heard"]
    for bad in (b"\x00garbage", b'{"ready":{},"signature":"00"}',
                word("USV1", signer="UAV1"), word("USV1", chain="c" * 64), word("org")):  # fmt: skip
        deliver(bad)
    assert org.metrics["rejected-ready"] == 5
    assert org.metrics["ready-heard"] == heard
    deliver(word("USV1", at=height - 1))
    assert org.metrics["ignored-ready"] == 1 and not rep.ready
    deliver(word("USV1", seq=rep.state.seqs.get("USV1", 0)))
    assert rep.ready == {"USV1": rep.state.seqs.get("USV1", 0)}
    assert not org.engine.answered(rep)  # UAV1 and UAV2 are in sight and said nothing


class Chatty:
    """An allocator that answers each of the next ``left`` blocks with a note."""

    in_flight = False

    def __init__(self, left: int) -> None:
        self.left = left

    def on_event(self, event: Any) -> list[Any]:
        if isinstance(event, Committed) and self.left > 0:
            self.left -= 1
            return [SubmitTxs(({"kind": "note", "data": f"n{self.left}"},))]
        return []


def test_a_robot_validator_that_answers_every_block_gets_each_next_one_from_the_loop() -> None:
    """A robot alone validating its chain, its allocator answering every block: each
    block is cut by its own word, from the event loop, never inside the commit of the
    one before (cut there, 200 blocks nested until the stack ran out, at about 100)."""
    world = World(make_config(5, faults=False, validators=("USV1",), strategy="market"))
    for peer in world.peers.values():
        world.start(peer)
    world.scheduler.run_until(200)
    robot = Member("USV1", world.peers["USV1"].signer.public_key, KIND_ROBOT)
    chain_id = node_of(world, "org").create_chain("c", ["USV1"], "market", [robot]).chain_id
    world.scheduler.run_until(world.scheduler.now + 3000)
    usv1 = node_of(world, "USV1")
    rep = usv1.replicas[chain_id]
    bidder = world.peers["USV1"].bidder
    assert bidder is not None
    bidder.allocators[chain_id] = Chatty(200)  # type: ignore[assignment]
    height, cut = rep.state.height, usv1.metrics["blocks-cut-answered"]
    bidder.on_commit(rep)
    world.scheduler.run_until(world.scheduler.now + 10_000)
    assert rep.state.height == height + 200
    assert usv1.metrics["blocks-cut-answered"] - cut == 200
    assert usv1.metrics["task-errors"] == 0


def test_a_plan_that_fails_to_start_or_a_word_that_cannot_go_yet_is_not_lost() -> None:
    """A robot's plan that raises as it starts is not counted as on its way (the robot
    still says it answered, at its next chance); a word it could not seal (not caught
    up) is said again at the next chance, not taken as said."""
    world, chain_id = started(strategy="bundles")
    bidder = world.peers["UAV1"].bidder
    assert bidder is not None
    node = node_of(world, "UAV1")
    rep = node.replicas[chain_id]

    def broken(think: Think, done: Callable[[Thought], None]) -> None:
        raise RuntimeError("the solver is gone")

    bidder.thinker = broken
    bidder._taken[chain_id] = rep.state.height
    bidder._said.pop(chain_id, None)
    with pytest.raises(RuntimeError):
        bidder._execute(rep, [Think(rep.state, bidder.profile, False, False, None, False)])
    assert bidder._pending[chain_id] == 0
    seal = node.sealing.seal
    node.sealing.seal = lambda *args: None  # type: ignore[method-assign]
    bidder._execute(rep, [])
    assert bidder._said.get(chain_id) != rep.state.height  # not sealed: not said
    node.sealing.seal = seal  # type: ignore[method-assign]
    bidder._execute(rep, [])
    assert bidder._said[chain_id] == rep.state.height


def test_a_proposers_advice_that_cannot_be_signed_is_left_out_and_the_block_still_comes() -> None:
    """A quote beyond what the chain encodes (a price past 2^53-1): the block goes without
    it (the robots solve the master themselves), where it stopped every block."""
    world, chain_id = started(("org",), "bundles")
    org = node_of(world, "org")
    rep = org.replicas[chain_id]
    real = org.engine.advise
    assert real is not None

    def too_dear(state: Any) -> dict[str, Any] | None:
        quote = real(state)
        return None if quote is None else {**quote, "units": {"t1": 2**60}}

    org.engine.advise = too_dear
    org.submit(chain_id, mission_payloads(CASE_STUDY_MISSION))

    def final() -> bool:
        return compute_allocation(rep.state).status == "final"

    world.scheduler.run_until(world.scheduler.now + 60_000, final)
    assert final()
    assert compute_allocation(rep.state).assignments == {"t1": "USV1", "t2": "UAV1", "t3": "UAV2"}
    assert org.metrics["advice"] == 0  # none of it went into a block


def test_a_catch_up_query_with_odd_numbers_is_refused_and_a_far_height_finds_nothing(
    tmp_path: Path,
) -> None:
    world, chain_id = started()
    org = node_of(world, "org")
    rep = org.replicas[chain_id]
    disk = SqliteStore(tmp_path / "chain.db")  # what a daemon answers from
    for cblock in org.stored_blocks(rep, 0, -1):
        b = cblock.block
        disk.put_block(rep.local_id, b.height, b.block_hash, cblock.encoded(), durable=True)
    org.syncer.store = disk
    key = f"flotilla/v1/chain/{chain_id}/blocks"
    before = org.metrics["rejected-query"]
    assert org.syncer.serve(key, {"for": "USV1", "from": "1", "limit": "2"})  # blocks
    for odd in ("+1", " 1", "1_0", "١٢", "-1", "1" * 21, ""):
        assert org.syncer.serve(key, {"for": "USV1", "from": odd}) == []
    assert org.metrics["rejected-query"] == before + 7
    # Past what SQLite's integers hold: nothing after that here, not an OverflowError.
    far = org.syncer.serve(key, {"for": "USV1", "from": "9" * 20})
    assert [data for _, data in far] == [b""]
    disk.close()


@pytest.mark.parametrize("validators", [("org",), ("org", "USV1", "UAV1", "UAV2")])
def test_a_pending_transaction_the_chain_comes_to_refuse_gives_its_number_to_a_note(
    validators: tuple[str, ...],
) -> None:
    """The organisation resumes USV1 while USV1 resumes itself: one of the two is refused
    once the other commits. Its sender had acknowledged a transaction after it; that one
    commits as it was signed, for the refused one's number goes to a note that says why
    (before, the outbox dropped every transaction after it: seed 276 of the fault
    simulator's bundles chains lost the organisation's second mission so). A validator
    that still holds the refused one takes the note in its place."""
    world, chain_id = started(validators, "bundles")
    org, usv1 = node_of(world, "org"), node_of(world, "USV1")
    org.submit(chain_id, mission_payloads(CASE_STUDY_MISSION))
    usv1.submit(chain_id, [{"kind": "pause", "robot": "USV1", "paused": True}])

    def paused() -> bool:
        return all("USV1" in n.replicas[chain_id].state.paused for n in (org, usv1))

    world.scheduler.run_until(world.scheduler.now + 30_000, paused)
    assert paused()
    resume = {"kind": "pause", "robot": "USV1", "paused": False}
    later = {
        "USV1": usv1.submit(chain_id, [resume, {"kind": "note", "data": "after my resume"}])[1],
        "org": org.submit(chain_id, [resume, {"kind": "region", "name": "rB", "position_milli": [1, 1]}])[1],
    }  # fmt: skip

    def settled() -> bool:
        return all(
            not node_of(world, n).replicas[chain_id].outbox for n in ("org", "USV1")
        ) and all(
            org.find_tx(org.replicas[chain_id], t)["status"] == "committed" for t in later.values()
        )

    world.scheduler.run_until(world.scheduler.now + 30_000, settled)
    assert settled()
    state = org.replicas[chain_id].state
    assert "USV1" not in state.paused and "rB" in state.regions
    notes = [
        (tx.sender, tx.payload["data"])
        for b in org.stored_blocks(org.replicas[chain_id], 1, -1)
        for tx in b.block.txs
        if tx.kind == "note" and isinstance(tx.payload["data"], dict)
    ]
    assert len(notes) == 1, notes
    sender, data = notes[0]
    assert data["kind"] == "pause" and data["reason"] == "USV1 is not paused"
    assert node_of(world, sender).metrics["tx-dropped"] >= 1  # (and robots' late offers)
    if len(validators) > 1:  # some held the refused one (or a robot's refused offer)
        assert sum(node_of(world, v).metrics["tx-replaced"] for v in validators) > 0
