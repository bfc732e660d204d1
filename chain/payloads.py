"""Shapes of transaction payloads, by kind.

A payload is a JSON object with a ``kind``. ``validate_payload_shape`` checks the fields
of its kind and nothing else (no state): the stateful rules (who may send it, what it
refers to) are in ``chain.rules``. Amounts are integers in thousandths (``*_milli``).

    kind      sender        fields
    share     organisation  members: [{name, key, kind: "robot", capabilities?: [id]}]
    region    organisation  name, position_milli: [x, y]
    role      organisation  name, capabilities: [str]
    task      organisation  task: a task tree (AT, DS, CN, CM)
    bid       robot         task (a unit: leaf or DS id), value_milli, robot (= sender)  [market]
    withdraw  robot         task, robot (= sender)                                     [market]
    declare   robot         max_tasks, utilities: {leaf: value_milli}                  [propose]
    propose   any member    assignments: {leaf: robot}, a whole allocation             [propose]
    bundle    robot         bundles: [{units: [unit ids, sorted], value_milli}], robot  [bundles]
                            (= sender): bundles it can take whole, each with its value to
                            it; a bundle bid again takes the new value, null withdraws it
    offer     any member    bids: {robot: [unit ids]}, one bundle of each robot named: a  [bundles]
                            whole allocation, worth the sum of the bundles' values;
                            bundle?: {units, value_milli}, a robot's own bundle bid with it
    quote     robot         basis: a market height, units: {unit id: milli}, robots:      [bundles]
                            {robot: milli}: its prices for the market as it was at that
                            height (advice: no rule reads them); search?: the node of the
                            search for a whole allocation they price (``_search``)
    agree     robot         basis: the height of the last change the robot has seen;
                            search?: the height of the quote of a search node it has
                            nothing to add to (a pass: the search goes on, no final)
    done      robot         task (a leaf), robot (= sender)
    note      any member    data: any JSON (kept, not interpreted)
    validators organisation validators: [member names], the set from two blocks on
    evidence  any member    votes: [vote, vote], one validator's two votes for one slot
    liveness  validator     robot, alive: lost sight of a robot (false) or seen it again
    failed    robot         task (a leaf it holds), robot (= sender): it cannot do it
    remove    organisation  member: a robot (not a validator) taken off the chain; chain_key?
    rekey     organisation  member, key: the robot's new public key (the old one signs no more);
                            chain_key?: {epoch, keys}, the next chain key in the same step
    attest    organisation  member, capabilities: [id], what the robot may play roles with
    chainkey  organisation  epoch, keys: {member: the new chain key sealed to it} (chain.privacy)
"""

from __future__ import annotations

import functools
import itertools
import re
from typing import Any

from chain.crypto import is_public_key
from chain.encoding import JsonValue, encode
from chain.exceptions import EncodingError, InvalidTransaction
from chain.model import KIND_ROBOT, TaskNode, is_count, is_id, is_int, is_name
from chain.votes import Evidence

ORG_KINDS = frozenset(
    {"share", "region", "role", "task", "cancel", "validators", "remove", "rekey", "attest",
     "chainkey"}
)  # fmt: skip
ROBOT_KINDS = frozenset(
    {"bid", "withdraw", "declare", "agree", "done", "failed", "bundle", "progress"}
)
VALIDATOR_KINDS = frozenset({"liveness"})
ROBOT_OR_VALIDATOR_KINDS = frozenset({"quote"})  # (the proposer quotes in its block)
ANY_KINDS = frozenset({"note", "propose", "evidence", "offer", "pause"})  # (pause: its rule
# lets the organisation or the robot itself post it)
STRATEGY_KINDS = {
    "market": frozenset({"bid", "withdraw"}),
    "propose": frozenset({"declare", "propose"}),
    "bundles": frozenset({"bundle", "offer", "quote"}),
}
MAX_BUNDLES_PER_TX = 64
MAX_BUNDLE_UNITS = 1000
MAX_LEAVES_PER_MESSAGE = 20_000
KINDS = ORG_KINDS | ROBOT_KINDS | ANY_KINDS | VALIDATOR_KINDS | ROBOT_OR_VALIDATOR_KINDS
TASK_TYPES = ("AT", "DS", "CN", "CM")
MAX_TASK_NODES = 2000
MAX_TASK_DEPTH = 16
MAX_NOTE_BYTES = 16_384
MAX_VALIDATORS = 100

