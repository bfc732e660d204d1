"""Utilities (SPEC §4): what an atomic task is worth to a robot.

``utility(robot, leaf) = utilities[leaf.id]`` when the robot's config has it, else
``reward − cost_per_unit × distance(position, region)``. Only robots that can play the
leaf's role are eligible: a role can be played when its capabilities are a subset of the
robot's. Values are integers in thousandths so that bids are exact on the chain.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

from chain.encoding import to_milli
from chain.model import ChainState, Leaf


@dataclass(frozen=True, slots=True)
class RobotProfile:
    """What a robot knows about itself (private: never on the chain)."""

    name: str
    capabilities: frozenset[str]
    max_tasks: int
    position: tuple[float, float] = (0.0, 0.0)
    cost_per_unit: float = 1.0
    utilities: Mapping[str, float] = field(default_factory=dict)


def can_play(profile: RobotProfile, role_capabilities: tuple[str, ...]) -> bool:
    return set(role_capabilities) <= profile.capabilities


def get_playable_roles(profile: RobotProfile, roles: Mapping[str, tuple[str, ...]]) -> list[str]:
    return sorted(name for name, caps in roles.items() if can_play(profile, caps))


def compute_utility(profile: RobotProfile, leaf: Leaf, state: ChainState) -> int | None:
    """The robot's utility for ``leaf`` in thousandths, or None when it cannot play it."""
    caps = state.roles.get(leaf.role)
    if caps is None or not can_play(profile, caps):
        return None
    me = state.members.get(profile.name)
    if me is not None and not me.attested_for(caps):  # the organisation says it cannot
        return None
    if leaf.id in profile.utilities:
        return to_milli(profile.utilities[leaf.id])
    region = state.regions.get(leaf.region)
    if region is None:
        return None
    rx, ry = region[0] / 1000, region[1] / 1000
    distance = math.hypot(profile.position[0] - rx, profile.position[1] - ry)
    return leaf.reward_milli - to_milli(profile.cost_per_unit * distance)
