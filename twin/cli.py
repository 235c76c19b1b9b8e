"""The ``sewtwin`` command line.

Each subcommand lives in its own module under :mod:`sewtwin.commands` exposing
``register(subparsers)``, which adds an :class:`argparse.ArgumentParser` whose ``func``
default takes the parsed arguments and returns the exit code. Modules import their heavy
dependencies (pybullet, OpenCV, python-can) inside ``func``, so ``sewtwin --help`` is fast and
one broken area does not break the others.

Exit codes: 0 success, 1 a check failed (the report says which) or a fault stopped a
stream, 2 bad input or an output that cannot be written (one line naming the file, the line,
the field and what was expected; nothing written), 3 an internal error (a bug: one line; set
``SEWTWIN_DEBUG=1`` for the traceback and debug log), 130 interrupted (Ctrl-C, at any
moment; nothing half-written). Usage errors are one line too (``sewtwin plan: error: ...``).
Python warnings raised during a command are printed as one line each after it, unless the
command failed with exit 2. A closed standard output (``sewtwin ... | head``) silences the
printing only: the command still does its work and writes its files.
"""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys
import warnings

from sewtwin.errors import SewTwinError

__all__ = ["main", "build_parser", "EXIT_OK", "EXIT_CHECK_FAILED", "EXIT_BAD_INPUT",
           "EXIT_INTERNAL", "EXIT_INTERRUPTED"]

EXIT_OK, EXIT_CHECK_FAILED, EXIT_BAD_INPUT, EXIT_INTERNAL, EXIT_INTERRUPTED = 0, 1, 2, 3, 130

# Subcommand name -> module implementing it (in the order shown in --help).
COMMANDS = {
    "plan": "sewtwin.commands.plan",
    "check": "sewtwin.commands.check",
    "simulate": "sewtwin.commands.simulate",
    "calibrate": "sewtwin.commands.calibrate",
    "stream": "sewtwin.commands.stream",
    "replay": "sewtwin.commands.replay",
}


class _OneLineParser(argparse.ArgumentParser):
    """argparse, with a usage error as one line (the usage itself is in --help)."""

    def error(self, message: str):
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {' '.join(message.split())} "
                                  f"(see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser with every subcommand that imports cleanly."""
    from sewtwin import __version__

    parser = _OneLineParser(
        prog="sewtwin",
        description="Digital twin and hardware link for robotic 3D-template sewing.")
    parser.add_argument("--version", action="version", version=f"sewtwin {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND",
                                parser_class=_OneLineParser)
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
        return EXIT_BAD_INPUT
    return run


