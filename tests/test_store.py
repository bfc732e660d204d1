"""The chain store contract, run over both stores (SQLite and its in-memory twin): what is
written is read back, a height is written once, failures are ``StorageError``; and what
only a file shows (surviving a reopen, an unopenable path, its mode)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from chain.exceptions import StorageError
from chain.memory import MemoryStore
from chain.store import BlockStore, SqliteStore


@pytest.fixture(params=["sqlite", "memory"])
def store(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[BlockStore]:
    s: BlockStore = (
        SqliteStore(tmp_path / "s.sqlite3") if request.param == "sqlite" else MemoryStore()
    )
    yield s
    s.close()


def test_blocks_meta_and_keys_read_back(store: BlockStore) -> None:
    store.put_chain("c1", {"perceiving": True})
    for h in range(5):
        store.put_block("c1", h, f"hash{h}", f"block{h}".encode())
    store.set("trusted_org", "abc")
    assert store.chains() == {"c1": {"perceiving": True}}
    assert store.blocks("c1") == [f"block{h}".encode() for h in range(5)]
    assert store.blocks("c1", 3, 1) == [b"block3"]
    assert store.blocks("c1", 3) == [b"block3", b"block4"]
    assert store.blocks("nope") == []
    assert store.get("trusted_org") == "abc"
    assert store.get("missing") is None
    store.put_chain("c1", {"perceiving": False})
    assert store.chains() == {"c1": {"perceiving": False}}
    store.copy_blocks("c1", "copy")
    assert store.blocks("copy", 4) == [b"block4"]
    store.delete_chain("c1")
    assert store.blocks("c1") == [] and "c1" not in store.chains()
    assert store.blocks("copy", 0, 1) == [b"block0"]


def test_a_height_is_written_once(store: BlockStore) -> None:
    store.put_block("c1", 0, "h", b"x")
    with pytest.raises(StorageError):
        store.put_block("c1", 0, "other", b"y")
    assert store.blocks("c1") == [b"x"]


def test_the_vote_log_keeps_order_per_height_and_prunes(store: BlockStore) -> None:
    store.append_wal("c1", 5, [b"a", b"b"])
    store.append_wal("c1", 5, [b"c"])
    store.append_wal("c1", 6, [b"d"])
    store.append_wal("c2", 5, [b"other chain"])
    assert store.wal("c1", 5) == [b"a", b"b", b"c"]
    assert store.wal("c1", 6) == [b"d"]
    store.prune_wal("c1", 6)
    assert store.wal("c1", 5) == [] and store.wal("c1", 6) == [b"d"]
    assert store.wal("c2", 5) == [b"other chain"]
    store.delete_chain("c2")  # a validator that joins again must know what it signed
    assert store.wal("c2", 5) == [b"other chain"]


def test_sqlite_survives_reopening_and_is_private(tmp_path: Path) -> None:
    path = tmp_path / "chains.sqlite3"
    store = SqliteStore(path)
    store.put_chain("c1", {"perceiving": True})
    store.put_block("c1", 0, "h0", b"block0")
    store.append_wal("c1", 1, [b"vote"])
    store.close()
    again = SqliteStore(path)
    assert again.chains() == {"c1": {"perceiving": True}}
    assert again.blocks("c1") == [b"block0"]
    assert again.wal("c1", 1) == [b"vote"]
    again.close()
    assert path.stat().st_mode & 0o077 == 0


def test_a_write_that_does_not_wait_for_the_disk_still_outlives_the_process(
    tmp_path: Path,
) -> None:
    """A follower's block and an allocator's transaction (``durable=False``), and a
    dropped pending transaction, are in SQLite's log when the call returns: a daemon
    killed then finds them; the writes after them wait for the disk again."""
    import subprocess
    import sys

    path = tmp_path / "chains.sqlite3"
    script = (
        "from chain.store import SqliteStore; import os\n"
        f"s = SqliteStore({str(path)!r})\n"
        "s.put_block('c1', 0, 'h0', b'b0', durable=False)\n"
        "s.put_pending('c1', [(1, b'tx1'), (2, b'tx2')])\n"
        "s.drop_pending('c1', [1])\n"
        "s.put_pending('c1', [(3, b'tx3')], durable=False)\n"
        "assert s._db.execute('PRAGMA synchronous').fetchone()[0] == 2  # FULL again\n"
        "os._exit(0)  # no close: as a killed daemon\n"
    )
    subprocess.run([sys.executable, "-c", script], check=True, timeout=60)
    again = SqliteStore(path)
    assert again.blocks("c1") == [b"b0"]
    assert again.pending("c1") == [b"tx2", b"tx3"]
    again.close()


def test_memory_store_outlives_its_node_and_can_fail_like_a_full_disk() -> None:
    store = MemoryStore()
    store.put_block("c1", 0, "h0", b"block0")
    store.close()
    with pytest.raises(StorageError):
        store.put_block("c1", 1, "h1", b"block1")
    again = store.reopen()
    assert again.blocks("c1") == [b"block0"]
    again.fail_writes = True
    with pytest.raises(StorageError, match="full"):
        again.append_wal("c1", 1, [b"vote"])
    assert again.wal("c1", 1) == []


def test_an_unopenable_store_is_a_storage_error(tmp_path: Path) -> None:
    with pytest.raises(StorageError):
        SqliteStore(tmp_path / "missing-dir" / "x.sqlite3")


def test_pending_transactions_are_kept_by_sequence_until_dropped(store: BlockStore) -> None:
    store.put_pending("c1", [(3, b"tx3"), (4, b"tx4")])
    store.put_pending("c1", [(5, b"tx5")])
    store.put_pending("c2", [(1, b"other")])
    assert store.pending("c1") == [b"tx3", b"tx4", b"tx5"]
    store.drop_pending("c1", [3, 5, 9])
    assert store.pending("c1") == [b"tx4"]
    store.put_pending("c1", [(4, b"tx4, signed again after a drop that was not forgotten")])
    assert store.pending("c1") == [b"tx4, signed again after a drop that was not forgotten"]
    store.delete_chain("c1")
    assert store.pending("c1") == [] and store.pending("c2") == [b"other"]
