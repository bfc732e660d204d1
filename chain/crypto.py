"""Ed25519 signatures over canonical sign inputs.

Keys travel as lowercase hex of their 32 raw bytes; signatures as hex of 64 bytes. Signing
is deterministic (RFC 8032), so the same key and message give the same signature on every
peer. Key *generation* needs randomness and lives in the shell (``chain.keys``).
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass, field
from functools import lru_cache

from cryptography.exceptions import InvalidSignature as _OpenSslInvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import (
    Ed25519PrivateKey,
    Ed25519PublicKey,
)
from nacl.exceptions import BadSignatureError, CryptoError
from nacl.signing import VerifyKey

from chain.exceptions import InvalidSignature

_HEX64 = re.compile(r"[0-9a-f]{64}\Z")
_HEX128 = re.compile(r"[0-9a-f]{128}\Z")


@dataclass(frozen=True, slots=True)
class Signer:
    """A daemon's signing identity: its name and its private key."""

    name: str
    private_key: Ed25519PrivateKey
    public_key: str = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        key = self.private_key.public_key().public_bytes_raw().hex()
        object.__setattr__(self, "public_key", key)

    @classmethod
    def from_seed(cls, name: str, seed: bytes) -> Signer:
        return cls(name, Ed25519PrivateKey.from_private_bytes(seed))

    def sign(self, message: bytes) -> str:
        """Sign ``message``; what we sign is known to verify (every peer checks its own
        transactions in every block: they need not cost it a verification)."""
        signature = self.private_key.sign(message).hex()
        _VERIFIED.remember(VerifiedSignatures.digest(self.public_key, signature, message))
        return signature


def is_public_key(text: object) -> bool:
    return isinstance(text, str) and bool(_HEX64.match(text))


def verify(public_key: str, signature: object, message: bytes) -> None:
    """Raise ``InvalidSignature`` unless ``signature`` signs ``message`` under ``public_key``."""
    if not is_public_key(public_key):
        raise InvalidSignature("public key is not 64 hex digits")
    if not isinstance(signature, str) or not _HEX128.match(signature):
        raise InvalidSignature("signature is not 128 hex digits")
    digest = VerifiedSignatures.digest(public_key, signature, message)
    if digest in _VERIFIED:
        return
    if not _verifies(public_key, signature, message):
        raise InvalidSignature("signature does not verify")
    _VERIFIED.remember(digest)


class VerifiedSignatures:
    """Signatures known to verify, by the digest of (key, signature, message): a vote or
    a transaction arrives several times (resent, in a proposal, in a block), and whether
    a signature verifies is a pure function of the three, so the answer can be kept.
    Bounded (the oldest go first); only the digest is kept, not the message."""

    def __init__(self, size: int) -> None:
        self.size = size
        self._known: dict[bytes, None] = {}

    @staticmethod
    def digest(public_key: str, signature: str, message: bytes) -> bytes:
        # The key and the signature have fixed lengths (checked before): no ambiguity.
        return hashlib.sha256(f"{public_key}{signature}".encode() + message).digest()

    def __contains__(self, digest: bytes) -> bool:
        return digest in self._known

    def remember(self, digest: bytes) -> None:
        self._known[digest] = None
        if len(self._known) > self.size:
            del self._known[next(iter(self._known))]

    def clear(self) -> None:
        self._known.clear()


_VERIFIED = VerifiedSignatures(65_536)


def forget_verified() -> None:
    """Forget which signatures verified (for benchmarks: a peer seeing them first)."""
    _VERIFIED.clear()


def use_verified(cache: VerifiedSignatures) -> VerifiedSignatures:
    """Make ``cache`` the record of verified signatures, and return the one before (a
    simulation of several peers in one process gives each its own)."""
    global _VERIFIED
    before, _VERIFIED = _VERIFIED, cache
    return before


def _verifies(public_key: str, signature: str, message: bytes) -> bool:
    # libsodium verifies in about 55 µs here, OpenSSL (cryptography) in 95: every peer
    # checks every transaction of every block, so this is the chain's floor. What libsodium
    # refuses, OpenSSL decides: libsodium is the stricter (small-order points), and the
    # chain's rule stays what it was, OpenSSL's, for chains stored before and for peers
    # of the version before.
    try:
        _verify_key(public_key).verify(message, bytes.fromhex(signature))
    except (BadSignatureError, CryptoError, ValueError):
        try:
            Ed25519PublicKey.from_public_bytes(bytes.fromhex(public_key)).verify(
                bytes.fromhex(signature), message
            )
        except (_OpenSslInvalidSignature, ValueError):
            return False
    return True


@lru_cache(maxsize=4096)
def _verify_key(public_key: str) -> VerifyKey:
    return VerifyKey(bytes.fromhex(public_key))
