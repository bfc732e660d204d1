"""Task structure rules: units, all or nothing, DS, CN, capacity, declarations, done."""

from __future__ import annotations

import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from chain.exceptions import InvalidTransaction
from chain.model import Declaration, TaskNode
from chain.payloads import parse_task
from chain.structure import (
    Fixed,
    complete_roots,
    evaluate_proposal,
    get_units,
    validate_assignment,
)


def at(tid: str, role: str = "mapper") -> dict:
    return {"id": tid, "name": "job", "type": "AT", "region": "r", "role": role, "reward_milli": 0}


LEVEE = parse_task({"id": "t4", "name": "surveyLevee", "type": "CN", "subtasks": [
    at("t4.1"),
    {"id": "t4.2", "name": "sweep", "type": "DS", "subtasks": [at("t4.2.1"), at("t4.2.2")]},
    {"id": "t4.3", "name": "spread", "type": "CM", "subtasks": [at("t4.3.1"), at("t4.3.2")]},
]})  # fmt: skip
TASKS = {"t4": LEVEE, "t1": parse_task(at("t1"))}
ALL = {"t4.1": "A", "t4.2.1": "B", "t4.2.2": "B", "t4.3.1": "C", "t4.3.2": "D"}


def test_units_and_their_cn_groups() -> None:
    units = {u.id: u for u in get_units(LEVEE)}
    assert set(units) == {"t4.1", "t4.2", "t4.3.1", "t4.3.2"}
    assert units["t4.2"].leaves == ("t4.2.1", "t4.2.2")
    assert units["t4.3.1"].groups == (("t4", "t4.3"),)
    assert all(u.root == "t4" for u in units.values())


def test_units_are_remembered_by_task_and_never_shared() -> None:
    """``get_units`` remembers a task's units while it is the same object: the same
    answer again, for an equal task built anew too, and a caller's list is its own."""
    first = get_units(LEVEE)
    first.append(first[0])  # a caller changes its list: not the remembered one
    again = get_units(LEVEE)
    assert [u.id for u in again] == ["t4.1", "t4.2", "t4.3.1", "t4.3.2"]
    assert all(a is b for a, b in zip(again, first, strict=False))  # remembered, not cut again
    anew = parse_task({"id": "t4", "name": "surveyLevee", "type": "CN", "subtasks": [
        at("t4.1"),
        {"id": "t4.2", "name": "sweep", "type": "DS", "subtasks": [at("t4.2.1"), at("t4.2.2")]},
        {"id": "t4.3", "name": "spread", "type": "CM", "subtasks": [at("t4.3.1"), at("t4.3.2")]},
    ]})  # fmt: skip
    assert anew is not LEVEE and get_units(anew) == again


def test_a_valid_allocation_passes() -> None:
    validate_assignment(TASKS, ALL)
    validate_assignment(
        TASKS, {**ALL, "t4.3.1": "C", "t4.3.2": "C", "t1": "A"}
    )  # CM: one robot is fine


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        ({"t4.2.2": "E"}, "DS task t4.2 must be done by one robot"),
        ({"t4.3.1": "A"}, "CN task t4: A plays both"),
        ({"t4.2.1": "C", "t4.2.2": "C"}, "CN task t4: C plays both"),
        ({"t9": "A"}, "no atomic task t9"),
    ],
)
def test_structural_violations(change: dict, needle: str) -> None:
    with pytest.raises(InvalidTransaction, match=needle):
        validate_assignment(TASKS, {**ALL, **change})


def test_all_or_nothing() -> None:
    partial = {k: v for k, v in ALL.items() if k != "t4.3.2"}
    with pytest.raises(InvalidTransaction, match="in part"):
        validate_assignment(TASKS, partial)
    assert complete_roots(TASKS, {**partial, "t1": "Z"}) == {"t1": "Z"}
    assert complete_roots(TASKS, {**ALL, "t4.3.1": "A"}) == {}


def test_proposals_need_declarations_capacity_and_keep_done_work() -> None:
    full = {leaf: 1000 for leaf in ALL}
    declarations = {r: Declaration(2, full) for r in "ABCD"}
    none = Fixed()
    assert evaluate_proposal(TASKS, declarations, none, ALL) == 5000
    with pytest.raises(InvalidTransaction, match="has not declared"):
        evaluate_proposal(TASKS, {**declarations, "D": Declaration(2, {})}, none, ALL)
    with pytest.raises(InvalidTransaction, match="capacity is 1"):
        evaluate_proposal(TASKS, {**declarations, "B": Declaration(1, full)}, none, ALL)
    # a done leaf does not use capacity, and must stay with the robot that did it
    done_b = Fixed(done={"t4.2.1": "B"})
    assert (
        evaluate_proposal(TASKS, {**declarations, "B": Declaration(1, full)}, done_b, ALL) == 5000
    )
    with pytest.raises(InvalidTransaction, match="done by C and stays with it"):
        evaluate_proposal(TASKS, declarations, Fixed(done={"t4.1": "C"}), ALL)


