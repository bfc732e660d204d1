"""What travels on the wire: key expressions, size limits and one decoder per message kind.

Every message a daemon receives is decoded here and nowhere else: it is size-limited
before parsing, must be canonical JSON (``chain.encoding.decode``) and must have the shape
of its kind; anything else is an ``EncodingError`` (the sender's fault), which the node
logs and counts. Signatures and chain rules are checked after decoding, by the modules
that own them.

Key expressions (``<id>`` a chain id, ``<name>`` a daemon name):
    flotilla/v1/peer/<name>                signed peer card (name, public key, kind)
    flotilla/v1/alive/<name>               liveliness token
    flotilla/v1/invite/<robot>             an organisation's invitation, pushed
    flotilla/v1/invites/<robot>/<org>      the same, pulled (queryable on the organisation)
    flotilla/v1/chain/<id>/tx              transactions
    flotilla/v1/chain/<id>/ready           a robot's word that it answered a block
    flotilla/v1/chain/<id>/consensus       proposals and votes among the validators
    flotilla/v1/chain/<id>/block           committed blocks (with their certificate)
    flotilla/v1/chain/<id>/blocks/<name>   catch-up by height: ?from=<h>;limit=<n>;for=<asker>
    flotilla/v1/chain/<id>/status/<name>   a robot's signed status for the operators' page

Everything on ``flotilla/v1/chain/<id>/...`` and every invitation travels sealed
(``chain.privacy``): it is opened before it is decoded here.
"""

from __future__ import annotations

from collections.abc import Callable
from enum import Enum
from typing import Any

from chain.encoding import NOT_CANONICAL, decode, is_canonical, parse
from chain.exceptions import EncodingError
from chain.model import BlockHeader, CommittedBlock, Tx
from chain.votes import decode_consensus

PREFIX = "flotilla/v1"
MAX_TX_BYTES = 256 * 1024
MAX_SMALL_BYTES = 64 * 1024
MAX_BLOCK_BYTES = 8 * 1024 * 1024  # what every peer accepts (chain.rules keeps blocks below)
MAX_CONSENSUS_BYTES = MAX_BLOCK_BYTES + MAX_SMALL_BYTES  # a proposal carries its block
CATCH_UP_BATCH = 64


def key_peer(name: str) -> str:
    return f"{PREFIX}/peer/{name}"


def key_alive(name: str) -> str:
    return f"{PREFIX}/alive/{name}"


def key_invite(robot: str) -> str:
    return f"{PREFIX}/invite/{robot}"


def key_invites(robot: str, org: str) -> str:
    return f"{PREFIX}/invites/{robot}/{org}"


def key_chain(chain_id: str, channel: str) -> str:
    """``channel`` is ``tx``, ``ready``, ``consensus``, ``block``, ``blocks/<name>`` or
    ``status/<name>``."""
    return f"{PREFIX}/chain/{chain_id}/{channel}"


def blocks_selector(
    chain_id: str, start: int, asker: str, limit: int = CATCH_UP_BATCH, *, source: str = "*"
) -> str:
    """The catch-up query for blocks from ``start``, the replies sealed to ``asker``, to
    the daemon named ``source`` (``*``: to every one)."""
    return f"{key_chain(chain_id, f'blocks/{source}')}?from={start};limit={limit};for={asker}"


def chain_of_key(key: str) -> str | None:
    """The chain id in ``flotilla/v1/chain/<id>/...``, or None."""
    parts = key.split("/")
    if len(parts) < 5 or parts[:3] != ["flotilla", "v1", "chain"]:
        return None
    return parts[3]


def last_part(key: str) -> str:
    return key.rsplit("/", 1)[-1]


def parse_parameters(text: str) -> dict[str, str]:
    """Selector parameters ``a=1;b=2`` as a dict (the last of a repeated name wins)."""
    out = {}
    for part in text.split(";"):
        if part:
            name, _, value = part.partition("=")
            out[name] = value
    return out


class Kind(Enum):
    """Every kind of message a daemon accepts."""

    TX = "tx"
    BLOCK = "block"
    CONSENSUS = "consensus"
    CARD = "card"
    INVITE = "invite"
    STATUS = "status"
    READY = "ready"


