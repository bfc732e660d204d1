"""Convergence at scale: orgd and N robot daemons as separate processes (real Zenoh, SQLite,
HTTP), a mixed 24-task mission (``bench.generators.reference``: AT, DS, CN, CM), posted to
``final`` on every peer, for both strategies; beside the baseline of the same mission in
``flotilla simulate`` (the same mechanism and chain rules in memory, no network or disk).

For each run: seconds from posting the mission to the last daemon ``final``, at the same
height on all (from the line each daemon logs when the status changes, so that watching
costs the daemons nothing; inf: not final within ``FLOTILLA_BENCH_TIMEOUT`` seconds,
default 300), the blocks and transactions the mission took, CPU seconds (orgd, and the
mean and worst robot), peak RSS in MB (orgd, worst robot), read from ``/proc``, and how
many times orgd lost sight of a robot meanwhile.

    python -m bench.scale                  # N = 5, 15, 25, 35; 2 runs each; both strategies
    python -m bench.scale --robots 5 15 --runs 1 --plot bench/out/scale.png --profile bench/out
    python -m bench.scale --robots 35 --strategies propose --validators 4  # orgd + 3 robots
    python -m bench.scale --lease 5        # the daemons' Zenoh lease (zenoh.lease), seconds
    python -m bench.scale --topology mesh routers   # strategy "/r": robots as Zenoh clients
    python -m bench.scale --robots 35 --strategies bundles --breakdown  # CPU by stage
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import secrets
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import httpx

from alloc.optimum import load_solver
from alloc.simulation import simulate
from bench.generators import reference
from bench.plots import save
from flotilla.cluster import EXAMPLES, Cluster, eventually, json_of
from flotilla.instances import parse_instance

TASKS = 24
TIMEOUT = float(os.environ.get("FLOTILLA_BENCH_TIMEOUT", "300"))
CLK_TCK = os.sysconf("SC_CLK_TCK")


@dataclass
class Run:
    robots: int
    strategy: str  # with the validators, when more than orgd: "propose/4v"
    seconds: float
    blocks: int
    txs: int
    org_cpu: float
    robot_cpu_mean: float
    robot_cpu_max: float
    org_rss_mb: float
    robot_rss_max_mb: float
    baseline_s: float
    lost: int  # robots the organisation lost sight of meanwhile (a starved Zenoh lease)
    tasks: int = TASKS
    # payload MB the daemons received meanwhile, each delivery counted where it arrives
    # (messages and replies; not Zenoh's framing, keep-alives or hops through routers)
    delivered_mb: float = 0.0
    # CPU ms by stage over the mission (``cpu_split``): orgd's, and each robot's
    cpu_org: dict[str, float] = field(default_factory=dict)
    cpu_robots: list[dict[str, float]] = field(default_factory=list)


def robot_config(directory: Path, robot: dict[str, Any]) -> Path:
    lines = [
        f"name = {json.dumps(robot['name'])}",
        'data_dir = "var"',
        f"capabilities = {json.dumps(robot['capabilities'])}",
        f"max_tasks = {robot['max_tasks']}",
        f"position = {json.dumps(list(robot.get('position', [0.0, 0.0])))}",
        f"cost_per_unit = {robot.get('cost_per_unit', 1.0)}",
        "publish_status = true",
    ]
    utilities = robot.get("utilities") or {}
    if utilities:
        lines.append("[utilities]")
        lines += [f"{json.dumps(leaf)} = {value}" for leaf, value in sorted(utilities.items())]
    path = directory / f"{robot['name']}.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime, stime


def peak_rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return 0.0


def healths(cluster: Cluster) -> dict[str, dict[str, Any]]:
    """Every daemon's ``GET /health``."""
    return {
        name: json_of(httpx.get(f"{daemon.url}/health", timeout=30))
        for name, daemon in cluster.daemons.items()
    }


def wire_bytes(health: dict[str, dict[str, Any]]) -> int:
    """Payload bytes every daemon has received so far (samples and replies, each counted
    where it arrives)."""
    return sum(int(h["metrics"].get("bytes-received", 0)) for h in health.values())


def cpu_split(
    before: dict[str, dict[str, Any]], after: dict[str, dict[str, Any]]
) -> dict[str, dict[str, float]]:
    """Each daemon's CPU milliseconds by stage between two readings of ``/health``
    (``chain.meter``), with ``other``: its process's CPU that no stage names (the event
    loop, Zenoh's threads, HTTP, garbage collection)."""
    out = {}
    for name, now in after.items():
        then = before[name]["cpu_ms"]
        spent = {k: v - then.get(k, 0.0) for k, v in now["cpu_ms"].items()}
        process = spent.pop("process")
        spent["other"] = process - sum(spent.values())
        spent["process"] = process
        out[name] = spent
    return out


