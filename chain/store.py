"""The chain store: committed blocks, the vote log and per-chain metadata.

``BlockStore`` is the seam: the node needs nothing else from a disk. ``SqliteStore`` is
the real one: one file (``<data_dir>/chains.sqlite3``) in WAL mode with ``synchronous =
FULL``, so a call that returned is on disk. Its in-memory twin is
``chain.memory.MemoryStore``; both pass the same contract test (``tests/test_store.py``).

What the node relies on:
- a block is written once per (chain, height), before it is announced, so a restarted
  daemon never loses what it committed (a second write of a height is a ``StorageError``);
  a follower's copy (``durable=False``) does not wait for the disk: it outlives a crash of
  the daemon, and what a power cut takes is fetched again from the peers (the validators'
  copies, the vote log and the outbox always wait);
- the vote log (``append_wal``) is durable before the votes it holds are sent, so a
  restarted validator never signs two different things at one height and round;
- the daemon's own transactions are kept (``put_pending``) before the API acknowledges
  them, until a block includes them: a restarted daemon resends them, and never signs a
  second transaction with a sequence number it already used. Those its allocator makes
  (``durable=False``) outlive a crash of the daemon but not a power cut, after which a
  number may be signed twice: the allocator makes them again from the chain, and the
  outbox signs again the one whose number the other took;
- every failure of the medium is a ``StorageError`` (sqlite3 errors are translated here).
"""

from __future__ import annotations

import contextlib
import json
import os
import sqlite3
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Protocol

from chain.exceptions import CorruptStore, StorageError

SCHEMA = """
CREATE TABLE IF NOT EXISTS chains (
    local_id TEXT PRIMARY KEY,
    meta     TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS blocks (
    local_id TEXT NOT NULL,
    height   INTEGER NOT NULL,
    hash     TEXT NOT NULL,
    data     BLOB NOT NULL,
    PRIMARY KEY (local_id, height)
);
CREATE TABLE IF NOT EXISTS wal (
    local_id TEXT NOT NULL,
    height   INTEGER NOT NULL,
    n        INTEGER NOT NULL,
    data     BLOB NOT NULL,
    PRIMARY KEY (local_id, height, n)
);
CREATE TABLE IF NOT EXISTS pending (
    local_id TEXT NOT NULL,
    seq      INTEGER NOT NULL,
    data     BLOB NOT NULL,
    PRIMARY KEY (local_id, seq)
);
CREATE TABLE IF NOT EXISTS kv (
    key   TEXT PRIMARY KEY,
    value TEXT NOT NULL
);
"""


class BlockStore(Protocol):
    """What a node keeps on disk. ``failing`` is why the last write failed (the disk full,
    an I/O error), None again once a write succeeds."""

    failing: str | None

    def put_chain(self, local_id: str, meta: dict[str, Any]) -> None: ...

    def chains(self) -> dict[str, dict[str, Any]]: ...

    def delete_chain(self, local_id: str) -> None: ...

    def put_block(
        self, local_id: str, height: int, block_hash: str, data: bytes, *, durable: bool = True
    ) -> None: ...

    def blocks(self, local_id: str, start: int = 0, limit: int = -1) -> list[bytes]: ...

    def copy_blocks(self, source: str, target: str) -> None: ...

    def append_wal(self, local_id: str, height: int, records: list[bytes]) -> None: ...

    def wal(self, local_id: str, height: int) -> list[bytes]: ...

    def prune_wal(self, local_id: str, below: int) -> None: ...

    def put_pending(
        self, local_id: str, txs: list[tuple[int, bytes]], *, durable: bool = True
    ) -> None: ...

    def pending(self, local_id: str) -> list[bytes]: ...

    def drop_pending(self, local_id: str, seqs: list[int]) -> None: ...

    def get(self, key: str) -> str | None: ...

    def set(self, key: str, value: str) -> None: ...

    def close(self) -> None: ...


