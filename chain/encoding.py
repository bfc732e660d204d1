"""Canonical encoding of signed data.

Everything that is hashed or signed is encoded as RFC 8785 JSON (the JSON Canonicalization
Scheme): object keys sorted by UTF-16 code units, no insignificant white space, one
spelling per string. Signed data never holds floats: amounts are integers in fixed units
(thousandths, see ``to_milli``). ``decode`` rejects input that is not already canonical, so
that a message has exactly one byte form and one hash.

Sign inputs start with a domain tag (``flotilla/v1/tx``, ``flotilla/v1/block``,
``flotilla/v1/proposal``, ``flotilla/v1/prevote``, ``flotilla/v1/vote`` (a precommit),
``flotilla/v1/peer``, ``flotilla/v1/invite``, ``flotilla/v1/status``) and a NUL byte, so
that a signature over one kind of message can never be replayed as another.
"""

from __future__ import annotations

import hashlib
import json
import math
from decimal import ROUND_HALF_EVEN, Decimal, InvalidOperation
from typing import Any

import orjson
import rfc8785

from chain.exceptions import EncodingError

JsonValue = Any

MAX_INT = 2**53 - 1
TAG_TX = b"flotilla/v1/tx"
TAG_BLOCK = b"flotilla/v1/block"
TAG_VOTE = b"flotilla/v1/vote"  # a precommit: what a commit certificate is made of
TAG_PREVOTE = b"flotilla/v1/prevote"
TAG_PROPOSAL = b"flotilla/v1/proposal"
TAG_PEER = b"flotilla/v1/peer"
TAG_INVITE = b"flotilla/v1/invite"
TAG_STATUS = b"flotilla/v1/status"
TAG_READY = b"flotilla/v1/ready"


def _check(value: JsonValue, depth: int = 0) -> None:
    """Refuse what RFC 8785 JSON of signed data may not hold. Plain dicts and lists and
    their string and small integer members are checked inline, by exact type; anything
    else (subclasses included) by ``_check_any``: the same verdicts, in the same order."""
    if depth > 64:
        raise EncodingError("value nested deeper than 64 levels")
    kind = type(value)
    inline = depth < 64  # a member of a value at depth 64 is too deep, even a string
    if kind is dict:
        for key, item in value.items():
            if type(key) is not str and not isinstance(key, str):
                raise EncodingError("object keys must be strings")
            kind = type(item)
            if inline and (kind is str or (kind is int and -MAX_INT <= item <= MAX_INT)):
                continue
            _check(item, depth + 1)
    elif kind is list or kind is tuple:
        for item in value:
            kind = type(item)
            if inline and (kind is str or (kind is int and -MAX_INT <= item <= MAX_INT)):
                continue
            _check(item, depth + 1)
    else:
        _check_any(value, depth)


def _check_any(value: JsonValue, depth: int) -> None:
    if value is None or isinstance(value, bool | str):
        return
    if isinstance(value, int):
        if abs(value) > MAX_INT:
            raise EncodingError(f"integer {value} outside ±2^53-1")
        return
    if isinstance(value, float):
        raise EncodingError("floats are not allowed in signed data; use integer milli-units")
    if isinstance(value, list | tuple):
        for item in value:
            _check(item, depth + 1)
        return
    if isinstance(value, dict):
        for key, item in value.items():
            if not isinstance(key, str):
                raise EncodingError("object keys must be strings")
            _check(item, depth + 1)
        return
    raise EncodingError(f"type {type(value).__name__} cannot be encoded")


def encode(value: JsonValue) -> bytes:
    """Canonical bytes of a JSON value (RFC 8785); floats and big integers are refused."""
    _check(value)
    fast = _ascii_form(value)
    if fast is not None:
        return fast
    try:
        return bytes(rfc8785.dumps(value))
    except Exception as exc:  # rfc8785 raises its own error types
        raise EncodingError(str(exc)) from exc


def _ascii_form(value: JsonValue) -> bytes | None:
    """RFC 8785 of an already checked value when it is all ASCII, else None.

    For ASCII text of integers, strings, booleans and null, RFC 8785 is what JSON writes
    with sorted keys and no spaces: keys sort the same by code point as by UTF-16 unit,
    and the escapes are the same. ``orjson`` writes it so, in a tenth of the time the
    standard library takes (``tests/test_encoding.py`` holds the two to the same bytes),
    if it is a release that writes every ASCII character as the standard library does
    (``_ORJSON_AGREES``: 3.10.17 wrote a vertical tab as a bare backslash-u; else the
    standard library writes it here). What orjson does not take (a key, a tuple that is a
    subclass), and anything not ASCII, goes through ``rfc8785``."""
    if not _ORJSON_AGREES:
        text = _stdlib_form(value)
        return text.encode() if text.isascii() else None
    try:
        fast = orjson.dumps(value, option=orjson.OPT_SORT_KEYS)
    except orjson.JSONEncodeError:
        return None
    return fast if fast.isascii() else None


