"""Chains private to their members: every chain message is sealed on the wire.

Each chain has a secret *chain key* per epoch (32 random bytes). A message published on
a chain's key expressions (transactions, consensus, blocks, robot status) is sealed with
the newest chain key its sender holds: XChaCha20-Poly1305 under a random 24-byte nonce,
the key expression as associated data (a message cannot be moved to another chain or
channel), the epoch in clear in front so a receiver knows which key opens it. Whoever holds
no key of the chain reads nothing but the key expression and the size.

How a member gets the keys:
- epoch 0 is drawn by the organisation when it creates the chain;
- an invitation (``chain.invites``) carries the newest key, the whole invitation sealed to
  the invited robot's own key;
- a ``chainkey`` transaction (organisation only; ``chain.rules``) starts the next epoch: it
  holds the new key sealed to every member's key, one entry each. The organisation posts
  one whenever a member was removed or re-keyed (``ChainState.rekey_due``), so from the
  block that carries it on, the removed member (or the old key) reads no more.
Catch-up replies (``chain.sync``) are sealed to the member who asked, so a member can read
the chain's history whatever epoch it joined in, and an outsider who asks gets nothing.

"Sealed to a member's key" is a libsodium sealed box (ephemeral X25519 + XSalsa20-Poly1305)
to the X25519 form of the member's Ed25519 key: the key the chain already knows for it, so
nothing new has to be distributed or trusted (the same key pair used to sign and to decrypt;
Thormarker, "On using the same key pair for Ed25519 and an X25519 based KEM", 2021).

Signatures still do all the authentication: sealing is for confidentiality only, and a
message that opens is verified as before.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING

import nacl.bindings as sodium
import nacl.exceptions
import nacl.public

from chain.crypto import Signer
from chain.exceptions import EncodingError
from chain.model import CommittedBlock
from chain.wire import LIMITS, Kind, key_chain

if TYPE_CHECKING:
    from chain.node import Node
    from chain.replica import Replica

KEY_BYTES = 32
NONCE_BYTES = 24
MAGIC = b"FLS1"  # Flotilla sealed, version 1
_HEADER = struct.Struct(">4sI")  # magic, epoch
OVERHEAD = _HEADER.size + NONCE_BYTES + 16  # and the tag: what sealing adds to a message


class UnknownEpoch(EncodingError):
    """Sealed under a chain key this daemon does not hold (yet, or any more)."""


def seal(keys: Mapping[int, bytes], aad: str, data: bytes, nonce: bytes) -> bytes:
    """``data`` sealed under the newest of ``keys`` (epoch -> key), bound to ``aad``."""
    epoch = max(keys)
    header = _HEADER.pack(MAGIC, epoch)
    box = sodium.crypto_aead_xchacha20poly1305_ietf_encrypt(
        data, header + aad.encode(), nonce, keys[epoch]
    )
    return header + nonce + box


def open_sealed(keys: Mapping[int, bytes], aad: str, data: bytes) -> bytes:
    """The plaintext of a message ``seal`` made, or ``EncodingError`` (``UnknownEpoch``
    when it is sealed under a key not in ``keys``)."""
    if len(data) < OVERHEAD:
        raise EncodingError("not a sealed chain message (too short)")
    magic, epoch = _HEADER.unpack_from(data)
    if magic != MAGIC:
        raise EncodingError("not a sealed chain message")
    key = keys.get(epoch)
    if key is None:
        raise UnknownEpoch(f"sealed under chain key epoch {epoch}, which this daemon lacks")
    nonce = data[_HEADER.size : _HEADER.size + NONCE_BYTES]
    try:
        return sodium.crypto_aead_xchacha20poly1305_ietf_decrypt(
            data[_HEADER.size + NONCE_BYTES :], data[: _HEADER.size] + aad.encode(), nonce, key
        )
    except nacl.exceptions.CryptoError as exc:
        raise EncodingError(f"sealed message does not open under epoch {epoch}") from exc


def _box_public(public_key: str) -> nacl.public.PublicKey:
    return nacl.public.PublicKey(
        sodium.crypto_sign_ed25519_pk_to_curve25519(bytes.fromhex(public_key))
    )


def seal_to(public_key: str, data: bytes, seed: bytes) -> bytes:
    """``data`` readable only by the holder of the Ed25519 key ``public_key`` (hex): a
    libsodium sealed box (``crypto_box_seal``), its ephemeral key made from ``seed`` (32
    random bytes) so that the simulator's runs replay exactly."""
    recipient = bytes(_box_public(public_key))
    ephemeral, secret = sodium.crypto_box_seed_keypair(seed)
    nonce = sodium.crypto_generichash_blake2b_salt_personal(
        ephemeral + recipient, digest_size=sodium.crypto_box_NONCEBYTES
    )
    return ephemeral + sodium.crypto_box(data, nonce, recipient, secret)


class Boxes:
    """Sealing to members' keys (``seal_to``, with the daemon's source of random bytes) and
    opening what was sealed to this daemon's own key."""

    def __init__(self, signer: Signer, random_bytes: Callable[[int], bytes]) -> None:
        seed = signer.private_key.private_bytes_raw()
        _pk, secret = sodium.crypto_sign_seed_keypair(seed)
        private = nacl.public.PrivateKey(sodium.crypto_sign_ed25519_sk_to_curve25519(secret))
        self._box = nacl.public.SealedBox(private)
        self.random_bytes = random_bytes

    def seal_to(self, public_key: str, data: bytes) -> bytes:
        return seal_to(public_key, data, self.random_bytes(KEY_BYTES))

    def open(self, data: bytes) -> bytes:
        try:
            return self._box.decrypt(data)
        except (nacl.exceptions.CryptoError, nacl.exceptions.TypeError, ValueError) as exc:
            raise EncodingError("sealed box does not open with this daemon's key") from exc

    def key_entries(self, members: Mapping[str, str], key: bytes) -> dict[str, str]:
        """A ``chainkey`` transaction's entries: ``key`` sealed to each member (name ->
        public key)."""
        return {name: self.seal_to(public, key).hex() for name, public in sorted(members.items())}


