"""Every chain rule, table-driven: for each rule of each payload kind, of the transaction
envelope and of each block field, the valid case and the smallest invalid one, both
checked through the block checks (``validate_block``, every validator's check of a
proposal, and ``apply_block``, a follower's of a committed block), not only through
gossip admission.

A valid case is committed by the in-memory log (``assemble_block`` then ``apply_block``
with every validator's precommit) and its effect is checked. An invalid case is put in a
block by a faulty proposer, who signs whatever it likes: ``validate_block`` must refuse
it with the rule's reason and leave the state as it was; and so must ``apply_block`` of
that block with every validator's precommit, but for a transaction's signature, which
the certificate vouches for (``SIGNATURE_REASONS``: a follower does not check it again).
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import pytest

from alloc.allocation import compute_allocation
from chain.crypto import Signer
from chain.encoding import encode, merkle_root, sha256_hex
from chain.exceptions import EncodingError, InvalidBlock, InvalidTransaction
from chain.memory import actor
from chain.model import KIND_ROBOT, Block, ChainState, CommittedBlock, Member, Quote, Tx
from chain.payloads import MAX_NOTE_BYTES, validate_payload_shape
from chain.rules import (
    ADVICE_SEQ,
    BLOCK_TX_BYTES,
    MAX_TXS_PER_BLOCK,
    apply_block,
    assemble_block,
    compute_tx_root,
    genesis_state,
    make_genesis,
    sign_tx,
    validate_block,
    validate_commit,
)
from chain.terms import parse_term
from chain.validators import get_proposer
from chain.votes import PRECOMMIT, PREVOTE, Evidence, make_commit, sign_vote
from tests.scenario import ORG, UAV1, UAV2, USV1, Scenario, case_study

UAV3 = actor("UAV3")
FOUR = ("org", "USV1", "UAV1", "UAV2")


def member(signer: Signer) -> dict[str, str]:
    return {"name": signer.name, "key": signer.public_key, "kind": KIND_ROBOT}


def bid(robot: Signer, task: str, value: int = 5000) -> dict[str, Any]:
    return {"kind": "bid", "task": task, "value_milli": value, "robot": robot.name}


def leaf(kind: str, robot: Signer, task: str) -> dict[str, Any]:
    return {"kind": kind, "task": task, "robot": robot.name}


def at(tid: str, region: str = "regionA", role: str = "mapper") -> dict[str, Any]:
    return {"id": tid, "name": "x", "type": "AT", "region": region, "role": role,
            "reward_milli": 1000}  # fmt: skip


def tree(tid: str, type_: str, *subtasks: dict[str, Any]) -> dict[str, Any]:
    return {"id": tid, "name": "x", "type": type_, "subtasks": list(subtasks)}


# --- the chains a case starts from ---------------------------------------------------


def shared() -> Scenario:
    sc = Scenario.new()
    sc.share(USV1, UAV1, UAV2)
    return sc


def market() -> Scenario:
    return case_study()


def propose() -> Scenario:
    return case_study(strategy="propose")


def with_bids() -> Scenario:
    """The case study's market with USV1 on t1 and UAV1 on t2."""
    sc = case_study()
    sc.commit([sc.tx(USV1, bid(USV1, "t1")), sc.tx(UAV1, bid(UAV1, "t2"))])
    return sc


def with_t1_done() -> Scenario:
    sc = with_bids()
    sc.commit([sc.tx(USV1, leaf("done", USV1, "t1"))])
    return sc


def all_but_uav2_agreed() -> Scenario:
    sc = case_study()
    sc.commit([sc.tx(USV1, bid(USV1, "t1")), sc.tx(UAV1, bid(UAV1, "t2")),
               sc.tx(UAV2, bid(UAV2, "t3"))])  # fmt: skip
    basis = sc.state.last_change
    sc.commit([sc.tx(r, {"kind": "agree", "basis": basis}) for r in (USV1, UAV1)])
    return sc


def settled() -> Scenario:
    """The case study's market, final: t1 USV1, t2 UAV1, t3 UAV2, all assigned."""
    sc = all_but_uav2_agreed()
    sc.commit([sc.tx(UAV2, {"kind": "agree", "basis": sc.state.last_change})])
    assert sc.state.assigned == {"t1": "USV1", "t2": "UAV1", "t3": "UAV2"}
    return sc


def with_t2_failed() -> Scenario:
    sc = with_bids()
    sc.commit([sc.tx(UAV1, leaf("failed", UAV1, "t2"))])
    return sc


def bundles() -> Scenario:
    """The case study on a bundles chain, with a CN task t5 of two leaves (two robots)."""
    sc = case_study(strategy="bundles")
    sc.commit([sc.tx(ORG, {"kind": "task", "task": tree("t5", "CN", at("t5.1"), at("t5.2"))})])
    return sc


def bundle(robot: Signer, *bundles: tuple[list[str], int | None]) -> dict[str, Any]:
    return {"kind": "bundle", "robot": robot.name,
            "bundles": [{"units": units, "value_milli": v} for units, v in bundles]}  # fmt: skip


def offer(**bids: list[str]) -> dict[str, Any]:
    return {"kind": "offer", "bids": bids}


def with_bundles() -> Scenario:
    """USV1 bids t1 and t5.1 together (9000) or t1 alone (5000); UAV1 bids t2 with t3
    (8000), t5.2 alone (3000); UAV2 bids t2 (4000), t5.2 (2500)."""
    sc = bundles()
    sc.commit([sc.tx(USV1, bundle(USV1, (["t1", "t5.1"], 9000), (["t1"], 5000))),
               sc.tx(UAV1, bundle(UAV1, (["t2", "t3"], 8000), (["t5.2"], 3000))),
               sc.tx(UAV2, bundle(UAV2, (["t2"], 4000), (["t5.2"], 2500)))])  # fmt: skip
    return sc


def with_offer() -> Scenario:
    """The offer USV1: t1 + t5.1, UAV1: t5.2 (12000) stands."""
    sc = with_bundles()
    sc.commit([sc.tx(UAV2, offer(USV1=["t1", "t5.1"], UAV1=["t5.2"]))])
    return sc


def bundles_settled() -> Scenario:
    """The offer USV1: t1, UAV1: t2 + t3 (13000), final and assigned."""
    sc = with_bundles()
    sc.commit([sc.tx(UAV2, offer(USV1=["t1"], UAV1=["t2", "t3"]))])
    sc.commit(
        [sc.tx(r, {"kind": "agree", "basis": sc.state.last_change}) for r in (USV1, UAV1, UAV2)]
    )
    assert sc.state.assigned == {"t1": "USV1", "t2": "UAV1", "t3": "UAV1"}
    return sc


def _paused(
    robot: str, *, by: Signer = ORG, start: Callable[[], Scenario] | None = None
) -> Scenario:
    sc = (start or settled)()
    sc.commit([sc.tx(by, {"kind": "pause", "robot": robot, "paused": True})])
    return sc


def _cancelled(task: str) -> Scenario:
    sc = settled()
    sc.commit([sc.tx(ORG, {"kind": "cancel", "task": task})])
    return sc


def _proposed() -> Scenario:
    """The case study on a propose chain, every robot declared, UAV1 holding t2 in the
    standing proposal."""
    sc = case_study(strategy="propose")
    decl = {
        "USV1": {"t1": 5000},
        "UAV1": {"t2": 5000, "t3": 2000},
        "UAV2": {"t2": 4000, "t3": 3000},
    }
    sc.commit(
        [
            sc.tx(r, {"kind": "declare", "max_tasks": 1, "utilities": decl[r.name]})
            for r in (USV1, UAV1, UAV2)
        ]
    )
    sc.commit(
        [
            sc.tx(
                USV1, {"kind": "propose", "assignments": {"t1": "USV1", "t2": "UAV1", "t3": "UAV2"}}
            )
        ]
    )
    return sc


def with_ds() -> Scenario:
    """The market with a DS task t4 of two leaves (one bid buys both)."""
    return _with_ds(case_study())


def _with_ds(sc: Scenario) -> Scenario:
    sc.commit([sc.tx(ORG, {"kind": "task", "task": tree("t4", "DS", at("t4.1"), at("t4.2"))})])
    return sc


def validators_four(strategy: str = "market") -> Scenario:
    """A chain whose validators are org and the three robots (members at genesis)."""
    members = tuple(Member(s.name, s.public_key, KIND_ROBOT) for s in (USV1, UAV1, UAV2))
    genesis = make_genesis(
        ORG, "four", created_ms=1_000, nonce="04", strategy=strategy,
        validators=FOUR, members=members,
    )  # fmt: skip
    sc = Scenario(ORG, genesis, genesis_state(genesis))
    sc.share(UAV3)
    sc.post_terms(["region(regionA, [0, 0])", "role(mapper, [fly, camera])"])
    sc.post_terms(["task(t2, takeImage, regionA, mapper)"])
    return sc


def robots_validate_bundles() -> Scenario:
    """A bundles chain whose validators are the three robots alone (not the org)."""
    members = tuple(Member(s.name, s.public_key, KIND_ROBOT) for s in (USV1, UAV1, UAV2))
    genesis = make_genesis(
        ORG, "robots", created_ms=1_000, nonce="05", strategy="bundles",
        validators=("USV1", "UAV1", "UAV2"), members=members,
    )  # fmt: skip
    return Scenario(ORG, genesis, genesis_state(genesis))


def with_one_suspicion() -> Scenario:
    sc = validators_four()
    sc.commit([sc.tx(USV1, {"kind": "liveness", "robot": "UAV3", "alive": False})])
    return sc


def with_two_suspicions() -> Scenario:
    sc = with_one_suspicion()
    sc.commit([sc.tx(UAV1, {"kind": "liveness", "robot": "UAV3", "alive": False})])
    return sc


def _attested(sc: Scenario, robot: str, capabilities: list[str]) -> Scenario:
    sc.commit([sc.tx(ORG, {"kind": "attest", "member": robot, "capabilities": capabilities})])
    return sc


def _attested_propose() -> Scenario:
    return _attested(case_study(strategy="propose"), "UAV1", ["camera"])


def with_uav3_lost() -> Scenario:
    sc = with_two_suspicions()
    sc.commit([sc.tx(UAV2, {"kind": "liveness", "robot": "UAV3", "alive": False})])
    assert sc.state.lost == {"UAV3"}
    return sc


def uav1_attested_camera_only() -> Scenario:
    """The case study's market with UAV1 attested for a camera only (mapper needs fly too)."""
    sc = case_study()
    sc.commit([sc.tx(ORG, {"kind": "attest", "member": "UAV1", "capabilities": ["camera"]})])
    return sc


def usv1_to_validate() -> Scenario:
    """USV1 named a validator, from two heights on."""
    sc = shared()
    sc.commit([sc.tx(ORG, {"kind": "validators", "validators": ["org", "USV1"]})])
    return sc


def rekeyed() -> Scenario:
    """The settled market with UAV2's key replaced by UAV3's (a robot that lost its disk)."""
    sc = settled()
    sc.commit([sc.tx(ORG, {"kind": "rekey", "member": "UAV2", "key": UAV3.public_key})])
    return sc


SEALED = "ab" * 80  # the shape of a chain key sealed to a member (the rules cannot open it)
MARKET_MEMBERS = ("org", "USV1", "UAV1", "UAV2")


def chainkey(
    names: tuple[str, ...] = MARKET_MEMBERS, epoch: int = 1, **keys: Any
) -> dict[str, Any]:
    return {"kind": "chainkey", "epoch": epoch, "keys": {n: SEALED for n in names} | keys}


def next_key(*args: Any, **keys: Any) -> dict[str, Any]:
    """The ``chain_key`` a remove or rekey carries."""
    return {k: v for k, v in chainkey(*args, **keys).items() if k != "kind"}


def removed_uav2() -> Scenario:
    """The settled market with UAV2 taken off: a new chain key is due."""
    sc = settled()
    sc.commit([sc.tx(ORG, {"kind": "remove", "member": "UAV2"})])
    return sc


def double_vote(signer: Signer, chain_id: str, height: int = 1) -> list[Any]:
    a = sign_vote(signer, PREVOTE, chain_id, height, 0, "aa" * 32)
    b = sign_vote(signer, PREVOTE, chain_id, height, 0, "bb" * 32)
    return Evidence.of(a, b).to_json()


# --- the table -------------------------------------------------------------------------

Make = Callable[[Scenario], list[Tx]]
Check = Callable[[ChainState], bool]


@dataclass(frozen=True)
class Case:
    name: str
    start: Callable[[], Scenario]
    make: Make
    reason: str | None = None  # the whole message of the rule that refuses it; None: valid
    check: Check | None = None  # what a valid case must have done

    def __str__(self) -> str:
        return self.name


def one(signer: Signer, payload: dict[str, Any]) -> Make:
    """The next transaction of ``signer`` with ``payload``."""
    return lambda sc: [sc.tx(signer, payload)]


def raw(signer: Signer, seq: int, payload: dict[str, Any], chain_id: str | None = None) -> Make:
    """A transaction with the given sequence number (and chain id)."""
    return lambda sc: [sign_tx(signer, chain_id or sc.state.chain_id, seq, payload)]


def advice(
    sc: Scenario,
    signer: Signer,
    basis: int | None = None,
    units: dict[str, int] | None = None,
    search: dict[str, Any] | None = None,
) -> Tx:
    """A quote bound to the next block (``ADVICE_SEQ``), as its proposer adds it."""
    height = sc.state.height + 1
    payload = {"kind": "quote", "basis": height if basis is None else basis,
               "units": {"t2": 3000} if units is None else units, "robots": {},
               **({} if search is None else {"search": search})}  # fmt: skip
    return sign_tx(signer, sc.state.chain_id, ADVICE_SEQ, payload)


