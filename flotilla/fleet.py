"""The fleet as the operators' page shows it: each robot's signed status.

A robot publishes its capabilities, capacity and position on
``flotilla/v1/chain/<id>/status/<name>`` of each chain it is a member of, sealed with that
chain's key (``chain.privacy``: only the chain's members read it), every few seconds and
whenever they change (unless ``publish_status = false``), and answers queries for it.
A daemon that follows the fleet keeps the latest verified status of each robot; a status
not signed by the key the chain knows for a robot of that name is rejected, and one made
before the status held (its ``at_ms``, the robot's clock) is a copy sent again, and
ignored. The statuses are for display only: no chain rule reads them.

The organisation follows the fleet all the time. A robot follows it only while its own
``/fleet`` is read (``watch``: the operator's page on that robot), and for ``WATCH_MS``
after: N robots each opening and verifying N statuses every few seconds would cost a
fleet of 100 a core of its processors at rest.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from chain.crypto import verify
from chain.encoding import TAG_STATUS, encode, sign_input
from chain.exceptions import ChainError, EncodingError, InvalidSignature
from chain.model import KIND_ROBOT, CommittedBlock, is_int, is_name
from chain.node import Node
from chain.replica import Replica
from chain.wire import Kind, chain_of_key, decode_message, key_chain, key_intersects, last_part

STATUS_EVERY_MS = 5000
WATCH_MS = 30_000  # a robot follows the fleet this long after its /fleet was last read

StatusProvider = Callable[[], dict[str, Any]]


def _malformed(body: dict[str, Any]) -> str | None:
    """What is wrong with the fields of a status the operators' page reads, or None: a
    robot signs its own, and one that does not add up must not break ``/fleet`` for all
    (fields it does not know, a later version's, are kept and not read)."""
    position = body.get("position_milli", [0, 0])
    capabilities = body.get("capabilities", [])
    if not (isinstance(position, list) and len(position) == 2 and all(map(is_int, position))):
        return "position_milli must be two integers"
    if not is_int(body.get("cost_per_unit_milli", 0)):
        return "cost_per_unit_milli must be an integer"
    max_tasks = body.get("max_tasks", 0)
    if not is_int(max_tasks) or max_tasks < 0:
        return "max_tasks must be a non-negative integer"
    if not isinstance(capabilities, list) or not all(isinstance(c, str) for c in capabilities):
        return "capabilities must be a list of names"  # (as its config has them: any text)
    if not isinstance(body.get("kind", ""), str):
        return "kind must be a string"
    at = body.get("at_ms", 0)
    if not is_int(at) or at < 0:
        return "at_ms must be a non-negative integer"
    return None


class Fleet:
    def __init__(self, node: Node, provider: StatusProvider | None = None) -> None:
        self.node = node
        self.provider = provider
        self.statuses: dict[str, dict[str, Any]] = {}  # robot name -> latest verified status
        self._told: set[str] = set()  # the chains this robot told its status since it started
        self._subscribed: Any = None  # the subscription to every robot's status, if any
        self._read_ms = 0  # when this robot's fleet was last read
        self._waiting: list[Callable[[], None]] | None = None  # reads until the pull is in
        self.heard_ms: dict[str, int] = {}  # robot -> when its last status arrived
        self.since_ms: dict[str, int] = {}  # robot -> when it last came or went (liveliness)

    @property
    def following(self) -> bool:
        return self._subscribed is not None

    def start(self) -> None:
        node = self.node
        t = node.transport
        if node.kind == KIND_ROBOT:
            t.serve(key_chain("*", f"status/{node.name}"), node.guard(self._serve))
            node.observers.append(self._on_block)
            node.caught_up_watchers.append(lambda rep: self.publish())
        else:
            self._follow()
        # A peer that appears is asked for its own status only: a fleet coming up would
        # otherwise have every daemon ask every other at every arrival (N³ replies).
        node.peer_watchers.append(self._on_peer)
        self._every()

    def _on_peer(self, peer: str, alive: bool) -> None:
        self.since_ms[peer] = self.node.clock.now_ms()
        if alive and self.following:
            self.pull(peer)

    def _follow(self) -> None:
        node = self.node
        self._subscribed = node.transport.subscribe(
            key_chain("*", "status/*"), node.guard(self._on_status)
        )
        self._waiting = []

        def answered() -> None:
            waiting, self._waiting = self._waiting or [], None
            for then in waiting:
                then()

        self.pull(then=answered)

    def watch(self, then: Callable[[], None]) -> None:
        """The fleet is being read: follow it (a robot, for ``WATCH_MS`` from now), and
        call ``then`` once the statuses are in (at once if they already were)."""
        node = self.node
        self._read_ms = node.clock.now_ms()
        if not self.following:
            self._follow()
            node.later(WATCH_MS, self._unwatch)
        if self._waiting is not None:
            self._waiting.append(then)  # the others' answers are on their way
        else:
            then()

    def _unwatch(self) -> None:
        node = self.node
        if self._subscribed is None:
            return
        idle = node.clock.now_ms() - self._read_ms
        if idle < WATCH_MS:
            node.later(WATCH_MS - idle, self._unwatch)
            return
        self._subscribed.undeclare()
        self._subscribed = None
        mine = self.statuses.get(node.name)
        self.statuses = {node.name: mine} if mine is not None else {}

    def _every(self) -> None:
        self.publish()
        self.node.later(STATUS_EVERY_MS, self._every)

    def status_bytes(self) -> bytes | None:
        if self.provider is None:
            return None
        signer = self.node.signer
        # When it was made (this robot's clock): a copy of an older one, sent again by a
        # member holding the chain key, is not taken over a newer one (``_on_status``).
        at = self.node.clock.now_ms()
        body = {"name": signer.name, "key": signer.public_key, "at_ms": at, **self.provider()}
        self.statuses[signer.name] = body  # its own, whether it follows the fleet or not
        self.heard_ms[signer.name] = self.node.clock.now_ms()
        return encode({"status": body, "signature": signer.sign(sign_input(TAG_STATUS, body))})

    def _sealed(self, chain_expr: str = "*") -> list[tuple[str, bytes]]:
        """This robot's status sealed for each chain it is a member of (and ``chain_expr``
        names)."""
        data = self.status_bytes()
        node = self.node
        if data is None:
            return []
        out = []
        for rep in node.replicas.values():
            if rep.private or not node.is_member(rep):
                continue
            if not key_intersects(chain_expr, rep.chain_id):
                continue
            sealed = node.sealing.seal(rep, f"status/{node.name}", data)
            if sealed is not None:
                out.append(sealed)
        return out

    def publish(self) -> None:
        for key, data in self._sealed():
            self.node.transport.publish(key, data)

    def _on_block(self, rep: Replica, cblock: CommittedBlock, live: bool) -> None:
        """A chain this robot just became a member of hears its status at once."""
        if not (live and rep.caught_up):
            return  # (it tells the chain once it has caught up)
        if rep.local_id not in self._told and self.node.is_member(rep):
            self._told.add(rep.local_id)
            self.publish()

    def _serve(self, key: str, params: dict[str, str]) -> list[tuple[str, bytes]]:
        parts = key.split("/")
        return self._sealed(parts[3] if len(parts) > 3 else "*")

    def _on_status(self, key: str, data: bytes) -> None:
        node = self.node
        if not self.following:
            return  # (one still on its way when this robot stopped following)
        rep = node.replicas.get(chain_of_key(key) or "")
        if rep is None or rep.private:
            return
        plain = node.sealing.open(rep, key, data, Kind.STATUS)
        if plain is None:
            return
        try:
            obj = decode_message(Kind.STATUS, plain)
            body = obj["status"]
            wrong = "name" if not is_name(body.get("name")) else _malformed(body)
            if wrong is not None:
                raise EncodingError(f"status body malformed: {wrong}")
            verify(str(body.get("key")), obj["signature"], sign_input(TAG_STATUS, body))
        except (ChainError, InvalidSignature) as exc:
            node.reject("status", str(exc))
            return
        if body["name"] != last_part(key):
            node.reject("status", f"status for {body['name']} on another robot's key {key}")
            return
        member = rep.state.members.get(body["name"])
        if member is None:
            # Sealed with the chain's key, so from a member this copy does not know yet:
            # it is behind (the robot tells its status again every few seconds).
            node.metrics["ignored-status"] += 1
            return
        if member.key != body["key"] or member.kind != KIND_ROBOT:
            node.reject("status", f"status for {body['name']}: not a robot of {rep.local_id}")
            return
        last = self.statuses.get(body["name"], {}).get("at_ms")
        if last is not None and body.get("at_ms", -1) < last:
            node.metrics["ignored-status"] += 1  # older than the one held: sent again
            return
        self.statuses[body["name"]] = dict(body)
        self.heard_ms[body["name"]] = node.clock.now_ms()

    def pull(self, robot: str = "*", then: Callable[[], None] | None = None) -> None:
        """Ask for ``robot``'s status on every chain (``*``: every robot's); ``then``
        once the answers are in."""

        def take(replies: list[tuple[str, bytes]]) -> None:
            try:
                for key, data in replies:
                    self._on_status(key, data)
            finally:
                if then is not None:
                    then()

        if robot != "*" and (robot == self.node.name or not is_name(robot)):
            if then is not None:
                then()
            return
        self.node.transport.query(
            key_chain("*", f"status/{robot}"), self.node.guard(take), timeout_ms=2000
        )
