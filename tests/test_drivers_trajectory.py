"""The trajectory reader and the streamer's caps: bad files are one line, nothing allocated."""

import json

import numpy as np
import pytest

from sewtwin.cli import main
from sewtwin.drivers.protocols import dbc as D
from sewtwin.drivers.streamer import StreamConfig, Streamer
from sewtwin.drivers.testing import sine_trajectory
from sewtwin.errors import ConfigError, TrajectoryFileError
from sewtwin.trajectory import read_trajectory


def _json(tmp_path, edit):
    p = tmp_path / "t.json"
    sine_trajectory(1.0, amplitude=0.05).write(p)
    doc = json.loads(p.read_text())
    edit(doc["columns"])
    p.write_text(json.dumps(doc))
    return p


def test_json_column_shorter_than_t_is_refused_not_read_past(tmp_path):
    p = _json(tmp_path, lambda c: c.__setitem__("x", c["x"][:-3]))
    with pytest.raises(TrajectoryFileError) as e:
        read_trajectory(p)
    assert e.value.field == "columns.x" and "expected 11 values (as many as t), got 8" in str(e.value)


def test_json_column_that_is_a_number_is_refused(tmp_path):
    p = _json(tmp_path, lambda c: c.__setitem__("qw", 1.0))
    with pytest.raises(TrajectoryFileError) as e:
        read_trajectory(p)
    assert e.value.field == "columns.qw" and "expected a list of values, got float" in str(e.value)


@pytest.mark.parametrize("edit, expect", [
    (lambda c: c.__setitem__("t", [v * 1e299 for v in c["t"]]), "commands at 250 Hz"),
    (lambda c: c["t"].__setitem__(-1, c["t"][-1] + 1e6), "more than the cap"),
])
def test_huge_times_are_refused_before_resampling(tmp_path, capsys, edit, expect):
    p = _json(tmp_path, edit)
    code = main(["stream", str(p), "--mock", "--mock-clock", "sim", "--no-progress"])
    err = [ln for ln in capsys.readouterr().err.splitlines() if "error" in ln]
    assert code == 2 and len(err) == 1 and expect in err[0], err


def test_sample_cap_is_checked_before_allocating():
    st = Streamer(None, D.DbcProtocol(6), None, StreamConfig(rate_hz=250, max_commands=1000))
    t = np.array([0.0, 10.0])
    with pytest.raises(ConfigError, match="2.5e\\+03 commands"):
        st.prepare_values(t, np.zeros((2, 6)))


def test_pose_limit_messages_are_in_metres(tmp_path):
    from sewtwin.errors import SafetyError

    st = Streamer(None, D.DbcProtocol(6, space="pose"), None, StreamConfig(rate_hz=250))
    t = np.array([0.0, 0.1])
    v = np.array([[0, 0, 0, 0, 0, 0, 1.0], [1.0, 0, 0, 0, 0, 0, 1.0]])
    with pytest.raises(SafetyError) as e:
        st.prepare_values(t, v, ease=False)
    assert "m/s exceeds" in str(e.value) and "rad/s" not in str(e.value)
