"""The ``sewtwin`` command line.

Each subcommand lives in its own module under :mod:`sewtwin.commands` exposing
``register(subparsers)``, which adds an :class:`argparse.ArgumentParser` whose ``func``
default takes the parsed arguments and returns the exit code. Modules import their heavy
dependencies (pybullet, OpenCV, python-can) inside ``func``, so ``sewtwin --help`` is fast and
one broken area does not break the others.

Exit codes: 0 success, 1 a check failed (the report says which), 2 bad input (one line
naming the file, the field and what was expected), 130 interrupted.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from sewtwin.errors import SewTwinError

__all__ = ["main", "build_parser"]

# Subcommand name -> module implementing it (in the order shown in --help).
COMMANDS = {
    "plan": "sewtwin.commands.plan",
    "simulate": "sewtwin.commands.simulate",
    "calibrate": "sewtwin.commands.calibrate",
    "stream": "sewtwin.commands.stream",
    "replay": "sewtwin.commands.replay",
}


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser with every subcommand that imports cleanly."""
    from sewtwin import __version__

    parser = argparse.ArgumentParser(
        prog="sewtwin",
        description="Digital twin and hardware link for robotic 3D-template sewing.")
    parser.add_argument("--version", action="version", version=f"sewtwin {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, modname in COMMANDS.items():
        try:
            mod = importlib.import_module(modname)
        except ImportError as e:  # an area that is not installed must not break the others
            p = sub.add_parser(name, help=f"(unavailable: {e})")
            p.set_defaults(func=_unavailable(name, e))
            continue
        mod.register(sub)
    return parser


def _unavailable(name, err):
    def run(args) -> int:
        print(f"sewtwin {name}: unavailable: {err}", file=sys.stderr)
        return 2
    return run


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``sewtwin`` console script; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except SewTwinError as e:
        print(f"sewtwin {args.command}: error: {e.one_line()}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"sewtwin {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
