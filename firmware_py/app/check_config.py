"""`tt1d check-config [FILE]`: validate a configuration without moving anything (FILE: a
YAML file or the name of a bundled configuration, ``field-can``; none: the embedded
default that `tt1d run` loads without ``--config``).

Prints ``FILE: OK`` (and with ``--print`` the resolved configuration, every default
filled in, as YAML) and exits 0; otherwise one line per problem on stderr, each naming
the key path, and exit code 2.
"""

from __future__ import annotations

import sys

import yaml

from firmware_py.app.config import DEFAULT_CONFIG, bundled_configs, load_config, resolved
from firmware_py.core.schema import ConfigError


def check_main(args) -> int:
    try:
        cfg = load_config(args.file)
    except ConfigError as exc:
        print(str(exc), file=sys.stderr)
        n = len(exc.problems)
        print(f"{exc.source}: {n} problem{'s' if n != 1 else ''}", file=sys.stderr)
        return 2
    if args.print:
        yaml.safe_dump(resolved(cfg), sys.stdout, sort_keys=False)
    else:
        print(f"{args.file or '<embedded ' + DEFAULT_CONFIG + '>'}: OK")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("check-config", help="validate a YAML configuration",
                              description=__doc__)
    p.add_argument("file", metavar="FILE", nargs="?", default=None,
                   help="YAML configuration file, or the name of a bundled one ("
                        f"{', '.join(bundled_configs())}; default: the embedded default)")
    p.add_argument("--print", action="store_true",
                   help="print the resolved configuration (defaults filled in)")
    p.set_defaults(func=check_main)
