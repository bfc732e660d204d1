"""Canonical encoding: golden vectors (bytes -> hash -> signature) and round trips."""

from __future__ import annotations

import hashlib
import json
import re

import pytest
import rfc8785
from hypothesis import example, given, settings
from hypothesis import strategies as st

from chain.crypto import verify
from chain.encoding import (
    MAX_INT,
    _ascii_form,
    decode,
    encode,
    from_milli,
    hash_value,
    merkle_root,
    to_milli,
)
from chain.exceptions import EncodingError, InvalidSignature
from chain.model import Tx
from chain.rules import sign_tx
from tests.scenario import USV1, Scenario

BID = {"kind": "bid", "task": "t1", "value_milli": 5000, "robot": "USV1"}
CHAIN = "bcTaskAlloc1-000000000000000000000000"

# Frozen: changing any of these breaks every stored chain and every peer on the wire.
GOLDEN_VALUE = {"b": [1, "é", True, None], "a": {"z": -5, "y": "\u2028"}}
GOLDEN_BYTES = b'{"a":{"y":"\xe2\x80\xa8","z":-5},"b":[1,"\xc3\xa9",true,null]}'
GOLDEN_HASH = "e02ee0cdfe38282b8cce6f2ae877f23637205d3dae74049a958d28b39d43d1d5"
GOLDEN_TX_INPUT = (
    b'flotilla/v1/tx\x00{"chain":"bcTaskAlloc1-000000000000000000000000","payload":'
    b'{"kind":"bid","robot":"USV1","task":"t1","value_milli":5000},"sender":"USV1","seq":1}'
)
GOLDEN_TX_ID = "5988a451c40ad6334915919b9efa0bed24559f59fb3ed6e5caa34e9efe2c0205"
GOLDEN_TX_SIG = (
    "42484e7b29f01ae5cdbd6ae4c3e0c30c66edccd8ba5c447bb3417974a75a37cc"
    "39c835bd65cdfc66f4e8e41f91cb2ad4f82b89320d98fdfbceb68c7df4bc6308"
)
GOLDEN_USV1_KEY = "c083e9e607fafb46b3d3ad66730ad02ac06230089f0d2106d8efc16e0a4666d7"
# The genesis carries the allocation strategy (since issue 3): one vector per strategy.
# Protocol version 2 (issue 7): the genesis names its first members, the state root covers
# the validator set and robots lost, assigned work and failures; blocks carry their
# parent's certificate.
GOLDEN_GENESIS = {
    "market": (
        "bcTaskAlloc1-2c767f0f1bb93beff34fddea",
        "676e0b6a716ad8a405ad390150f43ffc37204ee60eada19a2b09d9a4d7a19507",
    ),
    "propose": (
        "bcTaskAlloc1-15ad679e6d78ca7072d70a7c",
        "ed74cc50fe21e1586b754f7fb216c9ceac5c5841100ff8f2fc171974de9234c7",
    ),
}
# Votes: a prevote and a precommit have the same body under different tags; nil is null.
GOLDEN_PREVOTE_INPUT = (
    b'flotilla/v1/prevote\x00{"block":"' + b"ab" * 32 + b'","chain":"bcTaskAlloc1-'
    b'000000000000000000000000","height":1,"round":0}'
)
GOLDEN_NIL_PRECOMMIT_INPUT = (
    b'flotilla/v1/vote\x00{"block":null,"chain":"bcTaskAlloc1-000000000000000000000000",'
    b'"height":1,"round":0}'
)


def test_golden_value_bytes_and_hash() -> None:
    assert encode(GOLDEN_VALUE) == GOLDEN_BYTES
    assert hash_value(GOLDEN_VALUE) == GOLDEN_HASH


def test_golden_transaction_sign_input_id_and_signature() -> None:
    tx = sign_tx(USV1, CHAIN, 1, BID)
    assert USV1.public_key == GOLDEN_USV1_KEY
    assert tx.sign_input() == GOLDEN_TX_INPUT
    assert tx.tx_id == GOLDEN_TX_ID
    assert tx.signature == GOLDEN_TX_SIG
    verify(GOLDEN_USV1_KEY, GOLDEN_TX_SIG, GOLDEN_TX_INPUT)