SEARCH = {"since": 0, "nodes": 2, "bound": 12500, "closed": False,
          "path": [{"op": "on", "root": "t5", "sibling": True, "parent": 13000},
                   {"op": "not", "robot": "UAV1", "unit": "t2", "sibling": False, "parent": 12900}]}  # fmt: skip


def passes(sc: Scenario, *robots: Signer, node: int | None = None) -> list[Tx]:
    """Each robot's pass on the search node quoted with the market as it stands."""
    height = sc.state.market_height if node is None else node
    return [sc.tx(r, {"kind": "agree", "basis": sc.state.last_change, "search": height})
            for r in robots]  # fmt: skip


def with_node() -> Scenario:
    """``with_offer``, then UAV2 bids t3 and the proposer quotes the search node SEARCH."""
    sc = with_offer()
    sc.commit([sc.tx(UAV2, bundle(UAV2, (["t3"], 2000))), advice(sc, ORG, search=SEARCH)])
    return sc


def some(*makes: Make) -> Make:
    return lambda sc: [tx for make in makes for tx in make(sc)]


NOTE = {"kind": "note", "data": 1}
T4 = {"kind": "task", "task": at("t4")}


CASES = [
    # The envelope: chain, sender, signature, sequence, who may post what.
    Case("envelope: a member's next transaction", market, one(USV1, NOTE),
         check=lambda s: s.seqs["USV1"] == 1),
    Case("envelope: signed for another chain", market, raw(USV1, 1, NOTE, "other-1"),
         "wrong chain id"),
    Case("envelope: from a stranger", market, one(actor("mallory"), NOTE),
         "transaction from non-member mallory"),
    Case("envelope: signed by another key", market,
         lambda sc: [replace(sc.tx(USV1, NOTE), signature=sign_tx(UAV1, sc.state.chain_id, 1, NOTE).signature)],
         "signature does not verify"),
    Case("envelope: the first seq is 1", market, raw(USV1, -1, NOTE), "seq -1 from USV1, expected 1"),
    Case("envelope: seq 0 is a proposer's quote only", market, raw(USV1, 0, NOTE),
         "only a proposer's quote goes without a sequence number"),
    Case("envelope: a replayed seq", with_bids, raw(USV1, 1, NOTE), "seq 1 from USV1, expected 2"),
    Case("envelope: a gap in seqs", with_bids, raw(USV1, 3, NOTE), "seq 3 from USV1, expected 2"),
    Case("envelope: seqs in order within a block", market, some(raw(USV1, 1, NOTE), raw(USV1, 2, NOTE)),
         check=lambda s: s.seqs["USV1"] == 2),
    Case("envelope: one seq twice in a block", market, some(raw(USV1, 1, NOTE), raw(USV1, 1, {**NOTE, "data": 2})),
         "seq 1 from USV1, expected 2"),
    Case("envelope: organisation kinds from a robot", market,
         one(USV1, parse_term("region(regionC, [1, 1])")), "only the organisation org may post region"),
    Case("envelope: robot kinds from the organisation", market, one(ORG, bid(ORG, "t1")),
         "only robots may post bid"),
    Case("envelope: a robot bids only as itself", market, one(UAV1, bid(USV1, "t1")),
         "UAV1 may bid only as itself"),
    Case("envelope: market kinds on a propose chain", propose, one(USV1, bid(USV1, "t1")),
         "bid belongs to the market strategy; this chain uses propose"),
    Case("envelope: propose kinds on a market chain", market,
         one(USV1, {"kind": "declare", "max_tasks": 1, "utilities": {}}),
         "declare belongs to the propose strategy; this chain uses market"),
    Case("envelope: validator kinds from a non-validator", market,
         one(USV1, {"kind": "liveness", "robot": "UAV1", "alive": False}),
         "only validators may post liveness"),
    Case("envelope: an unknown kind", market, one(USV1, {"kind": "mint", "amount": 1}),
         "unknown payload kind 'mint'; known: ['agree', 'attest', 'bid', 'bundle', 'cancel', 'chainkey', 'declare', 'done', 'evidence', 'failed', 'liveness', 'note', 'offer', 'pause', 'progress', 'propose', 'quote', 'region', 'rekey', 'remove', 'role', 'share', 'task', 'validators', 'withdraw']"),
    Case("envelope: a missing field", market, one(USV1, {"kind": "bid", "task": "t1", "robot": "USV1"}),
         "bid payload fields wrong (missing ['value_milli'], unexpected [])"),
    Case("envelope: an extra field", market, one(USV1, {**NOTE, "x": 1}), "note payload fields wrong (missing [], unexpected ['x'])"),
    # share
    Case("share: a new robot", market, one(ORG, {"kind": "share", "members": [member(UAV3)]}),
         check=lambda s: s.members["UAV3"].key == UAV3.public_key),
    Case("share: a member again", market, one(ORG, {"kind": "share", "members": [member(USV1)]}),
         "USV1 is already a member"),
    Case("share: one name twice", market,
         one(ORG, {"kind": "share", "members": [member(UAV3), member(UAV3)]}), "share lists a member twice"),
    Case("share: nobody", market, one(ORG, {"kind": "share", "members": []}), "share needs a non-empty list of members"),
    Case("share: not a robot", market,
         one(ORG, {"kind": "share", "members": [{**member(UAV3), "kind": "organisation"}]}),
         "shared member 'UAV3' malformed"),
    Case("share: a bad key", market,
         one(ORG, {"kind": "share", "members": [{**member(UAV3), "key": "00"}]}), "shared member 'UAV3' malformed"),
    # region
    Case("region: a new one", market, one(ORG, parse_term("region(regionC, [1, 2])")),
         check=lambda s: s.regions["regionC"] == (1000, 2000)),
    Case("region: defined twice", market, one(ORG, parse_term("region(regionA, [1, 2])")),
         "region regionA already defined"),
    Case("region: one coordinate", market,
         one(ORG, {"kind": "region", "name": "r", "position_milli": [1]}), "region position_milli must be [x, y] integers"),
    Case("region: a bad name", market,
         one(ORG, {"kind": "region", "name": "a b", "position_milli": [1, 2]}), "region name 'a b' is not a valid id"),
    # role
    Case("role: a new one", market, one(ORG, parse_term("role(pilot, [fly])")),
         check=lambda s: s.roles["pilot"] == ("fly",)),
    Case("role: defined twice", market, one(ORG, parse_term("role(mapper, [fly])")),
         "role mapper already defined"),
    Case("role: a capability twice", market,
         one(ORG, {"kind": "role", "name": "r", "capabilities": ["fly", "fly"]}), "role lists a capability twice"),
    Case("role: no capability", market,
         one(ORG, {"kind": "role", "name": "r", "capabilities": []}), "role capabilities must be a non-empty list of ids"),
    # task
    Case("task: a new one", market, one(ORG, T4), check=lambda s: "t4" in s.units),
    Case("task: an id taken", market, one(ORG, {"kind": "task", "task": at("t1")}),
         "task id t1 is already used in this chain"),
    Case("task: an id taken by a subtask", with_ds, one(ORG, {"kind": "task", "task": at("t4.2")}),
         "task id t4.2 is already used in this chain"),
    Case("cancel: assigned work, its bids and its holders let go", settled,
         one(ORG, {"kind": "cancel", "task": "t1"}),
         check=lambda s: "t1" in s.cancelled and "t1" not in s.tasks and "t1" not in s.assigned
         and "t1" not in s.bids and "t1" not in s.leaves and s.assigned == {"t2": "UAV1", "t3": "UAV2"}
         and not s.agreed and s.problem_height == s.height),
    Case("cancel: a bundles chain's books and standing offer let go of it", with_offer,
         one(ORG, {"kind": "cancel", "task": "t5"}),
         check=lambda s: all("t5.1" not in b and "t5.2" not in b for book in s.bundles.values() for b in book)
         and (s.best is None or not {"t5.1", "t5.2"} & set(s.best.assignments))
         and s.market_height == s.height),
    Case("cancel: a proposal's place goes", lambda: _proposed(), one(ORG, {"kind": "cancel", "task": "t2"}),
         check=lambda s: s.best is not None and "t2" not in s.best.assignments
         and "t2" not in s.declarations["UAV1"].utilities),
    Case("cancel: by a robot", settled, one(USV1, {"kind": "cancel", "task": "t1"}),
         "only the organisation org may post cancel"),
    Case("cancel: no such task", market, one(ORG, {"kind": "cancel", "task": "t9"}),
         "no task t9 in this chain"),
    Case("cancel: a part of a task", with_ds, one(ORG, {"kind": "cancel", "task": "t4.1"}),
         "t4.1 is part of task t4: cancel t4 as a whole"),
    Case("cancel: work done", with_t1_done, one(ORG, {"kind": "cancel", "task": "t1"}),
         "task t1 has work done (t1): only a task none of which is done can be cancelled"),
    Case("cancel: twice", lambda: _cancelled("t1"), one(ORG, {"kind": "cancel", "task": "t1"}),
         "task t1 is cancelled already"),
    Case("cancel: its id stays taken", lambda: _cancelled("t1"), one(ORG, {"kind": "task", "task": at("t1")}),
         "task id t1 is already used in this chain"),
    Case("cancel: the id malformed", market, one(ORG, {"kind": "cancel", "task": "not an id"}),
         "cancel task must be a task id"),
    Case("progress: by the holder, the allocation unchanged", settled,
         one(UAV2, {"kind": "progress", "task": "t3", "robot": "UAV2", "percent": 40}),
         check=lambda s: s.assigned == {"t1": "USV1", "t2": "UAV1", "t3": "UAV2"} and len(s.agreed) == 3),
    Case("progress: by another", settled,
         one(UAV1, {"kind": "progress", "task": "t3", "robot": "UAV1", "percent": 40}),
         "t3 is not assigned to UAV1: work starts once final"),
    Case("progress: before the allocation is final", with_bids,
         one(USV1, {"kind": "progress", "task": "t1", "robot": "USV1", "percent": 10}),
         "t1 is not assigned to USV1: work starts once final"),
    Case("progress: of work done", with_t1_done,
         one(USV1, {"kind": "progress", "task": "t1", "robot": "USV1", "percent": 90}),
         "task t1 is already done"),
    Case("progress: more than 100 %", settled,
         one(UAV2, {"kind": "progress", "task": "t3", "robot": "UAV2", "percent": 101}),
         "progress percent must be an integer from 0 to 100"),
    Case("progress: as another robot", settled,
         one(UAV1, {"kind": "progress", "task": "t3", "robot": "UAV2", "percent": 1}),
         "UAV1 may progress only as itself"),
    Case("pause: by the organisation, its work and bids go back", settled,
         one(ORG, {"kind": "pause", "robot": "UAV1", "paused": True}),
         check=lambda s: s.paused == {"UAV1": "org"} and "t2" not in s.assigned and "UAV1" not in s.active_robots()
         and not s.agreed),
    Case("pause: by the robot itself", with_bids, one(UAV1, {"kind": "pause", "robot": "UAV1", "paused": True}),
         check=lambda s: s.paused == {"UAV1": "UAV1"} and all("UAV1" not in book for book in s.bids.values())),
    Case("pause: by another robot", with_bids, one(UAV2, {"kind": "pause", "robot": "UAV1", "paused": True}),
         "only the organisation org or UAV1 pauses UAV1"),
    Case("pause: twice", lambda: _paused("UAV1"), one(ORG, {"kind": "pause", "robot": "UAV1", "paused": True}),
         "UAV1 is paused already"),
    Case("pause: a paused robot bids no more", lambda: _paused("UAV1"), one(UAV1, bid(UAV1, "t2")),
         "UAV1 is paused: it bids again once resumed"),
    Case("pause: the allocation is final without it", lambda: _paused("UAV1"),
         lambda sc: [sc.tx(r, {"kind": "agree", "basis": sc.state.last_change}) for r in (USV1, UAV2)],
         check=lambda s: s.agreed == {"USV1", "UAV2"} and s.assigned == {"t1": "USV1", "t3": "UAV2"}
         and compute_allocation(s).status == "final"),
    Case("pause: resumed, it bids again", lambda: _paused("UAV1"),
         some(one(ORG, {"kind": "pause", "robot": "UAV1", "paused": False}), one(UAV1, bid(UAV1, "t2"))),
         check=lambda s: not s.paused and s.bids["t2"].get("UAV1") == 5000),
    Case("pause: a robot does not lift the organisation's pause", lambda: _paused("UAV1"),
         one(UAV1, {"kind": "pause", "robot": "UAV1", "paused": False}),
         "UAV1 was paused by the organisation org: only it resumes UAV1"),
    Case("pause: a robot lifts its own", lambda: _paused("UAV1", by=UAV1),
         one(UAV1, {"kind": "pause", "robot": "UAV1", "paused": False}), check=lambda s: not s.paused),
    Case("pause: a paused robot's offer brings no bundle", lambda: _paused("UAV2", start=with_bundles),
         one(UAV2, {**offer(USV1=["t1"], UAV1=["t2", "t3"]), "bundle": {"units": ["t5.2"], "value_milli": 9999}}),
         "UAV2 is paused: it bids again once resumed"),
    Case("pause: removed, a robot is paused no more", lambda: _paused("UAV2"),
         one(ORG, {"kind": "remove", "member": "UAV2"}),
         check=lambda s: "UAV2" not in s.members and not s.paused),
    Case("pause: resume a robot not paused", market, one(ORG, {"kind": "pause", "robot": "UAV1", "paused": False}),
         "UAV1 is not paused"),
    Case("pause: not a robot of the chain", market, one(ORG, {"kind": "pause", "robot": "UAV9", "paused": True}),
         "UAV9 is not a robot of this chain"),
    Case("pause: paused must be true or false", market, one(ORG, {"kind": "pause", "robot": "UAV1", "paused": 1}),
         "pause needs a robot name and paused true or false"),
    Case("task: an unknown role", market, one(ORG, {"kind": "task", "task": at("t4", role="pilot")}),
         "task t4: unknown role pilot"),
    Case("task: an unknown region", market, one(ORG, {"kind": "task", "task": at("t4", region="regionZ")}),
         "task t4: unknown region regionZ"),
    Case("task: one id twice in a tree", market,
         one(ORG, {"kind": "task", "task": tree("t4", "CN", at("t5"), at("t5"))}), "task id 't5' appears twice"),
    Case("task: a DS holding a CN", market,
         one(ORG, {"kind": "task", "task": tree("t4", "DS", tree("t5", "CN", at("t6")))}),
         "task t4: a DS task's subtasks must be AT or DS"),
    Case("task: a compound without subtasks", market, one(ORG, {"kind": "task", "task": tree("t4", "CN")}),
         "task t4: a CN task needs at least one subtask"),
    # bid
    Case("bid: an open unit", market, one(USV1, bid(USV1, "t1")),
         check=lambda s: s.bids["t1"] == {"USV1": 5000}),
    Case("bid: a bundle", with_ds, one(UAV1, bid(UAV1, "t4")), check=lambda s: s.bids["t4"] == {"UAV1": 5000}),
    Case("bid: no such task", market, one(USV1, bid(USV1, "t9")), "t9 is not a task one robot can bid for"),
    Case("bid: a leaf inside a DS", with_ds, one(UAV1, bid(UAV1, "t4.1")), "t4.1 is not a task one robot can bid for (bid for the DS task that contains it)"),
    Case("bid: the smallest value", market, one(USV1, bid(USV1, "t1", 1)), check=lambda s: s.bids["t1"] == {"USV1": 1}),
    Case("bid: nothing", market, one(USV1, bid(USV1, "t1", 0)), "bid value_milli must be a positive integer"),
    Case("bid: a done task", with_t1_done, one(UAV1, bid(UAV1, "t1")), "task t1 is already done"),
    Case("bid: work assigned to another", settled, one(UAV2, bid(UAV2, "t2", 9000)), "t2 is assigned to UAV1"),
    Case("bid: one's own assigned work", settled, one(UAV1, bid(UAV1, "t2", 9000)),
         check=lambda s: s.bids["t2"] == {"UAV1": 9000}),
    Case("bid: a task one failed", with_t2_failed, one(UAV1, bid(UAV1, "t2")), "UAV1 failed t2: it is not given it again"),
    Case("bid: a task another failed", with_t2_failed, one(UAV2, bid(UAV2, "t2")),
         check=lambda s: s.bids["t2"] == {"UAV2": 5000}),
    # withdraw
    Case("withdraw: one's bid", with_bids, one(USV1, leaf("withdraw", USV1, "t1")),
         check=lambda s: "USV1" not in s.bids.get("t1", {})),
    Case("withdraw: no bid", with_bids, one(UAV2, leaf("withdraw", UAV2, "t1")), "UAV2 has no bid on t1 to withdraw"),
    Case("withdraw: assigned work goes back", settled, one(UAV1, leaf("withdraw", UAV1, "t2")),
         check=lambda s: "t2" not in s.assigned and s.assigned["t1"] == "USV1"),
    # agree
    Case("agree: on the last change", with_bids, lambda sc: [sc.tx(USV1, {"kind": "agree", "basis": sc.state.last_change})],
         check=lambda s: s.agreed == {"USV1"}),
    Case("agree: on a stale change counts for nothing", with_bids,
         lambda sc: [sc.tx(USV1, {"kind": "agree", "basis": sc.state.last_change - 1})],
         check=lambda s: s.agreed == frozenset() and s.seqs["USV1"] == 2),
    Case("agree: on the block itself (basis = its height)", with_bids,
         lambda sc: [sc.tx(USV1, {"kind": "agree", "basis": sc.state.height + 1})],
         check=lambda s: s.agreed == frozenset()),
    Case("agree: on a block to come", with_bids,
         lambda sc: [sc.tx(USV1, {"kind": "agree", "basis": sc.state.height + 2})], "agree basis 6 is in the future"),
    Case("agree: a negative basis", market, one(USV1, {"kind": "agree", "basis": -1}), "agree basis must be a non-negative height"),
    Case("agree: a pass on a search node is kept and makes nothing final, all robots passing", with_offer,
         lambda sc: passes(sc, USV1, UAV1, UAV2),
         check=lambda s: s.passed == dict.fromkeys(("USV1", "UAV1", "UAV2"), s.market_height)
         and not s.agreed and not s.assigned and s.best is not None),
    Case("agree: a change voids the passes", with_offer,
         lambda sc: [*passes(sc, USV1), sc.tx(UAV2, bundle(UAV2, (["t3"], 2000)))],
         check=lambda s: not s.passed and s.market_height == s.height),
    Case("agree: a pass on a chain of another strategy", with_bids,
         lambda sc: [sc.tx(USV1, {"kind": "agree", "basis": sc.state.last_change, "search": 0})],
         "a pass on a search node belongs to the bundles strategy; this chain uses market"),
    Case("agree: a pass on a quote to come", with_offer,
         lambda sc: [sc.tx(USV1, {"kind": "agree", "basis": sc.state.last_change, "search": sc.state.height + 2})],
         "agree search 8 is in the future"),
    Case("agree: a pass on no height", with_offer,
         lambda sc: [sc.tx(USV1, {"kind": "agree", "basis": sc.state.last_change, "search": -1})],
         "agree search must be a non-negative height (of a quote)"),
    Case("agree: the last robot's makes it final", all_but_uav2_agreed,
         lambda sc: [sc.tx(UAV2, {"kind": "agree", "basis": sc.state.last_change})],
         check=lambda s: s.assigned == {"t1": "USV1", "t2": "UAV1", "t3": "UAV2"}),
    Case("agree: the last robot's on a stale change does not", all_but_uav2_agreed,
         lambda sc: [sc.tx(UAV2, {"kind": "agree", "basis": sc.state.last_change - 1})],
         check=lambda s: s.assigned == {} and s.agreed == {"USV1", "UAV1"}),
    # done
    Case("done: by the holder", with_bids, one(USV1, leaf("done", USV1, "t1")), check=lambda s: s.done == {"t1": "USV1"}),
    Case("done: by another", with_bids, one(UAV1, leaf("done", UAV1, "t1")), "UAV1 does not hold t1"),
    Case("done: twice", with_t1_done, one(USV1, leaf("done", USV1, "t1")), "task t1 is already done"),
    Case("done: no such leaf", with_bids, one(USV1, leaf("done", USV1, "t9")), "no atomic task t9 in this chain"),
    Case("done: assigned work", settled, one(UAV2, leaf("done", UAV2, "t3")), check=lambda s: s.done == {"t3": "UAV2"}),
    # failed
    Case("failed: by the holder", with_bids, one(UAV1, leaf("failed", UAV1, "t2")),
         check=lambda s: s.failed == {"t2": frozenset({"UAV1"})} and "UAV1" not in s.bids.get("t2", {})),
    Case("failed: by another", with_bids, one(UAV2, leaf("failed", UAV2, "t2")), "UAV2 does not hold t2"),
    Case("failed: a done task", with_t1_done, one(USV1, leaf("failed", USV1, "t1")), "task t1 is already done"),
    Case("failed: assigned work goes back", settled, one(UAV1, leaf("failed", UAV1, "t2")),
         check=lambda s: "t2" not in s.assigned and s.failed["t2"] == {"UAV1"}),
    # declare, propose
    Case("declare: utilities for known leaves", propose,
         one(USV1, {"kind": "declare", "max_tasks": 1, "utilities": {"t1": 5000}}),
         check=lambda s: s.declarations["USV1"].utilities == {"t1": 5000}),
    Case("declare: an unknown leaf", propose,
         one(USV1, {"kind": "declare", "max_tasks": 1, "utilities": {"t9": 5000}}),
         "declared utility for unknown task t9"),
    Case("declare: a negative capacity", propose,
         one(USV1, {"kind": "declare", "max_tasks": -1, "utilities": {}}), "declare max_tasks must be an integer from 0 to 10000"),
    Case("propose: better than nothing", propose,
         some(one(USV1, {"kind": "declare", "max_tasks": 1, "utilities": {"t1": 5000}}),
              one(USV1, {"kind": "propose", "assignments": {"t1": "USV1"}})),
         check=lambda s: s.best is not None and s.best.value_milli == 5000),
    Case("propose: worth nothing", propose, one(USV1, {"kind": "propose", "assignments": {}}),
         "proposal worth 0 does not beat the standing allocation worth 0"),
    Case("propose: no better than the standing one", propose,
         some(one(USV1, {"kind": "declare", "max_tasks": 1, "utilities": {"t1": 5000}}),
              one(USV1, {"kind": "propose", "assignments": {"t1": "USV1"}}),
              one(UAV1, {"kind": "propose", "assignments": {"t1": "USV1"}})),
         "proposal worth 5 does not beat the standing allocation worth 5"),
    # bundle
    Case("bundle: units one robot takes together", bundles, one(USV1, bundle(USV1, (["t1", "t5.1"], 9000))),
         check=lambda s: s.bundles == {"USV1": {("t1", "t5.1"): 9000}}),
    Case("bundle: bid again, at a new value", with_bundles, one(USV1, bundle(USV1, (["t1"], 6000))),
         check=lambda s: s.bundles["USV1"] == {("t1", "t5.1"): 9000, ("t1",): 6000}),
    Case("bundle: a value of null withdraws it", with_bundles, one(UAV2, bundle(UAV2, (["t2"], None))),
         check=lambda s: s.bundles["UAV2"] == {("t5.2",): 2500}),
    Case("bundle: withdrawn, the standing offer shrinks by its robot", with_offer,
         one(UAV1, bundle(UAV1, (["t5.2"], None))), check=lambda s: s.best is None),
    Case("bundle: re-valued, the standing offer is too", with_offer,
         one(UAV1, bundle(UAV1, (["t5.2"], 2000))), check=lambda s: s.best is not None and s.best.value_milli == 11000),
    Case("bundle: withdraw what was never bid", with_bundles, one(UAV2, bundle(UAV2, (["t3"], None))),
         "UAV2 has no bundle ['t3'] to withdraw"),
    Case("bundle: no such task", bundles, one(USV1, bundle(USV1, (["t9"], 1000))),
         "t9 is not a task one robot can take whole"),
    Case("bundle: a leaf inside a DS", lambda: _with_ds(bundles()), one(UAV1, bundle(UAV1, (["t4.1"], 1000))),
         "t4.1 is not a task one robot can take whole (bid for the DS task that contains it)"),
    Case("bundle: two children of a CN", bundles, one(USV1, bundle(USV1, (["t5.1", "t5.2"], 9000))),
         "t5.1 and t5.2 lie under different children of CN task t5: one robot plays only one of them"),
    # the units of one transaction's bundles are checked once each (they share most):
    # a later bundle that shares a checked unit is still refused for its others
    Case("bundle: two children of a CN, the first unit checked before", bundles,
         one(USV1, bundle(USV1, (["t1", "t5.1"], 9000), (["t1", "t5.2"], 7000), (["t5.1", "t5.2"], 1))),
         "t5.1 and t5.2 lie under different children of CN task t5: one robot plays only one of them"),
    Case("bundle: work assigned to another, beside a unit checked before", bundles_settled,
         one(USV1, bundle(USV1, (["t1"], 5000), (["t1", "t2"], 9000))), "t2 is assigned to UAV1"),
    Case("bundle: several sharing units", bundles,
         one(USV1, bundle(USV1, (["t1", "t5.1"], 9000), (["t1"], 5000), (["t5.1"], 4000))),
         check=lambda s: s.bundles == {"USV1": {("t1", "t5.1"): 9000, ("t1",): 5000, ("t5.1",): 4000}}),
    Case("bundle: units out of order", bundles, one(USV1, bundle(USV1, (["t2", "t1"], 9000))),
         "bundle units must be sorted, each id once"),
    Case("bundle: one bundle twice", bundles, one(USV1, bundle(USV1, (["t1"], 1), (["t1"], 2))),
         "bundle ['t1'] appears twice"),
    Case("bundle: a value below nothing (a unit that completes a root)", bundles,
         one(USV1, bundle(USV1, (["t1"], -1))), check=lambda s: s.bundles["USV1"] == {("t1",): -1}),
    Case("bundle: a value that is no integer", bundles, one(USV1, bundle(USV1, (["t1"], "5"))),  # type: ignore[arg-type]
         "bundle value_milli must be an integer or null (withdrawn)"),
    Case("offer: its own bundle withdrawn", with_bundles,
         one(USV1, {**offer(USV1=["t1"]), "bundle": {"units": ["t1"], "value_milli": None}}),
         "bundle value_milli must be an integer"),
    Case("offer: with its own bundle, bid with it", with_bundles,
         one(UAV2, {**offer(USV1=["t1"], UAV2=["t2", "t3"]), "bundle": {"units": ["t2", "t3"], "value_milli": 6000}}),
         check=lambda s: s.best is not None and s.best.value_milli == 11000
         and s.bundles["UAV2"][("t2", "t3")] == 6000 and s.market_height < s.height),
    Case("offer: refused, with its own bundle", with_offer,
         one(UAV2, {**offer(USV1=["t1", "t5.1"], UAV1=["t5.2"]), "bundle": {"units": ["t3"], "value_milli": 1}}),
         "offer worth 12 does not beat the standing offer worth 12 by 0.1"),
    Case("offer: from the organisation, with a bundle", with_bundles,
         one(ORG, {**offer(USV1=["t1"]), "bundle": {"units": ["t2"], "value_milli": 1}}),
         "only a robot bids a bundle with its offer"),
    Case("bundle: as another robot", bundles, one(USV1, bundle(UAV1, (["t1"], 1000))),
         "USV1 may bundle only as itself"),
    Case("bundle: work assigned to another", bundles_settled, one(UAV2, bundle(UAV2, (["t2"], 9000))),
         "t2 is assigned to UAV1"),
    Case("bundle: a role it is not attested for", lambda: _attested(bundles(), "UAV1", ["camera"]),
         one(UAV1, bundle(UAV1, (["t2"], 1000))), "UAV1 is not attested for t2: role mapper needs fly"),
    Case("bundle: on a market chain", market, one(USV1, bundle(USV1, (["t1"], 1000))),
         "bundle belongs to the bundles strategy; this chain uses market"),
    # offer
    Case("offer: whole roots, one bundle a robot", with_bundles, one(UAV2, offer(USV1=["t1", "t5.1"], UAV1=["t5.2"])),
         check=lambda s: s.best is not None and s.best.value_milli == 12000 and s.best.bids == {"UAV1": ("t5.2",), "USV1": ("t1", "t5.1")}
         and s.best.assignments == {"t1": "USV1", "t5.1": "USV1", "t5.2": "UAV1"}),
    Case("offer: from the organisation", with_bundles, one(ORG, offer(USV1=["t1"])),
         check=lambda s: s.best is not None and s.best.proposer == "org"),
    Case("offer: a bundle not bid", with_bundles, one(UAV2, offer(UAV1=["t2"])), "UAV1 has no bundle ['t2']"),
    Case("offer: two bundles share a unit", with_bundles, one(UAV2, offer(UAV1=["t2", "t3"], UAV2=["t2"])),
         "t2 is in the bundles of both UAV1 and UAV2"),
    Case("offer: part of a root", with_bundles, one(UAV2, offer(UAV1=["t5.2"])),
         "task t5 is allocated in part (all or nothing): t5.1 has no robot"),
    Case("offer: the standing one again", with_offer, one(UAV2, offer(USV1=["t1", "t5.1"], UAV1=["t5.2"])),
         "offer worth 12 does not beat the standing offer worth 12 by 0.1"),
    Case("offer: better, by less than epsilon", with_offer,
         some(one(UAV1, bundle(UAV1, (["t2", "t3"], 7099))), one(UAV2, offer(USV1=["t1"], UAV1=["t2", "t3"]))),
         "offer worth 12.099 does not beat the standing offer worth 12 by 0.1"),
    Case("offer: better by epsilon", with_offer,
         some(one(UAV1, bundle(UAV1, (["t2", "t3"], 7100))), one(UAV2, offer(USV1=["t1"], UAV1=["t2", "t3"]))),
         check=lambda s: s.best is not None and s.best.value_milli == 12100),
    Case("offer: the assigned work stays, whatever the offer", bundles_settled,
         some(one(USV1, bundle(USV1, (["t1", "t5.1"], 9500))), one(UAV2, bundle(UAV2, (["t5.2"], 3700))),
              one(UAV2, offer(USV1=["t1", "t5.1"], UAV2=["t5.2"]))),
         check=lambda s: s.best is not None and s.best.assignments == {"t1": "USV1", "t2": "UAV1", "t3": "UAV1", "t5.1": "USV1", "t5.2": "UAV2"}),
    Case("offer: a bundle without its robot's assigned work", bundles_settled,
         some(one(UAV1, bundle(UAV1, (["t5.2"], 3100))), one(UAV2, offer(USV1=["t1"], UAV1=["t5.2"]))),
         "UAV1's bundle ['t5.2'] does not hold t2, assigned to it"),
    Case("offer: an empty bundle", with_bundles, one(UAV2, offer(USV1=[])),
         "offer units of USV1 must be a list of 1 to 1000 task ids"),
    Case("offer: on a propose chain", propose, one(UAV2, offer(USV1=["t1"])),
         "offer belongs to the bundles strategy; this chain uses propose"),
    Case("agree: on a bundles chain, the offer becomes assigned, the bundles it does not name void", with_offer,
         lambda sc: [sc.tx(r, {"kind": "agree", "basis": sc.state.last_change}) for r in (USV1, UAV1, UAV2)],
         check=lambda s: s.assigned == {"t1": "USV1", "t5.1": "USV1", "t5.2": "UAV1"}
         and s.bundles == {"USV1": {("t1", "t5.1"): 9000}, "UAV1": {("t5.2",): 3000}}),
    Case("failed: on a bundles chain, the robot's bundles of it and the offer go", with_offer,
         one(USV1, leaf("failed", USV1, "t1")),
         check=lambda s: s.best is None and "USV1" not in s.bundles and s.failed == {"t1": {"USV1"}}),
    Case("remove: on a bundles chain, its bundles and its part of the offer go", with_offer,
         one(ORG, {"kind": "remove", "member": "UAV1"}), check=lambda s: "UAV1" not in s.bundles and s.best is None),
    # quote
    Case("quote: prices for units and robots, kept with its height; no agreement void", with_offer,
         lambda sc: [sc.tx(USV1, {"kind": "agree", "basis": sc.state.last_change}),
                     sc.tx(UAV1, {"kind": "quote", "basis": 0, "units": {"t1": 4000, "t5.1": -250}, "robots": {"UAV2": 10}})],
         check=lambda s: s.quotes["UAV1"] == Quote(s.height, 0, {"t1": 4000, "t5.1": -250}, {"UAV2": 10})
         and s.agreed == {"USV1"} and s.market_height < s.height),
    Case("quote: a later one replaces its last", bundles,
         some(one(UAV1, {"kind": "quote", "basis": 0, "units": {"t1": 1}, "robots": {}}),
              one(UAV1, {"kind": "quote", "basis": 0, "units": {"t2": 2}, "robots": {}})),
         check=lambda s: s.quotes["UAV1"].units == {"t2": 2}),
    Case("quote: for a market still to come", with_offer,
         lambda sc: [sc.tx(UAV1, {"kind": "quote", "basis": sc.state.market_height + 1, "units": {}, "robots": {}})],
         "quote basis 6 is after the market's last change at 5"),
    Case("quote: a basis that is no height", bundles,
         one(UAV1, {"kind": "quote", "basis": -1, "units": {}, "robots": {}}), "quote basis must be a non-negative height"),
    Case("quote: a unit the chain does not have", bundles,
         one(UAV1, {"kind": "quote", "basis": 0, "units": {"t9": 1}, "robots": {}}),
         "quote prices t9, not a unit of this chain"),
    Case("quote: a robot the chain does not have", bundles,
         one(UAV1, {"kind": "quote", "basis": 0, "units": {}, "robots": {"org": 1}}), "org is not a robot of this chain"),
    Case("quote: a price that is no integer", bundles,
         one(UAV1, {"kind": "quote", "basis": 0, "units": {"t1": "5"}, "robots": {}}), "quote price 't1': '5' malformed"),
    Case("quote: from the organisation, a validator (the proposer quotes in its block)", bundles,
         one(ORG, {"kind": "quote", "basis": 0, "units": {"t1": 7}, "robots": {}}),
         check=lambda s: s.quotes["org"] == Quote(s.height, 0, {"t1": 7}, {})),
    Case("quote: from the organisation, not a validator", robots_validate_bundles,
         one(ORG, {"kind": "quote", "basis": 0, "units": {}, "robots": {}}),
         "only robots and validators may post quote"),
    Case("quote: the proposer's, without a sequence number, after the bundles of its block", bundles,
         lambda sc: [sc.tx(UAV1, bundle(UAV1, (["t2"], 3000))), advice(sc, ORG)],
         check=lambda s: s.quotes["org"] == Quote(s.height, s.height, {"t2": 3000}, {})
         and s.seqs["org"] == 9 and s.market_height == s.height),  # org's seq untouched (9 before)
    Case("quote: without a sequence number, not the proposer's", bundles,
         lambda sc: [sc.tx(UAV1, bundle(UAV1, (["t2"], 3000))), advice(sc, UAV1)],
         "a quote without a sequence number is the block's proposer's, not UAV1's"),
    Case("quote: the proposer's, in a block that did not change the market", with_bundles,
         lambda sc: [advice(sc, ORG, basis=sc.state.market_height)],
         "a proposer's quote prices the market its block changed, or the next node of a search every robot passed on"),
    Case("quote: the proposer's, once only some robots passed on the search", with_node,
         lambda sc: [*passes(sc, USV1, UAV1), advice(sc, ORG, basis=sc.state.market_height)],
         "a proposer's quote prices the market its block changed, or the next node of a search every robot passed on"),
    Case("quote: the proposer's, once every robot passed, but on an older node", with_node,
         lambda sc: [*passes(sc, USV1, UAV1, UAV2, node=sc.state.market_height - 1),
                     advice(sc, ORG, basis=sc.state.market_height)],
         "a proposer's quote prices the market its block changed, or the next node of a search every robot passed on"),
    Case("quote: the proposer's next search node, once every robot passed (the market as it was)", with_node,
         lambda sc: [*passes(sc, USV1, UAV1, UAV2), advice(sc, ORG, basis=sc.state.market_height, search=SEARCH)],
         check=lambda s: s.quotes["org"].basis == s.market_height < s.height
         and s.quotes["org"].search == SEARCH and set(s.passed) == {"USV1", "UAV1", "UAV2"}),
    Case("quote: the proposer's, on an earlier market", with_bundles,
         lambda sc: [sc.tx(UAV1, bundle(UAV1, (["t2"], 3000))), advice(sc, ORG, basis=sc.state.height)],
         "a proposer's quote prices the market as its block leaves it"),
    Case("quote: a search node in a robot's quote (the proposer's only)", bundles,
         one(UAV1, {"kind": "quote", "basis": 0, "units": {}, "robots": {}, "search": SEARCH}),
         "a quote names a search node only as its block's proposer's"),
    Case("quote: a search node in a validator's signed quote (the proposer's only)", bundles,
         one(ORG, {"kind": "quote", "basis": 0, "units": {}, "robots": {}, "search": SEARCH}),
         "a quote names a search node only as its block's proposer's"),
    Case("quote: a search that is no search", bundles,
         one(UAV1, {"kind": "quote", "basis": 0, "units": {}, "robots": {}, "search": {"since": 0}}),
         "quote search must be an object with ['bound', 'closed', 'nodes', 'path', 'since']"),
    Case("quote: a search step that is no decision", bundles,
         one(UAV1, {"kind": "quote", "basis": 0, "units": {}, "robots": {},
                    "search": {**SEARCH, "path": [{"op": "maybe", "root": "t5", "sibling": True, "parent": 1}]}}),
         "quote search step {'op': 'maybe', 'root': 't5', 'sibling': True, 'parent': 1} malformed"),
    Case("quote: a search bound that is no integer", bundles,
         one(UAV1, {"kind": "quote", "basis": 0, "units": {}, "robots": {}, "search": {**SEARCH, "bound": "high"}}),
         "quote search bound must be an integer or null"),
    Case("quote: the proposer's, twice in a block", bundles,
         lambda sc: [sc.tx(UAV1, bundle(UAV1, (["t2"], 3000))), advice(sc, ORG), advice(sc, ORG, units={"t2": 1})],
         "a block carries at most one quote of its proposer's"),
    Case("quote: the market changes after the proposer's quote", bundles,
         lambda sc: [sc.tx(UAV1, bundle(UAV1, (["t2"], 3000))), advice(sc, ORG),
                     sc.tx(UAV2, bundle(UAV2, (["t3"], 2000)))],
         "the market changes after its proposer's quote of it"),
    Case("quote: on a propose chain", propose, one(UAV1, {"kind": "quote", "basis": 0, "units": {}, "robots": {}}),
         "quote belongs to the bundles strategy; this chain uses propose"),
    Case("agree: on a bundles chain, final, the quotes go", with_offer,
         lambda sc: [sc.tx(UAV1, {"kind": "quote", "basis": 0, "units": {"t1": 1}, "robots": {}}),
                     *(sc.tx(r, {"kind": "agree", "basis": sc.state.last_change}) for r in (USV1, UAV1, UAV2))],
         check=lambda s: s.assigned and not s.quotes),
    Case("remove: its quote goes", bundles,
         some(one(UAV1, {"kind": "quote", "basis": 0, "units": {"t1": 1}, "robots": {}}),
              one(ORG, {"kind": "remove", "member": "UAV1"})),
         check=lambda s: not s.quotes),
    # note
    Case("note: the largest", market, one(USV1, {"kind": "note", "data": "x" * (MAX_NOTE_BYTES - 2)}),
         check=lambda s: s.seqs["USV1"] == 1),
    Case("note: one byte too large", market, one(USV1, {"kind": "note", "data": "x" * (MAX_NOTE_BYTES - 1)}),
         "note data of 16385 bytes exceeds 16384"),
    # validators
    Case("validators: members", shared, one(ORG, {"kind": "validators", "validators": ["org", "USV1"]}),
         check=lambda s: s.pending_validators == (s.height + 2, ("org", "USV1"))),
    Case("validators: a stranger", shared, one(ORG, {"kind": "validators", "validators": ["org", "UAV3"]}),
         "validator UAV3 is not a member of the chain"),
    Case("validators: a name twice", shared, one(ORG, {"kind": "validators", "validators": ["org", "org"]}),
         "validators lists a name twice"),
    Case("validators: from a robot", shared, one(USV1, {"kind": "validators", "validators": ["USV1"]}),
         "only the organisation org may post validators"),
    # liveness
    Case("liveness: a validator loses sight of a robot", validators_four,
         one(USV1, {"kind": "liveness", "robot": "UAV3", "alive": False}),
         check=lambda s: s.suspicions == {"UAV3": {"USV1"}} and s.lost == frozenset()),
    Case("liveness: the quorum's report makes it lost", with_two_suspicions,
         one(UAV2, {"kind": "liveness", "robot": "UAV3", "alive": False}),
         check=lambda s: s.lost == {"UAV3"} and "UAV3" not in s.suspicions),
    Case("liveness: the same validator twice is not a quorum", with_two_suspicions,
         one(UAV1, {"kind": "liveness", "robot": "UAV3", "alive": False}),
         check=lambda s: s.lost == frozenset() and s.suspicions["UAV3"] == {"USV1", "UAV1"}),
    Case("liveness: seen again", with_one_suspicion, one(USV1, {"kind": "liveness", "robot": "UAV3", "alive": True}),
         check=lambda s: s.suspicions.get("UAV3", frozenset()) == frozenset()),
    Case("liveness: a sign of life clears suspicions", with_two_suspicions, one(UAV3, NOTE),
         check=lambda s: "UAV3" not in s.suspicions and s.lost == frozenset()),
    Case("liveness: a report on a robot already lost changes nothing", with_uav3_lost,
         one(ORG, {"kind": "liveness", "robot": "UAV3", "alive": False}),
         check=lambda s: s.lost == {"UAV3"} and s.last_change < s.height and "UAV3" not in s.suspicions),
    Case("liveness: on itself", validators_four, one(USV1, {"kind": "liveness", "robot": "USV1", "alive": False}),
         "a validator does not report on itself"),
    Case("liveness: on the organisation", validators_four, one(USV1, {"kind": "liveness", "robot": "org", "alive": False}),
         "org is not a robot of this chain"),
    Case("liveness: on a stranger", validators_four, one(USV1, {"kind": "liveness", "robot": "UAV9", "alive": False}),
         "UAV9 is not a robot of this chain"),
    # remove
    Case("remove: a robot's work goes back and final no longer waits for it", settled,
         one(ORG, {"kind": "remove", "member": "UAV2"}),
         check=lambda s: "UAV2" not in s.members and s.seqs["UAV2"] == 2
         and s.assigned == {"t1": "USV1", "t2": "UAV1"}
         and all("UAV2" not in book for book in s.bids.values())
         and s.active_robots() == ["UAV1", "USV1"] and not s.agreed and s.rekey_due),
    Case("remove: its declaration and place in the proposal go", lambda: case_study(strategy="propose"),
         some(one(UAV1, {"kind": "declare", "max_tasks": 1, "utilities": {"t2": 5000}}),
              one(ORG, {"kind": "remove", "member": "UAV1"})),
         check=lambda s: "UAV1" not in s.declarations and "UAV1" not in s.members),
    Case("remove: a robot under suspicion", with_one_suspicion, one(ORG, {"kind": "remove", "member": "UAV3"}),
         check=lambda s: "UAV3" not in s.members and s.suspicions == {}),
    Case("remove: a lost robot", with_uav3_lost, one(ORG, {"kind": "remove", "member": "UAV3"}),
         check=lambda s: "UAV3" not in s.members and s.lost == frozenset()),
    Case("remove: the organisation", market, one(ORG, {"kind": "remove", "member": "org"}),
         "org is not a robot of this chain"),
    Case("remove: a stranger", market, one(ORG, {"kind": "remove", "member": "UAV9"}),
         "UAV9 is not a robot of this chain"),
    Case("remove: a validator", validators_four, one(ORG, {"kind": "remove", "member": "USV1"}),
         "USV1 is a validator: change the validators before remove"),
    Case("remove: a validator to be", usv1_to_validate, one(ORG, {"kind": "remove", "member": "USV1"}),
         "USV1 is a validator: change the validators before remove"),
    Case("remove: from a robot", market, one(USV1, {"kind": "remove", "member": "UAV1"}),
         "only the organisation org may post remove"),
    Case("remove: a malformed name", market, one(ORG, {"kind": "remove", "member": "a b"}),
         "remove member 'a b' is not a valid name"),
    # rekey
    Case("rekey: a new key; what the robot holds stays its own", settled,
         one(ORG, {"kind": "rekey", "member": "UAV2", "key": UAV3.public_key}),
         check=lambda s: s.members["UAV2"] == Member("UAV2", UAV3.public_key, KIND_ROBOT)
         and s.seqs["UAV2"] == 2 and s.assigned["t3"] == "UAV2" and s.rekey_due),
    Case("rekey: suspicions of the old key lapse", with_one_suspicion,
         one(ORG, {"kind": "rekey", "member": "UAV3", "key": actor("UAV3-new").public_key}),
         check=lambda s: s.suspicions == {} and s.members["UAV3"].key == actor("UAV3-new").public_key),
    Case("rekey: the new key signs for the name, numbering on", rekeyed,
         lambda sc: [sign_tx(replace(UAV3, name="UAV2"), sc.state.chain_id, 3, NOTE)],
         check=lambda s: s.seqs["UAV2"] == 3),
    Case("rekey: the old key signs no more", rekeyed, raw(UAV2, 3, NOTE), "signature does not verify"),
    Case("rekey: the same key", market, one(ORG, {"kind": "rekey", "member": "USV1", "key": USV1.public_key}),
         "USV1 has that key already"),
    Case("rekey: another member's key", market, one(ORG, {"kind": "rekey", "member": "USV1", "key": UAV1.public_key}),
         "that key is UAV1's"),
    Case("rekey: the organisation", market, one(ORG, {"kind": "rekey", "member": "org", "key": UAV3.public_key}),
         "org is not a robot of this chain"),
    Case("rekey: a validator", validators_four, one(ORG, {"kind": "rekey", "member": "UAV1", "key": actor("x").public_key}),
         "UAV1 is a validator: change the validators before rekey"),
    Case("rekey: a malformed key", market, one(ORG, {"kind": "rekey", "member": "USV1", "key": "00"}),
         "rekey key must be a public key (64 hex digits)"),
    Case("rekey: from a robot", market, one(USV1, {"kind": "rekey", "member": "USV1", "key": UAV3.public_key}),
         "only the organisation org may post rekey"),
    # chainkey
    Case("chainkey: the next epoch, sealed to every member", market, one(ORG, chainkey()),
         check=lambda s: s.key_epoch == 1 and s.rekey_due is False and s.to_json()["key_epoch"] == 1),
    Case("chainkey: after a removal, to those left; nothing more is due", removed_uav2,
         one(ORG, chainkey(("org", "USV1", "UAV1"))),
         check=lambda s: s.key_epoch == 1 and s.rekey_due is False),
    Case("chainkey: due until given, whatever else comes", removed_uav2, one(ORG, NOTE),
         check=lambda s: s.rekey_due and s.key_epoch == 0),
    Case("chainkey: after a removal, one to the removed", removed_uav2, one(ORG, chainkey()),
         "a chain key is sealed to every member and only to them (missing [], not members ['UAV2'])"),
    Case("chainkey: the epoch after the next", market, one(ORG, chainkey(epoch=2)),
         "chainkey epoch must be 1, not 2"),
    Case("chainkey: two epochs in one block", market, some(one(ORG, chainkey()), one(ORG, chainkey(epoch=2))),
         check=lambda s: s.key_epoch == 2),
    Case("chainkey: the same epoch twice", market, some(one(ORG, chainkey()), one(ORG, chainkey())),
         "chainkey epoch must be 2, not 1"),
    Case("chainkey: a member left out", market, one(ORG, chainkey(("org", "USV1", "UAV1"))),
         "a chain key is sealed to every member and only to them (missing ['UAV2'], not members [])"),
    Case("chainkey: from a robot", market, one(USV1, chainkey()), "only the organisation org may post chainkey"),
    Case("chainkey: epoch 0", market, one(ORG, chainkey(epoch=0)), "chainkey epoch must be a positive integer"),
    Case("chainkey: an epoch that is no integer", market, one(ORG, chainkey(epoch=True)),  # type: ignore[arg-type]
         "chainkey epoch must be a positive integer"),
    Case("chainkey: no entries", market, one(ORG, {"kind": "chainkey", "epoch": 1, "keys": {}}),
         "chainkey keys must map member names to sealed keys"),
    Case("chainkey: entries in a list", market, one(ORG, {"kind": "chainkey", "epoch": 1, "keys": [SEALED]}),
         "chainkey keys must map member names to sealed keys"),
    Case("chainkey: an entry too short", market, one(ORG, chainkey(UAV2="ab" * 79)),
         "chainkey entry 'UAV2' must be a member name and a sealed key (160 hex digits)"),
    Case("chainkey: an entry in capitals", market, one(ORG, chainkey(UAV2="AB" * 80)),
         "chainkey entry 'UAV2' must be a member name and a sealed key (160 hex digits)"),
    Case("chainkey: an entry that is no string", market, one(ORG, chainkey(UAV2=7)),
         "chainkey entry 'UAV2' must be a member name and a sealed key (160 hex digits)"),
    Case("chainkey: an entry for a malformed name", market,
         one(ORG, {"kind": "chainkey", "epoch": 1, "keys": {"a b": SEALED}}),
         "chainkey entry 'a b' must be a member name and a sealed key (160 hex digits)"),
    Case("chainkey: in the remove itself, to those left", settled,
         one(ORG, {"kind": "remove", "member": "UAV2", "chain_key": next_key(("org", "USV1", "UAV1"))}),
         check=lambda s: "UAV2" not in s.members and s.key_epoch == 1 and not s.rekey_due),
    Case("chainkey: in the remove, one to the removed", settled,
         one(ORG, {"kind": "remove", "member": "UAV2", "chain_key": next_key()}),
         "a chain key is sealed to every member and only to them (missing [], not members ['UAV2'])"),
    Case("chainkey: in the remove, an epoch skipped", settled,
         one(ORG, {"kind": "remove", "member": "UAV2", "chain_key": next_key(("org", "USV1", "UAV1"), 2)}),
         "chainkey epoch must be 1, not 2"),
    Case("chainkey: in the rekey, to the new key's holder too", settled,
         one(ORG, {"kind": "rekey", "member": "UAV2", "key": UAV3.public_key, "chain_key": next_key()}),
         check=lambda s: s.members["UAV2"].key == UAV3.public_key and s.key_epoch == 1 and not s.rekey_due),
    Case("chainkey: in the remove, malformed", settled,
         one(ORG, {"kind": "remove", "member": "UAV2", "chain_key": {"epoch": 1}}),
         "chain_key must be {epoch, keys}"),
    Case("chainkey: in the remove, no object", settled,
         one(ORG, {"kind": "remove", "member": "UAV2", "chain_key": [1]}),
         "chain_key must be {epoch, keys}"),
    Case("chainkey: in the rekey, a bad entry", settled,
         one(ORG, {"kind": "rekey", "member": "UAV2", "key": UAV3.public_key,
                   "chain_key": next_key(UAV2="00")}),
         "chainkey entry 'UAV2' must be a member name and a sealed key (160 hex digits)"),
    Case("chainkey: a remove with its chain key and another field", settled,
         one(ORG, {"kind": "remove", "member": "UAV2", "chain_key": next_key(), "x": 1}),
         "remove payload fields wrong (missing [], unexpected ['x'])"),
    Case("chainkey: a remove with another field", settled,
         one(ORG, {"kind": "remove", "member": "UAV2", "x": 1}),
         "remove payload fields wrong (missing [], unexpected ['x'])"),
    Case("chainkey: no chain_key on other kinds", market,
         one(ORG, {**NOTE, "chain_key": next_key()}),
         "note payload fields wrong (missing [], unexpected ['chain_key'])"),
    # attest
    Case("attest: what a robot may play roles with", market,
         one(ORG, {"kind": "attest", "member": "UAV1", "capabilities": ["fly", "camera"]}),
         check=lambda s: s.members["UAV1"].capabilities == ("fly", "camera")),
    Case("attest: shared with its capabilities", market,
         one(ORG, {"kind": "share", "members": [{**member(UAV3), "capabilities": ["sail"]}]}),
         check=lambda s: s.members["UAV3"].capabilities == ("sail",)),
    Case("attest: a bid within them", uav1_attested_camera_only, one(USV1, bid(USV1, "t1")),
         check=lambda s: s.bids["t1"] == {"USV1": 5000}),
    Case("attest: a bid outside them", uav1_attested_camera_only, one(UAV1, bid(UAV1, "t2")),
         "UAV1 is not attested for t2: role mapper needs fly"),
    Case("attest: nothing, and a bid", lambda: _attested(case_study(), "UAV1", []), one(UAV1, bid(UAV1, "t2")),
         "UAV1 is not attested for t2: role mapper needs camera, fly"),
    Case("attest: the least utility declared outside them", lambda: _attested_propose(),
         one(UAV1, {"kind": "declare", "max_tasks": 1, "utilities": {"t2": 1}}),
         "UAV1 is not attested for t2: role mapper needs fly"),
    Case("attest: its bids within them stay", with_bids,
         one(ORG, {"kind": "attest", "member": "USV1", "capabilities": ["sail", "waterCollector"]}),
         check=lambda s: s.bids == {"t1": {"USV1": 5000}, "t2": {"UAV1": 5000}}
         and s.problem_height == s.height),
    Case("attest: a declaration outside them", lambda: _attested_propose(),
         one(UAV1, {"kind": "declare", "max_tasks": 1, "utilities": {"t2": 5000}}),
         "UAV1 is not attested for t2: role mapper needs fly"),
    Case("attest: a declaration of nothing it may not play", lambda: _attested_propose(),
         one(UAV1, {"kind": "declare", "max_tasks": 1, "utilities": {"t2": 0}}),
         check=lambda s: s.declarations["UAV1"].utilities == {"t2": 0}),
    Case("attest: its bids outside them go", with_bids,
         one(ORG, {"kind": "attest", "member": "UAV1", "capabilities": []}),
         check=lambda s: "t2" not in s.bids and s.bids["t1"] == {"USV1": 5000}),
    Case("attest: its assigned work outside them goes back", settled,
         one(ORG, {"kind": "attest", "member": "UAV2", "capabilities": ["sail"]}),
         check=lambda s: s.assigned == {"t1": "USV1", "t2": "UAV1"} and "t3" not in s.bids),
    Case("attest: a stranger", market, one(ORG, {"kind": "attest", "member": "UAV9", "capabilities": []}),
         "UAV9 is not a robot of this chain"),
    Case("attest: a capability twice", market,
         one(ORG, {"kind": "attest", "member": "UAV1", "capabilities": ["fly", "fly"]}),
         "attest capabilities must be a list of at most 64 distinct ids"),
    Case("attest: from a robot", market, one(UAV1, {"kind": "attest", "member": "UAV1", "capabilities": ["fly"]}),
         "only the organisation org may post attest"),
    Case("attest: a bad capability in a share", market,
         one(ORG, {"kind": "share", "members": [{**member(UAV3), "capabilities": ["a b"]}]}),
         "shared member 'UAV3' capabilities must be a list of at most 64 distinct ids"),
    # evidence
    Case("evidence: a validator's double vote", validators_four,
         lambda sc: [sc.tx(USV1, {"kind": "evidence", "votes": double_vote(UAV2, sc.state.chain_id)})],
         check=lambda s: ("UAV2", 1, 0, PREVOTE) in s.evidence),
    Case("evidence: from a height not reached", validators_four,
         lambda sc: [sc.tx(USV1, {"kind": "evidence", "votes": double_vote(UAV2, sc.state.chain_id, sc.state.height + 2)})],
         "evidence from a height not reached yet"),
    Case("evidence: against a stranger", validators_four,
         lambda sc: [sc.tx(USV1, {"kind": "evidence", "votes": double_vote(actor("mallory"), sc.state.chain_id)})],
         "evidence against mallory, not a member"),
    Case("evidence: of another chain", validators_four,
         lambda sc: [sc.tx(USV1, {"kind": "evidence", "votes": double_vote(UAV2, "other-1")})],
         "evidence: evidence votes are not one validator's on this chain"),
    Case("evidence: two votes that agree", validators_four,
         lambda sc: [sc.tx(USV1, {"kind": "evidence", "votes": [sign_vote(UAV2, PREVOTE, sc.state.chain_id, 1, 0, "aa" * 32).to_json()] * 2})],
         "evidence: evidence votes do not conflict"),
]  # fmt: skip


