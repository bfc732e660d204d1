"""A daemon's keys and secrets on disk (shell: file IO and randomness).

The Ed25519 seed lives in ``<data_dir>/node.key`` (32 raw bytes, mode 0600), created on
first start. A key file readable by others, or of the wrong size, is refused.
"""

from __future__ import annotations

import os
import secrets
import stat
from pathlib import Path

from chain.crypto import Signer
from chain.exceptions import ChainError

KEY_FILE = "node.key"


def write_secret(path: Path, data: bytes) -> None:
    """Create ``path`` with mode 0600 atomically (never readable by others, even briefly)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.write(fd, data)
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)


def read_secret(path: Path) -> bytes:
    mode = path.stat().st_mode
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise ChainError(f"{path} is readable by others (mode {oct(mode & 0o777)}); chmod 600 it")
    return path.read_bytes()


def load_or_create_signer(name: str, data_dir: Path) -> Signer:
    path = data_dir / KEY_FILE
    if not path.exists():
        write_secret(path, secrets.token_bytes(32))
    seed = read_secret(path)
    if len(seed) != 32:
        raise ChainError(f"{path} must hold 32 bytes, found {len(seed)}")
    return Signer.from_seed(name, seed)
