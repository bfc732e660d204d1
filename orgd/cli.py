"""``orgd``: run the organisation daemon."""

from __future__ import annotations

import sys
from collections.abc import Sequence

from flotilla.config import OrgConfig
from flotilla.serve import common_parser, serve
from orgd.app import create_org_app


def main(argv: Sequence[str] | None = None) -> int:
    parser = common_parser(
        "orgd", "Flotilla organisation daemon: creates and shares chains, posts missions."
    )
    return serve(OrgConfig, parser, create_org_app, argv)


if __name__ == "__main__":
    sys.exit(main())