def forge(sc: Scenario, txs: list[Tx]) -> CommittedBlock:
    """The next block as a faulty proposer makes it: ``txs`` unchecked, a consistent
    header (but for the state root: the transactions must be caught first) and every
    validator's precommit."""
    state = sc.state
    proposer = get_proposer(state.validators, state.height + 1, 0)
    empty = assemble_block(state, [], proposer, timestamp_ms=sc.clock + 10).block
    header = replace(empty.header, tx_root=compute_tx_root(txs))
    return certify(state, replace(empty, header=header, txs=tuple(txs)))


def certify(
    state: ChainState, block: Block, signers: tuple[str, ...] | None = None
) -> CommittedBlock:
    h = block.header
    votes = [
        sign_vote(actor(v), PRECOMMIT, h.chain_id, h.height, h.round, block.block_hash)
        for v in (signers if signers is not None else state.validators)
    ]
    return CommittedBlock(block, make_commit(votes))


@pytest.mark.parametrize("case", CASES, ids=str)
def test_every_rule_through_apply_block(case: Case) -> None:
    sc = case.start()
    txs = case.make(sc)
    if case.reason is None:
        sc.commit(txs)  # strict: a transaction the rules leave out fails the test
        assert case.check is not None
        assert case.check(sc.state), case.name
        return
    before, snapshot = sc.state, sc.state.to_json()
    forged = forge(sc, txs)
    checks = [validate_block] + ([] if case.reason in SIGNATURE_REASONS else [apply_block])
    for check in checks:
        with pytest.raises(InvalidBlock) as refused:
            check(before, forged.block if check is validate_block else forged)
        message = str(refused.value)  # the rule's whole message, after "transaction <id>: "
        assert message == case.reason or message.endswith(f": {case.reason}"), message
        if message != case.reason:
            assert message.split(": ")[0] in {f"transaction {t.tx_id[:12]}" for t in txs}
        assert before.to_json() == snapshot


