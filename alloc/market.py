"""The paper's market mechanism on the robot's side, as a sans-IO state machine.

What a robot bids for is a *unit*: an atomic task, or a whole DS task (a bundle bid: the
sum of its leaves' utilities, taking as many places of capacity as it has leaves). Each
robot bids its utility for the best units it can play and still win, up to its capacity
(``max_tasks`` leaves). It perceives the others' bids through the chain; when another robot
holds a unit it bid for (outbid), it withdraws that bid and bids for the next best unit.
Robots form the coalitions that CN and CM tasks need by bidding for their units; a robot
never bids for two units under different children of one CN task. When it has nothing
left to do it posts ``agree``; the allocation is final once every robot agrees on the same
change, and a root task counts only when all its units are held (all or nothing).

A robot holding units of a root that stays incomplete once every other robot has agreed
gives them up (``abandoned``), so that its capacity can serve tasks that can be finished.
Once final, work stays: a robot bids for no unit assigned to another (``chain.rules``
refuses it), nor for a leaf it reported failed.

Why it ends: a robot bids for a unit only when its bid beats the current holder's, and a
holder withdraws only when its capacity shrinks or it abandons a root (once per root), so
a unit's winning bid rises otherwise and a robot never bids twice at the same price.

Events in, effects out (``Allocator.on_event``):
    Committed(state, in_flight)  a block was committed on the robot's copy of the chain;
                                 in_flight: some of the robot's own txs are not yet in it
    ProfileChanged(p)            capacity or position changed at run time
The only effect is ``SubmitTxs(payloads)``: the shell signs and sends them, in order.
The allocator acts only when none of its own transactions are in flight, so it always
plans on a state that already contains its previous moves.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from alloc.utility import RobotProfile, compute_utility
from chain.model import ChainState, Unit
from chain.rules import get_winner


@dataclass(frozen=True, slots=True)
class Committed:
    """A block was committed; ``in_flight`` says whether any of this robot's own
    transactions are still waiting to be committed."""

    state: ChainState
    in_flight: bool = False


@dataclass(frozen=True, slots=True)
class ProfileChanged:
    profile: RobotProfile


@dataclass(frozen=True, slots=True)
class SubmitTxs:
    payloads: tuple[dict[str, Any], ...]


def _beats(value: int, name: str, holder: tuple[str, int] | None) -> bool:
    if holder is None:
        return True
    robot, best = holder
    return value > best or (value == best and name < robot)


def unit_value(profile: RobotProfile, unit: Unit, state: ChainState) -> int | None:
    """The robot's value for a unit (sum over its leaves), None if it cannot play one."""
    total = 0
    for leaf in unit.leaves:
        u = compute_utility(profile, state.leaves[leaf], state)
        if u is None:
            return None
        total += u
    return total


def _open_size(unit: Unit, state: ChainState) -> int:
    return sum(1 for leaf in unit.leaves if leaf not in state.done)


def _conflicts(unit: Unit, groups: set[tuple[str, str]]) -> bool:
    """True when taking ``unit`` would put the robot under two children of one CN task."""
    held = dict(groups)
    return any(cn in held and held[cn] != child for cn, child in unit.groups)


def _root_complete(state: ChainState, root: str) -> bool:
    units = [u for u in state.units.values() if u.root == root]
    return all(get_winner(state.bids.get(u.id, {})) is not None for u in units)


