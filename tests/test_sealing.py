"""The sealing of chain messages (``chain.privacy``): what opens and what does not, the
sealed box's compatibility with libsodium's, and, in the simulator, chains stored before
sealing existed: the organisation draws a key for them and its robots get it by
invitation."""

from __future__ import annotations

import random
from pathlib import Path

import nacl.bindings as sodium
import nacl.public
import pytest

from chain.exceptions import EncodingError
from chain.memory import actor
from chain.model import KIND_ROBOT, Member
from chain.payloads import SEALED_KEY_HEX
from chain.privacy import (
    MAGIC,
    OVERHEAD,
    Boxes,
    UnknownEpoch,
    open_sealed,
    seal,
    seal_to,
    sealed_epoch,
    usable_key,
)
from chain.rules import apply_block, genesis_state
from chain.wire import Kind, decode_message
from flotilla.chaos import World, make_config

DATA = Path(__file__).parent / "data"
KEY0, KEY1 = bytes(range(32)), bytes(range(1, 33))
AAD = "flotilla/v1/chain/c-1/tx"
NONCE = bytes(24)


def test_a_message_opens_under_its_epoch_and_its_key_expression_only() -> None:
    sealed = seal({0: KEY0, 1: KEY1}, AAD, b"hello", NONCE)
    assert sealed.startswith(MAGIC + (1).to_bytes(4, "big"))  # the newest epoch
    assert len(sealed) == len(b"hello") + OVERHEAD
    assert open_sealed({1: KEY1}, AAD, sealed) == b"hello"
    assert sealed_epoch(sealed) == 1
    with pytest.raises(UnknownEpoch) as lacking:
        open_sealed({0: KEY0}, AAD, sealed)
    assert lacking.value.epoch == 1
    refusals = [
        ({0: KEY0}, AAD, sealed, UnknownEpoch, "epoch 1, which this daemon lacks"),
        ({1: KEY0}, AAD, sealed, EncodingError, "does not open under epoch 1"),
        ({1: KEY1}, "flotilla/v1/chain/c-1/block", sealed, EncodingError, "does not open"),
        ({1: KEY1}, AAD, sealed[:-1] + bytes([sealed[-1] ^ 1]), EncodingError, "does not open"),
        ({1: KEY1}, AAD, b"XXXX" + sealed[4:], EncodingError, "not a sealed chain message"),
        ({1: KEY1}, AAD, sealed[: OVERHEAD - 1], EncodingError, "too short"),
        ({1: KEY1}, AAD, b'{"body": {}}', EncodingError, "too short"),
    ]
    for keys, aad, data, error, reason in refusals:
        with pytest.raises(error, match=reason):
            open_sealed(keys, aad, data)
    # the epoch in clear is bound too: a message relabelled to another epoch does not open
    relabelled = MAGIC + (0).to_bytes(4, "big") + sealed[8:]
    with pytest.raises(EncodingError, match="does not open under epoch 0"):
        open_sealed({0: KEY1}, AAD, relabelled)