def test_assigned_work_stays_and_lost_or_failing_robots_get_none() -> None:
    full = {leaf: 1000 for leaf in [*ALL, "t1"]}
    declarations = {r: Declaration(3, full) for r in "ABCD"}
    with_t1 = {**ALL, "t1": "A"}
    with pytest.raises(InvalidTransaction, match=r"t4\.1 is assigned to A and stays with it"):
        evaluate_proposal(
            TASKS, declarations, Fixed(pinned={"t4.1": "A"}), {**ALL, "t4.1": "D", "t4.3.2": "C"}
        )
    with pytest.raises(InvalidTransaction, match="t1 is assigned to A"):
        evaluate_proposal(TASKS, declarations, Fixed(pinned={"t1": "A"}), ALL)  # dropped
    assert evaluate_proposal(TASKS, declarations, Fixed(pinned={"t1": "A"}), with_t1) == 6000
    with pytest.raises(InvalidTransaction, match="C is lost"):
        evaluate_proposal(TASKS, declarations, Fixed(lost=frozenset({"C"})), with_t1)
    with pytest.raises(InvalidTransaction, match="A failed t1"):
        evaluate_proposal(TASKS, declarations, Fixed(banned={"t1": frozenset({"A"})}), with_t1)
    # a lost robot keeps the leaves it did; a root of which only done leaves remain is
    # unfinished work, not an invalid allocation
    gone = Fixed(done={"t4.1": "C"}, lost=frozenset({"C"}))
    assert evaluate_proposal(TASKS, declarations, gone, {"t4.1": "C", "t1": "A"}) == 2000
    with pytest.raises(InvalidTransaction, match="in part"):
        evaluate_proposal(TASKS, declarations, gone, {"t4.1": "C", "t4.2.1": "B", "t1": "A"})


def test_a_cn_violation_names_both_children() -> None:
    with pytest.raises(InvalidTransaction, match=r"CN task t4: A plays both t4\.1 and t4\.3"):
        validate_assignment(TASKS, {**ALL, "t4.3.1": "A"})


def test_every_root_is_checked_after_one_of_done_work_only() -> None:
    """A root of which only done leaves are given passes; the roots after it are still
    checked, whatever their order."""
    for order in (["t4", "t1", "t5"], ["t5", "t4", "t1"]):
        tasks = {**TASKS, "t5": parse_task({"id": "t5", "name": "pair", "type": "CN",
                                            "subtasks": [at("t5.1"), at("t5.2")]})}  # fmt: skip
        tasks = {k: tasks[k] for k in order}
        unfinished = {"t4.1": "A", "t1": "A", "t5.1": "B"}  # t5 in part, nothing of it done
        with pytest.raises(InvalidTransaction, match=r"task t5 is allocated in part"):
            validate_assignment(tasks, unfinished, {"t4.1": "A"})
        validate_assignment(
            tasks, {"t4.1": "A", "t1": "A", "t5.1": "B", "t5.2": "C"}, {"t4.1": "A"}
        )


def test_complete_roots_keeps_every_valid_root_after_an_invalid_one() -> None:
    tasks = {"t4": LEVEE, "t1": parse_task(at("t1")), "t2": parse_task(at("t2"))}
    broken = {**ALL, "t4.3.1": "A"}  # t4 breaks its CN rule
    assert complete_roots(tasks, {**broken, "t1": "Z", "t2": "Y"}) == {"t1": "Z", "t2": "Y"}


def test_done_work_of_a_robot_that_declared_nothing_is_worth_nothing() -> None:
    """Its robot is gone from the declarations: the leaf stays with it, worth 0 (not an
    error, not a guess)."""
    tasks = {"t1": parse_task(at("t1")), "t2": parse_task(at("t2"))}
    declarations = {"A": Declaration(1, {"t2": 3000})}
    value = evaluate_proposal(tasks, declarations, Fixed(done={"t1": "X"}), {"t1": "X", "t2": "A"})
    assert value == 3000


def _complete_roots_by_definition(tasks: dict, assignments: dict) -> dict:
    out = {}
    for root in tasks.values():
        part = {x.id: assignments[x.id] for x in root.leaves() if x.id in assignments}
        try:
            if len(part) == len(root.leaves()):
                validate_assignment({root.id: root}, part)
                out.update(part)
        except InvalidTransaction:
            pass
    return out


LEAVES = ["t1", "t4.1", "t4.2.1", "t4.2.2", "t4.3.1", "t4.3.2"]
TWIN = parse_task(at("t9.1"))
TWINS = TaskNode("t9", "twins", "CM", subtasks=(TWIN, TWIN))  # (no chain takes it)


@settings(max_examples=300, deadline=None)
@given(
    st.lists(
        st.lists(
            st.tuples(st.sampled_from([*LEAVES, "t9.1"]), st.sampled_from(["A", "B", "C", None])),
            max_size=8,
        ),
        min_size=1,
        max_size=4,
    )
)
@example([list(zip(LEAVES[1:], "ABBCC", strict=True)), list(zip(LEAVES[1:], "BABCC", strict=True))])
def test_complete_roots_is_its_definition_asked_again_or_not(steps: list) -> None:
    # complete_roots remembers each root's verdict for the robots on its leaves: the same
    # answer as working it out, for one assignment after another (a robot's order on a
    # root's leaves matters; a leaf given None is given; a root with two leaves of one
    # id is never whole).
    tasks = {**TASKS, "t9": TWINS}
    for pairs in steps:
        assignments = dict(pairs)
        expected = _complete_roots_by_definition(tasks, assignments)
        assert complete_roots(tasks, assignments) == expected
        assert complete_roots(tasks, assignments) == expected
