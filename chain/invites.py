"""Who a daemon is, and how a robot is invited to a chain.

A peer card is a daemon's signed claim of its name, public key and kind (a robot shows
it when it enrols, ``chain.enrol``; the organisation shows its own in answer). An
invitation is signed by the organisation, names one robot and carries the chain's genesis
block, so the robot can verify the chain it joins from the first block on, and the chain's
newest key (``chain.privacy``); the whole invitation is sealed to the robot's key, so
nobody else learns of the chain or its key from it. The robot
accepts an invitation only from an organisation it trusts (``trusts``): one of the keys in
its ``organisations``, or one it enrolled with (``chain.enrol``).
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from chain.crypto import Signer, verify
from chain.encoding import TAG_INVITE, TAG_PEER, decode, encode, sign_input
from chain.exceptions import (
    ChainError,
    EncodingError,
    InvalidBlock,
    InvalidSignature,
)
from chain.model import KIND_ORGANISATION, KIND_ROBOT, CommittedBlock, Member, is_name
from chain.rules import genesis_state
from chain.store import BlockStore
from chain.wire import (
    MAX_BLOCK_BYTES,
    PREFIX,
    Kind,
    decode_message,
    key_invite,
    key_invites,
    key_peer,
)

if TYPE_CHECKING:
    from chain.node import Node
    from chain.replica import Replica


@dataclass(frozen=True)
class Invite:
    chain_id: str
    org: Member
    genesis: CommittedBlock
    raw: bytes  # the signed invitation, unsealed
    key: tuple[int, bytes] | None = None  # the chain key it carries: (epoch, key)


def card_bytes(signer: Signer, kind: str) -> bytes:
    body = {"name": signer.name, "key": signer.public_key, "kind": kind}
    return encode({"card": body, "signature": signer.sign(sign_input(TAG_PEER, body))})


def parse_card(data: bytes) -> Member:
    """The member a signed peer card claims to be (the signature checked)."""
    obj = decode_message(Kind.CARD, data)
    body = obj["card"]
    if set(body) != {"name", "key", "kind"}:
        raise EncodingError("peer card body malformed")
    verify(body["key"], obj["signature"], sign_input(TAG_PEER, body))
    if not is_name(body["name"]) or body["kind"] not in (KIND_ROBOT, KIND_ORGANISATION):
        raise EncodingError("peer card name or kind malformed")
    return Member(body["name"], body["key"], body["kind"])


def invite_bytes(
    signer: Signer, chain_id: str, robot: str, genesis: bytes, key: tuple[int, bytes]
) -> bytes:
    """The signed invitation (seal it to the robot before it leaves: ``chain.privacy``)."""
    body = {
        "chain": chain_id,
        "robot": robot,
        "org": {"name": signer.name, "key": signer.public_key},
        "genesis": decode(genesis, max_size=MAX_BLOCK_BYTES),
        "chain_key": {"epoch": key[0], "key": key[1].hex()},
    }
    return encode({"invite": body, "signature": signer.sign(sign_input(TAG_INVITE, body))})


def _chain_key(obj: object) -> tuple[int, bytes]:
    if (
        not isinstance(obj, dict)
        or set(obj) != {"epoch", "key"}
        or not isinstance(obj["epoch"], int)
        or isinstance(obj["epoch"], bool)
        or not 0 <= obj["epoch"] < 2**32
        or not isinstance(obj["key"], str)
        or not _KEY_HEX.match(obj["key"])
    ):
        raise EncodingError("invitation chain key malformed")
    return obj["epoch"], bytes.fromhex(obj["key"])


def parse_invite(data: bytes, me: str) -> Invite:
    """An invitation for ``me``, its signature and its genesis verified; it must come from
    the chain's creator."""
    obj = decode_message(Kind.INVITE, data)
    body = obj["invite"]
    # (invitations kept from before chains were sealed carry no chain key)
    if set(body) - {"chain_key"} != {"chain", "robot", "org", "genesis"}:
        raise EncodingError("invitation body malformed")
    key = _chain_key(body["chain_key"]) if "chain_key" in body else None
    org = body["org"]
    if not isinstance(org, dict) or set(org) != {"name", "key"}:
        raise EncodingError("invitation org malformed")
    verify(org["key"], obj["signature"], sign_input(TAG_INVITE, body))
    if body["robot"] != me:
        raise InvalidBlock(f"invitation is for {body['robot']}, not {me}")
    genesis = CommittedBlock.from_json(body["genesis"])
    genesis_state(genesis)  # verifies the genesis block and its certificate
    info = genesis.block.genesis
    if info is None or (info.creator.name, info.creator.key) != (org["name"], org["key"]):
        raise InvalidBlock("invitation comes from someone other than the chain's creator")
    if info.chain_id != body["chain"]:
        raise InvalidBlock("invitation chain id does not match its genesis")
    org_member = Member(org["name"], org["key"], KIND_ORGANISATION)
    return Invite(body["chain"], org_member, genesis, data, key)


_KEY_HEX = re.compile(r"[0-9a-f]{64}\Z")
LEGACY_TRUSTED = "trusted_org"  # trusted on first use before enrolment: still honoured
ENROLLED = "enrolled_orgs"


