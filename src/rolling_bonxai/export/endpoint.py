"""The live view's ``HOST:PORT`` address: parsing, and a default for a bare ``--foxglove``."""

from __future__ import annotations

import re
from typing import Final

__all__ = ["DEFAULT_ENDPOINT", "parse_endpoint", "with_default_endpoint"]

DEFAULT_ENDPOINT: Final = "127.0.0.1:8765"
"""Loopback only: the view is never reachable from other machines unless asked."""


def parse_endpoint(text: str | None) -> tuple[str, int]:
    """Split ``HOST:PORT`` (``HOST``, ``:PORT``, ``[v6]:PORT``) with 127.0.0.1:8765 defaults.

    Raises:
        ValueError: if the port is not an integer in [0, 65535] (0 = any free port).
    """
    default_host, default_port = DEFAULT_ENDPOINT.split(":")
    value = (text or "").strip()
    if not value:
        return default_host, int(default_port)
    host, port_text = value, default_port
    if value.startswith("["):
        end = value.find("]")
        if end < 0:
            raise ValueError(f"bad address {text!r}: missing ']' after the IPv6 host")
        host, rest = value[1:end], value[end + 1 :]
        if rest:
            if not rest.startswith(":"):
                raise ValueError(f"bad address {text!r}: expected [HOST]:PORT")
            port_text = rest[1:]
    elif value.count(":") == 1:
        host, port_text = value.split(":")
    host = host or default_host
    try:
        port = int(port_text)
    except ValueError:
        raise ValueError(f"bad address {text!r}: port {port_text!r} is not an integer") from None
    if not 0 <= port <= 65535:
        raise ValueError(f"bad address {text!r}: port {port} is not in [0, 65535]")
    return host, port


_ADDRESS_RE: Final = re.compile(
    r"^(\[[0-9A-Fa-f:.]+\](:\d+)?|[\w.\-]*:\d+|\d{1,3}(\.\d{1,3}){3}|localhost)$"
)


def with_default_endpoint(
    argv: list[str], option: str = "--foxglove", default: str = DEFAULT_ENDPOINT
) -> list[str]:
    """Give a bare ``--foxglove`` its default address, so ``--foxglove [HOST:PORT]`` works.

    typer options cannot take an optional value; the CLI passes ``sys.argv[1:]`` through
    this first. The next word counts as the address only if it looks like one (``HOST:PORT``,
    ``:PORT``, ``[v6]:PORT``, an IPv4 address or ``localhost``); otherwise (another option, a
    bag path, nothing) ``default`` is inserted.

    Args:
        argv: Command-line words without the program name.
        option: The option that takes an optional address.
        default: Address used when none is given.

    Returns:
        A new list; ``argv`` is not changed.
    """
    out: list[str] = []
    for i, word in enumerate(argv):
        out.append(word)
        if word == "--":
            out.extend(argv[i + 1 :])
            break
        if word == option:
            following = argv[i + 1] if i + 1 < len(argv) else None
            if following is None or not _ADDRESS_RE.match(following):
                out.append(default)
    return out