def plan_moves(
    state: ChainState, profile: RobotProfile, abandoned: frozenset[str] = frozenset()
) -> list[dict[str, Any]]:
    """The bids and withdrawals the robot makes on this state (empty when content)."""
    me = profile.name
    if me not in state.members or me in state.paused:  # (paused: it bids once resumed)
        return []
    values = {}
    for unit in state.units.values():
        v = unit_value(profile, unit, state)
        if v is not None:
            values[unit.id] = v
    moves: list[dict[str, Any]] = []
    held: list[Unit] = []
    for unit_id in sorted(state.bids):
        book = state.bids[unit_id]
        bid_unit = state.units.get(unit_id)
        if me not in book or bid_unit is None or _open_size(bid_unit, state) == 0:
            continue
        winner = get_winner(book)
        keep = (
            winner is not None
            and winner[0] == me
            and values.get(unit_id, 0) > 0
            and bid_unit.root not in abandoned
        )
        if keep:
            held.append(bid_unit)
        else:
            moves.append({"kind": "withdraw", "task": unit_id, "robot": me})
    capacity = max(profile.max_tasks, 0)
    held.sort(key=lambda u: (-values[u.id], u.id))
    load = 0
    kept: list[Unit] = []
    for unit in held:  # capacity shrank: keep the best that fit, give up the rest
        size = _open_size(unit, state)
        if load + size <= capacity:
            kept.append(unit)
            load += size
        else:
            moves.append({"kind": "withdraw", "task": unit.id, "robot": me})
    groups = {g for u in kept for g in u.groups}
    candidates = []
    for unit_id, v in values.items():
        unit = state.units[unit_id]
        if v <= 0 or unit in kept or unit.root in abandoned or _open_size(unit, state) == 0:
            continue
        if any(leaf in state.done for leaf in unit.leaves):
            continue
        if any(state.assigned.get(leaf, me) != me for leaf in unit.leaves):
            continue  # another robot's assigned work: not for the taking
        if any(me in state.failed.get(leaf, frozenset()) for leaf in unit.leaves):
            continue
        others = {r: b for r, b in state.bids.get(unit_id, {}).items() if r != me}
        if _beats(v, me, get_winner(others)):
            candidates.append((-v, unit_id))
    for neg_v, unit_id in sorted(candidates):
        unit = state.units[unit_id]
        size = _open_size(unit, state)
        if load + size > capacity or _conflicts(unit, groups):
            continue
        moves.append({"kind": "bid", "task": unit_id, "value_milli": -neg_v, "robot": me})
        load += size
        groups.update(unit.groups)
    return moves


def wants_to_agree(state: ChainState, profile: RobotProfile) -> bool:
    me = profile.name
    return (
        me in state.members
        and me not in state.agreed
        and me not in state.paused
        and bool(state.tasks)
    )


def stalled_roots(state: ChainState, me: str) -> set[str]:
    """Roots where the robot holds a unit but which stay incomplete though every other
    robot has agreed on the current state (nobody else will move)."""
    others = [r for r in state.active_robots() if r != me]
    if not set(others) <= state.agreed:
        return set()
    mine = {
        state.units[u].root
        for u, book in state.bids.items()
        if u in state.units and (w := get_winner(book)) is not None and w[0] == me
    }
    return {root for root in mine if not _root_complete(state, root)}


@dataclass(slots=True)
class Allocator:
    """One robot's market allocator on one chain."""

    profile: RobotProfile
    state: ChainState | None = None
    in_flight: bool = False
    abandoned: set[str] = field(default_factory=set)

    def on_event(self, event: Committed | ProfileChanged | Any) -> list[SubmitTxs]:
        if isinstance(event, Committed):
            self.state = event.state
            self.in_flight = event.in_flight
        elif isinstance(event, ProfileChanged):
            self.profile = event.profile
        return self._step()

    def _step(self) -> list[SubmitTxs]:
        if self.in_flight or self.state is None:
            return []
        moves = plan_moves(self.state, self.profile, frozenset(self.abandoned))
        if not moves:
            stalled = stalled_roots(self.state, self.profile.name)
            if stalled:
                self.abandoned |= stalled
                moves = plan_moves(self.state, self.profile, frozenset(self.abandoned))
        if not moves and wants_to_agree(self.state, self.profile):
            moves = [{"kind": "agree", "basis": self.state.last_change}]
        if not moves:
            return []
        self.in_flight = True
        return [SubmitTxs(tuple(moves))]
