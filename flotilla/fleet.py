"""The fleet as the operators' page shows it: each robot's signed status.

A robot publishes its capabilities, capacity and position on ``flotilla/v1/status/<name>``
every few seconds and whenever they change (unless ``publish_status = false``), and
answers queries for it. Every daemon keeps the latest verified status of each robot; a
status signed by a key other than the one a chain knows for that name is rejected. The
statuses are for display only: no chain rule reads them.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from chain.crypto import verify
from chain.encoding import TAG_STATUS, encode, sign_input
from chain.exceptions import ChainError, EncodingError, InvalidSignature
from chain.model import KIND_ROBOT, is_name
from chain.node import Node
from chain.wire import PREFIX, Kind, decode_message, key_status

STATUS_EVERY_MS = 5000

StatusProvider = Callable[[], dict[str, Any]]


class Fleet:
    def __init__(self, node: Node, provider: StatusProvider | None = None) -> None:
        self.node = node
        self.provider = provider
        self.statuses: dict[str, dict[str, Any]] = {}  # robot name -> latest verified status

    def start(self) -> None:
        t = self.node.transport
        t.subscribe(f"{PREFIX}/status/*", self._on_status)
        if self.node.kind == KIND_ROBOT:
            t.serve(key_status(self.node.name), self._serve)
        self.node.peer_watchers.append(lambda peer, alive: self.pull() if alive else None)
        self.pull()
        self._every()

    def _every(self) -> None:
        self.publish()
        self.node.later(STATUS_EVERY_MS, self._every)

    def status_bytes(self) -> bytes | None:
        if self.provider is None:
            return None
        signer = self.node.signer
        body = {"name": signer.name, "key": signer.public_key, **self.provider()}
        return encode({"status": body, "signature": signer.sign(sign_input(TAG_STATUS, body))})

    def publish(self) -> None:
        data = self.status_bytes()
        if data is not None:
            self.node.transport.publish(key_status(self.node.name), data)

    def _serve(self, key: str, params: dict[str, str]) -> list[tuple[str, bytes]]:
        data = self.status_bytes()
        return [] if data is None else [(key_status(self.node.name), data)]

    def _on_status(self, key: str, data: bytes) -> None:
        try:
            obj = decode_message(Kind.STATUS, data)
            body = obj["status"]
            if not is_name(body.get("name")):
                raise EncodingError("status body malformed")
            verify(str(body.get("key")), obj["signature"], sign_input(TAG_STATUS, body))
        except (ChainError, InvalidSignature) as exc:
            self.node.metrics["rejected-status"] += 1
            self.node.log.warning("rejected status: %s", exc)
            return
        known = self.node.known_key(body["name"])
        if known is not None and known != body["key"]:
            self.node.metrics["rejected-status"] += 1
            self.node.log.warning("rejected status for %s: not its key", body["name"])
            return
        self.statuses[body["name"]] = dict(body)

    def pull(self) -> None:
        def take(replies: list[tuple[str, bytes]]) -> None:
            for key, data in replies:
                self._on_status(key, data)

        self.node.transport.query(f"{PREFIX}/status/*", take, timeout_ms=2000)
