"""Chains private to their members: every chain message is sealed on the wire.

Each chain has a secret *chain key* per epoch (32 random bytes). A message published on
a chain's key expressions (transactions, robots' readiness, consensus, blocks, robot
status) is sealed with the newest chain key its sender holds: XChaCha20-Poly1305 under a
random 24-byte nonce, the key expression as associated data (a message cannot be moved
to another chain or channel), the epoch in clear in front so a receiver knows which key
opens it. Whoever holds no key of the chain reads nothing but the key expression and the
size.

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
from typing import TYPE_CHECKING, Any

import nacl.bindings as sodium
import nacl.exceptions
import nacl.public

from chain.crypto import Signer
from chain.exceptions import ChainError, CorruptStore, EncodingError
from chain.model import KIND_ROBOT, ChainState, CommittedBlock
from chain.wire import LIMITS, Kind, key_chain

if TYPE_CHECKING:
    from chain.node import Node
    from chain.replica import Replica

KEY_BYTES = 32
NONCE_BYTES = 24
MAGIC = b"FLS1"  # Flotilla sealed, version 1
_HEADER = struct.Struct(">4sI")  # magic, epoch
OVERHEAD = _HEADER.size + NONCE_BYTES + 16  # and the tag: what sealing adds to a message
BOX_OVERHEAD = sodium.crypto_box_SEALBYTES  # what a sealed box adds (ephemeral key, tag)


class UnknownEpoch(EncodingError):
    """Sealed under a chain key this daemon does not hold (yet, or any more)."""

    def __init__(self, epoch: int) -> None:
        super().__init__(f"sealed under chain key epoch {epoch}, which this daemon lacks")
        self.epoch = epoch


def sealed_epoch(data: bytes) -> int:
    """The epoch a message ``seal`` made is sealed under (its header is checked by
    ``open_sealed``)."""
    return int(_HEADER.unpack_from(data)[1])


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
        raise UnknownEpoch(epoch)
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
        """``seal_to``; ``EncodingError`` when the key has no X25519 form (no valid point)."""
        try:
            return seal_to(public_key, data, self.random_bytes(KEY_BYTES))
        except (nacl.exceptions.CryptoError, ValueError) as exc:
            raise EncodingError(f"key {public_key[:16]}... cannot be sealed to") from exc

    def open(self, data: bytes, *, max_size: int) -> bytes:
        if len(data) > max_size + BOX_OVERHEAD:
            raise EncodingError(f"sealed box of {len(data)} bytes exceeds the limit")
        try:
            return self._box.decrypt(data)
        except (nacl.exceptions.CryptoError, nacl.exceptions.TypeError, ValueError) as exc:
            raise EncodingError("sealed box does not open with this daemon's key") from exc

    def key_entries(self, members: Mapping[str, str], key: bytes) -> dict[str, str]:
        """A ``chainkey`` transaction's entries: ``key`` sealed to each member (name ->
        public key). A key with no X25519 form gets random bytes: it cannot sign either."""
        out = {}
        for name, public in sorted(members.items()):
            try:
                out[name] = self.seal_to(public, key).hex()
            except EncodingError:
                out[name] = self.random_bytes(KEY_BYTES + BOX_OVERHEAD).hex()
        return out


def usable_key(public_key: str) -> bool:
    """Whether a member's key can be sealed to (a valid Ed25519 point)."""
    try:
        _box_public(public_key)
    except (nacl.exceptions.CryptoError, ValueError):
        return False
    return True


def _store_key(local_id: str) -> str:
    return f"chainkeys:{local_id}"


PULL_EVERY_MS = 2000
# What a daemon behind might seal under a retired key:
HELD_UNTIL_CAUGHT_UP = ("tx", "ready", "status/")


