"""The CLI's input contract, shared by the fuzz suites (tests/test_fuzz_*.py).

Bad input: exit 2 and exactly one line ``sewtwin CMD: error: FILE:LINE: FIELD: ...`` on
stderr, nothing written. Good input: exit 0 (or 1 when a simulate check fails). Never a
traceback, never a hang, never a numpy repr or a warning on a failing run.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import signal
import time
from pathlib import Path

from sewtwin import cli

#: Examples per fuzz test: small in CI, SEWTWIN_FUZZ_EXAMPLES=N for a longer hunt.
FUZZ_EXAMPLES = int(os.environ.get("SEWTWIN_FUZZ_EXAMPLES", "0") or 0)


def examples(default: int) -> int:
    return FUZZ_EXAMPLES or default


def field_paths(node, prefix=()):
    """Every key path of a YAML document's tree (dict keys and list indices), root first."""
    yield prefix
    if isinstance(node, dict):
        for k, v in node.items():
            yield from field_paths(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from field_paths(v, prefix + (i,))


class Hang(BaseException):
    """Raised by the alarm: not an Exception, so the CLI cannot swallow it."""


@contextlib.contextmanager
def time_bound(seconds: float):
    """Fail a case that runs longer than ``seconds`` (generous: a loaded machine)."""
    def on_alarm(signum, frame):
        raise Hang(f"still running after {seconds} s")

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def run_cli(args, seconds: float = 120.0) -> tuple[int, str, float]:
    """``sewtwin ARGS`` in-process: (exit code, stderr, seconds)."""
    err, out = io.StringIO(), io.StringIO()
    t0 = time.perf_counter()
    with time_bound(seconds), contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        rc = cli.main([str(a) for a in args])
    return rc, err.getvalue(), time.perf_counter() - t0


def assert_contract(rc: int, err: str, *, command: str, files, ok=(0,),
                    need_line: bool = True) -> str | None:
    """Check one run against the contract; return the error line (None on success).

    Parameters
    ----------
    files : iterable of path-like
        The input files one of which an error must name.
    ok : tuple of int
        Exit codes that count as success.
    need_line : bool
        Require ``FILE:LINE:`` (every error about a YAML or URDF file has a line).
    """
    assert "Traceback" not in err, err
    if rc in ok:
        return None
    assert rc == 2, f"exit {rc}: {err}"
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, f"expected one line, got {len(lines)}:\n{err}"
    line = lines[0]
    prefix = f"sewtwin {command}: error: "
    assert line.startswith(prefix), line
    assert "np.float" not in line and "np.int" not in line, line
    rest = line[len(prefix):]
    named = [str(f) for f in files if rest.startswith(str(f))]
    assert named, f"the error names none of {list(map(str, files))}: {line}"
    if need_line:
        assert re.match(re.escape(max(named, key=len)) + r":\d+: ", rest), \
            f"no line number: {line}"
    return line


def written(folder: Path, keep=()) -> set[str]:
    """Names in ``folder`` other than ``keep`` (the inputs)."""
    return {p.name for p in Path(folder).iterdir()} - set(keep)
