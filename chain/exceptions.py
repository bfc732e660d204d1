"""Errors raised by the chain package.

ChainError
├── EncodingError        bytes or values that are not canonical signed data
├── InvalidSignature     a signature does not verify under the claimed key
├── InvalidTransaction   a transaction breaks a chain rule (membership, sequence, kind)
├── InvalidBlock         a block or its commit certificate breaks a chain rule
├── TermSyntaxError      a paper-notation term does not parse (carries the position)
├── StorageError         the chain store failed (translated from sqlite3)
├── TransportError       the network could not be opened (an endpoint taken, a bad address)
├── UnknownChain         no chain with that id on this node
├── Conflict             well-formed, but clashes with the node's state
└── NotFound             a peer, block or transaction that is not known here
"""

from __future__ import annotations


class ChainError(Exception):
    """Base of every error the chain package raises."""


class EncodingError(ChainError):
    pass


class InvalidSignature(ChainError):
    pass


class InvalidTransaction(ChainError):
    pass


class InvalidBlock(ChainError):
    pass


class TermSyntaxError(ChainError):
    def __init__(self, message: str, position: int) -> None:
        super().__init__(f"{message} at position {position}")
        self.position = position


class StorageError(ChainError):
    pass


class CorruptStore(StorageError):
    """The store holds something that does not verify: the daemon refuses to start on it."""


class TransportError(ChainError):
    """The transport could not be opened: the daemon cannot start on it (Zenoh's words)."""


class UnknownChain(ChainError):
    pass


class Conflict(ChainError):
    """The call is well-formed but clashes with the node's state (read-only copy, name taken,
    a peer name claimed by two keys)."""


class NotFound(ChainError):
    """A peer, block or transaction the call names is not known here."""
