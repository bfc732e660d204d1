"""``flotilla``: the command-line client."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="flotilla",
        description="Flotilla: decentralised task allocation for robots over a blockchain.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="run the paper's flooding case study on four daemons")
    demo.add_argument("--keep", action="store_true", help="keep the daemons' data directories")
    args = parser.parse_args(argv)
    if args.command == "demo":
        from flotilla.demo import main as demo_main

        return demo_main(keep=args.keep)
    parser.error(f"unknown command {args.command}")
    return 2


if __name__ == "__main__":
    sys.exit(main())
