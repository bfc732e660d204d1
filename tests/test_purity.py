"""The import rules: the core stays pure, and lower floors never import higher ones.

Pure modules (the chain rules, the consensus machine, the allocation mechanism, the
in-memory twins) import no clock, randomness, IO, threads or asyncio, and of this
project's modules only other pure ones, so purity holds through every import, not only
the direct ones. The floors, from the bottom: ``chain`` < ``alloc`` < the daemons
(``flotilla``, ``orgd``, ``robotd``) < ``bench`` < ``tests``.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PURE_CHAIN = [
    "encoding", "crypto", "model", "payloads", "rules", "terms", "exceptions", "structure",
    "mission", "memory", "wire", "transport", "mempool", "validators", "votes", "consensus",
]  # fmt: skip
PURE = {f"chain.{m}" for m in PURE_CHAIN if (ROOT / "chain" / f"{m}.py").exists()} | {
    f"alloc.{p.stem}" for p in (ROOT / "alloc").glob("*.py") if p.stem != "__init__"
}
FORBIDDEN = {
    "time", "random", "uuid", "asyncio", "zenoh", "sqlite3", "fastapi", "secrets", "os",
    "socket", "threading", "subprocess", "datetime", "httpx", "uvicorn", "logging", "pathlib",
}  # fmt: skip
PROJECT = {"chain", "alloc", "flotilla", "orgd", "robotd", "bench", "tests"}
FLOOR = {"chain": 0, "alloc": 1, "flotilla": 2, "orgd": 2, "robotd": 2, "bench": 3, "tests": 4}


def module_path(module: str) -> Path:
    return ROOT / (module.replace(".", "/") + ".py")


def imports_of(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return names


def project_modules() -> list[str]:
    out = []
    for package in PROJECT:
        for path in sorted((ROOT / package).rglob("*.py")):
            out.append(".".join(path.relative_to(ROOT).with_suffix("").parts))
    return sorted(out)


@pytest.mark.parametrize("module", sorted(PURE))
def test_core_module_imports_nothing_impure(module: str) -> None:
    imported = imports_of(module_path(module))
    bad = {n for n in imported if n.split(".")[0] in FORBIDDEN}
    bad |= {n for n in imported if n.split(".")[0] in PROJECT and n not in PURE}
    assert not bad, f"{module} imports {sorted(bad)}"


@pytest.mark.parametrize("module", project_modules())
def test_no_floor_imports_a_higher_one(module: str) -> None:
    floor = FLOOR[module.split(".")[0]]
    higher = {n for n in imports_of(module_path(module)) if FLOOR.get(n.split(".")[0], -1) > floor}
    assert not higher, f"{module} imports {sorted(higher)} from a higher floor"


def test_the_rules_catch_impure_and_upward_imports(tmp_path: Path) -> None:
    sample = tmp_path / "impure.py"
    sample.write_text(
        "import time\nfrom chain.node import Node\nfrom tests.aio import eventually\n"
    )
    found = imports_of(sample)
    assert {"time", "chain.node", "tests.aio"} <= found
    assert "chain.node" not in PURE and "chain.rules" in PURE
    assert FLOOR["tests"] > FLOOR["bench"] > FLOOR["alloc"] > FLOOR["chain"]
