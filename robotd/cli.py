"""``robotd``: run one robot's daemon."""

from __future__ import annotations

import sys
from collections.abc import Sequence
from typing import Any

from flotilla.config import RobotConfig, parse_position
from flotilla.serve import common_parser, serve
from robotd.app import create_robot_app


def _convert(overrides: dict[str, Any]) -> dict[str, Any]:
    if "capabilities" in overrides:
        overrides["capabilities"] = [c for c in overrides["capabilities"].split(",") if c]
    if "position" in overrides:
        overrides["position"] = parse_position(overrides["position"], "--position")
    return overrides


def main(argv: Sequence[str] | None = None) -> int:
    parser = common_parser("robotd", "Flotilla robot daemon: joins invited chains and bids.")
    parser.add_argument("--capabilities", help="comma-separated, e.g. fly,camera")
    parser.add_argument("--max-tasks", type=int, help="atomic tasks it may hold at once")
    parser.add_argument("--position", help="x,y")
    parser.add_argument("--cost-per-unit", type=float, help="cost per unit of distance")
    extra = ("capabilities", "max_tasks", "position", "cost_per_unit")
    return serve(RobotConfig, parser, create_robot_app, argv, extra, _convert)


if __name__ == "__main__":
    sys.exit(main())
