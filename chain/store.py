"""The chain store: committed blocks and per-chain metadata in SQLite.

One file (``<data_dir>/chains.sqlite3``) in WAL mode. Blocks are kept as their canonical
JSON bytes, keyed by (chain, height); a block is written before it is announced, so a
restarted daemon never loses what it committed. sqlite3 errors become ``StorageError``.
"""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from chain.exceptions import StorageError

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
CREATE TABLE IF NOT EXISTS kv (
    key   TEXT PRIMARY KEY,
    value TEXT NOT NULL
);
"""


class SqliteStore:
    def __init__(self, path: Path | str) -> None:
        try:
            self._db = sqlite3.connect(str(path), isolation_level=None, check_same_thread=False)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=FULL")
            self._db.executescript(SCHEMA)
        except sqlite3.Error as exc:
            raise StorageError(f"cannot open chain store {path}: {exc}") from exc

    @contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        try:
            self._db.execute("BEGIN IMMEDIATE")
            yield self._db
            self._db.execute("COMMIT")
        except sqlite3.Error as exc:
            if self._db.in_transaction:
                self._db.execute("ROLLBACK")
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
        try:
            rows = self._db.execute("SELECT local_id, meta FROM chains ORDER BY local_id")
            return {lid: json.loads(meta) for lid, meta in rows}
        except sqlite3.Error as exc:
            raise StorageError(str(exc)) from exc

    def delete_chain(self, local_id: str) -> None:
        with self._tx() as db:
            db.execute("DELETE FROM blocks WHERE local_id = ?", (local_id,))
            db.execute("DELETE FROM chains WHERE local_id = ?", (local_id,))

    def put_block(self, local_id: str, height: int, block_hash: str, data: bytes) -> None:
        with self._tx() as db:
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
        try:
            rows = self._db.execute(
                "SELECT data FROM blocks WHERE local_id = ? AND height >= ? "
                "ORDER BY height LIMIT ?",
                (local_id, start, limit),
            )
            return [bytes(row[0]) for row in rows]
        except sqlite3.Error as exc:
            raise StorageError(str(exc)) from exc

    def get(self, key: str) -> str | None:
        try:
            row = self._db.execute("SELECT value FROM kv WHERE key = ?", (key,)).fetchone()
        except sqlite3.Error as exc:
            raise StorageError(str(exc)) from exc
        return None if row is None else str(row[0])

    def set(self, key: str, value: str) -> None:
        with self._tx() as db:
            db.execute(
                "INSERT INTO kv(key, value) VALUES(?, ?) "
                "ON CONFLICT(key) DO UPDATE SET value = excluded.value",
                (key, value),
            )
