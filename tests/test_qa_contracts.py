"""Documented contracts checked from outside: controllers, bus files, camera files, images and
cells written from the docs alone (docs/drivers.md, docs/calibration.md, README's cell table).

The dbc controller (tests/_qa_dbc_controller.py) knows only the DBC and docs/drivers.md; it
runs as a thread on python-can's virtual bus, and the stream is `sewtwin stream` in-process
(`cli.main`). Loopback only.
"""

from __future__ import annotations

import contextlib
import csv
import io
import math
import sys
from pathlib import Path

import can
import numpy as np
import pytest
from scipy.interpolate import PchipInterpolator

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _qa_dbc_controller import DbcController  # noqa: E402

from sewtwin import cli  # noqa: E402

RATE_HZ = 250.0
TWO_PI = 2.0 * math.pi
HAT_NEEDLE_RATE = 1000.0          # strokes/min, the hat cell's needle_rate_per_min
PENETRATION = 2.0                 # rad, the hat bus file's needle penetration_rad


def run_cli(argv):
    """(exit code, stdout, stderr) of one in-process sewtwin command."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = cli.main(argv)
    return rc, out.getvalue(), err.getvalue()


def write_trajectory(path, n_arm=6, n_pos=2, duration=2.0, dt=0.02, needle_rate=600.0,
                     seam=(0.4, 1.6)):
    """A rest-to-rest trajectory file written from docs/trajectory.md's column table.

    Returns t (n,), q (n, n_arm), theta (n, n_pos) in s and rad.
    """
    t = np.round(np.arange(0.0, duration + 1e-9, dt), 10)
    # Held still for 0.1 s at both ends: PCHIP's end slopes are then 0, so the stream adds
    # no speed ramp of its own and is the PCHIP of these samples.
    ramp = np.clip((t - 0.1) / (duration - 0.2), 0.0, 1.0)
    s = 0.5 - 0.5 * np.cos(np.pi * ramp)
    q0 = np.array([0.1, -0.4, 0.6, 0.2, -0.3, 0.5][:n_arm])
    q = q0[None, :] + 0.3 * s[:, None] * np.linspace(1.0, -1.0, n_arm)[None, :]
    theta = np.array([0.2, -0.1][:n_pos])[None, :] + 0.2 * s[:, None]
    sewing = ((t >= seam[0]) & (t <= seam[1])).astype(int)
    segment = np.where(t < seam[0], "approach", np.where(t <= seam[1], "seam", "leave"))
    cols = (["t", "u", "segment", "sewing", "px", "py", "pz", "x", "y", "z",
             "qx", "qy", "qz", "qw"] + [f"theta{i + 1}" for i in range(n_pos)]
            + ["feed", "needle_rate"] + [f"q{i + 1}" for i in range(n_arm)])
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for k in range(len(t)):
            w.writerow([repr(float(t[k])), 0.0, segment[k], int(sewing[k]), 0.0, 0.0, 0.0,
                        0.5, 0.0, 0.3, 0.0, 0.0, 0.0, 1.0]
                       + [repr(float(v)) for v in theta[k]]
                       + [0.01 * sewing[k], needle_rate * sewing[k]]
                       + [repr(float(v)) for v in q[k]])
    return t, q, theta


def stream_to(channel, initial, argv, controller_kw=None):
    """Run `sewtwin stream ARGV --interface virtual --channel CHANNEL` against the docs' controller."""
    with DbcController(channel, initial, **(controller_kw or {})) as ctrl:
        rc, out, err = run_cli(["stream", *argv, "--interface", "virtual", "--channel", channel,
                                "--no-progress", "--max-misses", "40"])
    return rc, out, err, ctrl


def expected_needle_turns(needle_rate, seam_s):
    """Stitches of one seam per docs/drivers.md: N = floor(w_L - penetration / 2 pi)."""
    w_l = needle_rate / 60.0 * seam_s
    return math.floor(w_l - PENETRATION / TWO_PI)


# ---------------------------------------------------------------------------------------------
# 1. dbc: a controller from docs/drivers.md, the hat's nine axes


def _check_nine_axes(tmp_path, applied, t, q, theta, sign=None, zero=None, slot_of=None):
    """Every applied set against the documented device values.

    slot_of[j]: the slot (0-based) of axis j (arm 0..5, positioner 6..7, needle 8).
    """
    sign = np.ones(9) if sign is None else np.asarray(sign, float)
    zero = np.zeros(9) if zero is None else np.asarray(zero, float)
    slot_of = list(range(9)) if slot_of is None else slot_of
    dev = np.array([e[2] for e in applied])                      # (k, 9) device rad per slot
    joint = np.empty_like(dev)
    for j in range(9):
        joint[:, j] = sign[j] * dev[:, slot_of[j]] + zero[j]     # q = sign * device + zero
    tk = np.arange(len(dev)) / RATE_HZ
    inside = tk <= t[-1] + 1e-9
    ref = PchipInterpolator(t, np.hstack([q, theta]), axis=0)(tk[inside])
    # Rest to rest: the stream is the PCHIP of the samples, each value to its 1e-6 rad quantum.
    assert np.max(np.abs(joint[inside, :8] - ref)) <= 0.5e-6 + 1e-9
    assert np.all(np.abs(joint[~inside, :8] - ref[-1]) <= 0.5e-6 + 1e-9)
    phi = joint[:, 8]
    n_stitch = expected_needle_turns(600.0, 1.2)
    assert abs(phi[0]) < 1e-6 and abs(phi[-1] - TWO_PI * n_stitch) < 1e-6
    assert np.all(np.diff(phi) >= -1e-6)
    crossings = np.floor((phi - PENETRATION) / TWO_PI)
    assert int(crossings[-1] - crossings[0]) == n_stitch
    omega = np.diff(phi) * RATE_HZ
    assert omega.max() <= TWO_PI * HAT_NEEDLE_RATE / 60.0 * 1.02


def test_dbc_controller_from_docs_streams_hat_axes(tmp_path):
    t, q, theta = write_trajectory(tmp_path / "traj.csv")
    initial = list(q[0]) + list(theta[0]) + [0.0]
    rc, out, err, ctrl = stream_to("qa-dbc-hat", initial,
                                   [str(tmp_path / "traj.csv"), "--log", str(tmp_path / "s.log")])
    assert rc == 0, out + err
    rec = ctrl.rec
    assert rec.e2e_errors == []
    hc = rec.host_control[0]
    assert (hc["COMMAND"], hc["N_AXES"], hc["SPACE"], hc["PERIOD_US"]) == (1, 9, 0, 4000)
    assert hc["BUFFER_DEPTH"] == 50 and hc["FD"] == 0       # 200 ms worth at 250 Hz
    order = [o[0] for o in rec.order]
    assert order.index("host_control") < order.index("command") < order.index("stop")
    assert rec.stops == [0]                                 # STOP REASON end
    assert ctrl.state == 3                                  # the controller holds: HOLDING
    _check_nine_axes(tmp_path, rec.applied, t, q, theta)
    assert {e[1] for e in rec.applied[:-1]} <= {1, 2}        # MODE track / hold ramp
    # Every frame sent is in the log, and the host heartbeat keeps its period.
    log = list(can.LogReader(str(tmp_path / "s.log")))
    sent = [m for m in log if not m.is_rx]
    hc_t = np.array([m.timestamp for m in sent if m.arbitration_id == 0x1F1])
    assert len(hc_t) >= 10 and np.median(np.diff(hc_t)) == pytest.approx(0.05, abs=0.005)
    n_cmd = sum(1 for m in sent if m.arbitration_id == 0x104)
    assert n_cmd == len(rec.applied)