def _debug() -> bool:
    return os.environ.get("SEWTWIN_DEBUG", "") not in ("", "0")


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``sewtwin`` console script; returns the exit code.

    Parameters
    ----------
    argv : list of str, optional
        Arguments without the program name; None: ``sys.argv[1:]`` (the console script).
        Then, once the command is done, Ctrl-C is ignored for the last moments of the
        process (a SIGINT after a complete report must not turn exit 0 into a signal death).
    """
    stdout = sys.stdout
    sys.stdout = _PipeSafe(stdout)
    try:
        return _main(argv)
    finally:
        sys.stdout = stdout


def _main(argv: list[str] | None) -> int:
    # Named from argv before the parser exists, so a Ctrl-C while it is built (slow on a
    # busy machine) still names the command.
    words = sys.argv[1:] if argv is None else [str(a) for a in argv]
    who = f"sewtwin {words[0]}" if words and words[0] in COMMANDS else "sewtwin"
    caught: list = []
    try:
        if _debug():
            import logging

            logging.basicConfig(level=logging.DEBUG, format="%(name)s: %(message)s")
        parser = build_parser()
        args = parser.parse_args(argv)
        who = f"sewtwin {args.command}"
        # recorded under the filters in force (library deprecations stay hidden) and
        # printed one line each once the command is done
        with warnings.catch_warnings(record=True) as caught:
            rc = int(args.func(args) or 0)
        _print_warnings(who, caught)
        return rc
    except SewTwinError as e:
        print(f"{who}: error: {e.one_line()}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        return _interrupt_exit(who, argv)
    except MemoryError:
        print(f"{who}: error: out of memory (the input asks for more than this machine has)",
              file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as e:  # an input or output the command did not expect to fail
        where = f"{e.filename}: " if getattr(e, "filename", None) else ""
        print(f"{who}: error: {where}{e.strerror or e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except Exception as e:  # noqa: BLE001 - a bug: one line for the user, traceback on demand
        if _interrupted(e):
            # a Ctrl-C inside a C extension's initialisation surfaces as its ImportError
            return _interrupt_exit(who, argv)
        if _debug():
            raise
        msg = " ".join(str(e).split())[:300]
        print(f"{who}: internal error (please report it; SEWTWIN_DEBUG=1 shows the "
              f"traceback): {type(e).__name__}: {msg}", file=sys.stderr)
        return EXIT_INTERNAL
    finally:
        if argv is None:
            with _suppress_interrupt():
                sys.stdout.flush()
            signal.signal(signal.SIGINT, signal.SIG_IGN)


def _interrupt_exit(who: str, argv) -> int:
    """Say the command was interrupted; 130 (the console script ends here with it)."""
    print(f"{who}: interrupted", file=sys.stderr)
    if argv is None:
        _exit_interrupted()
    return EXIT_INTERRUPTED


def _interrupted(e: BaseException) -> bool:
    """Whether a KeyboardInterrupt is in the exception's chain (a C extension interrupted in
    its initialisation reports ``ImportError: initialization failed`` from it)."""
    seen = set()
    while e is not None and id(e) not in seen:
        if isinstance(e, KeyboardInterrupt):
            return True
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return False


def _exit_interrupted() -> None:
    """End the console script with exit code 130 now.

    CPython remembers a KeyboardInterrupt that passed through an import (or other C-level
    code) even when it is caught later, and then ends the process by SIGINT (returncode -2)
    instead of the status returned; the contract is exit 130. Outputs are written
    atomically, so nothing is left half-written by skipping the interpreter's shutdown.
    """
    with _suppress_interrupt():
        sys.stdout.flush()
    with _suppress_interrupt():
        sys.stderr.flush()
    os._exit(EXIT_INTERRUPTED)


class _PipeSafe:
    """Standard output that goes quiet when its reader has gone (``| head``): the command's
    work and files must not depend on someone reading what it prints. The stream's file
    descriptor is pointed at the null device then, so the interpreter's last flush is quiet
    too."""

    def __init__(self, stream) -> None:
        self._stream = stream
        self._broken = False

    def _gone(self) -> None:
        self._broken = True
        try:
            null = os.open(os.devnull, os.O_WRONLY)
            os.dup2(null, self._stream.fileno())
            os.close(null)
        except (OSError, ValueError, AttributeError):
            pass                       # no descriptor (a test's capture): nothing to redirect

    def write(self, text: str) -> int:
        if not self._broken:
            try:
                return self._stream.write(text)
            except BrokenPipeError:
                self._gone()
        return len(text)

    def flush(self) -> None:
        if not self._broken:
            try:
                self._stream.flush()
            except BrokenPipeError:
                self._gone()

    def __getattr__(self, name):
        return getattr(self._stream, name)


class _suppress_interrupt:
    def __enter__(self):
        return self

    def __exit__(self, typ, *rest):
        return typ is not None and issubclass(typ, (KeyboardInterrupt, BrokenPipeError))


def _print_warnings(who: str, caught) -> None:
    seen = set()
    for w in caught or ():
        text = " ".join(str(w.message).split())
        if text not in seen:
            seen.add(text)
            print(f"{who}: warning: {text}", file=sys.stderr)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
