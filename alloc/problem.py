"""An allocation problem as every solver sees it: task trees, robots' capacities and
utilities (in thousandths), and what may not change (``chain.structure.Fixed``): leaves
done, leaves assigned by a final allocation, robots lost, leaves a robot failed.

``Problem.from_state`` reads it off a ``propose`` chain (the robots' declarations);
``Problem.from_profiles`` builds it from robot profiles, as the simulator, ``flotilla
optimum`` and the benchmarks do. ``value`` and ``check`` use the chain's own rules
(``chain.structure.evaluate_proposal``), so a solver's answer is judged exactly as the
peers judge a proposal.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property

from alloc.utility import RobotProfile, compute_utility
from chain.encoding import MAX_INT, hash_value
from chain.exceptions import InvalidTransaction
from chain.model import ChainState, Declaration, TaskNode, Unit
from chain.structure import Fixed, evaluate_proposal, get_units


@dataclass(frozen=True)
class Problem:
    tasks: Mapping[str, TaskNode]
    declarations: Mapping[str, Declaration]
    fixed: Fixed = field(default_factory=Fixed)
    label: str | None = None

    @classmethod
    def from_state(cls, state: ChainState) -> Problem:
        # The chain records the height at which the problem last changed: a cheap key.
        label = f"{state.chain_id}@{state.problem_height}"
        return cls(dict(state.tasks), dict(state.declarations), fixed_of(state), label)

    @classmethod
    def from_profiles(cls, state: ChainState, profiles: Mapping[str, RobotProfile]) -> Problem:
        return cls(
            dict(state.tasks),
            {name: declaration_of(p, state) for name, p in profiles.items()},
            fixed_of(state),
        )

    @property
    def done(self) -> Mapping[str, str]:
        return self.fixed.done

    def may_take(self, robot: str, unit: Unit) -> bool:
        """Whether ``robot`` may be given ``unit``: not lost (unless all of it is done), not
        banned from a leaf of it, and none of it done by or assigned to another robot."""
        f = self.fixed
        open_leaves = [leaf for leaf in unit.leaves if leaf not in f.done]
        if open_leaves and robot in f.lost:
            return False
        for leaf in unit.leaves:
            owner = f.done.get(leaf) or f.pinned.get(leaf)
            if owner is not None and owner != robot:
                return False
            if leaf in open_leaves and robot in f.banned.get(leaf, frozenset()):
                return False
        return True

    def owner(self, unit: Unit) -> str | None:
        """The robot a unit must stay with (done or assigned work in it), if any."""
        for leaf in unit.leaves:
            owner = self.fixed.done.get(leaf) or self.fixed.pinned.get(leaf)
            if owner is not None:
                return owner
        return None

    @cached_property
    def key(self) -> str:
        """Changes whenever anything a solver reads changes."""
        if self.label is not None:
            return self.label
        return hash_value(
            {
                "tasks": [t.to_json() for t in self.tasks.values()],
                "declarations": {
                    r: [d.max_tasks, dict(sorted(d.utilities.items()))]
                    for r, d in sorted(self.declarations.items())
                },
                "done": dict(sorted(self.fixed.done.items())),
                "pinned": dict(sorted(self.fixed.pinned.items())),
                "lost": sorted(self.fixed.lost),
                "banned": {k: sorted(v) for k, v in sorted(self.fixed.banned.items())},
            }
        )

    @cached_property
    def units(self) -> list[Unit]:
        return [u for task in self.tasks.values() for u in get_units(task)]

    @cached_property
    def open_sizes(self) -> dict[str, int]:
        """Each open unit's open work (its leaves not done), by unit id."""
        done = self.done
        out = {}
        for u in self.units:
            size = sum(1 for leaf in u.leaves if leaf not in done) if done else len(u.leaves)
            if size:
                out[u.id] = size
        return out

    def unit_value(self, robot: str, unit: Unit) -> int | None:
        """The robot's declared value for a whole unit, None if it cannot play a leaf."""
        utilities = self.declarations[robot].utilities
        if any(leaf not in utilities for leaf in unit.leaves):
            return None
        return sum(utilities[leaf] for leaf in unit.leaves)

    def open_size(self, unit: Unit) -> int:
        return sum(1 for leaf in unit.leaves if leaf not in self.done)

    def value(self, assignments: Mapping[str, str]) -> int:
        """The value of a valid allocation; raises InvalidTransaction when it is not valid,
        or worth more than a block may leave standing (utilities of a robot's that add up
        past 2^53-1 thousandths: no proposer takes it, ``chain.rules.assemble_block``)."""
        value = evaluate_proposal(self.tasks, self.declarations, self.fixed, assignments)
        if abs(value) > MAX_INT:
            raise InvalidTransaction(f"allocation worth {value} thousandths (past 2^53-1)")
        return value


def fixed_of(state: ChainState) -> Fixed:
    out = state.lost | set(state.paused)  # robots that take no open task
    pinned = {
        leaf: robot
        for leaf, robot in state.assigned.items()
        if leaf not in state.done and robot not in out
    }
    return Fixed(dict(state.done), pinned, out, dict(state.failed))


def declaration_of(profile: RobotProfile, state: ChainState) -> Declaration:
    """What a robot publishes on a ``propose`` chain: its capacity and its utility for every
    leaf it can play. Worked out again only when what it is made of changed (a robot
    plans at every block; do not change what it returns: it is shared)."""
    made_of = (state.leaves, state.roles, state.regions, state.members.get(profile.name))
    last = _DECLARED.get(profile.name)
    if last is not None and last[0] is profile and last[1] == made_of:
        return last[2]
    utilities = {}
    for leaf in state.leaves.values():
        u = compute_utility(profile, leaf, state)
        if u is not None:
            utilities[leaf.id] = u
    declaration = Declaration(profile.max_tasks, utilities)
    if len(_DECLARED) >= 4096:
        _DECLARED.clear()
    _DECLARED[profile.name] = (profile, made_of, declaration)
    return declaration


# Each robot's last declaration, with the profile and the parts of the state it was made
# of (``compute_utility`` reads no other): a pure cache, the same declaration either way.
_DECLARED: dict[str, tuple[RobotProfile, tuple[object, ...], Declaration]] = {}
