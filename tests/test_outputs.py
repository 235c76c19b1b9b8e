"""Outputs are whole or absent, never replace an input, get the usual permissions; failures
to write and Ctrl-C are one line (issue 12: outputs)."""

from __future__ import annotations

import errno
import json
import os
import signal
import stat
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from sewtwin import cli
from sewtwin.cell import BUILTIN_HAT, load_cell
from sewtwin.errors import OutputError
from sewtwin.fileio import atomic_folder, atomic_write, check_output
from sewtwin.report import REPORT_FILES, is_report_folder, write_report

ROOT = Path(__file__).resolve().parents[1]


def _run_main(args, capsys):
    rc = cli.main([str(a) for a in args])
    err = capsys.readouterr().err
    return rc, [ln for ln in err.splitlines() if ln.strip()]


def _one_error_line(lines, *fragments):
    assert len(lines) == 1, lines
    assert "Traceback" not in lines[0]
    for f in fragments:
        assert f in lines[0], lines[0]


def _listing(d: Path) -> set[str]:
    return {p.name for p in d.iterdir()}


@pytest.fixture(scope="module")
def result():
    from sewtwin.sim.simulate import simulate

    return simulate(load_cell(), mode="kinematic")


# ------------------------------------------------------------------ report folder atomicity
def test_report_interrupted_midway_leaves_no_folder(result, tmp_path, monkeypatch):
    import sewtwin.report as report

    real_save, saved = report._save, []

    def save_then_interrupt(fig, path):
        if len(saved) == 3:
            raise KeyboardInterrupt  # Ctrl-C after 3 figures (and metrics + trajectory)
        saved.append(path)
        return real_save(fig, path)

    monkeypatch.setattr(report, "_save", save_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        write_report(result, tmp_path / "rep")
    assert len(saved) == 3
    assert _listing(tmp_path) == set()  # neither the folder nor a temporary sibling


def test_report_over_an_older_one_is_replaced_whole(result, tmp_path, monkeypatch):
    out = tmp_path / "rep"
    out.mkdir()
    (out / "metrics.json").write_text('{"old": true}')
    (out / "snapshot.png").write_bytes(b"old figure")  # the new report has no snapshot
    series = dict(result.series)
    series["snapshot"] = None
    monkeypatch.setattr(result, "series", series)
    files = write_report(result, out)
    names = _listing(out)
    assert names == {f.name for f in files} == set(REPORT_FILES) - {"snapshot.png"}
    assert json.loads((out / "metrics.json").read_text())["passed"] is True
    assert _listing(tmp_path) == {"rep"}  # the older report is gone, no leftovers


def test_report_failure_keeps_the_older_report(result, tmp_path, monkeypatch):
    import sewtwin.report as report

    out = tmp_path / "rep"
    out.mkdir()
    (out / "metrics.json").write_text('{"old": true}')
    monkeypatch.setattr(report, "_save", lambda fig, path: (_ for _ in ()).throw(
        OSError(errno.ENOSPC, "No space left on device")))
    with pytest.raises(OutputError, match="No space left on device"):
        write_report(result, out)
    assert _listing(out) == {"metrics.json"}
    assert json.loads((out / "metrics.json").read_text()) == {"old": True}
    assert _listing(tmp_path) == {"rep"}


def test_report_never_replaces_a_folder_of_other_files(result, tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(OutputError, match="holds other files"):
        write_report(result, tmp_path)
    assert _listing(tmp_path) == {"notes.txt"}
    assert is_report_folder(tmp_path) is False


def test_killed_writer_leaves_only_a_temporary_sibling_that_the_next_run_removes(tmp_path):
    script = textwrap.dedent(f"""
        import os, signal
        from pathlib import Path
        from sewtwin.fileio import atomic_folder
        with atomic_folder(Path({str(tmp_path / 'rep')!r})) as tmp:
            for i in range(4):
                (tmp / f"f{{i}}.txt").write_text("x")
            os.kill(os.getpid(), signal.SIGKILL)
    """)
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, timeout=120)
    assert r.returncode == -signal.SIGKILL
    left = _listing(tmp_path)
    assert "rep" not in left and len(left) == 1 and next(iter(left)).startswith(".rep.")
    with atomic_folder(tmp_path / "rep") as tmp:
        (tmp / "metrics.json").write_text("{}")
    assert _listing(tmp_path) == {"rep"}


# ----------------------------------------------------------------- inputs are never replaced
def test_plan_out_naming_the_cell_is_refused(tmp_path, capsys):
    cell = tmp_path / "c.json"
    cell.write_text(BUILTIN_HAT.read_text())  # JSON is YAML: a cell may be named .json
    before = cell.read_bytes()
    rc, lines = _run_main(["plan", cell, "--out", cell], capsys)
    assert rc == 2
    _one_error_line(lines, "--out", "would replace the input")
    assert cell.read_bytes() == before
    link = tmp_path / "l.json"
    link.symlink_to(cell)
    rc, lines = _run_main(["plan", cell, "--out", link], capsys)
    assert rc == 2 and cell.read_bytes() == before


def test_simulate_report_may_not_hold_its_trajectory_input(tmp_path, capsys):
    rep = tmp_path / "rep"
    rep.mkdir()
    (rep / "metrics.json").write_text("{}")
    assert cli.main(["plan", "--out", str(rep / "trajectory.csv")]) == 0
    capsys.readouterr()
    rc, lines = _run_main(["simulate", "--trajectory", rep / "trajectory.csv", "--out", rep,
                           "--quiet", "--mode", "kinematic"], capsys)
    assert rc == 2
    _one_error_line(lines, "would replace the input")
    assert (rep / "trajectory.csv").exists()


@pytest.mark.parametrize("cmd", ["plan", "simulate"])
def test_out_of_the_wrong_kind_is_one_line_before_the_work(tmp_path, capsys, monkeypatch, cmd):
    import sewtwin.cell

    def no_work(*a, **k):
        raise AssertionError("the cell was loaded: --out is checked too late")

    monkeypatch.setattr(sewtwin.cell, "load_cell", no_work)
    if cmd == "plan":
        (tmp_path / "t.json").mkdir()
        args, frag = ["plan", "--out", tmp_path / "t.json"], "is a folder"
    else:
        (tmp_path / "rep").write_text("a file")
        args, frag = ["simulate", "--out", tmp_path / "rep", "--quiet"], "not a folder"
    rc, lines = _run_main(args, capsys)
    assert rc == 2
    _one_error_line(lines, "--out", frag)


# ------------------------------------------------------------------------------ permissions
@pytest.mark.parametrize("mask, mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_new_files_follow_the_umask(tmp_path, mask, mode):
    old = os.umask(mask)
    try:
        with atomic_write(tmp_path / "a.csv") as f:
            f.write("x")
        with atomic_folder(tmp_path / "rep") as d:
            (d / "m.json").write_text("{}")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "a.csv").stat().st_mode) == mode
    assert stat.S_IMODE((tmp_path / "rep").stat().st_mode) == mode | 0o111 & ~mask