def enrolled_orgs(store: BlockStore) -> set[str]:
    """The organisation keys a robot enrolled with (``chain.enrol``), and the one it trusted
    on first use before enrolment existed."""
    keys = set(json.loads(store.get(ENROLLED) or "[]"))
    legacy = store.get(LEGACY_TRUSTED)
    if legacy is not None:
        keys.add(legacy)
    return keys


def trusted_keys(configured: Iterable[str], store: BlockStore) -> set[str]:
    """The organisation keys a robot takes invitations from: those in its
    ``organisations`` and those it enrolled with. Nobody else: no trust on first use."""
    return set(configured) | enrolled_orgs(store)


def trusts(org: Member, configured: Iterable[str], store: BlockStore) -> bool:
    return org.key in trusted_keys(configured, store)


class Invitations:
    """Both ends of invitations, on one daemon: an organisation serves its peer card and
    invitations and pushes them when it shares a chain; a robot takes the ones it trusts
    (joining on its own unless ``auto_join`` is off) and asks for them when it starts or
    sees a peer appear."""

    def __init__(self, node: Node) -> None:
        self.node = node

    def start(self) -> None:
        node, t = self.node, self.node.transport
        t.serve(key_peer(node.name), node.guard(self._serve_card))
        if node.kind == KIND_ORGANISATION:
            t.serve(key_invites("*", node.name), node.guard(self._serve_invites))
        else:
            t.subscribe(key_invite(node.name), node.guard(self._on_invite))
            self.pull()

    def load(self, chain_id: str, meta: dict[str, Any]) -> None:
        node = self.node
        try:
            invite = parse_invite(bytes.fromhex(meta["invite"]), node.name)
        except (ChainError, ValueError, KeyError) as exc:
            node.log.warning("stored invitation %s unreadable: %s", chain_id, exc)
            return
        node.invites[chain_id] = invite
        if meta.get("left"):
            node.left.add(chain_id)

    def _serve_card(self, key: str, params: dict[str, str]) -> list[tuple[str, bytes]]:
        return [(key_peer(self.node.name), card_bytes(self.node.signer, self.node.kind))]

    def invitation(self, rep: Replica, robot: str) -> bytes | None:
        """The invitation of ``robot``, sealed to it (None: not a member, or no key)."""
        node = self.node
        newest = node.sealing.newest(rep)
        if newest is None:
            return None
        genesis = node.store.blocks(rep.local_id, 0, 1)[0]
        return node.sealing.seal_for(
            rep, robot, invite_bytes(node.signer, rep.chain_id, robot, genesis, newest)
        )

    def push(self, rep: Replica, robots: list[str]) -> None:
        for robot in robots:
            data = self.invitation(rep, robot)
            if data is not None:
                self.node.transport.publish(key_invite(robot), data)

    def on_block(self, rep: Replica, cblock: CommittedBlock) -> None:
        """The organisation invites the robots a committed ``share`` names, and a robot it
        gave a new key (``rekey``)."""
        if rep.state.creator != self.node.name:
            return
        for tx in cblock.block.txs:
            if tx.payload.get("kind") == "share":
                self.push(rep, [m["name"] for m in tx.payload["members"]])
            elif tx.payload.get("kind") == "rekey":
                self.push(rep, [tx.payload["member"]])

    def _serve_invites(self, key: str, params: dict[str, str]) -> list[tuple[str, bytes]]:
        node = self.node
        parts = key.split("/")
        robot = parts[3] if len(parts) > 3 else ""
        if not is_name(robot):
            return []
        out = []
        for rep in node.replicas.values():
            if rep.private or rep.state.creator != node.name:
                continue
            member = rep.state.members.get(robot)
            data = self.invitation(rep, robot) if member and member.kind == KIND_ROBOT else None
            if data is not None:
                out.append((key_invites(robot, node.name), data))
        return out

    def _on_invite(self, key: str, data: bytes) -> None:
        self.take(data)

    def take(self, sealed: bytes) -> None:
        node = self.node
        try:
            data = node.sealing.boxes.open(sealed, max_size=MAX_BLOCK_BYTES)
            invite = parse_invite(data, node.name)
        except (ChainError, InvalidSignature) as exc:
            node.reject("invite", str(exc))
            return
        if not trusts(invite.org, node.trusted_orgs, node.store):
            node.reject(
                "invite",
                f"organisation {invite.org.name} ({invite.org.key[:16]}...) is not trusted: "
                "enrol this robot with it (flotilla enrol join) or list its key in organisations",
            )
            return
        rep = node.replicas.get(invite.chain_id)
        if rep is not None:
            if invite.key is not None and invite.key[0] not in rep.keys:
                node.sealing.keep(rep, *invite.key)  # e.g. a chain sealed since we joined
            node.sync(rep)
            return
        if invite.chain_id not in node.invites:
            node.invites[invite.chain_id] = invite
            node.store.put_chain(invite.chain_id, {"invite": data.hex()})
            node.log.info("invited to %s by %s", invite.chain_id, invite.org.name)
        if node.auto_join and invite.chain_id not in node.left:
            node.join(invite.chain_id)

    def pull(self, org: str = "*") -> None:
        """Ask ``org`` (``*``: every organisation) for this robot's invitations."""
        node = self.node

        def take(replies: list[tuple[str, bytes]]) -> None:
            for _key, data in replies:
                self.take(data)

        if org != "*" and not is_name(org):
            return
        selector = f"{PREFIX}/invites/{node.name}/{org}"
        node.transport.query(selector, node.guard(take), timeout_ms=2000)