@pytest.mark.parametrize("strategy", ["market", "propose"])
def test_golden_genesis(strategy: str) -> None:
    genesis = Scenario.new(strategy=strategy).genesis
    assert genesis.block.genesis is not None
    assert (genesis.block.genesis.chain_id, genesis.block.block_hash) == GOLDEN_GENESIS[strategy]


def test_golden_vote_sign_inputs_verify_under_the_raw_library() -> None:
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

    from chain.votes import PRECOMMIT, PREVOTE, sign_vote
    from tests.scenario import ORG

    prevote = sign_vote(ORG, PREVOTE, CHAIN, 1, 0, "ab" * 32)
    nil = sign_vote(ORG, PRECOMMIT, CHAIN, 1, 0, None)
    assert prevote.sign_input() == GOLDEN_PREVOTE_INPUT
    assert nil.sign_input() == GOLDEN_NIL_PRECOMMIT_INPUT
    key = Ed25519PublicKey.from_public_bytes(bytes.fromhex(ORG.public_key))
    key.verify(bytes.fromhex(prevote.signature), GOLDEN_PREVOTE_INPUT)  # raises if wrong
    key.verify(bytes.fromhex(nil.signature), GOLDEN_NIL_PRECOMMIT_INPUT)
    with pytest.raises(InvalidSignature):  # a prevote's signature is no precommit's
        verify(ORG.public_key, prevote.signature, GOLDEN_PREVOTE_INPUT.replace(b"prevote", b"vote"))


def test_golden_merkle_roots() -> None:
    assert merkle_root([]) == "e3b0c44298fc1c149afbf4c8996fb92427ae41e4649b934ca495991b7852b855"
    assert merkle_root([GOLDEN_TX_ID]) == (
        "3ef6691b9f7c140ecc5a1ecabf9c9c267e069db62cc22e076611d1d9e24641d9"
    )
    assert merkle_root([GOLDEN_TX_ID] * 3) == (
        "f025ed4ebc704e719ec803344eb2ae99389b93f45f13df8eda2e0563a4d6b047"
    )


def test_signature_is_bound_to_every_field() -> None:
    tx = sign_tx(USV1, CHAIN, 1, BID)
    for forged in (
        Tx(tx.chain_id, tx.sender, 2, tx.payload, tx.signature),
        Tx("other-chain", tx.sender, 1, tx.payload, tx.signature),
        Tx(tx.chain_id, tx.sender, 1, {**BID, "value_milli": 9000}, tx.signature),
    ):
        with pytest.raises(InvalidSignature):
            verify(USV1.public_key, forged.signature, forged.sign_input())


json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(min_value=-MAX_INT, max_value=MAX_INT)
    | st.text(max_size=20),
    lambda children: (
        st.lists(children, max_size=5) | st.dictionaries(st.text(max_size=10), children, max_size=5)
    ),
    max_leaves=30,
)


@given(json_values)
def test_round_trip(value: object) -> None:
    data = encode(value)
    assert decode(data, max_size=1 << 20) == value
    assert encode(decode(data, max_size=1 << 20)) == data


@given(json_values)
def test_non_canonical_spelling_is_rejected(value: object) -> None:
    loose = json.dumps(value, indent=1).encode()
    if loose != encode(value):
        with pytest.raises(EncodingError):
            decode(loose, max_size=1 << 20)


@pytest.mark.parametrize(
    ("data", "reason"),
    [
        (b'{"a":1.5}', "float"),
        (b'{"a":1,"a":2}', "canonical"),
        (b"\xff\xfe", "JSON"),
        (b"[1,2", "JSON"),
        (b'{"b":1,"a":2}', "canonical"),
        (b"[" * 5000 + b"]" * 5000, "JSON|nested"),
    ],
)
def test_bad_bytes_are_rejected(data: bytes, reason: str) -> None:
    with pytest.raises(EncodingError, match=reason):
        decode(data, max_size=1 << 20)


def test_oversized_is_rejected_before_parsing() -> None:
    with pytest.raises(EncodingError, match="exceeds"):
        decode(b"[" + b"1," * 100 + b"1]", max_size=64)


def test_floats_and_huge_integers_cannot_be_signed() -> None:
    with pytest.raises(EncodingError, match="float"):
        encode({"x": 0.5})
    with pytest.raises(EncodingError, match="2\\^53"):
        encode({"x": 2**60})


