"""The `tt1d` console command: one sub-command per module under `firmware_py.app`.

Each command module exposes ``register(subparsers)``, which adds its parser and
sets ``func`` (called with the parsed namespace, returning the exit code).
Exit codes: 0 success, 1 run failed / fault, 2 bad usage or bad configuration.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

# Sub-command modules, in the order `tt1d --help` lists them.
COMMAND_MODULES: tuple[str, ...] = (
    "simulate",
    "paper_table",
    "run",
    "check_config",
    "report",
    "teach",
    "hil",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tt1d",
        description="Visual homing with the 1D trifocal tensor.",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        module = importlib.import_module(f"firmware_py.app.{name}")
        module.register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return 2
    return int(args.func(args) or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