_FIELDS: dict[str, set[str]] = {
    "share": {"members"},
    "region": {"name", "position_milli"},
    "role": {"name", "capabilities"},
    "task": {"task"},
    "cancel": {"task"},
    "pause": {"robot", "paused"},
    "bid": {"task", "value_milli", "robot"},
    "withdraw": {"task", "robot"},
    "declare": {"max_tasks", "utilities"},
    "propose": {"assignments"},
    "bundle": {"robot", "bundles"},
    "offer": {"bids"},
    "quote": {"basis", "units", "robots"},
    "agree": {"basis"},
    "done": {"task", "robot"},
    "progress": {"task", "robot", "percent"},
    "note": {"data"},
    "validators": {"validators"},
    "evidence": {"votes"},
    "liveness": {"robot", "alive"},
    "failed": {"task", "robot"},
    "remove": {"member"},
    "rekey": {"member", "key"},
    "attest": {"member", "capabilities"},
    "chainkey": {"epoch", "keys"},
}
_OPTIONAL: dict[str, set[str]] = {
    "remove": {"chain_key"},
    "rekey": {"chain_key"},
    "offer": {"bundle"},
    "quote": {"search"},
    "agree": {"search"},
}
SEARCH_OPS = frozenset({"on", "off", "has", "not"})
MAX_SEARCH_DEPTH = 64
MAX_CAPABILITIES = 64
SEALED_KEY_HEX = 160  # a 32-byte chain key in a sealed box (48 bytes more), as hex
_SEALED_KEY = re.compile(rf"[0-9a-f]{{{SEALED_KEY_HEX}}}\Z")


def validate_payload_shape(payload: dict[str, Any]) -> None:
    """Raise ``InvalidTransaction`` unless the payload has the fields of its kind."""
    kind = payload.get("kind")
    if not isinstance(kind, str) or kind not in KINDS:  # (a list or an object is no kind)
        raise InvalidTransaction(f"unknown payload kind {kind!r}; known: {sorted(KINDS)}")
    want = _FIELDS[str(kind)] | {"kind"}
    if not want <= set(payload) <= want | _OPTIONAL.get(str(kind), set()):
        extra = set(payload) - want - _OPTIONAL.get(str(kind), set())
        missing = want - set(payload)
        raise InvalidTransaction(
            f"{kind} payload fields wrong (missing {sorted(missing)}, unexpected {sorted(extra)})"
        )
    check = _CHECKS[str(kind)]
    check(payload)


def _share(p: dict[str, Any]) -> None:
    members = p["members"]
    if not isinstance(members, list) or not members:
        raise InvalidTransaction("share needs a non-empty list of members")
    names = set()
    for m in members:
        if not isinstance(m, dict) or set(m) - {"capabilities"} != {"name", "key", "kind"}:
            raise InvalidTransaction("each shared member is {name, key, kind[, capabilities]}")
        if not is_name(m["name"]) or not is_public_key(m["key"]) or m["kind"] != KIND_ROBOT:
            raise InvalidTransaction(f"shared member {m.get('name')!r} malformed")
        if "capabilities" in m:
            _capabilities(m["capabilities"], f"shared member {m['name']!r} capabilities")
        names.add(m["name"])
    if len(names) != len(members):
        raise InvalidTransaction("share lists a member twice")


def _region(p: dict[str, Any]) -> None:
    pos = p["position_milli"]
    if not is_id(p["name"]):
        raise InvalidTransaction(f"region name {p['name']!r} is not a valid id")
    if not isinstance(pos, list) or len(pos) != 2 or not all(is_int(c) for c in pos):
        raise InvalidTransaction("region position_milli must be [x, y] integers")


def _role(p: dict[str, Any]) -> None:
    caps = p["capabilities"]
    if not is_id(p["name"]):
        raise InvalidTransaction(f"role name {p['name']!r} is not a valid id")
    if not isinstance(caps, list) or not caps or not all(is_id(c) for c in caps):
        raise InvalidTransaction("role capabilities must be a non-empty list of ids")
    if len(set(caps)) != len(caps):
        raise InvalidTransaction("role lists a capability twice")


def _task(p: dict[str, Any]) -> None:
    parse_task(p["task"])


def _bid(p: dict[str, Any]) -> None:
    _task_robot(p)
    value = p["value_milli"]
    if not is_int(value) or value <= 0:
        raise InvalidTransaction("bid value_milli must be a positive integer")


def _cancel(p: dict[str, Any]) -> None:
    if not isinstance(p["task"], str) or not is_id(p["task"]):
        raise InvalidTransaction("cancel task must be a task id")


def _pause(p: dict[str, Any]) -> None:
    if not is_name(p["robot"]) or not isinstance(p["paused"], bool):
        raise InvalidTransaction("pause needs a robot name and paused true or false")