# What only a validator checks of a block's transactions: a committed block's certificate
# vouches for them (``chain.rules.validate_block``).
SIGNATURE_REASONS = {"signature does not verify"}


def test_a_follower_takes_a_transactions_signature_on_the_certificate_and_nothing_else() -> None:
    """A transaction signed by another key, in a block a faulty proposer made (its state
    root that of the transaction's effect): every validator refuses it as a proposal; a
    follower given it with a quorum's precommits (the validators must all have been
    faulty) applies it, for the certificate is what it trusts a block's signatures by;
    with a certificate short of a quorum, or a signature swapped after the validators
    signed (a relay's), it refuses it before looking further."""
    sc = validators_four()
    good = sc.tx(USV1, NOTE)
    bad = replace(good, signature=sign_tx(UAV1, sc.state.chain_id, 1, NOTE).signature)
    made = assemble_block(sc.state, [good], FOUR[0], timestamp_ms=sc.clock + 10).block
    block = replace(made, txs=(bad,), header=replace(made.header, tx_root=compute_tx_root([bad])))
    with pytest.raises(InvalidBlock, match="signature does not verify"):
        validate_block(sc.state, block)
    assert apply_block(sc.state, certify(sc.state, block)).seqs["USV1"] == 1
    with pytest.raises(InvalidBlock, match="quorum"):
        apply_block(sc.state, certify(sc.state, block, signers=FOUR[:2]))
    swapped = certify(sc.state, made)
    swapped = replace(swapped, block=replace(made, txs=(bad,)))
    with pytest.raises(InvalidBlock, match="transaction root mismatch"):
        apply_block(sc.state, swapped)


