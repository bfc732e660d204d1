"""`make mutation`: mutation testing of the pure core, with mutmut.

Runs ``mutmut run`` (configured in ``pyproject.toml``: the modules it mutates and the fast
tests it runs against each mutant), then prints, per module, the mutants made, killed,
equivalent and surviving, and the score (killed over the mutants that are not equivalent),
followed by the diff of every survivor. A survivor is *equivalent* when it matches an
entry of ``tools/equivalent_mutants.toml`` (the function, the line before and after the
change, and the reason no test can tell them apart); entries are matched by content, not
by mutmut's numbering, so they survive edits elsewhere in the function.

Exits 1 when a module scores under the target or a survivor is not explained.

    python -m tools.mutation            # run, then report
    python -m tools.mutation --report   # report on the last run only
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tomllib
from collections import Counter, defaultdict
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
EQUIVALENT = ROOT / "tools" / "equivalent_mutants.toml"
TARGET = 0.95
KILLED = {"killed", "timeout", "caught by type check", "segfault"}
# mutmut names a mutant module.x_function__mutmut_N, or module.xǁClassǁmethod__mutmut_N
_NAME = re.compile(r"^(?P<module>[\w.]+?)\.x(?:ǁ(?P<cls>\w+)ǁ|_)(?P<function>\w+?)__mutmut_\d+$")


@dataclass(frozen=True)
class Mutant:
    name: str
    module: str
    function: str
    status: str


@dataclass(frozen=True)
class Equivalent:
    module: str
    function: str
    before: str
    after: str
    reason: str


def mutmut(*args: str) -> str:
    out = subprocess.run(
        [str(Path(sys.executable).parent / "mutmut"), *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=False,
    )
    if out.returncode != 0:
        raise SystemExit(f"mutmut {' '.join(args)} failed:\n{out.stdout}\n{out.stderr}")
    return out.stdout


def results() -> list[Mutant]:
    mutants = []
    for line in mutmut("results", "--all", "true").splitlines():
        name, sep, status = line.strip().rpartition(": ")
        match = _NAME.match(name) if sep else None
        if match is None:
            continue
        function = match["function"]
        if match["cls"]:
            function = f"{match['cls']}.{function}"
        mutants.append(Mutant(name, match["module"], function, status))
    return mutants


def changed_lines(name: str) -> tuple[str, str]:
    """The line a mutant removes and the one it adds (stripped; several joined by ' / ')."""
    try:
        diff = mutmut("show", name).splitlines()
    except SystemExit:  # mutmut is writing its results (a run under way): try once more
        diff = mutmut("show", name).splitlines()
    body = [d for d in diff if not d.startswith(("---", "+++", "# "))]
    before = " / ".join(d[1:].strip() for d in body if d.startswith("-"))
    after = " / ".join(d[1:].strip() for d in body if d.startswith("+"))
    return before, after


def load_equivalents(path: Path = EQUIVALENT) -> list[Equivalent]:
    data = tomllib.loads(path.read_text()) if path.exists() else {}
    return [Equivalent(**entry) for entry in data.get("mutant", [])]


def report(mutants: list[Mutant], equivalents: list[Equivalent]) -> int:
    by_module: dict[str, Counter[str]] = defaultdict(Counter)
    unexplained: list[tuple[Mutant, str, str]] = []
    used: set[Equivalent] = set()
    for m in mutants:
        counts = by_module[m.module]
        counts["mutants"] += 1
        if m.status in KILLED:
            counts["killed"] += 1
            continue
        if m.status == "not checked":
            counts["not checked"] += 1
            continue
        before, after = changed_lines(m.name)
        match = next(
            (
                e
                for e in equivalents
                if (e.module, e.function, e.before, e.after)
                == (m.module, m.function, before, after)
            ),
            None,
        )
        if match is not None:
            counts["equivalent"] += 1
            used.add(match)
        else:
            counts["survived"] += 1
            unexplained.append((m, before, after))
    failed = False
    print(f"{'module':<22} {'mutants':>8} {'killed':>8} {'equiv.':>8} {'survived':>9} {'score':>7}")
    for module, c in sorted(by_module.items()):
        counted = c["mutants"] - c["equivalent"] - c["not checked"]
        score = c["killed"] / counted if counted else 1.0
        failed |= score < TARGET or c["not checked"] > 0
        print(
            f"{module:<22} {c['mutants']:>8} {c['killed']:>8} {c['equivalent']:>8}"
            f" {c['survived']:>9} {score:>7.1%}"
            + (f"  ({c['not checked']} not checked)" if c["not checked"] else "")
        )
    total = sum((c for c in by_module.values()), Counter())
    print(f"{'all':<22} {total['mutants']:>8} {total['killed']:>8} {total['equivalent']:>8}"
          f" {total['survived']:>9}")  # fmt: skip
    if unexplained:
        print(f"\n{len(unexplained)} surviving mutants (kill them with a test, or list them in "
              f"{EQUIVALENT.relative_to(ROOT)} with the reason they are equivalent):")  # fmt: skip
        for m, before, after in unexplained:
            print(f"\n  {m.name}  [{m.status}]\n    - {before}\n    + {after}")
    stale = [e for e in equivalents if e not in used]
    if stale:
        print(f"\n{len(stale)} entries of the equivalents file match no surviving mutant:")
        for e in stale:
            print(f"  {e.module}.{e.function}: {e.before!r} -> {e.after!r}")
    return 1 if failed or unexplained else 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--report", action="store_true", help="report on the last run only")
    parser.add_argument("--max-children", type=int, default=2, help="parallel test processes")
    args = parser.parse_args(argv)
    if not args.report:
        subprocess.run(
            [str(Path(sys.executable).parent / "mutmut"), "run",
             "--max-children", str(args.max_children)],
            cwd=ROOT, check=False,
        )  # fmt: skip
    return report(results(), load_equivalents())


if __name__ == "__main__":
    sys.exit(main())
