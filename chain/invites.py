"""Who a daemon is, and how a robot is invited to a chain.

A peer card is a daemon's signed claim of its name, public key and kind; the organisation
resolves a robot's name to its key from the card before it shares a chain with it. An
invitation is signed by the organisation, names one robot and carries the chain's genesis
block, so the robot can verify the chain it joins from the first block on. The robot
accepts an invitation only from an organisation it trusts (``trusts``): one of the keys in
its ``organisations``, or, when that list is empty, the first organisation that invites it
(remembered in its store).
"""

from __future__ import annotations

from dataclasses import dataclass

from chain.crypto import Signer, verify
from chain.encoding import TAG_INVITE, TAG_PEER, decode, encode, sign_input
from chain.exceptions import EncodingError, InvalidBlock
from chain.model import KIND_ORGANISATION, KIND_ROBOT, CommittedBlock, Member, is_name
from chain.rules import genesis_state
from chain.store import BlockStore
from chain.wire import MAX_BLOCK_BYTES, Kind, decode_message


@dataclass(frozen=True)
class Invite:
    chain_id: str
    org: Member
    genesis: CommittedBlock
    raw: bytes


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


def invite_bytes(signer: Signer, chain_id: str, robot: str, genesis: bytes) -> bytes:
    body = {
        "chain": chain_id,
        "robot": robot,
        "org": {"name": signer.name, "key": signer.public_key},
        "genesis": decode(genesis, max_size=MAX_BLOCK_BYTES),
    }
    return encode({"invite": body, "signature": signer.sign(sign_input(TAG_INVITE, body))})


def parse_invite(data: bytes, me: str) -> Invite:
    """An invitation for ``me``, its signature and its genesis verified; it must come from
    the chain's creator."""
    obj = decode_message(Kind.INVITE, data)
    body = obj["invite"]
    if set(body) != {"chain", "robot", "org", "genesis"}:
        raise EncodingError("invitation body malformed")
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
    return Invite(body["chain"], Member(org["name"], org["key"], KIND_ORGANISATION), genesis, data)


def trusts(org: Member, trusted: set[str], store: BlockStore) -> tuple[bool, bool]:
    """Whether a robot accepts invitations from ``org``, and whether it just started to
    (trust on first use, when ``trusted`` is empty)."""
    if trusted:
        return org.key in trusted, False
    first = store.get("trusted_org")
    if first is None:
        store.set("trusted_org", org.key)
        return True, True
    return first == org.key, False