@given(st.decimals(min_value=-(10**9), max_value=10**9, places=3, allow_nan=False))
def test_milli_round_trip(amount: object) -> None:
    milli = to_milli(amount)  # type: ignore[arg-type]
    assert to_milli(from_milli(milli)) == milli


def test_milli_refuses_non_numbers() -> None:
    for bad in (float("nan"), float("inf"), "abc", True):
        with pytest.raises(EncodingError):
            to_milli(bad)  # type: ignore[arg-type]


ascii_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(min_value=-MAX_INT, max_value=MAX_INT)
    | st.text(alphabet=st.characters(max_codepoint=127), max_size=20),
    lambda children: (
        st.lists(children, max_size=5)
        | st.dictionaries(
            st.text(alphabet=st.characters(max_codepoint=127), max_size=10), children, max_size=5
        )
    ),
    max_leaves=30,
)


@settings(max_examples=500)
@given(ascii_values)
def test_the_fast_canonical_check_agrees_with_rfc8785(value: object) -> None:
    canonical = encode(value)
    assert decode(canonical, max_size=1 << 20) == value
    for other in (json.dumps(value).encode(), json.dumps(value, indent=1).encode()):
        if other != canonical:
            with pytest.raises(EncodingError):
                decode(other, max_size=1 << 20)


def _h(data: bytes) -> bytes:
    return hashlib.sha256(data).digest()


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5])
def test_merkle_root_by_its_definition(n: int) -> None:
    """Computed here from the definition (leaves prefixed 0, nodes 1, the last of an odd
    level paired with itself), over distinct leaves so that order and pairing show."""
    leaves = [hashlib.sha256(bytes([i])).hexdigest() for i in range(n)]
    level = [_h(b"\x00" + bytes.fromhex(x)) for x in leaves]
    while len(level) > 1:
        pairs = [(level[i], level[i + 1] if i + 1 < len(level) else level[i])
                 for i in range(0, len(level), 2)]  # fmt: skip
        level = [_h(b"\x01" + a + b) for a, b in pairs]
    assert merkle_root(leaves) == level[0].hex()
    if n > 1:
        assert merkle_root(leaves[::-1]) != merkle_root(leaves)  # the order counts


def test_decode_takes_exactly_max_size_bytes() -> None:
    data = encode([1] * 10)
    assert decode(data, max_size=len(data)) == [1] * 10
    with pytest.raises(
        EncodingError, match=f"message of {len(data)} bytes exceeds {len(data) - 1}"
    ):
        decode(data, max_size=len(data) - 1)


def test_decoded_values_that_cannot_be_encoded_are_not_canonical() -> None:
    for data in (b"[9007199254740992]", b"[" * 70 + b"]" * 70):
        with pytest.raises(EncodingError, match=r"not in canonical form \(RFC 8785\)"):
            decode(data, max_size=1 << 20)
    assert decode(b"[9007199254740991]", max_size=64) == [MAX_INT]


def test_milli_messages_rounding_and_bounds() -> None:
    cases = [(True, "a boolean is not an amount"), (float("inf"), "amount must be finite"),
             ("abc", "not a number: 'abc'"), ("9007199254740.992", "amount 9007199254740.992 too large")]  # fmt: skip
    for bad, message in cases:
        with pytest.raises(EncodingError, match=re.escape(message)):
            to_milli(bad)  # type: ignore[arg-type]
    assert to_milli("9007199254740.991") == MAX_INT
    assert [to_milli(x) for x in ("0.0005", "0.0015", "-0.0025", "1.2345")] == [0, 2, -2, 1234]
    assert from_milli(2000) == 2 and isinstance(from_milli(2000), int)
    assert from_milli(-3000) == -3 and isinstance(from_milli(-3000), int)
    assert from_milli(2500) == 2.5 and from_milli(1) == 0.001


