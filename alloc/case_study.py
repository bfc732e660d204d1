"""The paper's flooding case study (section 4) as data: the mission and the three robots.

USV1 (sail, waterCollector) and the drones UAV1, UAV2 (fly, camera) with the paper's
utilities: USV1 values t1 at 5; UAV1 values t2 at 5 and t3 at 2; UAV2 values t2 at 4 and
t3 at 3. The market ends with t1 -> USV1, t2 -> UAV1, t3 -> UAV2 (the paper's Fig. 8).
``case_study_log`` is the chain after share, regions, roles and tasks (blocks 1 to 3),
in memory, for the tests and the benchmarks.
"""

from __future__ import annotations

from alloc.utility import RobotProfile
from chain.crypto import Signer
from chain.memory import MemoryLog, actor
from chain.terms import parse_term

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
PAPER_ALLOCATION = {"t1": "USV1", "t2": "UAV1", "t3": "UAV2"}


def case_study_log(
    shared: tuple[Signer, ...] | None = None, *, strategy: str = "market"
) -> MemoryLog:
    log = MemoryLog.new(actor("org"), strategy=strategy)
    log.share(*(shared if shared is not None else tuple(actor(r) for r in CASE_STUDY_PROFILES)))
    log.post([parse_term(t) for t in CASE_STUDY_SETUP])
    log.post([parse_term(t) for t in CASE_STUDY_TASKS])
    return log
