"""``make bench-quality``: allocation quality against the true optimum (the paper's Fig. 7).

For each generator (``bench.generators``), 24 tasks and 5 to 35 robots in steps of 5, it
draws ``--instances`` instances per point (30 by default), solves the MILP optimum
(HiGHS), and runs, on the same instance:
    propose   Flotilla's default strategy, in the simulator (chain rules, real allocators)
    market    the paper's market, in the simulator
    greedy    a sequential greedy (a baseline, computed centrally)
    cbba      the Consensus-Based Bundle Algorithm (a baseline, ``alloc.cbba``)
    bundles   price-guided bundle bids (``alloc.bundles``), in the simulator: robots reveal
              bundles and their values only (issue 11)
on the generators' missions and on the same missions made atomic (every leaf a task of its
own: ``bench.generators.ATOMIC``), where CBBA and the greedy must agree.
It prints the mean ± standard deviation of % of optimum and the minimum, rounds,
transactions and seconds per instance, checks every allocation against the chain's rules,
and draws ``bench/out/quality.png``. ``--scale`` adds a table of how the time grows with
tasks and robots (up to 60 tasks and 100 robots).
"""

from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path

from alloc.cbba import solve_cbba
from alloc.greedy import solve_greedy
from alloc.optimum import solve_optimum
from alloc.problem import Problem
from alloc.simulation import MemoSolver, setup_chain, simulate, true_value
from bench.generators import ATOMIC, GENERATORS
from chain.structure import validate_assignment
from flotilla.instances import parse_instance

OUT = Path(__file__).resolve().parent / "out"
STRATEGIES = ("propose", "market", "greedy", "cbba", "bundles")


@dataclass
class Point:
    pct: dict[str, list[float]] = field(default_factory=lambda: {s: [] for s in STRATEGIES})
    rounds: dict[str, list[int]] = field(default_factory=lambda: {s: [] for s in STRATEGIES})
    txs: dict[str, list[int]] = field(default_factory=lambda: {s: [] for s in STRATEGIES})
    secs: dict[str, list[float]] = field(
        default_factory=lambda: {s: [] for s in (*STRATEGIES, "optimum")}
    )


def run_instance(data: dict, point: Point, bundles: bool = True) -> None:
    mission, robots = parse_instance(data)
    profiles = {r.name: r for r in robots}
    state = setup_chain(mission, robots, "propose").state
    problem = Problem.from_profiles(state, profiles)
    start = time.perf_counter()
    optimum = solve_optimum(problem, time_limit=120)
    point.secs["optimum"].append(time.perf_counter() - start)
    if not optimum.optimal:
        raise RuntimeError("HiGHS did not prove optimality within the limit")
    best = optimum.value_milli

    def record(
        name: str, assignments: dict[str, str], value: int, rounds: int, txs: int, secs: float
    ) -> None:
        validate_assignment(state.tasks, assignments)  # never an invalid allocation
        if value > best:
            raise RuntimeError(f"{name} beat the optimum: the MILP is wrong")
        point.pct[name].append(100.0 if best <= 0 else 100.0 * value / best)
        point.rounds[name].append(rounds)
        point.txs[name].append(txs)
        point.secs[name].append(secs)

    for strategy in ("propose", "market", "bundles"):
        if strategy == "bundles" and not bundles:
            continue  # minutes an instance at 60 tasks and 100 robots: left out of --scale
        start = time.perf_counter()
        result = simulate(mission, robots, strategy, solver=MemoSolver(time_limit=120))
        secs = time.perf_counter() - start
        if result.status != "final":
            raise RuntimeError(f"{strategy} did not reach final")
        record(
            strategy,
            result.assignments,
            result.value_milli,
            result.rounds,
            result.transactions,
            secs,
        )
    for name, solve in (("greedy", solve_greedy), ("cbba", solve_cbba)):
        start = time.perf_counter()
        found = solve(problem)
        record(name, found, true_value(state, profiles, found), 0, 0, time.perf_counter() - start)


def fmt(values: list[float]) -> str:
    if not values:
        return "-"
    sd = statistics.pstdev(values) if len(values) > 1 else 0.0
    return f"{statistics.mean(values):6.2f} ± {sd:4.2f}"


