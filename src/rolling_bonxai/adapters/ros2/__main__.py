"""``python -m rolling_bonxai.adapters.ros2 --params FILE``: the DDS node without the CLI."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from rolling_bonxai.adapters.ros2.command import node_command, parse_overrides
from rolling_bonxai.errors import RollingBonxaiError
from rolling_bonxai.storage.base import store_overrides


def main(argv: list[str] | None = None) -> int:
    """Parse the arguments and run the node; returns the exit code."""
    parser = argparse.ArgumentParser(prog="python -m rolling_bonxai.adapters.ros2")
    parser.add_argument("--params", type=Path, help="ROS 2 parameters YAML file")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--domain-id", type=int, default=None, help="default: ROS_DOMAIN_ID")
    parser.add_argument(
        "--store",
        default=None,
        metavar="URL",
        help="chunk store: a folder or postgresql://user@host:port/db?map=name "
        "(sets rolling.storage.url and turns rolling.asyncio.enable_io on)",
    )
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        overrides = parse_overrides(args.set)
        if args.store is not None:
            overrides.update(store_overrides(args.store))
        return node_command(args.params, overrides, domain_id=args.domain_id)
    except (RollingBonxaiError, ValueError) as err:
        logging.getLogger("rolling_bonxai").error("%s", err)
        return 2


if __name__ == "__main__":
    sys.exit(main())
