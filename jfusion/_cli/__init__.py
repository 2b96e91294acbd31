"""The ``jfusion`` command line: one command, one module per subcommand."""

from __future__ import annotations

import argparse
import importlib
import sys

# Each module defines ``register(subparsers)``, adding its subcommand with ``set_defaults(func=...)``;
# ``func(args) -> int`` is the exit status.
_COMMANDS = [
    "odometry",
    "emulate",
    "scan3d",
    "demo",
    "fuse",
    "bench",
    "info",
    "calibrate",
    "corridor",
]


def build_parser() -> argparse.ArgumentParser:
    from .. import __version__

    parser = argparse.ArgumentParser(
        prog="jfusion",
        description="2D laser + camera fusion in JAX. Run `jfusion COMMAND --help` for examples.",
    )
    parser.add_argument("--version", action="version", version=f"jfusion {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _COMMANDS:
        importlib.import_module(f"._{name}", __name__).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    from ..errors import JfusionError

    try:
        return int(args.func(args) or 0)
    except JfusionError as exc:
        print(f"jfusion {args.command}: error: {exc}", file=sys.stderr)
        return 1