def quality(instances: int, robots: list[int], n_tasks: int) -> dict[str, dict[int, Point]]:
    results: dict[str, dict[int, Point]] = {}
    for gen_name, generate in {**GENERATORS, **ATOMIC}.items():
        results[gen_name] = {}
        print(
            f"\n{gen_name}: {n_tasks} tasks{' (their leaves as tasks)' if gen_name in ATOMIC else ''},"
            f" {instances} instances per row; % of the optimum (mean ± sd, min)"
        )
        print(
            f"{'robots':>6} | {'propose':>15} {'min':>6} | {'market':>15} {'min':>6} | {'greedy':>15} {'min':>6} |"
            f" {'cbba':>15} {'min':>6} | {'bundles':>15} {'min':>6} |"
            f" {'rounds p/m/b':>14} {'txs p/m/b':>15} | {'s opt':>6} {'s p':>6} {'s m':>6} {'s b':>6}"
        )
        for n in robots:
            point = Point()
            for seed in range(instances):
                run_instance(generate(n_tasks, n, seed), point)
            results[gen_name][n] = point
            p, m, g, c, b = (point.pct[s] for s in STRATEGIES)
            rounds = "/".join(
                f"{statistics.mean(point.rounds[s]):.1f}" for s in ("propose", "market", "bundles")
            )
            txs = "/".join(
                f"{statistics.mean(point.txs[s]):.0f}" for s in ("propose", "market", "bundles")
            )
            secs = " ".join(
                f"{statistics.mean(point.secs[s]):6.2f}"
                for s in ("optimum", "propose", "market", "bundles")
            )
            print(
                f"{n:>6} | {fmt(p):>15} {min(p):6.2f} | {fmt(m):>15} {min(m):6.2f} | {fmt(g):>15} {min(g):6.2f} |"
                f" {fmt(c):>15} {min(c):6.2f} | {fmt(b):>15} {min(b):6.2f} |"
                f" {rounds:>14} {txs:>15} | {secs}",
                flush=True,
            )
    return results


def plot(results: dict[str, dict[int, Point]]) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(results), figsize=(5 * len(results), 4.5), sharey=True)
    for ax, (gen_name, points) in zip(axes, results.items(), strict=True):
        xs = sorted(points)
        for strategy, style in (
            ("propose", "o-"),
            ("market", "s--"),
            ("greedy", "^:"),
            ("cbba", "x-."),
            ("bundles", "D-"),
        ):
            means = [statistics.mean(points[x].pct[strategy]) for x in xs]
            sds = [statistics.pstdev(points[x].pct[strategy]) for x in xs]
            ax.errorbar(xs, means, yerr=sds, fmt=style, capsize=3, label=strategy)
        ax.axhline(100, color="grey", linewidth=0.8)
        ax.set_title(f"{gen_name} instances (from 24 tasks)", fontsize=10)
        ax.set_xlabel("robots")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("% of the optimum (mean ± sd)")
    axes[0].legend(loc="lower right")
    fig.tight_layout()
    OUT.mkdir(exist_ok=True)
    path = OUT / "quality.png"
    fig.savefig(path, dpi=120)
    return path


def scale(sizes: list[tuple[int, int]], instances: int) -> None:
    print("\nscaling: seconds per instance (reference generator; mean over instances)")
    print(
        f"{'tasks':>5} {'robots':>6} {'leaves':>6} | {'optimum':>8} {'propose':>8} {'market':>8} {'greedy':>8} |"
        f" {'propose %':>9} {'market %':>8}"
    )
    for n_tasks, n_robots in sizes:
        point = Point()
        leaves = 0
        for seed in range(instances):
            data = GENERATORS["reference"](n_tasks, n_robots, seed)
            leaves = len(next(iter(data["robots"]))["utilities"])
            run_instance(data, point, bundles=False)
        print(
            f"{n_tasks:>5} {n_robots:>6} {leaves:>6} | {statistics.mean(point.secs['optimum']):8.3f}"
            f" {statistics.mean(point.secs['propose']):8.3f} {statistics.mean(point.secs['market']):8.3f}"
            f" {statistics.mean(point.secs['greedy']):8.3f} | {statistics.mean(point.pct['propose']):9.2f}"
            f" {statistics.mean(point.pct['market']):8.2f}",
            flush=True,
        )


def main() -> None:
    parser = argparse.ArgumentParser(description="Allocation quality against the optimum")
    parser.add_argument("--instances", type=int, default=30)
    parser.add_argument("--tasks", type=int, default=24)
    parser.add_argument("--robots", type=int, nargs="*", default=[5, 10, 15, 20, 25, 30, 35])
    parser.add_argument(
        "--scale", action="store_true", help="also time 24/60 tasks × 35/100 robots"
    )
    parser.add_argument("--no-plot", action="store_true")
    args = parser.parse_args()
    started = time.perf_counter()
    results = quality(args.instances, args.robots, args.tasks)
    if not args.no_plot:
        print(f"\nplot: {plot(results)}")
    if args.scale:
        scale([(24, 35), (60, 35), (24, 100), (60, 100)], max(3, args.instances // 10))
    print(f"\nbench-quality took {time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    main()
