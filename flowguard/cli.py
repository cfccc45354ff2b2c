"""The ``flowguard`` command: calibrate | score | demo | replay | evaluate.

Each subcommand lives in ``flowguard/commands/<name>.py`` with ``add_parser(sub)``
and ``run(args) -> int``. Exit codes: 0 success, 2 usage or input error (one line
on stderr: bad arguments, missing, unreadable, binary or non-UTF-8 files, an
existing file where a folder goes, a bad model path), 1 anything else (a bug).
"""

from __future__ import annotations

import argparse
import importlib
import sys
import zipfile

from .errors import FlowguardError

COMMANDS = ("calibrate", "score", "demo", "replay", "evaluate")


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
    except UnicodeDecodeError as exc:
        _error(args.command, f"an input file is not UTF-8 text ({exc.reason} at byte {exc.start}); pass a text file")
    except (FlowguardError, OSError, ValueError, EOFError, MemoryError, zipfile.BadZipFile) as exc:
        # Bad input (ValueError by Python's convention: e.g. numpy refusing a file), missing,
        # unreadable or existing files, truncated archives, a file too large to read: one line, exit 2.
        text = str(exc).strip().splitlines()
        _error(args.command, text[0] if text else type(exc).__name__)
    return 2


def _error(command: str, message: str) -> None:
    print(f"flowguard {command}: error: {message}", file=sys.stderr)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
