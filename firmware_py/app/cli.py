"""The `tt1d` console command: one sub-command per module under `firmware_py.app`.

Each command module exposes ``register(subparsers)``, which adds its parser and
sets ``func`` (called with the parsed namespace, returning the exit code).
Exit codes: 0 success, 1 run failed / fault, 2 bad usage or bad configuration.
"""

from __future__ import annotations

import argparse
import gc
import importlib
import sys
from collections.abc import Sequence

#: Sub-commands and their modules under `firmware_py.app`, in the order `tt1d --help`
#: lists them.
COMMANDS: dict[str, str] = {
    "simulate": "simulate",
    "paper-table": "paper_table",
    "run": "run",
    "check-config": "check_config",
    "report": "report",
    "teach": "teach",
    "hil": "hil",
    "sim": "sim",
    "campaign": "campaign.command",
}


def build_parser(commands: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The parser with the given sub-commands (None: all). Only their modules are
    imported: ``tt1d run`` on a robot loads no renderer, OpenCV or matplotlib."""
    parser = argparse.ArgumentParser(
        prog="tt1d",
        description="Visual homing with the 1D trifocal tensor.",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS if commands is None else commands:
        module = importlib.import_module(f"firmware_py.app.{COMMANDS[name]}")
        module.register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    chosen = [argv[0]] if argv and argv[0] in COMMANDS else None
    parser = build_parser(chosen)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help(sys.stderr)
        return 2
    return int(args.func(args) or 0)


def console_main() -> int:
    """The console script (and ``python -m firmware_py.app.cli``): `main`, then the heap
    is frozen (`gc.freeze`) for the exit, so that the interpreter's last collections skip
    what the command built: numba's type system and compiled code are most of it, and
    collecting them took 0.35 s of a 1.9 s ``tt1d simulate`` (0.04 s frozen). Every
    command closes its own files, sockets and processes before it returns."""
    try:
        return main()
    finally:
        gc.freeze()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(console_main())
