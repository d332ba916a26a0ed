"""The `fjr` command line: one parser, subcommands contributed by each room.

Each room exposes ``register(subparsers)`` that adds its subcommands; a subcommand's handler
takes the parsed namespace and returns an exit code. Errors that are the user's (bad input,
bad files) are raised as one of ``USER_ERRORS`` and printed as one line, exit code 2.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from fmu_plant import cli as fmu_cli


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fjr",
        description="fjr-hil: flexible-joint robot co-simulation and HIL bridge",
    )
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    fmu_cli.register(subparsers)
    return parser


def user_errors() -> tuple[type[BaseException], ...]:
    """Exception types that mean "your input is wrong": printed as one line, no traceback."""
    from fmu_plant.errors import FmuPlantError

    return (FmuPlantError, FileNotFoundError, ValueError)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.handler(args) or 0)
    except user_errors() as exc:
        print(f"fjr {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"fjr {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