def test_a_robot_refuses_a_certified_block_with_a_transaction_in_its_name_it_did_not_sign() -> None:
    """A sole validator (the organisation) gone rogue certifies a bid in USV1's name:
    the others take it on the certificate, USV1 (whose own are checked) refuses it."""
    sc = market()
    good = sc.tx(USV1, NOTE)
    bad = replace(good, signature=sign_tx(UAV1, sc.state.chain_id, 1, NOTE).signature)
    made = assemble_block(sc.state, [good], "org", timestamp_ms=sc.clock + 10).block
    forged = certify(
        sc.state, replace(made, txs=(bad,), header=replace(made.header, tx_root=compute_tx_root([bad])))
    )  # fmt: skip
    assert apply_block(sc.state, forged, own=("UAV1",)).seqs["USV1"] == 1
    with pytest.raises(InvalidBlock, match="signature does not verify"):
        apply_block(sc.state, forged, own=("USV1",))


def forge_applied(sc: Scenario, txs: list[Tx]) -> CommittedBlock:
    """The next block as a faulty quorum certifies it: ``txs`` applied without the checks
    that only refuse (``chain.rules._Draft.checks``), and the state root of what they did."""
    from chain.rules import ZERO_HASH, _apply_tx, _Draft

    state = sc.state
    proposer = get_proposer(state.validators, state.height + 1, 0)
    empty = assemble_block(state, [], proposer, timestamp_ms=sc.clock + 10).block
    draft = _Draft.of(state, state.height + 1)
    draft.proposer, draft.checks = proposer, False
    for tx in txs:
        _apply_tx(draft, tx)
    after = draft.freeze(ZERO_HASH, empty.header.timestamp_ms, state.head_commit, block=True)
    header = replace(empty.header, tx_root=compute_tx_root(txs), state_root=after.state_root)
    return certify(state, replace(empty, header=header, txs=tuple(txs)))