class Sealing:
    """One daemon's side of it: the chain keys it holds (``Replica.keys``), sealing what it
    publishes on a chain and opening what it receives, and, on the organisation, the next
    epoch whenever one is due.

    The keys that came from outside the chain (drawn at creation, carried by an invitation)
    are kept on disk; those from ``chainkey`` entries are read from the blocks again when
    the chain is reloaded. A daemon seals nothing under an epoch older than its chain's
    (it waits for the key), and no transaction, readiness or status before its first
    catch-up after a start (it may be behind a rotation); it drops what is sealed under an
    epoch its chain has left behind, so a removed member can neither read nor inject."""

    def __init__(self, node: Node) -> None:
        self.node = node
        self.boxes = Boxes(node.signer, node.random_bytes)
        self._asked_at = -PULL_EVERY_MS

    # --- the keys --------------------------------------------------------------------

    def load(self, rep: Replica) -> None:
        raw = self.node.store.get(_store_key(rep.local_id)) or "{}"
        try:
            rep.keys = {int(epoch): bytes.fromhex(key) for epoch, key in json.loads(raw).items()}
        except (ValueError, AttributeError) as exc:
            raise CorruptStore(f"the chain keys of {rep.local_id} are damaged: {exc}") from exc

    def keep(self, rep: Replica, epoch: int, key: bytes, *, durable: bool = True) -> None:
        """Hold ``key`` for ``epoch`` of ``rep`` from now on (``durable``: on disk first,
        for a key the chain itself does not hold)."""
        if rep.keys.get(epoch) == key:
            return
        keys = {**rep.keys, epoch: key}
        if durable:
            stored = json.loads(self.node.store.get(_store_key(rep.local_id)) or "{}")
            stored[str(epoch)] = key.hex()
            self.node.store.set(_store_key(rep.local_id), json.dumps(stored))
        rep.keys = keys

    def forget(self, rep: Replica) -> None:
        self.node.store.set(_store_key(rep.local_id), "{}")

    def first_key(self, rep: Replica) -> None:
        """A chain the organisation creates (or created before chains were sealed): a
        fresh key for its first epoch."""
        if rep.state.key_epoch == 0:
            self.keep(rep, 0, self.node.random_bytes(KEY_BYTES))

    def newest(self, rep: Replica) -> tuple[int, bytes] | None:
        if not rep.keys:
            return None
        epoch = max(rep.keys)
        return epoch, rep.keys[epoch]

    def on_block(self, rep: Replica, cblock: CommittedBlock) -> None:
        """A new key epoch with an entry for this daemon (a ``chainkey``, or a ``remove`` or
        ``rekey`` that carries one): its key."""
        node = self.node
        for tx in cblock.block.txs:
            p = tx.payload
            new = p if p.get("kind") == "chainkey" else p.get("chain_key")
            if not isinstance(new, dict) or new.get("keys") is None:
                continue
            entry = new["keys"].get(node.name)
            if entry is None or not node.is_member(rep):
                continue
            try:
                key = self.boxes.open(bytes.fromhex(entry), max_size=KEY_BYTES + BOX_OVERHEAD)
            except EncodingError:
                key = b""
            if len(key) != KEY_BYTES:
                node.metrics["chain-key-unreadable"] += 1
                node.log.error(
                    "%s: the chain key of epoch %d does not open with this daemon's key",
                    rep.local_id,
                    new["epoch"],
                )
                continue
            self.keep(rep, int(new["epoch"]), key, durable=False)

    # --- on the wire -----------------------------------------------------------------

    def seal(self, rep: Replica, channel: str, data: bytes) -> tuple[str, bytes] | None:
        """``data`` sealed for ``rep``'s ``channel`` with its key expression; None while it
        must wait (it is sent again later: the outbox resends, status is periodic, a
        robot says it is ready at its next chance)."""
        node = self.node
        newest = max(rep.keys, default=-1)
        if newest < rep.state.key_epoch:  # not (yet) given the chain's key: never an old one
            node.metrics["sealed-held"] += 1
            now = node.clock.now_ms()
            if node.kind == KIND_ROBOT and now - self._asked_at >= PULL_EVERY_MS:
                self._asked_at = now  # its invitation carries the newest key
                node.invitations.pull()
            return None
        if not rep.caught_up and channel.startswith(HELD_UNTIL_CAUGHT_UP):
            node.metrics["sealed-held"] += 1
            return None
        key = key_chain(rep.chain_id, channel)
        return key, seal(rep.keys, key, data, node.random_bytes(NONCE_BYTES))

    def publish(self, rep: Replica, channel: str, data: bytes) -> bool:
        """Seal and publish to the other daemons (what this one says on a chain it has
        already taken in: its transactions, votes and blocks); False when it must wait
        (``seal``)."""
        sealed = self.seal(rep, channel, data)
        if sealed is not None:
            self.node.transport.publish(*sealed, others_only=True)
        return sealed is not None

    def open(self, rep: Replica, key: str, data: bytes, kind: Kind) -> bytes | None:
        """The plaintext of a message of ``kind`` received on ``key`` of ``rep``, or None
        (counted; under a newer key than this daemon holds, it is behind: it catches up)."""
        node = self.node
        what = kind.value
        if len(data) > LIMITS[kind] + OVERHEAD:
            node.reject(what, f"sealed message of {len(data)} bytes exceeds the limit")
            return None
        try:
            plain = open_sealed(rep.keys, key, data)
        except UnknownEpoch as exc:
            if exc.epoch > max(rep.keys, default=-1) and node.is_member(rep):
                node.metrics["sealed-unknown-epoch"] += 1
                node.sync(rep)
            else:
                node.reject(what, str(exc))
            return None
        except EncodingError as exc:
            node.reject(what, str(exc))
            return None
        if sealed_epoch(data) < rep.state.key_epoch:
            node.metrics["sealed-retired-epoch"] += 1  # from before the last rotation
            return None
        return plain

    def seal_for(self, rep: Replica, name: str, data: bytes) -> bytes | None:
        """``data`` sealed to the member ``name`` of ``rep`` (None: not a member)."""
        member = rep.state.members.get(name)
        if member is None:
            return None
        try:
            return self.boxes.seal_to(member.key, data)
        except EncodingError as exc:
            self.node.log.warning("%s: cannot seal to %s: %s", rep.local_id, name, exc)
            return None

    # --- the organisation's rotation -------------------------------------------------

    def next_key(self, projected: ChainState, members: Mapping[str, str]) -> dict[str, Any]:
        """The next key epoch after ``projected`` (the chain with this daemon's pending
        transactions), sealed to ``members`` (name -> public key): a ``chainkey``
        payload's fields."""
        key = self.node.random_bytes(KEY_BYTES)
        return {"epoch": projected.key_epoch + 1, "keys": self.boxes.key_entries(members, key)}

    def rotate_if_due(self, rep: Replica) -> None:
        """After a member was removed or re-keyed without a new key: one for those who
        remain (once: a pending one leaves none due in the projection)."""
        node = self.node
        if rep.private or rep.state.creator != node.name or not node.is_member(rep):
            return
        projected = node.projected(rep)
        if not projected.rekey_due:
            return
        try:
            self.rotate(rep, projected)
        except ChainError as exc:  # e.g. the disk is full: the next tick tries again
            node.log.warning("%s: could not post the next chain key: %s", rep.local_id, exc)

    def rotate(self, rep: Replica, projected: ChainState | None = None) -> list[str]:
        """Post the chain's next key epoch, sealed to every member."""
        node = self.node
        projected = projected or node.projected(rep)
        members = {name: m.key for name, m in projected.members.items()}
        payload = {"kind": "chainkey", **self.next_key(projected, members)}
        tx_ids = node.submit(rep.local_id, [payload])
        node.log.info(
            "%s: chain key epoch %d for %d member(s)", rep.local_id, payload["epoch"], len(members)
        )
        return tx_ids