def test_rewritten_file_keeps_its_mode_and_symlink(tmp_path):
    real = tmp_path / "real.yaml"
    real.write_text("old")
    os.chmod(real, 0o640)
    link = tmp_path / "link.yaml"
    link.symlink_to(real)
    with atomic_write(link) as f:
        f.write("new")
    assert link.is_symlink() and real.read_text() == "new"
    assert stat.S_IMODE(real.stat().st_mode) == 0o640


def test_plan_output_has_the_umask_mode(tmp_path):
    r = subprocess.run(f"umask 022 && {sys.executable} -m sewtwin.cli plan --out "
                       f"{tmp_path / 't.csv'}", shell=True, capture_output=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert stat.S_IMODE((tmp_path / "t.csv").stat().st_mode) == 0o644


# --------------------------------------------------------------- read-only and full disks
@pytest.fixture
def read_only_dir(tmp_path):
    """A real read-only folder: mode 0555, or for root (who writes anyway) immutable."""
    ro = tmp_path / "ro"
    ro.mkdir()
    if os.geteuid() != 0:
        os.chmod(ro, 0o555)
        yield ro
        os.chmod(ro, 0o755)
        return
    r = subprocess.run(["chattr", "+i", str(ro)], capture_output=True)
    if r.returncode != 0:
        pytest.skip("running as root and chattr +i is not available here")
    try:
        yield ro
    finally:
        subprocess.run(["chattr", "-i", str(ro)], check=True)


@pytest.mark.parametrize("cmd", ["plan", "simulate"])
def test_read_only_folder_is_one_line_exit_2_nothing_written(read_only_dir, capsys, cmd):
    out = read_only_dir / ("t.json" if cmd == "plan" else "rep")
    args = ["plan", "--out", out] if cmd == "plan" else ["simulate", "--out", out, "--quiet"]
    t0 = time.process_time()
    rc, lines = _run_main(args, capsys)
    assert rc == 2
    _one_error_line(lines, "--out", "permission denied")
    assert time.process_time() - t0 < 5.0  # refused before planning or simulating
    assert list(read_only_dir.iterdir()) == []


def test_permission_error_at_write_time_is_one_line(tmp_path, capsys, monkeypatch):
    import tempfile as tf

    def denied(*a, **k):
        raise PermissionError(errno.EACCES, "Permission denied")

    monkeypatch.setattr(tf, "mkstemp", denied)  # e.g. the folder became read-only meanwhile
    rc, lines = _run_main(["plan", "--out", tmp_path / "t.csv"], capsys)
    assert rc == 2
    _one_error_line(lines, "t.csv", "cannot write: Permission denied")
    assert _listing(tmp_path) == set()


def test_full_disk_is_one_line_exit_2_nothing_written(tmp_path, capsys, monkeypatch):
    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    out = tmp_path / "t.csv"
    rc, lines = _run_main(["plan", "--out", out], capsys)
    assert rc == 2
    _one_error_line(lines, str(out), "No space left on device")
    assert _listing(tmp_path) == set()


def test_write_error_inside_the_body_is_an_output_error(tmp_path):
    with pytest.raises(OutputError, match="Read-only file system"):
        with atomic_write(tmp_path / "a.txt") as f:
            f.write("x")
            raise OSError(errno.EROFS, "Read-only file system")
    with pytest.raises(FileNotFoundError):  # an unrelated error of the body stays itself
        with atomic_write(tmp_path / "a.txt") as f:
            open(tmp_path / "missing")
    assert _listing(tmp_path) == set()
    with pytest.raises(OutputError, match="does not exist"):
        check_output(tmp_path / "no" / "t.csv")


# ------------------------------------------------------------------------------ Ctrl-C
def test_ctrl_c_while_building_the_parser(monkeypatch, capsys):
    def interrupted():
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "build_parser", interrupted)
    rc, lines = _run_main(["plan", "--out", "x.csv"], capsys)
    assert rc == 130 and lines == ["sewtwin plan: interrupted"]


