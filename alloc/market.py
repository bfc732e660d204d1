"""The robot's side of the paper's market mechanism, as a sans-IO state machine.

Each robot bids its utility for the best leaves it can play, up to its capacity
(``max_tasks``). It perceives the others' bids through the chain; when another robot holds
a leaf it bid for (outbid), it withdraws that bid and bids for the next best leaf it can
still win. When it has nothing left to do it posts ``agree`` with the height of the last
change it saw; the allocation is final once every robot has agreed on the same change.

Why it ends: a robot bids on a leaf only when its bid beats the current holder's, and a
holder withdraws only when its capacity shrinks, so with fixed capacities a leaf's winning
bid only rises and a robot never bids twice on the same leaf.

Events in, effects out (``Allocator.on_event``):
    Committed(state, in_flight)  a block was committed on the robot's copy of the chain;
                                 in_flight: some of the robot's own txs are not yet in it
    ProfileChanged(p)            capacity or position changed at run time
The only effect is ``SubmitTxs(payloads)``: the shell signs and sends them, in order.
The allocator acts only when none of its own transactions are in flight, so it always
plans on a state that already contains its previous moves.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from alloc.utility import RobotProfile, compute_utility
from chain.model import ChainState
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


Event = Committed | ProfileChanged
Effect = SubmitTxs


def _beats(value: int, name: str, holder: tuple[str, int] | None) -> bool:
    if holder is None:
        return True
    robot, best = holder
    return value > best or (value == best and name < robot)


def plan_moves(state: ChainState, profile: RobotProfile) -> list[dict[str, Any]]:
    """The bids and withdrawals the robot makes on this state (empty when content)."""
    me = profile.name
    if me not in state.members:
        return []
    moves: list[dict[str, Any]] = []
    utilities: dict[str, int] = {}
    for leaf in state.leaves.values():
        u = compute_utility(profile, leaf, state)
        if u is not None:
            utilities[leaf.id] = u
    held: list[str] = []
    for leaf_id in sorted(state.bids):
        book = state.bids[leaf_id]
        if me not in book or leaf_id in state.done:
            continue
        winner = get_winner(book)
        if winner is not None and winner[0] == me and utilities.get(leaf_id, 0) > 0:
            held.append(leaf_id)
        else:
            moves.append({"kind": "withdraw", "task": leaf_id, "robot": me})
    # Done leaves no longer use capacity: a robot holds a leaf until it reports it done.
    capacity = max(profile.max_tasks, 0)
    if len(held) > capacity:
        held.sort(key=lambda leaf: (utilities.get(leaf, 0), leaf))
        for leaf_id in held[: len(held) - capacity]:
            moves.append({"kind": "withdraw", "task": leaf_id, "robot": me})
        held = held[len(held) - capacity :]
    free = capacity - len(held)
    candidates = []
    for leaf_id, u in utilities.items():
        if u <= 0 or leaf_id in state.done or leaf_id in held:
            continue
        book = state.bids.get(leaf_id, {})
        others = {r: v for r, v in book.items() if r != me}
        if _beats(u, me, get_winner(others)):
            candidates.append((-u, leaf_id))
    for neg_u, leaf_id in sorted(candidates)[: max(free, 0)]:
        moves.append({"kind": "bid", "task": leaf_id, "value_milli": -neg_u, "robot": me})
    return moves


def wants_to_agree(state: ChainState, profile: RobotProfile) -> bool:
    return profile.name in state.members and profile.name not in state.agreed and bool(state.tasks)


@dataclass(slots=True)
class Allocator:
    """One robot's allocator on one chain."""

    profile: RobotProfile
    state: ChainState | None = None
    in_flight: bool = False

    def on_event(self, event: Event) -> list[Effect]:
        if isinstance(event, Committed):
            self.state = event.state
            self.in_flight = event.in_flight
        elif isinstance(event, ProfileChanged):
            self.profile = event.profile
        return self._step()

    def _step(self) -> list[Effect]:
        if self.in_flight or self.state is None:
            return []
        moves = plan_moves(self.state, self.profile)
        if not moves and wants_to_agree(self.state, self.profile):
            moves = [{"kind": "agree", "basis": self.state.last_change}]
        if not moves:
            return []
        self.in_flight = True
        return [SubmitTxs(tuple(moves))]