def pids(cluster: Cluster) -> dict[str, int]:
    return {n: d.proc.pid for n, d in cluster.daemons.items() if d.proc is not None}


# What every daemon logs when a chain's allocation changes status (flotilla.percepts).
STATUS_LINE = re.compile(
    r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}) \w+ \[[^]]*\] [\w.]+: \S+: "
    r"allocation (\w+) at height (\d+)",
    re.MULTILINE,
)


def last_status(log: str) -> tuple[str, int, float] | None:
    """The last allocation status a daemon logged: (status, height, when, epoch seconds)."""
    found = STATUS_LINE.findall(log)
    if not found:
        return None
    stamp, status, height = found[-1]
    when = datetime.strptime(stamp, "%Y-%m-%d %H:%M:%S,%f").timestamp()
    return status, int(height), when


def wait_final(cluster: Cluster, started: float) -> float:
    """Seconds from ``started`` (epoch seconds) to the last daemon's ``final``, at one
    height on all: read from the daemons' logs (the line each writes when the status
    changes, to the millisecond), so watching costs the daemons nothing."""
    deadline = time.monotonic() + TIMEOUT
    waiting: list[str] = []
    while time.monotonic() < deadline:
        seen = {name: last_status(d.logs()) for name, d in cluster.daemons.items()}
        final = {n: v for n, v in seen.items() if v is not None and v[0] == "final"}
        waiting = sorted(set(seen) - set(final))
        if not waiting and len({h for _, h, _ in final.values()}) == 1:
            return max(t for _, _, t in final.values()) - started
        time.sleep(0.1)
    raise TimeoutError(f"not final everywhere within {TIMEOUT} s: not yet {waiting[:10]}")


def profilers(
    cluster: Cluster, names: list[str], out: Path | None
) -> list[subprocess.Popen[bytes]]:
    """py-spy recording ``names`` (a flame graph each, in ``out``) until stopped."""
    if out is None:
        return []
    out.mkdir(parents=True, exist_ok=True)
    spy = Path(sys.executable).parent / "py-spy"
    return [
        subprocess.Popen(
            [str(spy), "record", "--nonblocking", "-r", "200", "-p", str(pid), "-o",
             str(out / f"flame-{name}.svg")],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )
        for name in names
        if (pid := pids(cluster).get(name)) is not None
    ]  # fmt: skip


def stop_profilers(procs: list[subprocess.Popen[bytes]]) -> None:
    for proc in procs:
        proc.send_signal(signal.SIGINT)
    for proc in procs:
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


def add_fleet(cluster: Cluster, robots: list[dict[str, Any]], configs: Path, topology: str) -> None:
    """orgd and the robots: ``mesh``, every daemon a peer linked to every other; or
    ``routers``, orgd and the first robot routers linked to each other and every other robot
    a client of one of them (half start on each; each moves to the other if its own goes)."""
    routers = topology == "routers"
    cluster.add("org", "orgd", EXAMPLES / "org.toml", mode="router" if routers else "peer")
    for i, robot in enumerate(robots):
        config = robot_config(configs, robot)
        if not routers:
            cluster.add(robot["name"], "robotd", config, connect_to="org")
        elif i == 0:
            cluster.add(robot["name"], "robotd", config, connect_to="org", mode="router")
        else:
            both = ["org", robots[0]["name"]]
            order = both if i % 2 else both[::-1]
            cluster.add(robot["name"], "robotd", config, connect_to=order, mode="client")