def test_ctrl_c_during_plan_is_130_one_line_nothing_written(tmp_path, monkeypatch, capsys):
    import sewtwin.plan as plan

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(plan, "_make_plan", interrupted)
    rc, lines = _run_main(["plan", "--out", tmp_path / "t.csv"], capsys)
    assert rc == 130 and lines == ["sewtwin plan: interrupted"]
    assert _listing(tmp_path) == set()


def _wait_cpu(proc, seconds: float) -> None:
    """Until the child has used ``seconds`` of CPU (or ended): a moment of its own work, not of
    the wall clock, so a busy machine does not move the signal into interpreter start-up."""
    tick = os.sysconf("SC_CLK_TCK")
    while proc.poll() is None:
        try:
            fields = open(f"/proc/{proc.pid}/stat").read().rsplit(")", 1)[1].split()
        except OSError:
            return
        if (int(fields[11]) + int(fields[12])) / tick >= seconds:
            return
        time.sleep(0.01)


def test_sigint_at_random_moments_of_a_real_plan(tmp_path):
    # after interpreter start-up (before it Python itself cannot catch a signal): moments in
    # the child's CPU time (start-up to main() takes about 0.05 s of it)
    delays = (0.2, 0.4, 0.6, 1.0)
    for k, delay in enumerate(delays):
        out = tmp_path / f"t{k}.json"
        proc = subprocess.Popen([sys.executable, "-m", "sewtwin.cli", "plan", "--out",
                                 str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                text=True)
        _wait_cpu(proc, delay)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=300)
        assert proc.returncode in (0, 130), (delay, proc.returncode, err)
        assert "Traceback" not in err
        if proc.returncode == 130:
            assert err.strip().splitlines() == ["sewtwin plan: interrupted"]
            assert not out.exists()
        else:
            json.loads(out.read_text())  # whole
        assert {p.name for p in tmp_path.iterdir()} <= {f"t{i}.json" for i in range(k + 1)}


def test_sigint_after_a_complete_run_does_not_kill(tmp_path):
    script = textwrap.dedent(f"""
        import os, signal, sys
        from sewtwin.cli import main
        sys.argv = ["sewtwin", "plan", "--out", {str(tmp_path / 't.csv')!r}]
        rc = main()
        os.kill(os.getpid(), signal.SIGINT)   # Ctrl-C just as the command ends
        sys.exit(rc)
    """)
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, (r.returncode, r.stderr)
    assert (tmp_path / "t.csv").exists()


# ----------------------------------------------------------------------- pybullet's prints
def test_simulate_error_after_pybullet_is_one_line(tmp_path):
    # with --trajectory nothing is planned: the Scene imports pybullet, then refuses the
    # cell's home_rad (6 joints, 2 given); pybullet's build-time line must not show
    from sewtwin.plan import plan_cell

    plan_cell(load_cell()).write(tmp_path / "t.csv")
    text = BUILTIN_HAT.read_text().replace("home_rad: [-0.4, 0.7, -0.5, 0.0, 1.4, 2.7]",
                                          "home_rad: [-0.4, 0.7]")
    cell = tmp_path / "short.yaml"
    cell.write_text(text)
    r = subprocess.run([sys.executable, "-m", "sewtwin.cli", "simulate", str(cell),
                        "--trajectory", str(tmp_path / "t.csv"), "--out", str(tmp_path / "rep"),
                        "--quiet", "--mode", "kinematic"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    _one_error_line(lines, "sewtwin simulate: error:", f"{cell}:17: arm.home_rad")
    assert "pybullet build time" not in r.stderr + r.stdout and r.stdout == ""
    assert not (tmp_path / "rep").exists()


def test_captured_output_keeps_c_prints_for_the_log(capfd):
    from sewtwin.sim.quiet import captured_output, last_output

    with captured_output("test"):
        os.write(1, b"from C on stdout\n")
        os.write(2, b"from C on stderr\n")
    out, err = capfd.readouterr()
    assert out == "" and err == ""
    assert "from C on stdout" in last_output() and "from C on stderr" in last_output()