class SqliteStore:
    def __init__(self, path: Path | str) -> None:
        try:
            self._db = sqlite3.connect(str(path), isolation_level=None, check_same_thread=False)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=FULL")
            self._db.executescript(SCHEMA)
        except sqlite3.Error as exc:
            raise CorruptStore(f"cannot open chain store {path}: {exc}") from exc
        self.failing: str | None = None
        for suffix in ("", "-wal", "-shm"):  # the chains are the members' business only
            with contextlib.suppress(FileNotFoundError):
                os.chmod(f"{path}{suffix}", 0o600)

    @contextmanager
    def _tx(self, durable: bool = True) -> Iterator[sqlite3.Connection]:
        """A transaction; ``durable``: the call returns once it is on the disk (else once
        SQLite has it: a later durable one, or a checkpoint, takes it to the disk)."""
        if not durable:
            with self._relaxed(), self._tx() as db:
                yield db
            return
        try:
            self._db.execute("BEGIN IMMEDIATE")
            yield self._db
            self._db.execute("COMMIT")
        except sqlite3.Error as exc:
            if self._db.in_transaction:
                self._db.execute("ROLLBACK")
            if not isinstance(exc, sqlite3.IntegrityError):  # a clash is no fault of the disk
                self.failing = str(exc)
            raise StorageError(str(exc)) from exc
        self.failing = None

    @contextmanager
    def _relaxed(self) -> Iterator[None]:
        try:
            self._db.execute("PRAGMA synchronous=NORMAL")
            try:
                yield
            finally:
                self._db.execute("PRAGMA synchronous=FULL")
        except sqlite3.Error as exc:
            self.failing = str(exc)
            raise StorageError(str(exc)) from exc

    def _read(self, sql: str, args: tuple[Any, ...]) -> list[Any]:
        try:
            return list(self._db.execute(sql, args))
        except sqlite3.Error as exc:
            raise StorageError(str(exc)) from exc

    def close(self) -> None:
        self._db.close()

    def put_chain(self, local_id: str, meta: dict[str, Any]) -> None:
        with self._tx() as db:
            db.execute(
                "INSERT INTO chains(local_id, meta) VALUES(?, ?) "
                "ON CONFLICT(local_id) DO UPDATE SET meta = excluded.meta",
                (local_id, json.dumps(meta, sort_keys=True)),
            )

    def chains(self) -> dict[str, dict[str, Any]]:
        rows = self._read("SELECT local_id, meta FROM chains ORDER BY local_id", ())
        return {lid: json.loads(meta) for lid, meta in rows}

    def delete_chain(self, local_id: str) -> None:
        with self._tx() as db:
            # The vote log stays: a validator that joins the chain again must not sign
            # anything it signed differently before.
            db.execute("DELETE FROM blocks WHERE local_id = ?", (local_id,))
            db.execute("DELETE FROM pending WHERE local_id = ?", (local_id,))
            db.execute("DELETE FROM chains WHERE local_id = ?", (local_id,))

    def put_block(
        self, local_id: str, height: int, block_hash: str, data: bytes, *, durable: bool = True
    ) -> None:
        with self._tx(durable) as db:
            db.execute(
                "INSERT INTO blocks(local_id, height, hash, data) VALUES(?, ?, ?, ?)",
                (local_id, height, block_hash, data),
            )

    def copy_blocks(self, source: str, target: str) -> None:
        with self._tx() as db:
            db.execute(
                "INSERT INTO blocks(local_id, height, hash, data) "
                "SELECT ?, height, hash, data FROM blocks WHERE local_id = ?",
                (target, source),
            )

    def blocks(self, local_id: str, start: int = 0, limit: int = -1) -> list[bytes]:
        rows = self._read(
            "SELECT data FROM blocks WHERE local_id = ? AND height >= ? ORDER BY height LIMIT ?",
            (local_id, start, limit),
        )
        return [bytes(row[0]) for row in rows]

    def append_wal(self, local_id: str, height: int, records: list[bytes]) -> None:
        with self._tx() as db:
            row = db.execute(
                "SELECT COALESCE(MAX(n), -1) FROM wal WHERE local_id = ? AND height = ?",
                (local_id, height),
            ).fetchone()
            first = int(row[0]) + 1
            db.executemany(
                "INSERT INTO wal(local_id, height, n, data) VALUES(?, ?, ?, ?)",
                [(local_id, height, first + i, data) for i, data in enumerate(records)],
            )

    def wal(self, local_id: str, height: int) -> list[bytes]:
        rows = self._read(
            "SELECT data FROM wal WHERE local_id = ? AND height = ? ORDER BY n",
            (local_id, height),
        )
        return [bytes(row[0]) for row in rows]

    def prune_wal(self, local_id: str, below: int) -> None:
        with self._tx() as db:
            db.execute("DELETE FROM wal WHERE local_id = ? AND height < ?", (local_id, below))

    def put_pending(
        self, local_id: str, txs: list[tuple[int, bytes]], *, durable: bool = True
    ) -> None:
        with self._tx(durable) as db:
            db.executemany(
                # A row already there at that number was dropped without being forgotten
                # (the disk refused): the new transaction replaces it.
                "INSERT OR REPLACE INTO pending(local_id, seq, data) VALUES(?, ?, ?)",
                [(local_id, seq, data) for seq, data in txs],
            )

    def pending(self, local_id: str) -> list[bytes]:
        rows = self._read("SELECT data FROM pending WHERE local_id = ? ORDER BY seq", (local_id,))
        return [bytes(row[0]) for row in rows]

    def drop_pending(self, local_id: str, seqs: list[int]) -> None:
        # Not waiting for the disk: a drop a power cut forgets is done again at the start
        # (the outbox settles what the chain has committed).
        with self._tx(durable=False) as db:
            db.executemany(
                "DELETE FROM pending WHERE local_id = ? AND seq = ?",
                [(local_id, seq) for seq in seqs],
            )

    def get(self, key: str) -> str | None:
        rows = self._read("SELECT value FROM kv WHERE key = ?", (key,))
        return None if not rows else str(rows[0][0])

    def set(self, key: str, value: str) -> None:
        with self._tx() as db:
            db.execute(
                "INSERT INTO kv(key, value) VALUES(?, ?) "
                "ON CONFLICT(key) DO UPDATE SET value = excluded.value",
                (key, value),
            )
