"""The README's quick start, run as written: its shell block, line for line, in a copy of
the examples (so that the chains it makes land in a temporary directory), with the
repository's virtual environment. Only the live ``flotilla watch`` is told to end once the
allocation is final (``--until-final``); then the daemons the block started in the
background are stopped as the README says (``kill %1 %2 %3 %4``), and by their pids
should that fail."""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PORTS = (8000, 8101, 8102, 8103, 7447, 7448, 7449, 7450)


def quick_start_block() -> list[str]:
    """The lines of the first ``sh`` block under "Quick start"."""
    text = (ROOT / "README.md").read_text()
    section = text[text.index("## Quick start") :]
    block = re.search(r"```sh\n(.*?)```", section, re.S)
    assert block is not None, "the quick start has no sh block"
    return block.group(1).splitlines()


def _ports_in_use() -> list[int]:
    import socket

    busy = []
    for port in PORTS:
        with socket.socket() as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                busy.append(port)
    return busy


def test_the_readmes_quick_start_runs_as_written(tmp_path: Path) -> None:
    if busy := _ports_in_use():
        pytest.skip(f"the quick start's fixed ports are taken here: {busy}")
    lines = quick_start_block()
    assert lines[0].startswith("make demo")
    watch = [i for i, line in enumerate(lines) if line.startswith("flotilla watch")]
    assert len(watch) == 1, "the block ends by watching the chain"
    lines[watch[0]] = lines[watch[0]].split("#")[0].rstrip() + " --until-final --timeout 120"
    # A copy of what the block reads (its Makefile, examples and environment), so that
    # `make demo` and the daemons' data stay out of the checkout.
    for name in ("Makefile", "pyproject.toml"):
        shutil.copy2(ROOT / name, tmp_path / name)
    shutil.copytree(ROOT / "examples", tmp_path / "examples",
                    ignore=shutil.ignore_patterns("var"))  # fmt: skip
    (tmp_path / ".venv").symlink_to(ROOT / ".venv")
    stamp = ROOT / ".venv" / ".installed"
    assert stamp.stat().st_mtime >= (tmp_path / "pyproject.toml").stat().st_mtime  # no install
    pids = tmp_path / "pids"
    script = "\n".join(
        [
            "set -e",
            *lines,
            f"jobs -p > {pids}",
            'echo "--- each daemon\'s table:"',
            *(f"flotilla --url http://127.0.0.1:{p} watch bcTaskAlloc1 --once" for p in PORTS[:4]),
            "kill %1 %2 %3 %4",
            "wait",
        ]
    )
    env = {k: v for k, v in os.environ.items() if not k.startswith("FLOTILLA_")}
    env["PATH"] = f"{ROOT / '.venv' / 'bin'}:{env['PATH']}"
    proc = subprocess.Popen(
        ["bash", "-c", script],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    try:
        out, _ = proc.communicate(timeout=300)
    finally:  # the block's background daemons share its process group: all go
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        if proc.poll() is None:
            proc.wait(timeout=30)
        for line in pids.read_text().split() if pids.exists() else []:
            with contextlib.suppress(ProcessLookupError):
                os.kill(int(line), signal.SIGKILL)
    assert proc.returncode in (0, 143), out  # (the daemons killed by `wait` report 143)
    assert "t1 -> USV1" in out or re.search(r"t1\b.*USV1", out), out  # the demo's answer
    # orgd and each robot: final, on the paper's allocation.
    after = out[out.index("--- each daemon's table:") :]
    assert after.count("final") >= 4, after
    rows = [line.split() for line in after.splitlines() if re.match(r"\s*t[123]\s", line)]
    assert len(rows) == 12 and {row[0] for row in rows} == {"t1", "t2", "t3"}, after
    for task, robot in (("t1", "USV1"), ("t2", "UAV1"), ("t3", "UAV2")):
        assert all(robot in row for row in rows if row[0] == task), after
    assert (tmp_path / "examples" / "flooding" / "var" / "org").is_dir()  # its data, here