def measure(
    n: int,
    strategy: str,
    seed: int,
    base: Path,
    profile: Path | None = None,
    validators: int = 1,
    topology: str = "mesh",
    timeline: bool = False,
    tasks: int = TASKS,
) -> Run:
    instance = reference(tasks, n, seed)
    mission = {k: instance[k] for k in ("regions", "roles", "tasks")}
    _, profiles = parse_instance(instance)
    started = time.perf_counter()
    simulate(mission, profiles, strategy)
    baseline = time.perf_counter() - started

    configs = base / "configs"
    configs.mkdir(parents=True, exist_ok=True)
    cluster = Cluster(base / "run", secrets.token_urlsafe(12))
    add_fleet(cluster, instance["robots"], configs, topology)
    with cluster.running(timeout=180):
        org = cluster.client("org")
        names = [r["name"] for r in instance["robots"]]
        chosen = ["org", *names[: validators - 1]]  # orgd and the first robots
        created = org.post(
            "/chains", json={"name": "scale", "strategy": strategy, "validators": chosen}
        )
        chain_id = json_of(created)["chain_id"]
        eventually(
            lambda: org.post(f"/chains/{chain_id}/share", json={"members": names}).status_code
            == 200,
            timeout=60, interval=0.2, what="the robots to be reachable",
        )  # fmt: skip

        def joined() -> bool:
            for name in names:
                r = httpx.get(f"{cluster.daemons[name].url}/chains/{chain_id}", timeout=60)
                if r.status_code != 200 or not r.json()["member"]:
                    return False
            return True

        eventually(joined, timeout=120, interval=0.2, what="every robot to join")
        before = json_of(org.get(f"/chains/{chain_id}"))
        procs = pids(cluster)
        cpu0 = {name: cpu_seconds(pid) for name, pid in procs.items()}
        spies = profilers(cluster, ["org", names[0]], profile)
        lost_before = cluster.daemons["org"].logs().count("lost from sight")
        health = healths(cluster)
        posted = time.time()
        json_of(org.post(f"/chains/{chain_id}/mission", json=mission))
        try:
            seconds = wait_final(cluster, posted)
        except TimeoutError as exc:
            print(f"  {n} robots, {strategy}, seed {seed}: {exc}")
            seconds = math.inf
        finally:
            stop_profilers(spies)
        health_after = healths(cluster)
        received = wire_bytes(health_after) - wire_bytes(health)
        split = cpu_split(health, health_after)
        lost = cluster.daemons["org"].logs().count("lost from sight") - lost_before
        after = json_of(org.get(f"/chains/{chain_id}"))
        if timeline:
            print_timeline(org, chain_id, before["height"] + 1, posted)
        cpu = {name: cpu_seconds(pid) - cpu0[name] for name, pid in procs.items()}
        rss = {name: peak_rss_mb(pid) for name, pid in procs.items()}
    robot_cpu = [cpu[n] for n in names]
    return Run(
        n,
        (strategy if validators == 1 else f"{strategy}/{validators}v")
        + ("/r" if topology == "routers" else ""),
        seconds,
        after["height"] - before["height"],
        after["transactions"] - before["transactions"],
        cpu["org"],
        statistics.mean(robot_cpu),
        max(robot_cpu),
        rss["org"],
        max(rss[n] for n in names),
        baseline,
        lost,
        tasks,
        received / 1e6,
        split["org"],
        [split[n] for n in names],
    )


def print_timeline(org: httpx.Client, chain_id: str, start: int, posted: float) -> None:
    """Each block of the mission: ms after posting (its timestamp), and its transactions
    by kind."""
    blocks = json_of(org.get(f"/chains/{chain_id}/blocks", params={"from": start, "limit": 500}))
    for b in blocks:
        header = b["block"]["header"]
        kinds: dict[str, int] = {}
        for tx in b["block"]["txs"]:
            kind = tx["body"]["payload"]["kind"]
            kinds[kind] = kinds.get(kind, 0) + 1
        ms = header["timestamp_ms"] - posted * 1000
        print(f"  height {header['height']:>4} +{ms:>7.0f} ms  "
              + " ".join(f"{k}×{v}" for k, v in sorted(kinds.items())))  # fmt: skip


def print_table(runs: list[Run]) -> None:
    print(
        f"{'robots':>6} {'strategy':>11} {'median s':>9} {'worst s':>8} {'blocks':>7} {'txs':>6}"
        f" {'org cpu s':>9} {'robot cpu s':>15} {'org MB':>7} {'robot MB':>9} {'lost':>5}"
        f" {'delivered MB':>12} {'simulate s':>10}"
    )
    keys = sorted({(r.robots, r.strategy) for r in runs}, key=lambda k: (k[1], k[0]))
    for n, strategy in keys:
        group = [r for r in runs if (r.robots, r.strategy) == (n, strategy)]
        secs = [r.seconds for r in group]
        print(
            f"{n:>6} {strategy:>11} {statistics.median(secs):>9.2f} {max(secs):>8.2f}"
            f" {statistics.median(r.blocks for r in group):>7.0f}"
            f" {statistics.median(r.txs for r in group):>6.0f}"
            f" {statistics.median(r.org_cpu for r in group):>9.2f}"
            f" {statistics.median(r.robot_cpu_mean for r in group):>5.2f}"
            f" (max {max(r.robot_cpu_max for r in group):>4.1f})"
            f" {max(r.org_rss_mb for r in group):>7.0f}"
            f" {max(r.robot_rss_max_mb for r in group):>9.0f}"
            f" {sum(r.lost for r in group):>5}"
            f" {statistics.median(r.delivered_mb for r in group):>12.2f}"
            f" {statistics.median(r.baseline_s for r in group):>10.3f}"
        )


