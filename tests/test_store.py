"""The SQLite chain store: what is written survives a reopen; failures are StorageError."""

from __future__ import annotations

from pathlib import Path

import pytest

from chain.exceptions import StorageError
from chain.store import SqliteStore


def test_blocks_and_meta_survive_reopening(tmp_path: Path) -> None:
    path = tmp_path / "chains.sqlite3"
    store = SqliteStore(path)
    store.put_chain("c1", {"perceiving": True})
    for h in range(5):
        store.put_block("c1", h, f"hash{h}", f"block{h}".encode())
    store.set("trusted_org", "abc")
    store.close()
    again = SqliteStore(path)
    assert again.chains() == {"c1": {"perceiving": True}}
    assert again.blocks("c1") == [f"block{h}".encode() for h in range(5)]
    assert again.blocks("c1", 3, 1) == [b"block3"]
    assert again.get("trusted_org") == "abc"
    again.copy_blocks("c1", "copy")
    assert again.blocks("copy", 4) == [b"block4"]
    again.delete_chain("c1")
    assert again.blocks("c1") == []
    again.close()


def test_a_height_is_written_once(tmp_path: Path) -> None:
    store = SqliteStore(tmp_path / "s.sqlite3")
    store.put_block("c1", 0, "h", b"x")
    with pytest.raises(StorageError):
        store.put_block("c1", 0, "other", b"y")
    assert store.blocks("c1") == [b"x"]
    store.close()


def test_an_unopenable_store_is_a_storage_error(tmp_path: Path) -> None:
    with pytest.raises(StorageError):
        SqliteStore(tmp_path / "missing-dir" / "x.sqlite3")