LIMITS = {
    Kind.TX: MAX_TX_BYTES,
    Kind.BLOCK: MAX_BLOCK_BYTES,
    Kind.CONSENSUS: MAX_CONSENSUS_BYTES,
    Kind.CARD: MAX_SMALL_BYTES,
    Kind.INVITE: MAX_BLOCK_BYTES,  # it carries the chain's genesis block
    Kind.STATUS: MAX_SMALL_BYTES,
    Kind.READY: MAX_SMALL_BYTES,
}


def _signed(field: str) -> Callable[[Any], dict[str, Any]]:
    def parse(obj: Any) -> dict[str, Any]:
        if not isinstance(obj, dict) or set(obj) != {field, "signature"}:
            raise EncodingError(f"{field} message must be {{{field}, signature}}")
        if not isinstance(obj[field], dict) or not isinstance(obj["signature"], str):
            raise EncodingError(f"{field} message malformed")
        return obj

    return parse


_PARSERS: dict[Kind, Callable[[Any], Any]] = {
    Kind.TX: Tx.from_json,
    Kind.BLOCK: CommittedBlock.from_json,
    Kind.CONSENSUS: decode_consensus,
    Kind.CARD: _signed("card"),
    Kind.INVITE: _signed("invite"),
    Kind.STATUS: _signed("status"),
    Kind.READY: _signed("ready"),
}


# Messages that encode themselves from their parts (``encoded``): their canonical form is
# checked on the decoded message, so the transactions of a block are encoded once, not
# twice (the whole, then each again for its id and signature).
_SELF_ENCODING = (Kind.TX, Kind.BLOCK, Kind.CONSENSUS)


def decode_message(kind: Kind, data: bytes) -> Any:
    """Decode one message of ``kind``: its size first, then JSON, then its shape, and it
    must be the canonical encoding of what it decodes to (so exactly one byte form of
    each message is accepted)."""
    if kind not in _SELF_ENCODING:
        return _PARSERS[kind](decode(data, max_size=LIMITS[kind]))
    value = parse(data, max_size=LIMITS[kind])
    try:
        message = _PARSERS[kind](value)
    except EncodingError:
        if not is_canonical(value, data):
            raise EncodingError(NOT_CANONICAL) from None
        raise
    try:
        canonical = message.encoded() == data
    except EncodingError:
        canonical = False
    if not canonical:
        raise EncodingError(NOT_CANONICAL)
    return message


_HEADER_AT = b'{"block":{"header":'


def peek_header(data: bytes) -> BlockHeader | None:
    """The header of an encoded committed block (not the genesis), read without decoding
    the rest, or None: a block announced again, or by a second validator, is known by its
    header's hash for the price of the header. Canonical JSON puts the header first, and
    a header holds no object, so its end is the first brace; a message that is not so is
    None here, and decoded in full (what the header says is only trusted if its hash is
    one the peer committed)."""
    if not data.startswith(_HEADER_AT):
        return None
    end = data.find(b"}", len(_HEADER_AT))
    if end < 0:
        return None
    text = data[len(_HEADER_AT) : end + 1]
    try:
        header = BlockHeader.from_json(parse(text, max_size=4096))
    except EncodingError:
        return None
    return header if header.encoded() == text else None  # (its one byte form only)


def key_intersects(a: str, b: str) -> bool:
    """Whether two key expressions share a key (``*`` is one chunk, ``**`` any number)."""
    return _intersects(tuple(a.split("/")), tuple(b.split("/")))


def _intersects(a: tuple[str, ...], b: tuple[str, ...]) -> bool:
    if not a or not b:
        return all(c == "**" for c in a + b)
    if a[0] == "**":
        return _intersects(a[1:], b) or _intersects(a, b[1:])
    if b[0] == "**":
        return _intersects(a, b[1:]) or _intersects(a[1:], b)
    if a[0] == "*" or b[0] == "*" or a[0] == b[0]:
        return _intersects(a[1:], b[1:])
    return False
