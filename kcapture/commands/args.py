"""Argument types and option groups shared by several subcommands."""

from __future__ import annotations

import argparse
from typing import Final

DEFAULT_HOST: Final = "127.0.0.1"  # a studio listens on 0.0.0.0 by saying so
DEFAULT_PORT: Final = 9750


def host_port(text: str) -> tuple[str, int]:
    """`HOST:PORT` (or `:PORT`, `PORT`) -> (host, port)."""
    host, _, port = text.rpartition(":")
    try:
        number = int(port)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}") from None
    if not 0 <= number <= 65535:
        raise argparse.ArgumentTypeError(f"port must be 0 to 65535, got {number}")
    return host or DEFAULT_HOST, number


def add_alignment_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--fusion", default=None, help="fusion mode (default: robust)")
    p.add_argument("--latency-ms", type=float, default=50.0,
                   help="how long a tick waits for late sensors (default 50)")
    p.add_argument("--fps", type=float, default=30.0, help="the sensors' frame rate (default 30)")
