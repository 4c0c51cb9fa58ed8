"""``ros2 run rolling_bonxai_ros rolling_bonxai_server_node``: the rclpy backend's entry point."""

from __future__ import annotations

import sys


def main(args: list[str] | None = None) -> None:
    """Run the server node until Ctrl-C (parameters via ``--ros-args --params-file``)."""
    from rolling_bonxai.adapters.ros2.rclpy_node import main as run

    run(args if args is not None else sys.argv)
