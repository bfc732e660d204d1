"""Cost growth: how post → ``final`` time, transactions and bytes on the wire (the payload
bytes delivered to the daemons, ``bench.scale``) grow with the tasks (24 → 240 at 15
robots) and with the robots (5 → 100 at 24 tasks): orgd and the
robots as separate processes (``bench.scale``: mixed missions, robots as clients of two
routers), each cost beside the same mission in ``flotilla simulate`` (the baseline, in the
same run), and for each the exponent k of the power law ``cost ∝ size^k`` fitted to it by
least squares on logarithms (k = 1: linear).

    python -m bench.growth                 # tasks 24 48 96 240; robots 5 15 35 70 100
    python -m bench.growth --tasks 24 96 --robots 5 35 --strategies propose market
    python -m bench.growth --plot bench/out/growth.png
"""

from __future__ import annotations

import argparse
import math
import statistics
import tempfile
from pathlib import Path

from alloc.optimum import load_solver
from bench.plots import save
from bench.scale import TASKS, Run, measure

ROBOTS_AT = 15  # the fleet while the tasks grow


def exponent(sizes: list[float], costs: list[float]) -> float:
    """The k of ``cost = c · size^k`` that fits best (least squares on the logarithms)."""
    pairs = [(math.log(s), math.log(c)) for s, c in zip(sizes, costs, strict=True) if c > 0]
    if len(pairs) < 2:
        return math.nan
    mx = statistics.fmean(x for x, _ in pairs)
    my = statistics.fmean(y for _, y in pairs)
    sxx = sum((x - mx) ** 2 for x, _ in pairs)
    return sum((x - mx) * (y - my) for x, y in pairs) / sxx if sxx else math.nan


COSTS = {  # name: what of a run it is
    "s": lambda r: r.seconds,
    "txs": lambda r: float(r.txs),
    "delivered MB": lambda r: r.delivered_mb,
    "simulate s": lambda r: r.baseline_s,
}


def print_growth(title: str, runs: list[Run], size_of: str) -> dict[str, float]:
    """The table of ``runs`` by their ``size_of`` ("tasks" or "robots"), and the fitted
    exponent of each cost."""
    sizes = [float(getattr(r, size_of)) for r in runs]
    print(f"\n{title}")
    print(
        f"{size_of:>7} {'s':>7} {'blocks':>7} {'txs':>6} {'delivered MB':>12} {'KB/daemon':>10}"
        f" {'simulate s':>10}"
    )
    for r in runs:
        print(
            f"{getattr(r, size_of):>7} {r.seconds:>7.2f} {r.blocks:>7} {r.txs:>6}"
            f" {r.delivered_mb:>12.2f} {r.delivered_mb * 1000 / (r.robots + 1):>10.1f}"
            f" {r.baseline_s:>10.3f}"
        )
    fitted = {name: exponent(sizes, [cost(r) for r in runs]) for name, cost in COSTS.items()}
    print("fitted k: " + ", ".join(f"{name} {k:.2f}" for name, k in fitted.items()))
    return fitted


def plot(panels: list[tuple[str, str, list[Run], dict[str, float]]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(panels), figsize=(6 * len(panels), 4.5), squeeze=False)
    for ax, (title, size_of, runs, fitted) in zip(axes[0], panels, strict=True):
        sizes = [getattr(r, size_of) for r in runs]
        for name, cost in COSTS.items():
            values = [cost(r) for r in runs]
            if not values or values[0] <= 0:
                continue
            ax.plot(sizes, [v / values[0] for v in values], marker="o",
                    label=f"{name} (k = {fitted[name]:.2f})")  # fmt: skip
        ax.plot(sizes, [s / sizes[0] for s in sizes], "k:", label="linear (k = 1)")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(size_of)
        ax.set_ylabel("cost / cost at the smallest size")
        ax.set_title(title, fontsize=10)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    save(fig, path)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", type=int, nargs="+", default=[24, 48, 96, 240])
    parser.add_argument("--robots", type=int, nargs="+", default=[5, 15, 35, 70, 100])
    parser.add_argument("--strategies", nargs="+", default=["propose"])
    parser.add_argument("--plot", type=Path, default=None)
    args = parser.parse_args(argv)
    load_solver()  # so that the first baseline does not pay for importing HiGHS
    print(
        "5. cost growth: orgd + robot daemons (clients of two routers), mixed missions, "
        "post -> final; baseline: flotilla simulate"
    )
    panels = []
    measured: dict[tuple[str, int, int], Run] = {}  # 15 robots, 24 tasks is on both axes
    with tempfile.TemporaryDirectory() as tmp:
        for strategy in args.strategies:
            for size_of, sizes, fixed in (
                ("tasks", args.tasks, f"{ROBOTS_AT} robots"),
                ("robots", args.robots, f"{TASKS} tasks"),
            ):
                runs = []
                for s in sizes:
                    robots, tasks = (s, TASKS) if size_of == "robots" else (ROBOTS_AT, s)
                    key = (strategy, robots, tasks)
                    if key not in measured:
                        where = Path(tmp) / f"{strategy}-{robots}-{tasks}"
                        measured[key] = measure(
                            robots, strategy, 0, where, topology="routers", tasks=tasks
                        )
                    runs.append(measured[key])
                title = f"{strategy}: {size_of} grow, {fixed}"
                panels.append((title, size_of, runs, print_growth(title, runs, size_of)))
    if args.plot is not None:
        plot(panels, args.plot)


if __name__ == "__main__":
    main()