def _store_key(local_id: str) -> str:
    return f"chainkeys:{local_id}"


class Sealing:
    """One daemon's side of it: the chain keys it holds (``Replica.keys``, kept on disk as
    they come), sealing what it publishes on a chain and opening what it receives, and, on
    the organisation, the next epoch whenever one is due."""

    def __init__(self, node: Node) -> None:
        self.node = node
        self.boxes = Boxes(node.signer, node.random_bytes)

    # --- the keys --------------------------------------------------------------------

    def load(self, rep: Replica) -> None:
        raw = json.loads(self.node.store.get(_store_key(rep.local_id)) or "{}")
        rep.keys = {int(epoch): bytes.fromhex(key) for epoch, key in raw.items()}

    def keep(self, rep: Replica, epoch: int, key: bytes) -> None:
        """Hold ``key`` for ``epoch`` of ``rep`` from now on (on disk first)."""
        if rep.keys.get(epoch) == key:
            return
        keys = {**rep.keys, epoch: key}
        self.node.store.set(
            _store_key(rep.local_id), json.dumps({str(e): k.hex() for e, k in keys.items()})
        )
        rep.keys = keys

    def first_key(self, rep: Replica) -> None:
        """A chain the organisation creates (or created before chains were sealed): a
        fresh key for its current epoch."""
        self.keep(rep, rep.state.key_epoch, self.node.random_bytes(KEY_BYTES))

    def newest(self, rep: Replica) -> tuple[int, bytes] | None:
        if not rep.keys:
            return None
        epoch = max(rep.keys)
        return epoch, rep.keys[epoch]

    def on_block(self, rep: Replica, cblock: CommittedBlock) -> None:
        """A ``chainkey`` transaction with an entry for this daemon: the next epoch's key."""
        node = self.node
        for tx in cblock.block.txs:
            if tx.payload.get("kind") != "chainkey":
                continue
            entry = tx.payload["keys"].get(node.name)
            if entry is None or not node.is_member(rep):
                continue
            try:
                key = self.boxes.open(bytes.fromhex(entry))
            except EncodingError:
                node.metrics["chain-key-unreadable"] += 1
                node.log.error(
                    "%s: the chain key of epoch %d does not open with this daemon's key",
                    rep.local_id,
                    tx.payload["epoch"],
                )
                continue
            if len(key) == KEY_BYTES:
                self.keep(rep, int(tx.payload["epoch"]), key)

    # --- on the wire -----------------------------------------------------------------

    def seal(self, rep: Replica, channel: str, data: bytes) -> tuple[str, bytes] | None:
        """``data`` sealed for ``rep``'s ``channel`` with its key expression; None while
        this daemon holds no key of the chain (what it sends is sent again later)."""
        node = self.node
        if not rep.keys:
            node.metrics["unsealed-held"] += 1
            return None
        key = key_chain(rep.chain_id, channel)
        return key, seal(rep.keys, key, data, node.random_bytes(NONCE_BYTES))

    def publish(self, rep: Replica, channel: str, data: bytes) -> None:
        sealed = self.seal(rep, channel, data)
        if sealed is not None:
            self.node.transport.publish(*sealed)

    def open(self, rep: Replica, key: str, data: bytes, kind: Kind) -> bytes | None:
        """The plaintext of a message of ``kind`` received on ``key`` of ``rep``, or None
        (counted: under a key this daemon lacks, it is probably behind, so it catches up)."""
        node = self.node
        what = kind.value
        if len(data) > LIMITS[kind] + OVERHEAD:
            node.reject(what, f"sealed message of {len(data)} bytes exceeds the limit")
            return None
        try:
            return open_sealed(rep.keys, key, data)
        except UnknownEpoch:
            node.metrics["sealed-unknown-epoch"] += 1
            node.sync(rep)
        except EncodingError as exc:
            node.reject(what, str(exc))
        return None

    def seal_for(self, rep: Replica, name: str, data: bytes) -> bytes | None:
        """``data`` sealed to the member ``name`` of ``rep`` (None: not a member)."""
        member = rep.state.members.get(name)
        return None if member is None else self.boxes.seal_to(member.key, data)

    # --- the organisation's rotation -------------------------------------------------

    def rotate_if_due(self, rep: Replica) -> None:
        """After a member was removed or re-keyed: a new chain key for those who remain
        (once: not while one is pending)."""
        node = self.node
        if rep.private or rep.state.creator != node.name or not node.is_member(rep):
            return
        if any(tx.payload.get("kind") == "chainkey" for tx, _ in rep.outbox.values()):
            return
        if node.projected(rep).rekey_due:
            self.rotate(rep)

    def rotate(self, rep: Replica) -> list[str]:
        """Post the chain's next key epoch, sealed to every member (after this daemon's
        pending transactions)."""
        node = self.node
        projected = node.projected(rep)
        members = {name: m.key for name, m in projected.members.items()}
        epoch = projected.key_epoch + 1
        key = node.random_bytes(KEY_BYTES)
        payload = {"kind": "chainkey", "epoch": epoch, "keys": self.boxes.key_entries(members, key)}
        tx_ids = node.submit(rep.local_id, [payload])
        node.log.info("%s: chain key epoch %d for %d member(s)", rep.local_id, epoch, len(members))
        return tx_ids