def _progress(p: dict[str, Any]) -> None:
    _task_robot(p)
    if not is_int(p["percent"]) or not 0 <= p["percent"] <= 100:
        raise InvalidTransaction("progress percent must be an integer from 0 to 100")


def _task_robot(p: dict[str, Any]) -> None:
    if not is_id(p["task"]) or not is_name(p["robot"]):
        raise InvalidTransaction("task or robot malformed")


def _declare(p: dict[str, Any]) -> None:
    if not is_int(p["max_tasks"]) or not 0 <= p["max_tasks"] <= 10_000:
        raise InvalidTransaction("declare max_tasks must be an integer from 0 to 10000")
    utilities = p["utilities"]
    if not isinstance(utilities, dict) or len(utilities) > MAX_LEAVES_PER_MESSAGE:
        raise InvalidTransaction("declare utilities must be an object {leaf: value_milli}")
    for leaf, value in utilities.items():
        if not is_id(leaf) or not is_int(value):
            raise InvalidTransaction(f"declared utility for {leaf!r} malformed")


def _propose(p: dict[str, Any]) -> None:
    assignments = p["assignments"]
    if not isinstance(assignments, dict) or len(assignments) > MAX_LEAVES_PER_MESSAGE:
        raise InvalidTransaction("propose assignments must be an object {leaf: robot}")
    for leaf, robot in assignments.items():
        if not is_id(leaf) or not is_name(robot):
            raise InvalidTransaction(f"proposed assignment {leaf!r} -> {robot!r} malformed")


def _unit_list(units: object, what: str) -> None:
    if (
        not isinstance(units, list)
        or not 0 < len(units) <= MAX_BUNDLE_UNITS
        or not all(isinstance(u, str) for u in units)
    ):
        raise InvalidTransaction(f"{what} must be a list of 1 to {MAX_BUNDLE_UNITS} task ids")
    verdict = _units_verdict(tuple(units))
    if verdict is not None:
        raise InvalidTransaction(f"{what} {verdict}")


@functools.lru_cache(maxsize=16_384)
def _units_verdict(units: tuple[str, ...]) -> str | None:
    """What is wrong with a list of units, or None: a robot bids the same bundles round
    after round, at new values, so each list is checked once (a pure function)."""
    if not all(is_id(u) for u in units):
        return f"must be a list of 1 to {MAX_BUNDLE_UNITS} task ids"
    if any(a >= b for a, b in itertools.pairwise(units)):
        return "must be sorted, each id once"
    return None


def _bundle(p: dict[str, Any]) -> None:
    if not is_name(p["robot"]):
        raise InvalidTransaction("bundle robot malformed")
    bundles = p["bundles"]
    if not isinstance(bundles, list) or not 0 < len(bundles) <= MAX_BUNDLES_PER_TX:
        raise InvalidTransaction(f"bundles must be a list of 1 to {MAX_BUNDLES_PER_TX} bundles")
    seen = set()
    for b in bundles:
        _one_bundle(b, withdraw=True)
        key = tuple(b["units"])
        if key in seen:
            raise InvalidTransaction(f"bundle {list(key)} appears twice")
        seen.add(key)


def _one_bundle(b: object, *, withdraw: bool = False) -> None:
    """A bundle and its value (an integer: a unit worth less than nothing to its robot
    may complete a root worth more), or null to withdraw it (where ``withdraw``)."""
    if not isinstance(b, dict) or set(b) != {"units", "value_milli"}:
        raise InvalidTransaction("each bundle is {units: [unit ids], value_milli}")
    _unit_list(b["units"], "bundle units")
    value = b["value_milli"]
    if not is_int(value) and not (withdraw and value is None):
        raise InvalidTransaction(
            "bundle value_milli must be an integer" + (" or null (withdrawn)" if withdraw else "")
        )


def _offer(p: dict[str, Any]) -> None:
    if "bundle" in p:
        _one_bundle(p["bundle"])
    bids = p["bids"]
    if not isinstance(bids, dict) or not 0 < len(bids) <= MAX_LEAVES_PER_MESSAGE:
        raise InvalidTransaction("offer bids must be a non-empty object {robot: [unit ids]}")
    for robot, units in bids.items():
        if not is_name(robot):
            raise InvalidTransaction(f"offer robot {robot!r} malformed")
        _unit_list(units, f"offer units of {robot}")


