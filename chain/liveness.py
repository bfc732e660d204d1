"""A validator's eyes on the robots: it reports the ones it has lost sight of.

Zenoh's liveliness tokens tell a daemon within milliseconds that a peer's process died,
and within about a second (the link lease) that it froze or was cut off. A validator that
has not seen a robot member for ``lost_after_ms`` posts ``liveness(robot, alive=false)``;
when it sees the robot again before the chain declared it lost, it takes its report back
(``alive=true``). Whether a robot is lost is then decided by the chain alone: a quorum of
the validators' reports (``chain.rules``), so one validator's clock or view decides
nothing, and every peer derives the same allocation.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from chain.exceptions import ChainError
from chain.model import KIND_ROBOT

if TYPE_CHECKING:
    from chain.node import Node
    from chain.replica import Replica

LOST_AFTER_MS = 1500


class Watch:
    def __init__(self, node: Node, lost_after_ms: int = LOST_AFTER_MS) -> None:
        self.node = node
        self.lost_after_ms = lost_after_ms
        self.gone_since: dict[str, int] = {}
        self.started_ms = 0

    def start(self) -> None:
        self.started_ms = self.node.clock.now_ms()
        self.node.peer_watchers.append(self.on_peer)

    def on_peer(self, peer: str, alive: bool) -> None:
        if alive:
            self.gone_since.pop(peer, None)
        else:
            self.gone_since[peer] = self.node.clock.now_ms()
        self.node.later(0 if alive else self.lost_after_ms + 1, self.check)

    def check(self) -> None:
        for rep in list(self.node.replicas.values()):
            if self.node.is_validator(rep) and self.node.is_member(rep):
                self._check(rep)

    def _check(self, rep: Replica) -> None:
        node, state = self.node, rep.state
        now = node.clock.now_ms()
        pending = {
            (tx.payload.get("robot"), tx.payload.get("alive"))
            for tx, _ in rep.outbox.values()
            if tx.payload.get("kind") == "liveness"
        }
        reports = []
        for robot, member in sorted(state.members.items()):
            if member.kind != KIND_ROBOT or robot == node.name or robot in state.lost:
                continue
            reported = node.name in state.suspicions.get(robot, frozenset())
            if robot in node.peers_alive:
                if reported and (robot, True) not in pending:
                    reports.append({"kind": "liveness", "robot": robot, "alive": True})
                continue
            since = self.gone_since.get(robot, self.started_ms)
            if now - since >= self.lost_after_ms and not reported and (robot, False) not in pending:
                reports.append({"kind": "liveness", "robot": robot, "alive": False})
        if reports:
            try:
                node.submit(rep.local_id, reports)
            except ChainError as exc:  # the state moved under us: the next check retries
                node.log.info("liveness report on %s not sent: %s", rep.local_id, exc)
            else:
                for report in reports:
                    node.log.info(
                        "%s: %s %s",
                        rep.local_id,
                        report["robot"],
                        "seen again" if report["alive"] else "lost from sight",
                    )
