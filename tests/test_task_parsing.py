"""The task-tree parser (``chain.payloads.parse_task``), table-driven: for each rule of a
task node and each bound of a tree (depth, node count, id length, reward), the valid case
and the smallest invalid one, with the exact reason.

Every row is run twice: through ``parse_task`` and through ``validate_payload_shape`` of a
``task`` payload (the path a transaction takes), which must refuse with the same reason.
A valid tree must parse to the nodes it spells: its ``to_json`` is the payload again.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest

from chain.encoding import MAX_INT
from chain.exceptions import InvalidTransaction
from chain.model import TaskNode
from chain.payloads import MAX_TASK_DEPTH, MAX_TASK_NODES, parse_task, validate_payload_shape

ID_RULE = "([A-Za-z0-9_.:-]{1,64})"


def at(tid: Any = "t1", **fields: Any) -> dict[str, Any]:
    """A valid AT (atomic) task, with ``fields`` replaced."""
    node = {"id": tid, "name": "survey", "type": "AT", "region": "regionA", "role": "mapper",
            "reward_milli": 1000}  # fmt: skip
    node.update(fields)
    return node


def tree(tid: str, type_: str, *subtasks: Any, **fields: Any) -> dict[str, Any]:
    """A valid composite task (DS, CN or CM) over ``subtasks``, with ``fields`` replaced."""
    node = {"id": tid, "name": "mission", "type": type_, "subtasks": list(subtasks)}
    node.update(fields)
    return node


def deep(levels: int) -> dict[str, Any]:
    """A tree ``levels`` deep: a chain of CN tasks ending in one AT leaf."""
    node = at(f"t{levels - 1}")
    for i in range(levels - 2, -1, -1):
        node = tree(f"t{i}", "CN", node)
    return node


def wide(nodes: int) -> dict[str, Any]:
    """A tree of ``nodes`` nodes: a CN root over ``nodes - 1`` AT leaves."""
    return tree("root", "CN", *(at(f"t{i}") for i in range(nodes - 1)))


ROWS: list[tuple[str, Any, str | None]] = [
    # bounds of the tree
    ("the deepest tree", deep(MAX_TASK_DEPTH), None),
    ("a level deeper", deep(MAX_TASK_DEPTH + 1), "task tree deeper than 16 levels"),
    ("the most nodes", wide(MAX_TASK_NODES), None),
    ("a node more", wide(MAX_TASK_NODES + 1), "task tree has more than 2000 nodes"),
    # every node is an object
    ("a root that is a list", [at()], "a task must be an object"),
    ("a subtask that is a string", tree("t0", "CN", "t1"), "a task must be an object"),
    # ids
    ("the longest id", at("i" * 64), None),
    ("an id a character longer", at("i" * 65), f"task id {'i' * 65!r} is not a valid id {ID_RULE}"),
    ("an id with a space", at("a b"), f"task id 'a b' is not a valid id {ID_RULE}"),
    ("an id that is a number", at(7), f"task id 7 is not a valid id {ID_RULE}"),
    ("no id", {k: v for k, v in at().items() if k != "id"}, f"task id None is not a valid id {ID_RULE}"),
    ("an id twice", tree("t0", "CN", at("t1"), at("t1")), "task id 't1' appears twice"),
    # types and names
    ("every type", tree("t0", "CN", at("t1"), tree("t2", "CM", at("t3")), tree("t4", "DS", at("t5"))), None),
    ("an unknown type", at(type="XX"), "task t1: type 'XX' is not one of ['AT', 'DS', 'CN', 'CM']"),
    ("a name with a space", at(name="a b"), "task t1: name 'a b' is not a valid id"),
    ("a name that is a number", at(name=7), "task t1: name 7 is not a valid id"),
    # AT fields
    ("an AT with subtasks", at(subtasks=[]), "task t1: an AT task has id, name, type, region, role, reward_milli"),
    ("an AT without a reward", {k: v for k, v in at().items() if k != "reward_milli"},
     "task t1: an AT task has id, name, type, region, role, reward_milli"),
    ("a region that is a number", at(region=5), "task t1: region and role must be ids"),
    ("a role that is a number", at(role=5), "task t1: region and role must be ids"),
    ("a region with a space", at(region="a b"), "task t1: region and role must be ids"),
    ("a role with a space", at(role="a b"), "task t1: region and role must be ids"),
    ("the largest reward", at(reward_milli=MAX_INT), None),
    ("the most negative reward", at(reward_milli=-MAX_INT), None),
    ("a reward one larger", at(reward_milli=MAX_INT + 1), "task t1: reward_milli must be an integer"),
    ("a reward that is a string", at(reward_milli="1000"), "task t1: reward_milli must be an integer"),
    ("a reward that is a boolean", at(reward_milli=True), "task t1: reward_milli must be an integer"),
    # composite fields
    ("a CN with a region", tree("t0", "CN", at(), region="regionA"), "task t0: a CN task has id, name, type, subtasks"),
    ("a CM without subtasks", {"id": "t0", "name": "m", "type": "CM"}, "task t0: a CM task has id, name, type, subtasks"),
    ("a DS with no subtask", tree("t0", "DS"), "task t0: a DS task needs at least one subtask"),
    ("a DS under a DS", tree("t0", "DS", tree("t1", "DS", at("t2"))), None),
    ("a CN under a DS", tree("t0", "DS", tree("t1", "CN", at("t2"))), "task t0: a DS task's subtasks must be AT or DS"),
]  # fmt: skip


def _through_payload(task: Any) -> None:
    validate_payload_shape({"kind": "task", "task": task})


ENTRIES: list[Callable[[Any], object]] = [parse_task, _through_payload]


@pytest.mark.parametrize("entry", ENTRIES, ids=["parse_task", "payload"])
@pytest.mark.parametrize(("what", "task", "reason"), ROWS, ids=[r[0] for r in ROWS])
def test_task_trees_at_their_bounds(
    entry: Callable[[Any], object], what: str, task: Any, reason: str | None
) -> None:
    if reason is None:
        entry(task)
        return
    with pytest.raises(InvalidTransaction) as refused:
        entry(task)
    assert str(refused.value) == reason


@pytest.mark.parametrize(
    "task",
    [task for _, task, reason in ROWS if reason is None],
    ids=[r[0] for r in ROWS if r[2] is None],
)
def test_a_valid_tree_parses_to_what_it_spells(task: dict[str, Any]) -> None:
    parsed = parse_task(task)
    assert parsed.to_json() == task


def test_the_nodes_of_a_parsed_tree() -> None:
    parsed = parse_task(tree("t0", "CN", at("t1"), tree("t2", "DS", at("t3", reward_milli=-5))))
    assert parsed == TaskNode("t0", "mission", "CN", subtasks=(
        TaskNode("t1", "survey", "AT", region="regionA", role="mapper", reward_milli=1000),
        TaskNode("t2", "mission", "DS", subtasks=(
            TaskNode("t3", "survey", "AT", region="regionA", role="mapper", reward_milli=-5),
        )),
    ))  # fmt: skip


def test_each_tree_is_counted_afresh() -> None:
    """The node count and the ids seen belong to one call: two trees of the most nodes,
    with the same ids, parse one after the other."""
    biggest = wide(MAX_TASK_NODES)
    assert len(parse_task(biggest).walk()) == MAX_TASK_NODES
    assert len(parse_task(biggest).walk()) == MAX_TASK_NODES