def _quote(p: dict[str, Any]) -> None:
    if not is_int(p["basis"]) or p["basis"] < 0:
        raise InvalidTransaction("quote basis must be a non-negative height")
    for field, is_key in (("units", is_id), ("robots", is_name)):
        prices = p[field]
        if not isinstance(prices, dict) or len(prices) > MAX_LEAVES_PER_MESSAGE:
            raise InvalidTransaction(f"quote {field} must be an object {{id: milli}}")
        for key, value in prices.items():
            if not is_key(key) or not is_int(value):
                raise InvalidTransaction(f"quote price {key!r}: {value!r} malformed")
    if "search" in p:
        _search(p["search"])


def _search(search: Any) -> None:
    """A search node (``alloc.bundles.Search``): {since: the problem height it began at,
    nodes: how many it visited, bound: the node's value or null, closed: bool, path:
    [{op: on|off (root) or has|not (robot, unit), sibling: bool, parent: milli}]}."""
    want = {"since", "nodes", "bound", "closed", "path"}
    if not isinstance(search, dict) or set(search) != want:
        raise InvalidTransaction(f"quote search must be an object with {sorted(want)}")
    if not all(is_count(search[k]) for k in ("since", "nodes")):
        raise InvalidTransaction("quote search since and nodes must be non-negative integers")
    if search["bound"] is not None and not is_int(search["bound"]):
        raise InvalidTransaction("quote search bound must be an integer or null")
    if not isinstance(search["closed"], bool):
        raise InvalidTransaction("quote search closed must be true or false")
    path = search["path"]
    if not isinstance(path, list) or len(path) > MAX_SEARCH_DEPTH:
        raise InvalidTransaction(f"quote search path must be a list of at most {MAX_SEARCH_DEPTH}")
    for step in path:
        op = step.get("op") if isinstance(step, dict) else None
        subject = {"root"} if op in ("on", "off") else {"robot", "unit"}
        if op not in SEARCH_OPS or set(step) != {"op", "sibling", "parent", *subject}:
            raise InvalidTransaction(f"quote search step {step!r} malformed")
        if not isinstance(step["sibling"], bool) or not is_int(step["parent"]):
            raise InvalidTransaction(f"quote search step {step!r} malformed")
        ids = [step["root"]] if op in ("on", "off") else [step["unit"]]
        if not all(is_id(i) for i in ids) or ("robot" in step and not is_name(step["robot"])):
            raise InvalidTransaction(f"quote search step {step!r} malformed")


def _agree(p: dict[str, Any]) -> None:
    if not is_int(p["basis"]) or p["basis"] < 0:
        raise InvalidTransaction("agree basis must be a non-negative height")
    if "search" in p and not is_count(p["search"]):
        raise InvalidTransaction("agree search must be a non-negative height (of a quote)")


def _note(p: dict[str, Any]) -> None:
    try:
        size = len(encode(p["data"]))
    except EncodingError as exc:
        raise InvalidTransaction(f"note data: {exc}") from exc
    if size > MAX_NOTE_BYTES:
        raise InvalidTransaction(f"note data of {size} bytes exceeds {MAX_NOTE_BYTES}")


def _validators(p: dict[str, Any]) -> None:
    names = p["validators"]
    if not isinstance(names, list) or not names or not all(is_name(n) for n in names):
        raise InvalidTransaction("validators must be a non-empty list of member names")
    if len(set(names)) != len(names):
        raise InvalidTransaction("validators lists a name twice")
    if len(names) > MAX_VALIDATORS:
        raise InvalidTransaction(f"at most {MAX_VALIDATORS} validators")


def _liveness(p: dict[str, Any]) -> None:
    if not is_name(p["robot"]) or not isinstance(p["alive"], bool):
        raise InvalidTransaction("liveness is {robot: name, alive: true|false}")


def _evidence(p: dict[str, Any]) -> None:
    try:
        Evidence.from_json(p["votes"])
    except EncodingError as exc:
        raise InvalidTransaction(f"evidence: {exc}") from exc


def _member_name(p: dict[str, Any]) -> None:
    if not is_name(p["member"]):
        raise InvalidTransaction(f"{p['kind']} member {p['member']!r} is not a valid name")


def _capabilities(caps: object, what: str) -> None:
    if (
        not isinstance(caps, list)
        or len(caps) > MAX_CAPABILITIES
        or not all(isinstance(c, str) and is_id(c) for c in caps)
        or len(set(caps)) != len(caps)
    ):
        raise InvalidTransaction(
            f"{what} must be a list of at most {MAX_CAPABILITIES} distinct ids"
        )


def _remove(p: dict[str, Any]) -> None:
    _member_name(p)
    if "chain_key" in p:
        _nested_chainkey(p["chain_key"])


def _nested_chainkey(obj: object) -> None:
    if not isinstance(obj, dict) or set(obj) != {"epoch", "keys"}:
        raise InvalidTransaction("chain_key must be {epoch, keys}")
    _chainkey(obj)


