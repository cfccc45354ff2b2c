"""The ``flowguard`` command: calibrate | score | demo | replay | evaluate.

Each subcommand lives in ``flowguard/commands/<name>.py`` with ``add_parser(sub)``
and ``run(args) -> int``. Exit codes: 0 success, 2 usage or input error (one-line
message on stderr), 1 anything else.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from .errors import FlowguardError

COMMANDS = ("calibrate", "score", "demo", "replay", "evaluate", "screen")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="flowguard", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"flowguard.commands.{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"flowguard.commands.{name}":
                raise
            continue
        module.add_parser(sub)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)  # argparse exits with 2 on usage errors
    try:
        return int(args.func(args) or 0)
    except (FlowguardError, FileNotFoundError, IsADirectoryError, PermissionError) as exc:
        print(f"flowguard {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