def test_a_follower_takes_the_checks_that_only_refuse_of_the_others_on_the_certificate() -> None:
    """A bundle one robot cannot take (two children of one CN task), certified by a
    faulty quorum with the state root of what it did: every validator refuses it as a
    proposal; a follower applies it (the certificate vouches for the others' bundles as
    for their signatures), with the effects every peer derives; its sender, whose own
    transactions are checked in full, refuses the block with the rule's reason."""
    sc = bundles()
    tx = sc.tx(USV1, bundle(USV1, (["t5.1", "t5.2"], 9000)))
    forged = forge_applied(sc, [tx])
    reason = "lie under different children of CN task t5"
    with pytest.raises(InvalidBlock, match=reason):
        validate_block(sc.state, forged.block)
    after = apply_block(sc.state, forged, own=("UAV1",))
    assert after.bundles["USV1"] == {("t5.1", "t5.2"): 9000}
    with pytest.raises(InvalidBlock, match=reason):
        apply_block(sc.state, forged, own=("USV1",))


def test_a_follower_takes_a_bidding_payloads_shape_on_the_certificate_and_no_others() -> None:
    """A bundle of units out of order (a fault of its shape alone), certified with the
    root of what it did: a follower takes it, its sender refuses it. A declaration whose
    capacity is ``true`` (a shape fault of a kind outside the bundles market's), made the
    same way: every peer refuses it, for only the bidding's shapes are the certificate's."""
    sc = bundles()
    forged = forge_applied(sc, [sc.tx(USV1, bundle(USV1, (["t2", "t1"], 9000)))])
    after = apply_block(sc.state, forged, own=("UAV1",))
    assert after.bundles["USV1"] == {("t2", "t1"): 9000}
    with pytest.raises(InvalidBlock, match="must be sorted"):
        apply_block(sc.state, forged, own=("USV1",))
    sc = propose()
    declare = {"kind": "declare", "max_tasks": True, "utilities": {}}
    with pytest.MonkeyPatch.context() as mp:  # a faulty quorum's rules, without shapes
        mp.setattr("chain.rules.validate_payload_shape", lambda payload: None)
        forged = forge_applied(sc, [sc.tx(USV1, declare)])
    with pytest.raises(InvalidBlock, match="declare max_tasks must be an integer"):
        apply_block(sc.state, forged, own=("UAV1",))


def test_what_a_faulty_quorum_left_in_the_state_refuses_a_later_block_and_stops_nothing() -> None:
    """A bundle of a unit that does not exist, certified with the root of what it did,
    is in a follower's state; an offer naming it, later, fails on that state (a
    ``KeyError``), with every check too: the follower refuses the block as one that
    cannot be applied, an ``InvalidBlock`` like any other (the node logs and counts it)."""
    sc = bundles()
    forged = forge_applied(sc, [sc.tx(USV1, bundle(USV1, (["t9"], 1000)))])
    sc.state = apply_block(sc.state, forged, own=("UAV1",))
    sc.clock += 10
    offer_t9 = forge(sc, [sc.tx(UAV2, offer(USV1=["t9"]))])
    with pytest.raises(InvalidBlock, match="cannot be applied: KeyError"):
        apply_block(sc.state, offer_t9, own=("UAV1",))


@pytest.mark.parametrize(
    ("bundles_field", "reason"),
    [("t1", "bundles must be a list"), ([["t1"]], "each bundle is {units"),
     ([{"units": "t1", "value_milli": 1}], "bundle units must be a list")],
)  # fmt: skip
def test_a_certified_payload_of_the_wrong_shape_is_refused_for_its_shape(
    bundles_field: object, reason: str
) -> None:
    """A payload of the wrong shape in a certified block, which the rules' effects would
    read as something else or fail on (a string for a list): the follower, having left
    its shape to the certificate, checks the block again in full and refuses it for its
    shape (never a TypeError)."""
    sc = bundles()
    payload = {"kind": "bundle", "robot": "USV1", "bundles": bundles_field}
    forged = forge(sc, [sc.tx(USV1, payload)])
    with pytest.raises(InvalidBlock, match=re.escape(reason)):
        apply_block(sc.state, forged, own=("UAV1",))


def test_a_proposal_is_of_this_version_and_a_root_counts_its_transactions() -> None:
    """Validators make and take blocks of version 3 only (a proposer of version 2
    blocks would leave their signatures to every follower again); and the root of a
    block's transactions differs when the last is repeated (a Merkle tree pairs an odd
    level's last with itself)."""
    sc = market()
    txs = [sc.tx(USV1, NOTE), sc.tx(UAV1, NOTE), sc.tx(UAV2, NOTE)]
    made = assemble_block(sc.state, txs, "org", timestamp_ms=sc.clock + 10).block
    old = replace(made, header=replace(made.header, version=2, tx_root=compute_tx_root(txs, 2)))
    with pytest.raises(InvalidBlock, match="wrong version"):
        validate_block(sc.state, old)
    assert apply_block(sc.state, certify(sc.state, old)).seqs["UAV2"] == 1
    assert compute_tx_root([*txs, txs[-1]]) != compute_tx_root(txs)
    assert merkle_root([t.tx_id for t in [*txs, txs[-1]]]) == merkle_root([t.tx_id for t in txs])


def test_a_follower_checks_every_signature_of_a_version_2_block() -> None:
    """Blocks stored before version 3 held only the transactions' ids in their root: the
    certificate does not vouch for their signatures, so a follower checks each."""
    sc = validators_four()
    good = sc.tx(USV1, NOTE)
    bad = replace(good, signature=sign_tx(UAV1, sc.state.chain_id, 1, NOTE).signature)
    made = assemble_block(sc.state, [good], FOUR[0], timestamp_ms=sc.clock + 10).block
    header = replace(made.header, version=2, tx_root=compute_tx_root([good], 2))
    assert header.tx_root == compute_tx_root([bad], 2) != made.header.tx_root
    after = apply_block(sc.state, certify(sc.state, replace(made, header=header)))
    assert after.seqs["USV1"] == 1
    with pytest.raises(InvalidBlock, match="signature does not verify"):
        apply_block(sc.state, certify(sc.state, replace(made, header=header, txs=(bad,))))


