"""``flotilla``: the command-line client."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="flotilla",
        description="Flotilla: decentralised task allocation for robots over a blockchain.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="run the paper's flooding case study on four daemons")
    demo.add_argument("--keep", action="store_true", help="keep the daemons' data directories")
    demo.add_argument(
        "--strategy",
        choices=["market", "propose"],
        default="market",
        help="market: the paper's auction (default here); propose: Flotilla's default",
    )
    sim = sub.add_parser(
        "simulate",
        help="run the allocation mechanism on an instance file, in memory (no network)",
        description="Prints {assignments, value, rounds, transactions, status} as JSON.",
    )
    sim.add_argument("file", type=Path, help="JSON with regions, roles, tasks and robots")
    sim.add_argument("--strategy", choices=["propose", "market"], default="propose")
    opt = sub.add_parser(
        "optimum",
        help="solve the instance's MILP (SPEC §4) with HiGHS",
        description="Prints the optimal allocation in the same JSON shape as simulate.",
    )
    opt.add_argument("file", type=Path)
    opt.add_argument("--greedy", action="store_true", help="the sequential greedy instead")
    opt.add_argument("--time-limit", type=float, default=60.0, help="seconds for HiGHS")
    args = parser.parse_args(argv)
    if args.command == "demo":
        from flotilla.demo import main as demo_main

        return demo_main(keep=args.keep, strategy=args.strategy)
    from flotilla.instances import InstanceError, run_optimum, run_simulation

    try:
        if args.command == "simulate":
            result = run_simulation(args.file, args.strategy)
        else:
            result = run_optimum(args.file, greedy=args.greedy, time_limit=args.time_limit)
    except InstanceError as exc:
        print(f"flotilla {args.command}: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
