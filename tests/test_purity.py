"""The import rule: the chain rules and the allocation mechanism stay pure."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PURE = [
    "chain/encoding.py",
    "chain/crypto.py",
    "chain/model.py",
    "chain/payloads.py",
    "chain/rules.py",
    "chain/terms.py",
    "chain/exceptions.py",
    "chain/structure.py",
    "chain/mission.py",
    "chain/memory.py",
    *sorted(str(p.relative_to(ROOT)) for p in (ROOT / "alloc").glob("*.py")),
]
FORBIDDEN = {
    "time", "random", "uuid", "asyncio", "zenoh", "sqlite3", "fastapi", "secrets", "os",
    "socket", "threading", "subprocess", "datetime", "httpx", "uvicorn", "logging",
}  # fmt: skip
SHELL_MODULES = {"chain.node", "chain.store", "chain.transport", "chain.keys", "flotilla"}


def imports_of(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return names


@pytest.mark.parametrize("module", PURE)
def test_core_module_imports_nothing_impure(module: str) -> None:
    imported = imports_of(ROOT / module)
    bad = {n for n in imported if n.split(".")[0] in FORBIDDEN}
    bad |= {n for n in imported if any(n == s or n.startswith(s + ".") for s in SHELL_MODULES)}
    assert not bad, f"{module} imports {sorted(bad)}"


def test_the_rule_catches_an_impure_import(tmp_path: Path) -> None:
    sample = tmp_path / "impure.py"
    sample.write_text("import time\nfrom chain.node import Node\n")
    assert {"time", "chain.node"} <= imports_of(sample)
