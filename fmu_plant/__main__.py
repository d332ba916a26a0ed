"""``python -m fmu_plant build|info|simulate``: the ``fjr fmu`` commands without the ``fjr`` CLI."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from fmu_plant import cli
from fmu_plant.errors import FmuPlantError


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m fmu_plant", description="The plant FMU (FJRPlant).")
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    cli.register(subparsers)
    # `python -m fmu_plant build` means `fjr fmu build`
    args = parser.parse_args(["fmu", *(sys.argv[1:] if argv is None else argv)])
    try:
        return int(args.handler(args) or 0)
    except (FmuPlantError, FileNotFoundError, ValueError) as exc:
        print(f"python -m fmu_plant: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
