"""Named actors and scenario builders for the pure-logic tests (no sockets, no disk)."""

from __future__ import annotations

from alloc.case_study import (
    CASE_STUDY_MISSION,
    CASE_STUDY_PROFILES,
    CASE_STUDY_SETUP,
    CASE_STUDY_TASKS,
)
from chain.crypto import Signer
from chain.memory import MemoryLog, actor
from chain.rules import genesis_state, make_genesis
from chain.terms import parse_term

ORG = actor("org")
USV1 = actor("USV1")
UAV1 = actor("UAV1")
UAV2 = actor("UAV2")
ROBOTS = {s.name: s for s in (USV1, UAV1, UAV2)}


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
    "CASE_STUDY_PROFILES",
    "CASE_STUDY_SETUP",
    "CASE_STUDY_TASKS",
    "ORG",
    "ROBOTS",
    "UAV1",
    "UAV2",
    "USV1",
    "Scenario",
    "actor",
    "case_study",
]
