"""Enrolment: a robot and its organisation learn each other's keys by an explicit act, not
by trusting whoever speaks first.

1. The organisation issues a one-time code for a robot's name (``Enrolments.issue``: its
   SHA-256, the key both sides MAC with, kept with an expiry in the store, which is the
   daemon's alone) and the operator hands it to the robot.
2. The robot proves it holds the code without sending it: it asks the organisation's
   enrolment queryable (``flotilla/v1/enrol/<org>/<robot>``) with its signed peer card and
   an HMAC-SHA256 of the card under the code.
3. The organisation checks the card and the proof (once: the code is then spent; before
   it expires; wrong proofs are refused and counted), pins the robot's key to its name and
   answers with its own signed card and an HMAC of it under the code.
4. The robot checks the answer's signature and MAC (an organisation without the code, an
   impostor, gets nowhere) and from then on takes invitations from that key (and from any
   key in its ``organisations``), from no other.

An operator who already knows the keys can skip the code: ``Enrolments.pin`` (the
organisation side, ``flotilla enrol pin``) and the robot's ``organisations`` setting.
Everything here is checked like any other message from the network: bad input is refused,
logged and counted, never raised into the daemon.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from chain.crypto import is_public_key
from chain.encoding import decode, encode
from chain.exceptions import ChainError, Conflict, EncodingError, InvalidSignature, NotFound
from chain.invites import ENROLLED, card_bytes, parse_card
from chain.model import KIND_ORGANISATION, KIND_ROBOT, Member, is_name
from chain.wire import MAX_SMALL_BYTES, PREFIX

if TYPE_CHECKING:
    from chain.node import Node


def key_enrol(org: str, robot: str) -> str:
    return f"{PREFIX}/enrol/{org}/{robot}"


def new_code(random_bytes: Callable[[int], bytes]) -> str:
    """A one-time code a person can read out: 120 random bits, base32 in groups of four."""
    text = base64.b32encode(random_bytes(15)).decode()
    return "-".join(text[i : i + 4] for i in range(0, len(text), 4))


def secret_of(code: str) -> str:
    """What the organisation keeps of a code (and both sides MAC with): the SHA-256 of the
    code as typed, case, spaces and dashes aside."""
    plain = "".join(c for c in code.upper() if c.isalnum())
    return hashlib.sha256(plain.encode()).hexdigest()


def mac(secret: str, data: bytes, role: str) -> str:
    """HMAC-SHA256 of ``data`` under ``secret``, for ``role`` ("robot": its proof; "org": the
    answer), so that one can never be passed off as the other."""
    return hmac.new(secret.encode(), role.encode() + b"\0" + data, hashlib.sha256).hexdigest()


def same(expected: str, given: object) -> bool:
    """``given`` is ``expected``, compared in constant time, whatever ``given`` is."""
    return isinstance(given, str) and hmac.compare_digest(
        expected.encode(), given.encode("utf-8", "replace")
    )


@dataclass(frozen=True)
class Enrolled:
    organisation: Member


class Enrolments:
    """The organisation's side: codes issued, robots pinned, the enrolment queryable."""

    def __init__(self, node: Node, wall_ms: Callable[[], int] | None = None) -> None:
        self.node = node
        # Codes outlive restarts, so they expire by the wall clock, not the node's.
        self.wall_ms = wall_ms or (lambda: int(time.time() * 1000))

    def start(self) -> None:
        if self.node.kind == KIND_ORGANISATION:
            self.node.transport.serve(key_enrol(self.node.name, "*"), self.node.guard(self._serve))

    def issue(self, robot: str, code: str, ttl_ms: int) -> None:
        """Remember ``code`` (hashed) for ``robot`` for ``ttl_ms``; a new code replaces the
        last one."""
        expires = self.wall_ms() + ttl_ms
        record = {"secret": secret_of(code), "expires_ms": expires}
        self.node.store.set(f"enrol-code/{robot}", json.dumps(record))

    def _spend(self, robot: str) -> None:
        self.node.store.set(f"enrol-code/{robot}", "")

    def pin(self, robot: str, key: str) -> None:
        self.node.store.set(f"pinned/{robot}", key)
        self.node.log.info("enrolled %s with key %s…", robot, key[:16])

    def pinned(self, robot: str) -> str | None:
        return self.node.store.get(f"pinned/{robot}")

    def pending(self, robot: str) -> dict[str, Any] | None:
        raw = self.node.store.get(f"enrol-code/{robot}")
        return dict(json.loads(raw)) if raw else None

    def code_pending(self, robot: str) -> bool:
        """Whether a code issued for ``robot`` waits to be used, not yet expired."""
        record = self.pending(robot)
        return record is not None and record["expires_ms"] >= self.wall_ms()

    def _serve(self, key: str, params: dict[str, str]) -> list[tuple[str, bytes]]:
        node = self.node
        robot = key.rsplit("/", 1)[-1]
        try:
            secret = self._check(robot, params)
        except _Refused as exc:
            node.reject("enrolment", f"{robot}: {exc}")
            return [(key, encode({"refused": str(exc)}))]
        card = card_bytes(node.signer, node.kind)
        return [(key, encode({"card": decode(card, max_size=MAX_SMALL_BYTES),
                              "mac": mac(secret, card, "org")}))]  # fmt: skip

    def _check(self, robot: str, params: dict[str, str]) -> str:
        """The secret the proof in ``params`` was made with, once checked and spent."""
        if not is_name(robot):
            raise _Refused("not a robot name")
        record = self.pending(robot)
        if record is None:
            raise _Refused("no enrolment code was issued for this robot (or it was used)")
        if self.wall_ms() > record["expires_ms"]:
            self._spend(robot)
            raise _Refused("the enrolment code has expired")
        try:
            card_data = bytes.fromhex(params.get("card", ""))
            card = parse_card(card_data)
        except (ValueError, ChainError, InvalidSignature) as exc:
            raise _Refused(f"peer card unreadable: {exc}") from None
        if card.name != robot or card.kind != KIND_ROBOT:
            raise _Refused(f"the card is {card.kind} {card.name}'s, not robot {robot}'s")
        secret = str(record["secret"])
        if not same(mac(secret, card_data, "robot"), params.get("proof", "")):
            # Counted (metrics) but never voiding the code: anyone on the mesh could then
            # void it, and 120 random bits need no lockout.
            raise _Refused("the proof does not match the code")
        self._spend(robot)
        self.pin(robot, card.key)
        return secret


