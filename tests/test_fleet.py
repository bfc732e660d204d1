"""What a daemon makes of the robots' signed statuses (``flotilla.fleet``), on the real
nodes in the simulator."""

from __future__ import annotations

import json
from typing import Any

import pytest

from chain.encoding import TAG_STATUS, encode, sign_input
from chain.memory import actor
from chain.node import Node
from chain.wire import key_chain
from flotilla.api import fleet_json
from flotilla.fleet import WATCH_MS, Fleet
from tests.test_scale_mechanics import node_of, started


def status_from(name: str, signed_by: str | None = None, **fields: Any) -> bytes:
    signer = actor(signed_by or name)
    body = {"name": name, "key": signer.public_key, "position": [1, 2], **fields}
    return encode({"status": body, "signature": signer.sign(sign_input(TAG_STATUS, body))})


def test_a_status_from_a_robot_not_known_yet_is_ignored_and_a_wrong_one_refused() -> None:
    world, chain_id = started()
    org = node_of(world, "org")
    rep = org.replicas[chain_id]
    fleet = Fleet(org)
    fleet.start()  # orgd follows every robot's status

    def deliver(name: str, data: bytes) -> None:
        sealed = org.sealing.seal(rep, f"status/{name}", data)
        assert sealed is not None
        fleet._on_status(*sealed)

    deliver("USV1", status_from("USV1"))
    assert fleet.statuses["USV1"]["position"] == [1, 2]
    # Sealed with the chain's key but not a member here (yet): this copy is behind.
    deliver("UAV9", status_from("UAV9"))
    assert "UAV9" not in fleet.statuses
    assert org.metrics["ignored-status"] == 1
    assert org.metrics["rejected-status"] == 0
    # A member's name under another key (well signed by that key) is refused.
    deliver("UAV1", status_from("UAV1", signed_by="UAV9"))
    assert org.metrics["rejected-status"] == 1
    assert "UAV1" not in fleet.statuses


@pytest.mark.parametrize(
    ("fields", "reason"),
    [
        ({"position_milli": "12"}, "position_milli must be two integers"),
        ({"position_milli": 7}, "position_milli must be two integers"),
        ({"position_milli": [1, True]}, "position_milli must be two integers"),
        ({"cost_per_unit_milli": "x"}, "cost_per_unit_milli must be an integer"),
        ({"max_tasks": -1}, "max_tasks must be a non-negative integer"),
        ({"capabilities": "fly"}, "capabilities must be a list of names"),
        ({"capabilities": ["fly", 3]}, "capabilities must be a list of names"),
        ({"kind": 3}, "kind must be a string"),
        ({"at_ms": "1"}, "at_ms must be a non-negative integer"),
    ],
)
def test_a_robots_own_status_that_does_not_add_up_is_refused_and_the_fleet_still_reads(
    fields: dict[str, Any], reason: str, caplog: pytest.LogCaptureFixture
) -> None:
    # Well signed by the robot itself: before, /fleet failed for every operator until
    # that robot sent another status.
    world, chain_id = started()
    org = node_of(world, "org")
    rep = org.replicas[chain_id]
    fleet = Fleet(org)
    fleet.start()
    good = {"position_milli": [1000, 2000], "cost_per_unit_milli": 500, "max_tasks": 2,
            "capabilities": ["fly"], "kind": "robot"}  # fmt: skip
    for data in (status_from("USV1", **good), status_from("USV1", **{**good, **fields})):
        sealed = org.sealing.seal(rep, "status/USV1", data)
        assert sealed is not None
        fleet._on_status(*sealed)
    assert org.metrics["rejected-status"] == 1
    assert f"status body malformed: {reason}" in caplog.text
    (usv1,) = [r for r in fleet_json(org, fleet) if r["name"] == "USV1"]
    assert (usv1["position"], usv1["cost_per_unit"]) == ([1.0, 2.0], 0.5)  # the last good one


def test_a_robot_follows_the_fleet_only_while_its_fleet_is_read() -> None:
    """orgd follows every robot's status; a robot hears them only from a read of its fleet
    (answered once the others have replied) until ``WATCH_MS`` without one."""
    world, _ = started()
    robot = node_of(world, "USV1")
    org = node_of(world, "org")
    status_key = key_chain("*", "status/*")
    fleets = {}
    for node in (org, robot):
        fleets[node.name] = fleet = Fleet(node, provider=lambda: {"position": [1, 2]})
        fleet.start()

    def subscribed(node: Node) -> bool:
        return any(k == status_key for k, _ in node.transport.subscriptions)  # type: ignore[attr-defined]

    world.scheduler.run_until(world.scheduler.now + 100)
    assert subscribed(org) and fleets["org"].following
    assert not subscribed(robot) and not fleets["USV1"].following
    assert set(fleets["USV1"].statuses) == {"USV1"}  # its own only
    answered: list[int] = []
    fleets["USV1"].watch(lambda: answered.append(world.scheduler.now))
    fleets["USV1"].watch(lambda: answered.append(world.scheduler.now))  # before the answers
    assert answered == []  # both wait for the others' answers
    world.scheduler.run_until(world.scheduler.now + 100)
    assert len(answered) == 2 and subscribed(robot)
    assert "USV1" in fleets["org"].statuses
    world.scheduler.run_until(world.scheduler.now + WATCH_MS // 2)
    fleets["USV1"].watch(lambda: answered.append(world.scheduler.now))  # read again
    assert len(answered) == 3  # at once: it follows already
    world.scheduler.run_until(world.scheduler.now + WATCH_MS // 2 + 1000)
    assert subscribed(robot)  # 30 s from the last read, not the first
    world.scheduler.run_until(world.scheduler.now + WATCH_MS)
    assert not subscribed(robot) and set(fleets["USV1"].statuses) == {"USV1"}


def test_a_status_older_than_the_one_held_is_a_copy_sent_again_and_ignored() -> None:
    # Any member holding the chain key can send a robot's older signed status again: it
    # does not replace the newer one on the operators' page.
    world, chain_id = started()
    org = node_of(world, "org")
    rep = org.replicas[chain_id]
    fleet = Fleet(org)
    fleet.start()

    def deliver(data: bytes) -> None:
        sealed = org.sealing.seal(rep, "status/USV1", data)
        assert sealed is not None
        fleet._on_status(*sealed)

    old, new = (
        status_from("USV1", at_ms=1000, max_tasks=1),
        status_from("USV1", at_ms=2000, max_tasks=2),
    )
    deliver(new)
    ignored = org.metrics["ignored-status"]
    deliver(old)
    deliver(status_from("USV1", max_tasks=0))  # (one of a version before: no time in it)
    assert org.metrics["ignored-status"] == ignored + 2
    assert fleet.statuses["USV1"]["max_tasks"] == 2
    deliver(status_from("USV1", at_ms=3000, max_tasks=3))
    assert fleet.statuses["USV1"]["max_tasks"] == 3
    # What a robot tells carries its time.
    usv1 = node_of(world, "USV1")
    data = Fleet(usv1, provider=lambda: {"kind": "robot"}).status_bytes()
    assert data is not None
    assert json.loads(data)["status"]["at_ms"] == usv1.clock.now_ms()
