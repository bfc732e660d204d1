"""Canonical encoding at its bounds, table-driven: what ``encode`` takes and refuses (nesting
depth, keys, types, strings RFC 8785 cannot spell), with the exact bytes or the exact
reason; and the exact reasons of ``decode`` and ``to_milli``.

The depth bound counts containers: a scalar inside 64 lists (or objects) is encoded, one
inside 65 is refused, whichever kind of container holds it.
"""

from __future__ import annotations

from typing import Any

import pytest

from chain.encoding import MAX_INT, decode, encode, to_milli
from chain.exceptions import EncodingError

DEEP = "value nested deeper than 64 levels"


def lists(levels: int, inner: Any = 0) -> Any:
    """``inner`` inside ``levels`` nested lists."""
    value: Any = inner
    for _ in range(levels):
        value = [value]
    return value


def objects(levels: int) -> Any:
    """0 inside ``levels`` nested objects, each with the key "k"."""
    value: Any = 0
    for _ in range(levels):
        value = {"k": value}
    return value


def mixed(levels: int) -> Any:
    """0 inside ``levels`` containers, lists and objects by turns (a list outermost)."""
    value: Any = 0
    for i in range(levels):
        value = {"k": value} if (levels - i) % 2 == 0 else [value]
    return value


ENCODED: list[tuple[str, Any, bytes | str]] = [
    ("64 lists deep", lists(64), b"[" * 64 + b"0" + b"]" * 64),
    ("65 lists deep", lists(65), DEEP),
    ("64 objects deep", objects(64), b'{"k":' * 64 + b"0" + b"}" * 64),
    ("65 objects deep", objects(65), DEEP),
    ("64 deep, lists and objects", mixed(64), b'[{"k":' * 32 + b"0" + b"}]" * 32),
    ("65 deep, lists and objects", mixed(65), DEEP),
    ("an empty list inside 64 lists", lists(64, []), b"[" * 65 + b"]" * 65),
    ("an empty list inside 65 lists", lists(65, []), DEEP),
    ("an integer key", {"a": {1: "x"}}, "object keys must be strings"),
    ("a tuple is a list", {"a": (1, "b")}, b'{"a":[1,"b"]}'),
    ("a set", {"a": {1}}, "type set cannot be encoded"),
    ("bytes", [b"x"], "type bytes cannot be encoded"),
    ("the largest integer", [-MAX_INT, MAX_INT], b"[-9007199254740991,9007199254740991]"),
    ("an integer one larger", [MAX_INT + 1], "integer 9007199254740992 outside ±2^53-1"),
    ("a float", {"a": 0.5}, "floats are not allowed in signed data; use integer milli-units"),
    # Keys sort by UTF-16 code units: U+1F600 (D83D DE00) before U+FFFF, unlike code points.
    ("keys beyond the BMP", {"\uffff": 1, "\U0001f600": 2, "a": 3},
     b'{"a":3,"\xf0\x9f\x98\x80":2,"\xef\xbf\xbf":1}'),
    ("non-ASCII text as UTF-8", ["é\u2028"], b'["\xc3\xa9\xe2\x80\xa8"]'),
    ("a lone surrogate", ["\ud800"], "input contains non-UTF-8 codepoints"),
    ("a lone surrogate in a key", {"\udfff": 1},
     "'utf-16-be' codec can't encode character '\\udfff' in position 0: surrogates not allowed"),
]  # fmt: skip


@pytest.mark.parametrize(("what", "value", "want"), ENCODED, ids=[r[0] for r in ENCODED])
def test_encode_at_its_bounds(what: str, value: Any, want: bytes | str) -> None:
    if isinstance(want, bytes):
        assert encode(value) == want
        assert encode(decode(want, max_size=1 << 20)) == want  # and decode takes it back
        return
    with pytest.raises(EncodingError) as refused:
        encode(value)
    assert str(refused.value) == want


def test_the_canonicaliser_s_reason_is_kept() -> None:
    """What ``rfc8785`` refuses is translated once, with the library's own reason."""
    with pytest.raises(EncodingError) as refused:
        encode("\ud800")
    assert refused.value.__cause__ is not None
    assert str(refused.value) == str(refused.value.__cause__)


@pytest.mark.parametrize(
    ("what", "data", "reason"),
    [
        ("keys out of order", b'{"b":1,"a":2}', "not in canonical form (RFC 8785)"),
        ("white space", b"[1, 2]", "not in canonical form (RFC 8785)"),
        ("an escaped lone surrogate", b'["\\ud800"]', "not in canonical form (RFC 8785)"),
        ("65 lists deep", b"[" * 65 + b"0" + b"]" * 65, "not in canonical form (RFC 8785)"),
        ("a float", b"[1.5]", "float 1.5 in signed data"),
    ],
)
def test_decode_reasons(what: str, data: bytes, reason: str) -> None:
    with pytest.raises(EncodingError) as refused:
        decode(data, max_size=1 << 20)
    assert str(refused.value) == reason


def test_decode_takes_64_lists_deep() -> None:
    data = b"[" * 64 + b"0" + b"]" * 64
    assert decode(data, max_size=len(data)) == lists(64)


@pytest.mark.parametrize(
    ("amount", "reason"),
    [
        (True, "a boolean is not an amount"),
        (False, "a boolean is not an amount"),
        (float("inf"), "amount must be finite"),
        (float("-inf"), "amount must be finite"),
        (float("nan"), "amount must be finite"),
        ("9007199254740.992", "amount 9007199254740.992 too large"),
        # Text and Decimals too: NaN was a ValueError, and more digits than Decimal keeps
        # "not a number" or decimal.Overflow.
        ("nan", "not a number: 'nan'"),
        ("-Infinity", "not a number: '-Infinity'"),
        ("1e99", "amount 1e99 too large"),
        ("1e999999", "amount 1e999999 too large"),
    ],
)
def test_to_milli_reasons(amount: Any, reason: str) -> None:
    with pytest.raises(EncodingError) as refused:
        to_milli(amount)
    assert str(refused.value) == reason


@pytest.mark.parametrize(
    ("amount", "milli"), [(1, 1000), (0, 0), (1.5, 1500), ("9007199254740.991", MAX_INT)]
)
def test_to_milli_beside_its_refusals(amount: Any, milli: int) -> None:
    assert to_milli(amount) == milli