def test_the_rows_name_every_payload_kind() -> None:
    """A kind added without its rows here fails this."""
    from chain.payloads import KINDS

    named = {c.name.split(":")[0] for c in CASES}
    assert named >= KINDS, sorted(KINDS - named)


# --- block fields -------------------------------------------------------------------


def _block(sc: Scenario, **header: Any) -> Block:
    state = sc.state
    proposer = get_proposer(state.validators, state.height + 1, 0)
    made = assemble_block(state, [sc.tx(USV1, NOTE)], proposer, timestamp_ms=sc.clock + 10)
    return replace(made.block, header=replace(made.block.header, **header))


BlockEdit = Callable[[Scenario, Block], Block]


def _header(**fields: Any) -> BlockEdit:
    return lambda sc, b: replace(b, header=replace(b.header, **fields))


BLOCK_CASES: list[tuple[str, BlockEdit, str]] = [  # {h}: the head's height
    ("version", _header(version=1), "wrong version or chain id"),
    ("chain id", _header(chain_id="other-1"), "wrong version or chain id"),
    ("height skips one", lambda sc, b: replace(b, header=replace(b.header, height=sc.state.height + 2)),
     "height {h2} does not follow {h}"),
    ("height repeats the head", lambda sc, b: replace(b, header=replace(b.header, height=sc.state.height)),
     "height {h} does not follow {h}"),
    ("parent", _header(parent="ab" * 32), "parent hash does not match the head"),
    ("timestamp equal to the parent's", lambda sc, b: replace(b, header=replace(b.header, timestamp_ms=sc.state.head_timestamp_ms)),
     "timestamp not after the parent's"),
    ("proposer", _header(proposer="USV1"), "USV1 is not the proposer at height {h1}"),
    ("validators hash", _header(validators_hash="00" * 32), "validators hash mismatch"),
    ("transaction root", _header(tx_root="00" * 32), "transaction root mismatch"),
    ("state root", _header(state_root="00" * 32), "state root mismatch: this peer derives a different state"),
    ("parent certificate missing", lambda sc, b: replace(b, last_commit=None),
     "the block does not carry its parent's certificate"),
    ("parent certificate for another block",
     lambda sc, b: replace(b, last_commit=replace(b.last_commit, block_hash="ab" * 32)),
     "the block does not carry its parent's certificate"),
    ("parent certificate hash", _header(parent_commit="00" * 32),
     "parent commit does not match the certificate the block carries"),
]  # fmt: skip


def test_the_honest_block_applies() -> None:
    """The counterpart of every row below: the same block, unaltered, is accepted."""
    sc = market()
    block = _block(sc)
    after = apply_block(sc.state, certify(sc.state, block))
    assert after.height == sc.state.height + 1 and after.seqs["USV1"] == 1


@pytest.mark.parametrize(("field", "edit", "reason"), BLOCK_CASES, ids=[c[0] for c in BLOCK_CASES])
def test_every_block_field_through_apply_block(field: str, edit: BlockEdit, reason: str) -> None:
    """Through ``apply_block`` (a committed block) and ``validate_block`` (a proposal, as
    a validator checks it before voting): the same reason."""
    sc = market()
    before, snapshot = sc.state, sc.state.to_json()
    block = edit(sc, _block(sc))
    h = before.height
    expected = reason.format(h=h, h1=h + 1, h2=h + 2)
    with pytest.raises(InvalidBlock) as refused:
        apply_block(before, certify(before, block))
    assert str(refused.value) == expected
    with pytest.raises(InvalidBlock) as proposed:
        validate_block(before, block)
    assert str(proposed.value) == expected
    assert before.to_json() == snapshot


def test_a_genesis_block_cannot_follow_the_head() -> None:
    sc = market()
    with pytest.raises(InvalidBlock, match=r"^a genesis block can only start a chain$"):
        apply_block(sc.state, sc.genesis)
    with pytest.raises(InvalidBlock, match=r"^a genesis block can only start a chain$"):
        validate_block(sc.state, sc.genesis.block)


def test_an_assembled_block_and_the_state_after_it() -> None:
    """The proposer's block: its transactions under their Merkle root, a timestamp just
    after the parent's when the clock says earlier, and the state it leads to (the block
    as head, the parent's certificate until its own is known)."""
    sc = market()
    state = sc.state
    txs = [sc.tx(USV1, NOTE), sc.tx(UAV1, NOTE)]
    made = assemble_block(state, txs, "org", timestamp_ms=0)
    header = made.block.header
    signed = [sha256_hex(encode(t.to_json())) for t in txs]  # signatures in (version 3)
    assert header.version == 3
    counted = sha256_hex(b"2:" + merkle_root(signed).encode())
    assert header.tx_root == counted != merkle_root([t.tx_id for t in txs])
    assert header.timestamp_ms == state.head_timestamp_ms + 1
    assert made.state.head_hash == made.block.block_hash
    assert made.state.head_timestamp_ms == header.timestamp_ms
    assert made.state.head_commit == state.head_commit
    checked = validate_block(state, made.block)
    assert checked.head_commit == state.head_commit and checked.state_root == header.state_root
    assert assemble_block(state, [], "org", timestamp_ms=state.head_timestamp_ms + 50).block.header.timestamp_ms == (
        state.head_timestamp_ms + 50)  # fmt: skip


def test_an_assembled_block_stops_at_the_limits_and_the_rest_waits() -> None:
    sc = market()
    state = sc.state
    many = [sign_tx(USV1, state.chain_id, i + 1, NOTE) for i in range(MAX_TXS_PER_BLOCK + 5)]
    made = assemble_block(state, many, "org", timestamp_ms=0)
    assert made.block.txs == tuple(many[:MAX_TXS_PER_BLOCK]) and made.rejected == ()
    # by bytes: notes as large as they may be, the last one sized to fill the block exactly
    big = {"kind": "note", "data": "x" * (MAX_NOTE_BYTES - 2)}
    size = len(encode(sign_tx(USV1, state.chain_id, 999, big).to_json()))
    n = BLOCK_TX_BYTES // size
    txs = [sign_tx(USV1, state.chain_id, i + 1, big) for i in range(n)]
    room = BLOCK_TX_BYTES - sum(len(encode(t.to_json())) for t in txs)
    filler = None
    for k in range(room + 1):
        candidate = sign_tx(USV1, state.chain_id, n + 1, {"kind": "note", "data": "y" * k})
        if len(encode(candidate.to_json())) == room:
            filler = candidate
            break
    assert filler is not None
    extra = sign_tx(USV1, state.chain_id, n + 2, {"kind": "note", "data": 1})
    made = assemble_block(state, [*txs, filler, extra], "org", timestamp_ms=0)
    assert made.block.txs == (*txs, filler)  # exactly full; the next waits
    assert sum(len(encode(t.to_json())) for t in made.block.txs) == BLOCK_TX_BYTES


def test_transactions_per_block_up_to_the_limit() -> None:
    sc = market()
    chain_id = sc.state.chain_id
    txs = [sign_tx(USV1, chain_id, i + 1, NOTE) for i in range(MAX_TXS_PER_BLOCK + 1)]
    before = sc.state
    with pytest.raises(InvalidBlock, match=r"^too many transactions$"):
        apply_block(before, forge(sc, txs))
    full = sc.commit(txs[:MAX_TXS_PER_BLOCK])
    assert len(full.block.txs) == MAX_TXS_PER_BLOCK
    assert sc.state.seqs["USV1"] == MAX_TXS_PER_BLOCK


# --- certificates: who signs, how many ------------------------------------------------


def test_a_quorum_of_four_is_three_precommits() -> None:
    sc = validators_four()
    block = _block(sc)
    after = apply_block(sc.state, certify(sc.state, block, ("org", "USV1", "UAV1")))
    assert after.height == sc.state.height + 1
    with pytest.raises(InvalidBlock, match=r"^2 votes, quorum is 3$"):
        apply_block(sc.state, certify(sc.state, block, ("org", "USV1")))
    with pytest.raises(InvalidBlock, match=r"^UAV3 is not a validator$"):
        apply_block(sc.state, certify(sc.state, block, ("org", "USV1", "UAV3")))


def test_a_certificate_for_another_block_or_an_earlier_round() -> None:
    sc = market()
    block = _block(sc)
    other = _block(sc, timestamp_ms=sc.clock + 99)
    wrong = CommittedBlock(block, certify(sc.state, other).commit)
    with pytest.raises(InvalidBlock, match=r"^commit certificate is for another block$"):
        apply_block(sc.state, wrong)
    later = replace(block, header=replace(block.header, round=1))
    h = later.header
    early = make_commit([sign_vote(ORG, PRECOMMIT, h.chain_id, h.height, 0, later.block_hash)])
    with pytest.raises(InvalidBlock, match=r"^commit round comes before the block's$"):
        apply_block(sc.state, CommittedBlock(later, early))
    forged = replace(certify(sc.state, block).commit, signatures={"org": "11" * 64})
    with pytest.raises(InvalidBlock, match=r"^bad vote signature from org$"):
        apply_block(sc.state, CommittedBlock(block, forged))
    # A signer set of an earlier height may name a validator removed since (a peer
    # checking a fork): refused, not a KeyError.
    gone = replace(certify(sc.state, block).commit, signatures={"R_gone": "11" * 64})
    h = block.header
    with pytest.raises(InvalidBlock, match=r"^R_gone is no longer a member$"):
        validate_commit(sc.state.members, ("org", "R_gone"), h.chain_id, h.height,
                        block.block_hash, gone)  # fmt: skip


# --- the genesis ----------------------------------------------------------------------

GENESIS_CASES: list[tuple[str, dict[str, Any], str]] = [
    ("a member twice", {"members": (Member("USV1", USV1.public_key, KIND_ROBOT),) * 2},
     "a genesis names a member twice"),
    ("a validator twice", {"validators": ("org", "org")}, "a genesis names a validator twice"),
    ("a validator not a member", {"validators": ("org", "USV1")}, "validator USV1 is not a member of the chain"),
    ("a member without a robot's kind", {"members": (Member("USV1", USV1.public_key, "organisation"),)},
     "genesis member USV1 must be a robot with a key"),
]  # fmt: skip


@pytest.mark.parametrize(
    ("what", "fields", "reason"), GENESIS_CASES, ids=[c[0] for c in GENESIS_CASES]
)
def test_genesis_rules(what: str, fields: dict[str, Any], reason: str) -> None:
    with pytest.raises(InvalidTransaction) as refused:
        make_genesis(ORG, "g", created_ms=1, nonce="00", **fields)
    assert str(refused.value) == reason


def test_the_genesis_creator_is_an_organisation() -> None:
    good = make_genesis(ORG, "g", created_ms=1, nonce="00", validators=("org", "USV1"),
                        members=(Member("USV1", USV1.public_key, KIND_ROBOT),))  # fmt: skip
    assert genesis_state(good).validators == ("org", "USV1")
    info = good.block.genesis
    assert info is not None
    robot_made = replace(info, creator=replace(info.creator, kind=KIND_ROBOT))
    from chain.rules import validate_genesis_info

    with pytest.raises(InvalidTransaction, match=r"^the creator of a chain is an organisation$"):
        validate_genesis_info(robot_made)


# --- payload shapes at their bounds -----------------------------------------------------
# Checked by ``validate_payload_shape`` (the first thing ``apply_tx`` does with a payload,
# so each is reached through ``apply_block`` as the envelope rows above show), here
# directly, because some bounds are larger than a block.


def _many(n: int, value: Any) -> dict[str, Any]:
    return {f"t{i}": value for i in range(n)}


