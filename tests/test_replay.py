"""The sewn seam from a log alone: the built-in hat, 250 Hz, both protocols, on the mock.

The stream runs on simulated time (deterministic); `sewtwin replay` decodes the log with
cantools / canopen, runs the FK and finds the stitches. Must show: every sewing stitch within
1 % of d, seam deviation <= 0.05 mm, every stitch of the plan found, and the mock received
every axis within its quantum, 0 lost.
"""

import json

import pytest

from sewtwin.cli import main


@pytest.mark.parametrize("protocol, suffix", [("dbc", ".log"), ("cia402", ".blf")])
def test_hat_end_to_end_stitches_within_1_percent_and_seam_within_50_um(protocol, suffix,
                                                                         tmp_path, capsys):
    log = tmp_path / f"hat{suffix}"
    assert main(["stream", "--mock", "--mock-clock", "sim", "--protocol", protocol,
                 "--no-progress", "--log", str(log)]) == 0
    out = capsys.readouterr().out
    assert "frames lost 0" in out and "every axis within half its quantum: yes" in out
    assert "joint_1, joint_2, joint_3, joint_4, joint_5, joint_6, positioner_1, positioner_2, " \
           "needle" in out
    rep = tmp_path / "rep"
    assert main(["replay", str(log), "--out", str(rep)]) == 0
    out = capsys.readouterr().out
    summary = json.loads((rep / "replay.json").read_text())
    assert summary["ok"] and summary["protocol"] == protocol
    assert summary["stitch_points"] == sum(summary["expected_stitches"]) > 200
    assert summary["stitch_error_max"] <= 0.01
    assert summary["deviation_max_m"] <= 5e-5
    assert [s["seam"] for s in summary["seams"]] == ["crown", "brim"]
    assert (rep / "replay.png").stat().st_size > 10_000
    assert "result        OK" in out


def test_replay_refuses_what_is_not_a_stream_log(tmp_path, capsys):
    bad = tmp_path / "empty.log"
    bad.write_text("")
    assert main(["replay", str(bad), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no command frames" in err[0]
    assert main(["replay", str(tmp_path / "missing.log")]) == 2
    assert not (tmp_path / "r").exists()