def test_signatures_are_valid_by_the_same_rule_as_before_libsodium() -> None:
    """libsodium checks first (it is faster) but refuses some signatures OpenSSL takes (R a
    small-order point): those are still decided by OpenSSL, so no block stored before,
    nor any peer of the version before, disagrees on what is signed."""
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
    from nacl.exceptions import BadSignatureError
    from nacl.signing import VerifyKey

    order = 2**252 + 27742317777372353535851937790883648493
    seed = bytes(range(32))
    public = Ed25519PrivateKey.from_private_bytes(seed).public_key().public_bytes_raw()
    h = bytearray(hashlib.sha512(seed).digest()[:32])
    h[0] &= 248
    h[31] = (h[31] & 127) | 64
    a = int.from_bytes(h, "little")
    message = b"flotilla/v1/tx\x00{}"
    r = (1).to_bytes(32, "little")  # the identity: a small-order R
    k = int.from_bytes(hashlib.sha512(r + public + message).digest(), "little") % order
    signature = r + ((k * a) % order).to_bytes(32, "little")
    with pytest.raises(BadSignatureError):
        VerifyKey(public).verify(message, signature)
    verify(public.hex(), signature.hex(), message)  # as OpenSSL: valid
    with pytest.raises(InvalidSignature):
        verify(public.hex(), signature.hex(), message + b" ")


def _check_by_definition(value: object, depth: int = 0) -> None:
    """What ``encode`` refuses, spelled out (the checker as it was before it went fast)."""
    if depth > 64:
        raise EncodingError("value nested deeper than 64 levels")
    if value is None or isinstance(value, bool | str):
        return
    if isinstance(value, int):
        if abs(value) > MAX_INT:
            raise EncodingError("integer outside ±2^53-1")
        return
    if isinstance(value, float):
        raise EncodingError("floats are not allowed")
    if isinstance(value, list | tuple):
        for item in value:
            _check_by_definition(item, depth + 1)
        return
    if isinstance(value, dict):
        for key, item in value.items():
            if not isinstance(key, str):
                raise EncodingError("object keys must be strings")
            _check_by_definition(item, depth + 1)
        return
    raise EncodingError("cannot be encoded")


class _Text(str):
    pass


class _Count(int):
    pass


def _nested(depth: int, leaf: object) -> object:
    value = leaf
    for i in range(depth):
        value = [value] if i % 2 else {"k": value}
    return value


anything = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**60), max_value=2**60)
    | st.floats(allow_nan=False)
    | st.text(max_size=5)
    | st.builds(_Text, st.text(max_size=3))
    | st.builds(_Count, st.integers(min_value=-(2**60), max_value=2**60))
    | st.just(b"bytes"),
    lambda children: (
        st.lists(children, max_size=4)
        | st.tuples(children, children)
        | st.dictionaries(st.text(max_size=3) | st.integers() | st.booleans(), children, max_size=4)
    ),
    max_leaves=20,
)


@settings(max_examples=1000)
@given(anything)
def test_the_checker_refuses_exactly_what_the_definition_refuses(value: object) -> None:
    try:
        _check_by_definition(value)
    except EncodingError:
        with pytest.raises(EncodingError):
            encode(value)
        return
    encode(value)


@pytest.mark.parametrize("depth", [63, 64, 65, 66])
@pytest.mark.parametrize("leaf", ["s", 7, None, True, [], {}])
def test_the_depth_limit_holds_for_every_kind_of_leaf(depth: int, leaf: object) -> None:
    value = _nested(depth, leaf)
    try:
        _check_by_definition(value)
    except EncodingError:
        with pytest.raises(EncodingError, match="nested"):
            encode(value)
        return
    encode(value)


def test_messages_encode_themselves_as_their_json_form() -> None:
    """Transactions, blocks, commits and proposals compose their encoding from their
    parts' (``encoded``): byte for byte what encoding their JSON form gives."""
    from chain.votes import PRECOMMIT, sign_proposal, sign_vote
    from tests.scenario import case_study

    sc = case_study()
    sc.commit(
        [
            sc.tx(USV1, {"kind": "note", "data": "é \u2028 \U0001f600"}),
            sc.tx(USV1, {"kind": "note", "data": {"b": [1], "a": None}}),
        ]
    )
    blocks = sc.blocks
    assert len(blocks) > 2
    for cblock in blocks:
        assert cblock.encoded() == encode(cblock.to_json())
        assert cblock.block.encoded() == encode(cblock.block.to_json())
        for tx in cblock.block.txs:
            assert tx.encoded() == encode(tx.to_json())
            assert tx.sign_input() == b"flotilla/v1/tx\x00" + encode(tx.body())
            assert tx.tx_id == hash_value(tx.body())
    block = blocks[-1].block
    vote = sign_vote(sc.org, PRECOMMIT, sc.state.chain_id, block.height, 0, block.block_hash)
    proposal = sign_proposal(sc.org, sc.state.chain_id, block.height, 1, 0, block, (vote,))
    assert vote.encoded() == encode(vote.to_json())
    assert proposal.encoded() == encode(proposal.to_json())
    odd = Tx(sc.state.chain_id, "USV1", 3, {"kind": "note"}, 'not hex "quoted"')
    assert odd.encoded() == encode(odd.to_json())