def print_breakdown(runs: list[Run]) -> None:
    """Where each daemon's CPU went over the mission, by stage (``chain.meter``), in ms:
    orgd's and the robots' mean (medians of the runs), and the worst robot of any run."""
    keys = sorted({(r.robots, r.strategy) for r in runs}, key=lambda k: (k[1], k[0]))
    for n, strategy in keys:
        group = [r for r in runs if (r.robots, r.strategy) == (n, strategy) and r.cpu_robots]
        if not group:
            continue
        stages = sorted(
            {k for r in group for d in (r.cpu_org, *r.cpu_robots) for k in d} - {"other", "process"}
        )
        print(f"\n  CPU by stage, {n} robots, {strategy} (ms over the mission; chain.meter)")
        print(f"  {'stage':<14} {'orgd':>8} {'robot mean':>11} {'robot max':>10}")
        for stage in [*stages, "other", "process"]:
            org = statistics.median(r.cpu_org.get(stage, 0.0) for r in group)
            mean = statistics.median(
                statistics.mean(d.get(stage, 0.0) for d in r.cpu_robots) for r in group
            )
            worst = max(d.get(stage, 0.0) for r in group for d in r.cpu_robots)
            print(f"  {stage:<14} {org:>8.1f} {mean:>11.1f} {worst:>10.1f}")


def plot(runs: list[Run], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for strategy in sorted({r.strategy for r in runs}):
        ns = sorted({r.robots for r in runs if r.strategy == strategy})
        med = [
            statistics.median(r.seconds for r in runs if (r.robots, r.strategy) == (n, strategy))
            for n in ns
        ]
        base = [
            statistics.median(r.baseline_s for r in runs if (r.robots, r.strategy) == (n, strategy))
            for n in ns
        ]
        ax.plot(ns, med, "o-", label=f"{strategy}: daemons, post → final everywhere")
        ax.plot(ns, base, "x--", label=f"{strategy}: flotilla simulate (baseline)")
    ax.set_xlabel("robot daemons (plus orgd)")
    ax.set_ylabel("seconds")
    ax.set_yscale("log")
    ax.set_title(f"Convergence, {TASKS}-task mixed missions")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    save(fig, path)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, nargs="+", default=[5, 15, 25, 35])
    parser.add_argument("--strategies", nargs="+", default=["propose", "market"])
    parser.add_argument("--runs", type=int, default=2)
    parser.add_argument(
        "--validators", type=int, nargs="+", default=[1],
        help="validator counts to measure: orgd, and then the first robots",
    )  # fmt: skip
    parser.add_argument("--plot", type=Path, default=None)
    parser.add_argument("--profile", type=Path, default=None, help="py-spy flame graphs here")
    parser.add_argument(
        "--lease", type=float, default=None,
        help="the daemons' Zenoh link lease in seconds (zenoh.lease; default: theirs, 1)",
    )  # fmt: skip
    parser.add_argument(
        "--topology", choices=["mesh", "routers"], nargs="+", default=["mesh"],
        help="mesh: every daemon a Zenoh peer; routers: orgd and one robot route, the rest "
        "are their clients",
    )  # fmt: skip
    parser.add_argument(
        "--timeline", action="store_true", help="print each run's blocks: when, and what"
    )
    parser.add_argument(
        "--breakdown", action="store_true",
        help="print where the daemons' CPU went, by stage (their /health cpu_ms)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    load_solver()  # so that the first baseline does not pay for importing HiGHS
    if args.lease is not None:
        os.environ["FLOTILLA_ZENOH_LEASE"] = str(args.lease)
    lease = os.environ.get("FLOTILLA_ZENOH_LEASE", "1")
    print(
        f"4. convergence: orgd + N robot daemons, {TASKS}-task mixed mission, post -> final "
        f"(Zenoh lease {lease} s)"
    )
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for strategy in args.strategies:
            for topology in args.topology:
                for v in args.validators:
                    for n in args.robots:
                        for seed in range(args.runs):
                            label = f"{strategy}-{n}" + (f"-{v}v" if v > 1 else "")
                            label += "-routers" if topology == "routers" else ""
                            where = Path(tmp) / f"{label}-{seed}"
                            spy = args.profile / label if args.profile and seed == 0 else None
                            runs.append(
                                measure(n, strategy, seed, where, spy, v, topology, args.timeline)
                            )
    print_table(runs)
    if args.breakdown:
        print_breakdown(runs)
    if args.plot is not None:
        plot(runs, args.plot)


if __name__ == "__main__":
    main()