def _attest(p: dict[str, Any]) -> None:
    _member_name(p)
    _capabilities(p["capabilities"], "attest capabilities")


def _rekey(p: dict[str, Any]) -> None:
    _remove(p)
    if not is_public_key(p["key"]):
        raise InvalidTransaction("rekey key must be a public key (64 hex digits)")


def _chainkey(p: dict[str, Any]) -> None:
    if not is_int(p["epoch"]) or p["epoch"] < 1:
        raise InvalidTransaction("chainkey epoch must be a positive integer")
    keys = p["keys"]
    if not isinstance(keys, dict) or not keys:
        raise InvalidTransaction("chainkey keys must map member names to sealed keys")
    for name, sealed in keys.items():
        if not is_name(name) or not isinstance(sealed, str) or not _SEALED_KEY.match(sealed):
            raise InvalidTransaction(
                f"chainkey entry {name!r} must be a member name and a sealed key "
                f"({SEALED_KEY_HEX} hex digits)"
            )


_CHECKS = {
    "share": _share,
    "region": _region,
    "role": _role,
    "task": _task,
    "cancel": _cancel,
    "pause": _pause,
    "bid": _bid,
    "withdraw": _task_robot,
    "declare": _declare,
    "propose": _propose,
    "bundle": _bundle,
    "offer": _offer,
    "quote": _quote,
    "agree": _agree,
    "done": _task_robot,
    "progress": _progress,
    "note": _note,
    "validators": _validators,
    "evidence": _evidence,
    "liveness": _liveness,
    "failed": _task_robot,
    "remove": _remove,
    "rekey": _rekey,
    "attest": _attest,
    "chainkey": _chainkey,
}


def parse_task(obj: JsonValue) -> TaskNode:
    """A task tree from its payload form; every node is checked, ids must be unique."""
    seen: set[str] = set()
    count = [0]
    return _parse_node(obj, 0, seen, count)


def _parse_node(obj: JsonValue, depth: int, seen: set[str], count: list[int]) -> TaskNode:
    if depth >= MAX_TASK_DEPTH:
        raise InvalidTransaction(f"task tree deeper than {MAX_TASK_DEPTH} levels")
    count[0] += 1
    if count[0] > MAX_TASK_NODES:
        raise InvalidTransaction(f"task tree has more than {MAX_TASK_NODES} nodes")
    if not isinstance(obj, dict):
        raise InvalidTransaction("a task must be an object")
    tid, ttype = obj.get("id"), obj.get("type")
    if not isinstance(tid, str) or not is_id(tid):
        raise InvalidTransaction(f"task id {tid!r} is not a valid id ([A-Za-z0-9_.:-]{{1,64}})")
    if tid in seen:
        raise InvalidTransaction(f"task id {tid!r} appears twice")
    seen.add(tid)
    if ttype not in TASK_TYPES:
        raise InvalidTransaction(f"task {tid}: type {ttype!r} is not one of {list(TASK_TYPES)}")
    name = obj.get("name")
    if not isinstance(name, str) or not is_id(name):
        raise InvalidTransaction(f"task {tid}: name {name!r} is not a valid id")
    if ttype == "AT":
        if set(obj) != {"id", "name", "type", "region", "role", "reward_milli"}:
            raise InvalidTransaction(
                f"task {tid}: an AT task has id, name, type, region, role, reward_milli"
            )
        region, role, reward = obj["region"], obj["role"], obj["reward_milli"]
        if not isinstance(region, str) or not isinstance(role, str):
            raise InvalidTransaction(f"task {tid}: region and role must be ids")
        if not is_id(region) or not is_id(role):
            raise InvalidTransaction(f"task {tid}: region and role must be ids")
        if not is_int(reward):
            raise InvalidTransaction(f"task {tid}: reward_milli must be an integer")
        return TaskNode(tid, name, "AT", region=region, role=role, reward_milli=reward)
    if set(obj) != {"id", "name", "type", "subtasks"}:
        raise InvalidTransaction(f"task {tid}: a {ttype} task has id, name, type, subtasks")
    subs = obj["subtasks"]
    if not isinstance(subs, list) or not subs:
        raise InvalidTransaction(f"task {tid}: a {ttype} task needs at least one subtask")
    children = tuple(_parse_node(s, depth + 1, seen, count) for s in subs)
    if ttype == "DS" and any(c.type not in ("AT", "DS") for c in children):
        raise InvalidTransaction(f"task {tid}: a DS task's subtasks must be AT or DS")
    return TaskNode(tid, name, ttype, subtasks=children)
