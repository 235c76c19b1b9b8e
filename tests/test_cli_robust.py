"""The command line's edges: a closed standard output, a Ctrl-C inside an extension's import.

- ``sewtwin ... | head``: the reader of the pipe is gone before the command prints its first
  line; the command still writes its file, exits 0 and says nothing on stderr (it said
  "error: Broken pipe", exit 2).
- A Ctrl-C while a pybind11 extension initialises reaches Python as ``ImportError:
  initialization failed`` raised from the KeyboardInterrupt; that is an interruption (130),
  not an internal error (3, seen once in tests/test_outputs.py's SIGINT test on a busy host).
"""

from __future__ import annotations

import os
import subprocess
import sys


def test_plan_with_its_reader_gone(tmp_path):
    out = tmp_path / "plan.csv"
    r, w = os.pipe()
    os.close(r)                                  # nobody will read what it prints
    try:
        proc = subprocess.run([sys.executable, "-m", "sewtwin.cli", "plan", "--out", str(out)],
                              stdout=w, stderr=subprocess.PIPE, text=True, timeout=600)
    finally:
        os.close(w)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.strip() == ""
    assert out.exists() and out.read_text().count("\n") > 100


def test_interrupt_inside_an_extension_import_is_130(monkeypatch, capsys):
    import sewtwin.commands.plan as plan_cmd
    from sewtwin.cli import EXIT_INTERRUPTED, main

    def interrupted_import(args):
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as ki:
            raise ImportError("initialization failed") from ki

    monkeypatch.setattr(plan_cmd, "run", interrupted_import)
    assert main(["plan", "--out", "x.csv"]) == EXIT_INTERRUPTED
    assert capsys.readouterr().err.strip().splitlines() == ["sewtwin plan: interrupted"]