class _Refused(Exception):
    pass


def enrol(node: Node, org: str, code: str, done: Callable[[Enrolled | Exception], None]) -> None:
    """The robot's side: prove ``code`` to organisation ``org``; ``done`` gets the
    organisation it now trusts, or the reason it does not."""
    card = card_bytes(node.signer, node.kind)
    secret = secret_of(code)
    proof = mac(secret, card, "robot")
    selector = f"{key_enrol(org, node.name)}?card={card.hex()};proof={proof}"

    def on_replies(replies: list[tuple[str, bytes]]) -> None:
        reasons = []
        for _key, data in replies:
            try:
                organisation = _answer(org, secret, data)
            except Exception as exc:  # any answer may be a forgery: the next one is tried
                reasons.append(str(exc) or type(exc).__name__)
                continue
            keys = set(json.loads(node.store.get(ENROLLED) or "[]")) | {organisation.key}
            node.store.set(ENROLLED, json.dumps(sorted(keys)))
            node.log.info("enrolled with %s (%s…)", org, organisation.key[:16])
            node.invitations.pull()
            done(Enrolled(organisation))
            return
        if not replies:
            done(NotFound(f"organisation {org} is not reachable"))
        else:
            done(Conflict(f"enrolment with {org} refused: {'; '.join(reasons)}"))

    node.transport.query(selector, node.guard(on_replies), timeout_ms=3000)


def _answer(org: str, secret: str, data: bytes) -> Member:
    obj = decode(data, max_size=MAX_SMALL_BYTES)
    if isinstance(obj, dict) and set(obj) == {"refused"}:
        raise ChainError(str(obj["refused"]))
    if not isinstance(obj, dict) or set(obj) != {"card", "mac"}:
        raise EncodingError("enrolment answer malformed")
    card = encode(obj["card"])
    member = parse_card(card)
    if not same(mac(secret, card, "org"), obj["mac"]):
        raise ChainError("the answer was not made with the code: not the organisation")
    if member.name != org or member.kind != KIND_ORGANISATION or not is_public_key(member.key):
        raise ChainError(f"the answer is from {member.kind} {member.name}, not organisation {org}")
    return member
