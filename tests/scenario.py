"""Named actors and scenario builders for the pure-logic tests (no sockets, no disk)."""

from __future__ import annotations

from alloc.utility import RobotProfile
from chain.crypto import Signer
from chain.memory import MemoryLog, actor
from chain.rules import genesis_state, make_genesis
from chain.terms import parse_term

ORG = actor("org")
USV1 = actor("USV1")
UAV1 = actor("UAV1")
UAV2 = actor("UAV2")
ROBOTS = {s.name: s for s in (USV1, UAV1, UAV2)}

CASE_STUDY_SETUP = [
    "region(regionA, [0, 0])",
    "region(regionB, [40, 10])",
    "role(mapper, [fly, camera])",
    "role(collector, [sail, waterCollector])",
]
CASE_STUDY_TASKS = [
    "task(t1, collectWater, regionA, collector)",
    "task(t2, takeImage, regionA, mapper)",
    "task(t3, takeImage, regionB, mapper)",
]
CASE_STUDY_MISSION = {  # the same, as a mission in JSON (no rewards: the utilities decide)
    "regions": {"regionA": [0, 0], "regionB": [40, 10]},
    "roles": {"mapper": ["fly", "camera"], "collector": ["sail", "waterCollector"]},
    "tasks": [
        {"id": "t1", "name": "collectWater", "region": "regionA", "role": "collector"},
        {"id": "t2", "name": "takeImage", "region": "regionA", "role": "mapper"},
        {"id": "t3", "name": "takeImage", "region": "regionB", "role": "mapper"},
    ],
}
CASE_STUDY_PROFILES = {
    "USV1": RobotProfile("USV1", frozenset({"sail", "waterCollector"}), 1, utilities={"t1": 5}),
    "UAV1": RobotProfile("UAV1", frozenset({"fly", "camera"}), 1, utilities={"t2": 5, "t3": 2}),
    "UAV2": RobotProfile("UAV2", frozenset({"fly", "camera"}), 1, utilities={"t2": 4, "t3": 3}),
}


class Scenario(MemoryLog):
    """The in-memory log with the case study's organisation and the paper's notation."""

    @classmethod
    def new(cls, name: str = "bcTaskAlloc1", *, strategy: str = "market") -> Scenario:  # type: ignore[override]
        genesis = make_genesis(ORG, name, created_ms=1_000, nonce="00", strategy=strategy)
        return cls(ORG, genesis, genesis_state(genesis))

    def post_terms(self, terms: list[str]) -> None:
        self.post([parse_term(t) for t in terms])


def case_study(
    *, shared: tuple[Signer, ...] = (USV1, UAV1, UAV2), strategy: str = "market"
) -> Scenario:
    """The paper's chain after share, roles and tasks (blocks 1 to 3)."""
    sc = Scenario.new(strategy=strategy)
    sc.share(*shared)
    sc.post_terms(CASE_STUDY_SETUP)
    sc.post_terms(CASE_STUDY_TASKS)
    return sc


__all__ = [
    "CASE_STUDY_MISSION",
    "ORG",
    "ROBOTS",
    "UAV1",
    "UAV2",
    "USV1",
    "Scenario",
    "actor",
    "case_study",
]