def test_a_message_decodes_only_from_its_canonical_bytes() -> None:
    from chain.wire import Kind, decode_message
    from tests.scenario import case_study

    sc = case_study()
    cblock = sc.blocks[-1]
    data = cblock.encoded()
    assert decode_message(Kind.BLOCK, data) == cblock
    loose = json.dumps(cblock.to_json()).encode()
    with pytest.raises(EncodingError, match="canonical"):
        decode_message(Kind.BLOCK, loose)
    tx = cblock.block.txs[0]
    assert decode_message(Kind.TX, tx.encoded()) == tx
    spaced = tx.encoded().replace(b'":', b'": ', 1)
    with pytest.raises(EncodingError, match="canonical"):
        decode_message(Kind.TX, spaced)
    # A malformed message that is not canonical either says so first, as before.
    with pytest.raises(EncodingError, match="canonical"):
        decode_message(Kind.TX, b'{"signature": "x", "body": 1}')
    with pytest.raises(EncodingError, match="transaction body"):
        decode_message(Kind.TX, b'{"body":1,"signature":"x"}')
    huge = tx.encoded().replace(b'"seq":', b'"seq":9' + b"0" * 17 + b',"x":', 1)
    with pytest.raises(EncodingError):
        decode_message(Kind.TX, huge)


def test_what_a_signer_signs_needs_no_verification_and_a_forgery_still_fails(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import chain.crypto

    checked: list[bytes] = []
    real = chain.crypto._verifies

    def counting(public_key: str, signature: str, message: bytes) -> bool:
        checked.append(message)
        return real(public_key, signature, message)

    monkeypatch.setattr(chain.crypto, "_verifies", counting)
    tx = sign_tx(USV1, CHAIN, 7, {"kind": "note", "data": "mine"})
    verify(USV1.public_key, tx.signature, tx.sign_input())
    assert checked == []  # signed here: known to verify
    forged = Tx(CHAIN, "USV1", 7, {"kind": "note", "data": "not mine"}, tx.signature)
    with pytest.raises(InvalidSignature):
        verify(USV1.public_key, forged.signature, forged.sign_input())
    with pytest.raises(InvalidSignature):
        verify(USV1.public_key, forged.signature, forged.sign_input())
    assert len(checked) == 2  # a refusal is not remembered as a success
    chain.crypto.forget_verified()
    verify(USV1.public_key, tx.signature, tx.sign_input())
    verify(USV1.public_key, tx.signature, tx.sign_input())
    assert len(checked) == 3  # verified once, then remembered


def test_a_key_or_signature_with_a_final_newline_is_refused_though_its_hex_would_read() -> None:
    # bytes.fromhex skips white space, so "<signature>\n" would verify as the signature it
    # spells: a second byte form of one transaction. Hex is matched whole.
    tx = sign_tx(USV1, CHAIN, 8, {"kind": "note", "data": "x"})
    verify(USV1.public_key, tx.signature, tx.sign_input())
    with pytest.raises(InvalidSignature, match="signature is not 128 hex digits"):
        verify(USV1.public_key, tx.signature + "\n", tx.sign_input())
    with pytest.raises(InvalidSignature, match="public key is not 64 hex digits"):
        verify(USV1.public_key + "\n", tx.signature, tx.sign_input())


@settings(max_examples=300, deadline=None)
@given(
    units=st.lists(
        st.text(alphabet='AZaz09_.:-,\n"é\\', min_size=0, max_size=70), min_size=0, max_size=6
    ),
    value=st.integers(min_value=-(2**53) + 1, max_value=2**53 - 1),
)
@example(units=["t1\n"], value=1)  # an id but for its final newline
@example(units=["t1,t2"], value=1)  # two ids joined, but one unit
@example(units=[], value=1)
def test_a_bid_written_out_is_its_canonical_encoding(units: list[str], value: int) -> None:
    # The state root spells a book's bids by hand when they are ids and integers.
    from chain.model import _bid_bytes

    assert _bid_bytes.__wrapped__(tuple(units), value) == encode(
        {"units": units, "value_milli": value}
    )


def test_a_certificate_height_of_true_is_no_second_form_of_a_block() -> None:
    from chain.wire import Kind, decode_message

    # True == 1, and the signatures cover the height the peer asks for, not the field: a
    # relay could store and re-announce "height":true as another encoding of block 1.
    sc = Scenario.new()
    sc.share(USV1)
    honest = sc.blocks[0].encoded()
    at = b'"commit":{"block":"%s","height":' % sc.blocks[0].commit.block_hash.encode()
    assert decode_message(Kind.BLOCK, honest).commit.height == 1
    for forged in (honest.replace(at + b"1,", at + b"true,"),
                   sc.genesis.encoded().replace(b'"height":0,"round":0', b'"height":false,"round":0')):  # fmt: skip
        with pytest.raises(
            EncodingError, match="commit height and round must be non-negative integers"
        ):
            decode_message(Kind.BLOCK, forged)


def test_a_peeked_header_is_known_only_in_its_one_byte_form() -> None:
    # A block announced again is known by its header alone; a reordered, spaced header
    # followed by junk counted as a copy too (it held back a validator's backup).
    from chain.wire import Kind, decode_message, peek_header

    sc = Scenario.new()
    sc.share(USV1)
    data = sc.blocks[0].encoded()
    header = sc.blocks[0].block.header
    assert peek_header(data) == header
    prefix = b'{"block":{"header":'
    loose = json.dumps(header.to_json(), sort_keys=False, indent=1).encode()
    assert loose != header.encoded()
    junk = prefix + loose + b"} junk"
    assert peek_header(junk) is None
    with pytest.raises(EncodingError):
        decode_message(Kind.BLOCK, junk)


canonical_or_not = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(min_value=-MAX_INT, max_value=MAX_INT)
    | st.text(max_size=6)
    | st.text(alphabet=st.characters(max_codepoint=127), max_size=6)
    | st.builds(_Text, st.text(alphabet=st.characters(max_codepoint=127), max_size=3))
    | st.builds(_Count, st.integers(min_value=-MAX_INT, max_value=MAX_INT)),
    lambda children: (
        st.lists(children, max_size=4)
        | st.tuples(children, children)
        | st.dictionaries(
            st.text(max_size=3)
            | st.text(alphabet=st.characters(max_codepoint=127), max_size=3)
            | st.builds(_Text, st.text(alphabet=st.characters(max_codepoint=127), max_size=3)),
            children,
            max_size=4,
        )
    ),
    max_leaves=25,
)


