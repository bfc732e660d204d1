"""The robot's embedded allocator, wired to its node.

After every committed block on a chain the robot is a member of, the chain's ``Allocator``
gets ``Committed(state, in_flight)`` and answers with transactions to submit (bids,
withdrawals, agree). ``PATCH /robot`` feeds ``ProfileChanged`` to every allocator, which
re-plans (a robot whose capacity shrank withdraws its worst tasks).
"""

from __future__ import annotations

import logging
from dataclasses import replace
from typing import Any

from alloc.allocation import get_holders
from alloc.market import Allocator, Committed, Effect, ProfileChanged, SubmitTxs
from alloc.utility import RobotProfile, get_playable_roles
from chain.exceptions import ChainError
from chain.node import Node, PeerLog, Replica

_log = logging.getLogger("flotilla.robot")


class RobotAgent:
    def __init__(self, node: Node, profile: RobotProfile) -> None:
        self.node = node
        self.profile = profile
        self.allocators: dict[str, Allocator] = {}
        self.log = PeerLog(_log, {"peer": node.name})
        node.commit_hooks.append(self.on_commit)

    def _allocator(self, rep: Replica) -> Allocator:
        alloc = self.allocators.get(rep.local_id)
        if alloc is None:
            alloc = self.allocators[rep.local_id] = Allocator(self.profile)
        return alloc

    def on_commit(self, rep: Replica) -> None:
        if rep.private or self.node.name not in rep.state.members:
            return
        event = Committed(rep.state, in_flight=self.node.has_outbox(rep.local_id))
        self._execute(rep, self._allocator(rep).on_event(event))

    def kick(self) -> None:
        """Plan on every chain as it is now (at start-up, after a reload)."""
        for rep in list(self.node.replicas.values()):
            self.on_commit(rep)

    def update(self, **changes: Any) -> RobotProfile:
        self.profile = replace(self.profile, **changes)
        for local_id, alloc in list(self.allocators.items()):
            rep = self.node.replicas.get(local_id)
            if rep is None:
                del self.allocators[local_id]
                continue
            alloc.on_event(Committed(rep.state, in_flight=self.node.has_outbox(local_id)))
            self._execute(rep, alloc.on_event(ProfileChanged(self.profile)))
        return self.profile

    def _execute(self, rep: Replica, effects: list[Effect]) -> None:
        for effect in effects:
            if isinstance(effect, SubmitTxs):
                try:
                    self.node.submit(rep.local_id, list(effect.payloads))
                except ChainError as exc:
                    # The state moved under the plan; the next commit re-plans.
                    self.log.warning("allocator move refused on %s: %s", rep.local_id, exc)
                    self._allocator(rep).in_flight = False

    def held(self) -> dict[str, list[str]]:
        out: dict[str, list[str]] = {}
        for local_id, rep in self.node.replicas.items():
            holders = get_holders(rep.state)
            mine = [leaf for leaf, (robot, _) in holders.items() if robot == self.node.name]
            if mine:
                out[local_id] = sorted(mine)
        return out

    def describe(self) -> dict[str, Any]:
        p = self.profile
        return {
            "name": p.name,
            "capabilities": sorted(p.capabilities),
            "max_tasks": p.max_tasks,
            "position": list(p.position),
            "cost_per_unit": p.cost_per_unit,
            "roles": {
                local_id: get_playable_roles(p, rep.state.roles)
                for local_id, rep in self.node.replicas.items()
            },
            "tasks": self.held(),
            "done": {
                local_id: sorted(leaf for leaf, r in rep.state.done.items() if r == p.name)
                for local_id, rep in self.node.replicas.items()
                if any(r == p.name for r in rep.state.done.values())
            },
        }
