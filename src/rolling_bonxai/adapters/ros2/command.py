"""``rolling-bonxai node --params FILE`` without the CLI: load, install signal handlers, run.

The CLI's ``node`` command calls :func:`node_command`; ``python -m
rolling_bonxai.adapters.ros2 --params FILE [--set key=value ...]`` does the same without
typer. The first SIGINT/SIGTERM stops the node gracefully (every dirty chunk is saved);
the exit code is then 128 + the signal number, as for ``replay``.
"""

from __future__ import annotations

import logging
import signal
import threading
from pathlib import Path
from types import FrameType
from typing import Any

from rolling_bonxai.errors import RosError

__all__ = ["node_command", "parse_overrides"]

log = logging.getLogger(__name__)


def parse_overrides(items: list[str]) -> dict[str, object]:
    """``["a.b=1", "frame_id=odom"]`` → ``{"a.b": 1, "frame_id": "odom"}`` (YAML scalars).

    Raises:
        ValueError: if an item has no ``=``.
    """
    import yaml

    out: dict[str, object] = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"override {item!r} must be key=value, e.g. frame_id=odom")
        out[key.strip()] = yaml.safe_load(text)
    return out


def node_command(
    params_path: Path | None,
    overrides: dict[str, object] | None = None,
    *,
    domain_id: int | None = None,
    stop_event: threading.Event | None = None,
) -> int:
    """Run the DDS node until SIGINT/SIGTERM (or ``stop_event``).

    Must be called from the main thread when ``stop_event`` is None (it installs the
    signal handlers and restores the previous ones on return).

    Args:
        params_path: A ROS 2 parameters YAML file (the original's file loads as-is); None
            for the defaults.
        overrides: Dotted keys to replace after loading.
        domain_id: DDS domain; None reads ``ROS_DOMAIN_ID``.
        stop_event: Stop when set instead of on signals.

    Returns:
        0 when stopped through ``stop_event``, else 128 + the signal number.

    Raises:
        ConfigError: bad parameters.
        RosError: the ``ros`` extra is missing or DDS cannot start.
    """
    from rolling_bonxai.config import RollingParams, load_params

    params = load_params(params_path) if params_path is not None else RollingParams()
    if overrides:
        params = params.with_overrides(**overrides)
    try:
        from rolling_bonxai.adapters.ros2.node import run_node
    except ImportError as err:
        raise RosError(
            f"the live node needs cyclonedds ({err}): install rolling-bonxai[ros]"
        ) from err
    stop = stop_event if stop_event is not None else threading.Event()
    received: list[int] = []
    previous: dict[int, Any] = {}

    def handle(signum: int, frame: FrameType | None) -> None:
        # Signals only set flags: closing always ends (it gives up on a disk that makes no
        # progress and names what it could not save), so a second signal has nothing to cut.
        del frame
        if received:
            log.warning("signal %d: already stopping; saving every dirty chunk", signum)
            return
        received.append(signum)
        log.info("signal %d: stopping the node, saving every dirty chunk", signum)
        stop.set()

    if stop_event is None:
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[int(sig)] = signal.signal(sig, handle)
    try:
        run_node(params, stop, domain_id=domain_id)
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler)
    return 128 + received[0] if received else 0