_KEY = USV1.public_key
SHAPES: list[tuple[str, dict[str, Any], str | None]] = [
    ("bid: the largest value", bid(USV1, "t1", 2**53 - 1), None),
    ("bid: a boolean value", {**bid(USV1, "t1"), "value_milli": True}, "bid value_milli must be a positive integer"),
    ("bid: a string value", {**bid(USV1, "t1"), "value_milli": "5"}, "bid value_milli must be a positive integer"),
    ("bid: a malformed robot", {**bid(USV1, "t1"), "robot": "a b"}, "task or robot malformed"),
    ("bid: a malformed task", {**bid(USV1, "t1"), "task": "a b"}, "task or robot malformed"),
    # A name or id is matched whole: a final newline is not let through as the end.
    ("bid: a robot with a final newline", {**bid(USV1, "t1"), "robot": "USV1\n"}, "task or robot malformed"),
    ("bid: a task with a final newline", {**bid(USV1, "t1"), "task": "t1\n"}, "task or robot malformed"),
    ("role: a name with a final newline", {"kind": "role", "name": "scan\n", "capabilities": ["fly"]},
     "role name 'scan\\n' is not a valid id"),
    ("withdraw: a malformed robot", {"kind": "withdraw", "task": "t1", "robot": "a b"}, "task or robot malformed"),
    ("share: a member without its kind", {"kind": "share", "members": [{"name": "X", "key": _KEY}]},
     "each shared member is {name, key, kind[, capabilities]}"),
    ("share: a member that is not an object", {"kind": "share", "members": ["X"]},
     "each shared member is {name, key, kind[, capabilities]}"),
    ("attest: the most capabilities", {"kind": "attest", "member": "X", "capabilities": [f"c{i}" for i in range(64)]}, None),
    ("attest: one capability too many", {"kind": "attest", "member": "X", "capabilities": [f"c{i}" for i in range(65)]},
     "attest capabilities must be a list of at most 64 distinct ids"),
    ("attest: capabilities not a list", {"kind": "attest", "member": "X", "capabilities": "fly"},
     "attest capabilities must be a list of at most 64 distinct ids"),
    ("attest: nothing at all", {"kind": "attest", "member": "X", "capabilities": []}, None),
    ("role: a bad name", {"kind": "role", "name": "a b", "capabilities": ["fly"]}, "role name 'a b' is not a valid id"),
    ("declare: the largest capacity", {"kind": "declare", "max_tasks": 10_000, "utilities": {}}, None),
    ("declare: one more", {"kind": "declare", "max_tasks": 10_001, "utilities": {}},
     "declare max_tasks must be an integer from 0 to 10000"),
    ("declare: utilities as a list", {"kind": "declare", "max_tasks": 1, "utilities": []},
     "declare utilities must be an object {leaf: value_milli}"),
    ("declare: as many utilities as allowed", {"kind": "declare", "max_tasks": 1, "utilities": _many(20_000, 1)}, None),
    ("declare: one utility more", {"kind": "declare", "max_tasks": 1, "utilities": _many(20_001, 1)},
     "declare utilities must be an object {leaf: value_milli}"),
    ("declare: a utility that is no integer", {"kind": "declare", "max_tasks": 1, "utilities": {"t1": "x"}},
     "declared utility for 't1' malformed"),
    ("declare: a malformed leaf", {"kind": "declare", "max_tasks": 1, "utilities": {"a b": 1}},
     "declared utility for 'a b' malformed"),
    ("propose: assignments as a list", {"kind": "propose", "assignments": []},
     "propose assignments must be an object {leaf: robot}"),
    ("propose: as many leaves as allowed", {"kind": "propose", "assignments": _many(20_000, "R")}, None),
    ("propose: one leaf more", {"kind": "propose", "assignments": _many(20_001, "R")},
     "propose assignments must be an object {leaf: robot}"),
    ("propose: a malformed robot", {"kind": "propose", "assignments": {"t1": "a b"}},
     "proposed assignment 't1' -> 'a b' malformed"),
    ("propose: a malformed leaf", {"kind": "propose", "assignments": {"a b": "R"}},
     "proposed assignment 'a b' -> 'R' malformed"),
    ("agree: on the genesis", {"kind": "agree", "basis": 0}, None),
    ("note: data that cannot be signed", {"kind": "note", "data": 1.5},
     "note data: floats are not allowed in signed data; use integer milli-units"),
    ("validators: as many as allowed", {"kind": "validators", "validators": [f"V{i}" for i in range(100)]}, None),
    ("validators: one more", {"kind": "validators", "validators": [f"V{i}" for i in range(101)]},
     "at most 100 validators"),
    ("validators: none", {"kind": "validators", "validators": []},
     "validators must be a non-empty list of member names"),
    ("liveness: alive that is no boolean", {"kind": "liveness", "robot": "USV1", "alive": "yes"},
     "liveness is {robot: name, alive: true|false}"),
    ("liveness: a malformed robot", {"kind": "liveness", "robot": "a b", "alive": True},
     "liveness is {robot: name, alive: true|false}"),
    ("evidence: not two votes", {"kind": "evidence", "votes": {}}, "evidence: evidence is a list of two votes"),
]  # fmt: skip


@pytest.mark.parametrize(("what", "payload", "reason"), SHAPES, ids=[c[0] for c in SHAPES])
def test_payload_shapes_at_their_bounds(
    what: str, payload: dict[str, Any], reason: str | None
) -> None:
    if reason is None:
        validate_payload_shape(payload)
        return
    with pytest.raises(InvalidTransaction) as refused:
        validate_payload_shape(payload)
    assert str(refused.value) == reason


@pytest.mark.parametrize("fault", ["transactions", "parent certificate", "height"])
def test_a_genesis_block_is_height_0_with_a_genesis_and_nothing_else(fault: str) -> None:
    sc = market()
    genesis = sc.genesis
    block = genesis.block
    if fault == "transactions":
        block = replace(block, txs=(sc.tx(USV1, NOTE),))
    elif fault == "parent certificate":
        block = replace(block, last_commit=genesis.commit)
    else:
        block = replace(block, header=replace(block.header, height=1))
    with pytest.raises(InvalidBlock) as refused:
        genesis_state(CommittedBlock(block, genesis.commit))
    assert str(refused.value) == "a genesis block has height 0, a genesis and no transactions"


def test_a_task_records_its_leaves_and_marks_the_problem_changed() -> None:
    sc = market()
    state = sc.state
    assert state.leaves["t1"].name == "collectWater" and state.leaves["t1"].role == "collector"
    assert state.problem_height == state.height == state.last_change
    sc.commit([sc.tx(USV1, bid(USV1, "t1"))])  # a bid changes the allocation, not the problem
    assert sc.state.last_change == sc.state.height and sc.state.problem_height == state.height
    sc.commit([sc.tx(ORG, T4)])
    assert sc.state.problem_height == sc.state.height


def test_a_genesis_is_checked_against_its_chain_and_its_own_rules() -> None:
    from chain.rules import compute_genesis_header, seal, validate_genesis

    sc = market()
    with pytest.raises(InvalidBlock) as refused:
        validate_genesis(sc.genesis, "other-1")
    assert str(refused.value) == "genesis does not match the chain id"
    info = sc.genesis.block.genesis
    assert info is not None
    twice = replace(info, validators=("org", "org"))
    forged = seal(ORG, Block(compute_genesis_header(twice), (), twice))
    with pytest.raises(InvalidBlock) as refused:
        genesis_state(forged)
    assert str(refused.value) == "a genesis names a validator twice"


def test_a_genesis_header_certificate_and_kind() -> None:
    from chain.rules import seal, validate_commit

    sc = market()
    genesis = sc.genesis
    with pytest.raises(InvalidBlock) as refused:
        genesis_state(sc.blocks[-1])
    assert str(refused.value) == "not a genesis block"
    moved = replace(genesis.block, header=replace(genesis.block.header, timestamp_ms=7))
    with pytest.raises(InvalidBlock) as refused:
        genesis_state(seal(ORG, moved))
    assert str(refused.value) == "genesis header does not match its genesis"
    with pytest.raises(InvalidBlock) as refused:
        genesis_state(seal(ORG, genesis.block, 1))
    assert str(refused.value) == "a genesis block is signed in round 0"
    # a block decided in a late round is as final as one decided at once
    block = _block(sc)
    late = sign_vote(ORG, PRECOMMIT, block.header.chain_id, block.height, 200, block.block_hash)
    state = sc.state
    validate_commit(state.members, state.validators, state.chain_id, block.height,
                    block.block_hash, make_commit([late]))  # fmt: skip


def test_a_genesis_names_a_known_strategy_and_carries_nothing_else() -> None:
    with pytest.raises(InvalidTransaction) as refused:
        make_genesis(ORG, "g", created_ms=1, nonce="00", strategy="lottery")
    assert str(refused.value) == "strategy must be one of ['propose', 'market', 'bundles']"
    genesis = make_genesis(ORG, "g", created_ms=1, nonce="00")
    assert genesis.block.txs == () and genesis.block.genesis is not None
    assert genesis.block.genesis.members == () and genesis.block.genesis.validators == ("org",)
    assert genesis_state(genesis).strategy == "propose"


def test_apply_tx_refuses_a_stranger_with_its_own_reason() -> None:
    """``apply_block`` refuses a stranger before its signature is checked; ``apply_tx`` (the
    projection of pending work) has its own check."""
    from chain.rules import apply_tx

    sc = market()
    stranger = sign_tx(actor("mallory"), sc.state.chain_id, 1, NOTE)
    with pytest.raises(InvalidTransaction) as refused:
        apply_tx(sc.state, stranger, sc.state.height + 1)
    assert str(refused.value) == "mallory is not a member of the chain"


def test_the_state_counts_every_transaction_applied() -> None:
    sc = market()
    before = sc.state.tx_count
    sc.commit([sc.tx(USV1, NOTE), sc.tx(UAV1, NOTE), sc.tx(USV1, NOTE)])
    assert sc.state.tx_count == before + 3
    sc.commit([sc.tx(UAV2, NOTE)])
    assert sc.state.tx_count == before + 4


def test_a_kind_that_is_a_list_or_an_object_is_an_unknown_kind() -> None:
    # (it was looked up in a set: TypeError, a traceback per message and no rejection)
    for kind in ([], {}, ["bid"]):
        with pytest.raises(InvalidTransaction, match=r"^unknown payload kind"):
            validate_payload_shape({"kind": kind})


def _assembled(sc: Scenario, *txs: Tx) -> Any:
    return assemble_block(sc.state, list(txs), "org", timestamp_ms=sc.clock + 10)


def test_an_allocation_worth_more_than_the_chain_holds_is_left_out_and_blocks_still_come() -> None:
    """Each utility or bid may be 2^53-1 thousandths; an allocation's worth is their sum,
    and a state holding one worth more cannot be encoded: every block the proposer made
    failed (one robot stopped the chain). The proposer now leaves out each transaction
    after which the standing allocation is worth more; the rules every peer checks are
    as they were (only the block's state must encode), so a block whose allocation comes
    back within bounds before its end is the same block to this version and the last."""
    top = 2**53 - 1
    sc = case_study(strategy="propose")
    sc.commit(
        [sc.tx(UAV1, {"kind": "declare", "max_tasks": 10, "utilities": {"t2": top, "t3": top}})]
    )
    proposal = sc.tx(UAV1, {"kind": "propose", "assignments": {"t2": "UAV1", "t3": "UAV1"}})
    note = sc.tx(USV1, NOTE)
    made = _assembled(sc, proposal, note)
    assert made.block.txs == (note,)  # the rest of the block is made as before
    assert [r for _, r in made.rejected] == [
        f"the allocation after it is worth {2 * top} thousandths (past 2^53-1)"
    ]
    assert made.state.best is None
    apply_block(sc.state, certify(sc.state, made.block))  # and every peer takes it

    sc = case_study(strategy="bundles")
    sc.commit([sc.tx(USV1, {"kind": "bundle", "robot": "USV1", "bundles": [{"units": ["t1"], "value_milli": top}]}),
               sc.tx(UAV1, {"kind": "bundle", "robot": "UAV1", "bundles": [{"units": ["t2"], "value_milli": 1000}]})])  # fmt: skip
    offer = sc.tx(ORG, {"kind": "offer", "bids": {"USV1": ["t1"], "UAV1": ["t2"]}})
    made = _assembled(sc, offer)
    assert made.block.txs == () and len(made.rejected) == 1

    # One robot bids its bundle of the standing offer again at the most it may, then lower
    # in the same block: the offer passes the bound between the two and comes back.
    sc = case_study(strategy="bundles")
    sc.commit([sc.tx(USV1, {"kind": "bundle", "robot": "USV1", "bundles": [{"units": ["t1"], "value_milli": 2000}]}),
               sc.tx(UAV1, {"kind": "bundle", "robot": "UAV1", "bundles": [{"units": ["t2"], "value_milli": 1000}]})])  # fmt: skip
    sc.commit([sc.tx(ORG, {"kind": "offer", "bids": {"USV1": ["t1"], "UAV1": ["t2"]}})])
    up = sc.tx(
        USV1,
        {"kind": "bundle", "robot": "USV1", "bundles": [{"units": ["t1"], "value_milli": top}]},
    )
    down = sc.tx(
        USV1,
        {"kind": "bundle", "robot": "USV1", "bundles": [{"units": ["t1"], "value_milli": 2500}]},
    )
    made = _assembled(sc, up, down)
    assert made.block.txs == (up, down) and made.rejected == ()
    assert made.state.best is not None and made.state.best.value_milli == 3500
    # Alone, the first is left out, and the offer stands as it was.
    made = _assembled(sc, up)
    assert made.block.txs == () and sc.state.best.value_milli == made.state.best.value_milli == 3000


def test_a_block_whose_state_cannot_be_encoded_for_another_cause_goes_without_them(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Should a rule ever let in what the state cannot hold, for a cause the proposer does
    not know, its block leaves every candidate out (refused, each with the reason) rather
    than fail to be made; a peer given such a block refuses it as invalid."""
    sc = market()
    note = sc.tx(USV1, NOTE)
    real = ChainState.state_root
    base = sc.state.tx_count

    def poisoned(state: ChainState) -> str:
        if state.tx_count > base:
            raise EncodingError("integer 9007199254740992 outside ±2^53-1")
        return real.fget(state)  # type: ignore[attr-defined,no-any-return]

    monkeypatch.setattr(ChainState, "state_root", property(poisoned))
    made = _assembled(sc, note)
    assert made.block.txs == ()
    assert [r for _, r in made.rejected] == [
        "the state after them cannot be encoded: integer 9007199254740992 outside ±2^53-1"
    ]
    honest = replace(
        made.block, txs=(note,), header=replace(made.block.header, tx_root=compute_tx_root([note]))
    )
    with pytest.raises(InvalidBlock, match="the state after it cannot be encoded"):
        validate_block(sc.state, honest)


def test_a_solver_never_proposes_an_allocation_worth_more_than_a_block_may_hold() -> None:
    # One robot's utility of 2^53-1 and an honest one's: the greedy answer holds both.
    from alloc.greedy import solve_greedy
    from alloc.optimum import solve_optimum
    from alloc.problem import Problem

    sc = case_study(strategy="propose")
    sc.commit([sc.tx(UAV1, {"kind": "declare", "max_tasks": 10, "utilities": {"t2": 2**53 - 1}}),
               sc.tx(USV1, {"kind": "declare", "max_tasks": 10, "utilities": {"t1": 5000}})])  # fmt: skip
    problem = Problem.from_state(sc.state)
    greedy = solve_greedy(problem)
    assert greedy == {"t1": "USV1", "t2": "UAV1"}
    with pytest.raises(InvalidTransaction, match=r"\(past 2\^53-1\)$"):
        problem.value(greedy)
    assert solve_optimum(problem).value_milli <= 2**53 - 1  # (no exception from the solver)