def _stdlib_form(value: JsonValue) -> str:
    return json.dumps(value, ensure_ascii=False, sort_keys=True, separators=(",", ":"))


def _orjson_agrees() -> bool:
    """Whether this orjson writes every ASCII character, in keys and in values, nested
    and sorted, as the standard library does (what every peer must write)."""
    every = "".join(map(chr, range(128)))
    probe = {every: [every, {"b": 1, "a": [True, None, -(2**53) + 1]}], "": 0}
    try:
        return orjson.dumps(probe, option=orjson.OPT_SORT_KEYS) == _stdlib_form(probe).encode()
    except orjson.JSONEncodeError:
        return False


_ORJSON_AGREES = _orjson_agrees()


def compose(members: dict[str, bytes]) -> bytes:
    """RFC 8785 of an object from its members' canonical encodings (the scheme is
    compositional: an object is its members, keys sorted), so that a large value whose
    parts are already encoded is not encoded again. Keys are plain ASCII names, which
    sort the same by code point as by UTF-16 unit."""
    return b"{" + b",".join(b'"' + k.encode() + b'":' + members[k] for k in sorted(members)) + b"}"


def compose_list(items: list[bytes]) -> bytes:
    return b"[" + b",".join(items) + b"]"


NOT_CANONICAL = "not in canonical form (RFC 8785)"


def parse(data: bytes, *, max_size: int) -> JsonValue:
    """Parse JSON without floats; refuse oversized or malformed input (``decode`` also
    demands the canonical form)."""
    if len(data) > max_size:
        raise EncodingError(f"message of {len(data)} bytes exceeds {max_size}")
    try:
        return json.loads(data.decode("utf-8"), parse_float=_refuse_float)
    except EncodingError:
        raise
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise EncodingError(f"not JSON: {exc}") from exc


def decode(data: bytes, *, max_size: int) -> JsonValue:
    """Parse canonical JSON; refuse oversized, malformed or non-canonical input."""
    value = parse(data, max_size=max_size)
    if not is_canonical(value, data):
        raise EncodingError(NOT_CANONICAL)
    return value


def is_canonical(value: JsonValue, data: bytes) -> bool:
    try:
        return encode(value) == data
    except EncodingError:
        return False


def _refuse_float(text: str) -> float:
    raise EncodingError(f"float {text} in signed data")


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def hash_value(value: JsonValue) -> str:
    """Hex SHA-256 of a value's canonical encoding."""
    return sha256_hex(encode(value))


def sign_input(tag: bytes, value: JsonValue) -> bytes:
    return tagged(tag, encode(value))


def tagged(tag: bytes, encoded: bytes) -> bytes:
    """The sign input of a value already encoded."""
    return tag + b"\x00" + encoded


def merkle_root(leaves: list[str]) -> str:
    """Binary Merkle root over hex hashes (the last one is paired with itself when odd).

    The empty list has the hash of the empty string as its root. Leaves and nodes carry
    different prefixes so that a node can never pass for a leaf.
    """
    if not leaves:
        return sha256_hex(b"")
    level = [hashlib.sha256(b"\x00" + bytes.fromhex(leaf)).digest() for leaf in leaves]
    while len(level) > 1:
        if len(level) % 2:
            level.append(level[-1])
        level = [
            hashlib.sha256(b"\x01" + level[i] + level[i + 1]).digest()
            for i in range(0, len(level), 2)
        ]
    return level[0].hex()


def to_milli(number: int | float | str | Decimal) -> int:
    """A user-facing amount in thousandths, rounded half to even; refuses NaN and infinity."""
    if isinstance(number, bool):
        raise EncodingError("a boolean is not an amount")
    if isinstance(number, float) and not math.isfinite(number):
        raise EncodingError("amount must be finite")
    try:
        exact = Decimal(str(number))
    except InvalidOperation as exc:
        raise EncodingError(f"not a number: {number!r}") from exc
    if not exact.is_finite():  # ("nan", "inf" and their Decimals)
        raise EncodingError(f"not a number: {number!r}")
    try:
        scaled = (exact * 1000).quantize(Decimal(1), rounding=ROUND_HALF_EVEN)
    except ArithmeticError as exc:  # more digits than Decimal keeps ("1e99", "1e999999")
        raise EncodingError(f"amount {number} too large") from exc
    value = int(scaled)
    if abs(value) > MAX_INT:
        raise EncodingError(f"amount {number} too large")
    return value


def from_milli(value: int) -> float | int:
    """The user-facing number for an amount in thousandths (an int when whole)."""
    if value % 1000 == 0:
        return value // 1000
    return value / 1000