@settings(max_examples=1000)
@given(canonical_or_not)
@example({'\x7f\x1f\n"\\/': ["\x00", "\u2028", "é"]})
@example({_Text("b"): _Count(3), "a": (True, None)})
@example({"".join(map(chr, range(128))): "".join(map(chr, range(128)))})
def test_the_fast_writer_writes_what_rfc8785_writes(value: object) -> None:
    """``encode`` takes ``orjson``'s bytes when they are ASCII: they are RFC 8785's, and
    the standard library's (what the fast path wrote before), byte for byte."""
    assert encode(value) == bytes(rfc8785.dumps(value))
    ours = _ascii_form(value)
    text = json.dumps(value, ensure_ascii=False, sort_keys=True, separators=(",", ":"))
    if not text.isascii():
        assert ours is None
    elif ours is None:  # orjson takes no key that is a subclass of str: rfc8785 writes it
        assert _has_text_key(value)
    else:
        assert ours == text.encode()


def _has_text_key(value: object) -> bool:
    if isinstance(value, dict):
        return any(type(k) is _Text or _has_text_key(v) for k, v in value.items())
    if isinstance(value, list | tuple):
        return any(_has_text_key(v) for v in value)
    return False


def test_an_orjson_that_writes_ascii_otherwise_is_not_used() -> None:
    """The installed orjson writes every ASCII character as the standard library does
    (the floor in pyproject.toml: 3.10.17 wrote a vertical tab as a bare backslash-u, a
    split between peers of two releases); one that did not would be left aside, and the
    bytes the same."""
    import chain.encoding as encoding

    assert encoding._ORJSON_AGREES
    value = {"note": "a\x0bb\x7f", "list": [1, True, None, "\u2028"]}
    fast = encode(value)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(encoding, "_ORJSON_AGREES", False)
        assert encode(value) == fast == bytes(rfc8785.dumps(value))