def test_a_sealed_box_is_libsodiums_and_opens_for_its_member_only() -> None:
    usv1, uav1 = actor("USV1"), actor("UAV1")
    rng = random.Random(5)
    box = seal_to(usv1.public_key, KEY0, rng.randbytes(32))
    assert len(box.hex()) == SEALED_KEY_HEX  # what a chainkey entry must be
    assert box == seal_to(usv1.public_key, KEY0, random.Random(5).randbytes(32))  # replays
    mine = Boxes(usv1, rng.randbytes)
    assert mine.open(box, max_size=64) == KEY0
    # libsodium's own crypto_box_seal_open, with the X25519 form of USV1's key
    _pk, secret = sodium.crypto_sign_seed_keypair(usv1.private_key.private_bytes_raw())
    x_secret = nacl.public.PrivateKey(sodium.crypto_sign_ed25519_sk_to_curve25519(secret))
    assert nacl.public.SealedBox(x_secret).decrypt(box) == KEY0
    with pytest.raises(EncodingError, match="does not open with this daemon's key"):
        Boxes(uav1, rng.randbytes).open(box, max_size=64)
    with pytest.raises(EncodingError, match="does not open"):
        mine.open(b"short", max_size=64)
    with pytest.raises(EncodingError, match="exceeds the limit"):
        mine.open(box, max_size=31)
    # a key that is no point of the curve can be neither sealed to nor shared
    bad = next(k for k in (f"{n:064x}" for n in range(2, 100)) if not usable_key(k))
    assert usable_key(usv1.public_key) and not usable_key(bad)
    with pytest.raises(EncodingError, match="cannot be sealed to"):
        mine.seal_to(bad, KEY0)
    entries = mine.key_entries({"UAV1": uav1.public_key, "USV1": usv1.public_key, "bad": bad}, KEY1)
    assert list(entries) == ["UAV1", "USV1", "bad"]
    assert len(entries["bad"]) == SEALED_KEY_HEX  # filler: the rules take it, nobody reads it
    assert Boxes(uav1, rng.randbytes).open(bytes.fromhex(entries["UAV1"]), max_size=64) == KEY1
    assert mine.open(bytes.fromhex(entries["USV1"]), max_size=64) == KEY1


def test_chains_stored_before_sealing_get_a_key_and_go_on() -> None:
    """The real nodes in the simulator, no faults: a chain and its mission, then every
    daemon's chain keys forgotten (a store from the version before) and every daemon
    restarted. orgd draws a key, invites its robots again with it, and the chain goes on."""
    world = World(make_config(3, faults=False, validators=("org", "USV1", "UAV1", "UAV2")))
    for peer in world.peers.values():
        world.start(peer)
    world.scheduler.run_until(200)
    org = world.peers["org"].node
    assert org is not None
    robots = [
        Member(n, p.signer.public_key, KIND_ROBOT) for n, p in world.peers.items() if n != "org"
    ]
    rep = org.create_chain("old", ["org", "USV1", "UAV1", "UAV2"], "market", robots[:3])
    org.share(rep.local_id, robots[3:])
    chain_id = rep.chain_id
    world.scheduler.run_until(world.scheduler.now + 3000)
    joined = [p for p in world.peers.values() if p.node and chain_id in p.node.replicas]
    assert len(joined) == len(world.peers)
    for peer in world.peers.values():
        world.crash(peer)
        peer.store.reopen().set(f"chainkeys:{chain_id}", "{}")
    for peer in world.peers.values():
        world.start(peer)
    org = world.peers["org"].node
    assert org is not None
    height = org.replicas[chain_id].state.height
    world.scheduler.run_until(world.scheduler.now + 2000)
    org.submit(chain_id, [{"kind": "note", "data": "after"}])
    world.scheduler.run_until(world.scheduler.now + 5000)
    for peer in world.peers.values():
        assert peer.node is not None
        got = peer.node.replicas[chain_id]
        assert got.keys and max(got.keys) == 0, peer.name
        assert got.keys == org.replicas[chain_id].keys  # the one key orgd drew
        assert got.state.height > height, peer.name


def test_a_chain_stored_before_sealing_still_verifies() -> None:
    """Blocks made by the version before chain keys (share, bids, attest, rekey, remove, a
    note after), kept as they were written: every state root still matches, and the remove
    and rekey in them leave a new chain key due."""
    lines = (DATA / "chain_before_sealing.jsonl").read_text().splitlines()
    blocks = [decode_message(Kind.BLOCK, line.encode()) for line in lines]
    state = genesis_state(blocks[0])
    for cblock in blocks[1:]:
        state = apply_block(state, cblock)
    assert state.height == len(blocks) - 1
    assert "UAV2" not in state.members and state.key_epoch == 0 and state.rekey_due
