"""The paper's notation: parsing, errors with positions, and printing back."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from chain.exceptions import TermSyntaxError
from chain.payloads import validate_payload_shape
from chain.terms import format_payload, parse_term


@pytest.mark.parametrize(
    ("term", "payload"),
    [
        ("role(mapper, [fly, camera])", {"kind": "role", "name": "mapper", "capabilities": ["fly", "camera"]}),
        ("region(regionB, [40, 10.5])", {"kind": "region", "name": "regionB", "position_milli": [40000, 10500]}),
        ("task(t1, collectWater, regionA, collector)", {"kind": "task", "task": {
            "id": "t1", "name": "collectWater", "type": "AT", "region": "regionA",
            "role": "collector", "reward_milli": 0}}),
        ("task(t1, collectWater, regionA, collector, 12.5)", {"kind": "task", "task": {
            "id": "t1", "name": "collectWater", "type": "AT", "region": "regionA",
            "role": "collector", "reward_milli": 12500}}),
        ("bid(t1, 5, USV1)", {"kind": "bid", "task": "t1", "value_milli": 5000, "robot": "USV1"}),
        ("  bid( t3 ,3.25,UAV2 ) ", {"kind": "bid", "task": "t3", "value_milli": 3250, "robot": "UAV2"}),
        ("withdraw(t2, UAV2)", {"kind": "withdraw", "task": "t2", "robot": "UAV2"}),
    ],
)  # fmt: skip
def test_terms_of_the_paper(term: str, payload: dict) -> None:
    parsed = parse_term(term)
    assert parsed == payload
    validate_payload_shape(parsed)


@pytest.mark.parametrize(
    ("term", "position", "message"),
    [
        ("bid(t1, 5 USV1)", 10, "expected '\\)'"),
        ("bid(t1, five, USV1)", 8, "must be a number"),
        ("bid(t1, 5)", 10, "takes 3 arguments"),
        ("role(mapper, fly)", 13, "list of names"),
        ("fly(away)", 0, "unknown term"),
        ("bid(t1, 5, USV1) extra", 17, "unexpected text"),
        ("", 0, "expected a name"),
        ("bid(t1, [5, USV1)", 16, "expected ']'"),
        ("region(r, [1])", 10, "\\[x, y\\]"),
        # Amounts the chain cannot hold are the term's errors (decimal.Overflow was a 500).
        ("bid(t1, 1e20, USV1)", 8, "bid value: amount 1E\\+20 too large"),
        ("bid(t1, 1e999999, USV1)", 8, "bid value: amount 1E\\+999999 too large"),
        ("task(t1, c, r, ro, 1e99)", 19, "reward: amount 1E\\+99 too large"),
        ("region(r, [1e99, 2])", 10, "region position: amount 1E\\+99 too large"),
        ("bid(t1, \u0665, USV1)", 8, "expected a name"),  # an Arabic-Indic 5 is no number
    ],
)
def test_malformed_terms_say_where(term: str, position: int, message: str) -> None:
    with pytest.raises(TermSyntaxError, match=message) as info:
        parse_term(term)
    assert info.value.position == position
    assert f"position {position}" in str(info.value)


def test_overlong_terms_are_refused() -> None:
    with pytest.raises(TermSyntaxError, match="longer than"):
        parse_term("bid(" + "t" * 5000 + ", 1, R)")


names = st.from_regex(r"[A-Za-z_][A-Za-z0-9_]{0,10}", fullmatch=True)


@given(names, st.integers(min_value=1, max_value=10**9), names)
def test_bids_print_and_parse_back(task: str, milli: int, robot: str) -> None:
    payload = {"kind": "bid", "task": task, "value_milli": milli, "robot": robot}
    text = format_payload(payload)
    assert text is not None
    assert parse_term(text) == payload


@given(st.text(max_size=60))
def test_any_text_parses_or_fails_cleanly(text: str) -> None:
    try:
        parse_term(text)
    except TermSyntaxError as exc:
        assert 0 <= exc.position <= max(len(text), 4096)
