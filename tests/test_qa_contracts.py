"""Documented contracts checked from outside: controllers, bus files, camera files, images and
cells written from the docs alone (docs/drivers.md, docs/calibration.md, README's cell table).

The dbc controller (tests/_qa_dbc_controller.py) knows only the DBC and docs/drivers.md; it
runs as a thread on python-can's virtual bus, and the stream is `sewtwin stream` in-process
(`cli.main`). Loopback only.
"""

from __future__ import annotations

import contextlib
import copy
import csv
import io
import math
import re
import struct
import sys
import time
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


def slow_hat_bus(folder):
    """The hat's bus file with the drives' heartbeat at 200 ms (host timeout 500 ms).

    The controllers here are Python threads of the test process: on a loaded machine a
    50 ms heartbeat (125 ms timeout) can be late for reasons that are not the protocol's.
    """
    from sewtwin.drivers.busfile import HAT_BUS

    text = Path(HAT_BUS).read_text()
    assert "  heartbeat_ms: 50          # drive heartbeat" in text
    path = Path(folder) / "hat_slow_bus.yaml"
    path.write_text(text.replace("  heartbeat_ms: 50          # drive heartbeat",
                                 "  heartbeat_ms: 200         # drive heartbeat"))
    return path


def stream_to(channel, initial, argv, controller_kw=None):
    """Run `sewtwin stream ARGV --interface virtual --channel CHANNEL` against the docs'
    controller (with the slow-heartbeat hat bus unless ARGV names a bus file)."""
    argv = list(argv)
    if "--bus" not in argv:
        folder = Path(argv[argv.index("--log") + 1]).parent if "--log" in argv else Path(".")
        argv += ["--bus", str(slow_hat_bus(folder))]
    expect_timeout = (controller_kw or {}).get("misbehave") == "silent"
    for attempt in range(2):
        with DbcController(channel, initial, **(controller_kw or {})) as ctrl:
            rc, out, err = run_cli(["stream", *argv, "--interface", "virtual", "--channel",
                                    channel, "--no-progress", "--max-misses", "40"])
            # A buffered controller plays the host's stop ramp out after the host is done.
            deadline = time.monotonic() + 5.0
            while ctrl.state == 2 and time.monotonic() < deadline:
                time.sleep(0.01)
        if expect_timeout or not load_stop(out):
            break
    return rc, out, err, ctrl


def load_stop(out: str) -> bool:
    """True when a stream stopped for the host's or a Python controller's lateness (a
    loaded test machine) rather than for the protocol: such a run is repeated once."""
    return any(ln.startswith(("STOPPED       feedback-timeout", "STOPPED       deadline"))
               for ln in out.splitlines())


def expected_needle_turns(needle_rate, seam_s):
    """Stitches of one seam per docs/drivers.md: N = floor(w_L - penetration / 2 pi)."""
    w_l = needle_rate / 60.0 * seam_s
    return math.floor(w_l - PENETRATION / TWO_PI)


# ---------------------------------------------------------------------------------------------
# 1. dbc: a controller from docs/drivers.md, the hat's nine axes


QUANTUM_TOL = 0.5e-6 + 1e-9      # half the dbc quantum of 1e-6 rad


def match_samples(joint, t, q_ref, max_skip=41, tol=QUANTUM_TOL):
    """The sample index of each streamed set: the first k after the previous one (at most
    max_skip later) whose PCHIP value matches the set within half a quantum on every axis.

    joint : (n, m) joint values received; q_ref : (n_samples, m) reference at k / RATE_HZ
    (held at its last value past the end). Fails when a set matches no such sample.
    """
    ks, prev = [], -1
    for row in joint:
        window = q_ref[prev + 1: prev + 1 + max_skip]
        err = np.max(np.abs(window - row[None, :]), axis=1)
        ok = np.nonzero(err <= tol)[0]
        assert ok.size, f"set {len(ks)} matches no sample after {prev}: off by {err.min()} rad"
        prev = prev + 1 + int(ok[0])
        ks.append(prev)
    return np.array(ks)


def _check_nine_axes(tmp_path, applied, t, q, theta, sign=None, zero=None, slot_of=None,
                     skips=False):
    """Every applied set against the documented device values.

    slot_of[j]: the slot (0-based) of axis j (arm 0..5, positioner 6..7, needle 8).
    skips: unbuffered, a missed period skips its sample (docs/drivers.md, "Deadline
    policy"): each set is matched to a later sample instead of the next one.
    """
    sign = np.ones(9) if sign is None else np.asarray(sign, float)
    zero = np.zeros(9) if zero is None else np.asarray(zero, float)
    slot_of = list(range(9)) if slot_of is None else slot_of
    dev = np.array([e[2] for e in applied])                      # (k, 9) device rad per slot
    joint = np.empty_like(dev)
    for j in range(9):
        joint[:, j] = sign[j] * dev[:, slot_of[j]] + zero[j]     # q = sign * device + zero
    n_ref = int(round(t[-1] * RATE_HZ)) + 1
    grid = np.arange(n_ref + 100) / RATE_HZ
    ref = PchipInterpolator(t, np.hstack([q, theta]), axis=0)(np.minimum(grid, t[-1]))
    if skips:
        ks = match_samples(joint[:, :8], t, ref)
    else:
        ks = np.arange(len(joint))
        # Rest to rest: the stream is the PCHIP of the samples, each value to its quantum.
        assert np.max(np.abs(joint[:, :8] - ref[ks])) <= QUANTUM_TOL
    # Streamed to the end (matching takes the first sample of the final held still part).
    assert np.max(np.abs(joint[-1, :8] - ref[-1])) <= QUANTUM_TOL
    assert skips or ks[-1] >= n_ref - 1
    phi = joint[:, 8]
    n_stitch = expected_needle_turns(600.0, 1.2)
    assert abs(phi[0]) < 1e-6 and abs(phi[-1] - TWO_PI * n_stitch) < 1e-6
    assert np.all(np.diff(phi) >= -1e-6)
    crossings = np.floor((phi - PENETRATION) / TWO_PI)
    assert int(crossings[-1] - crossings[0]) == n_stitch
    omega = np.diff(phi) / (np.diff(ks) / RATE_HZ)
    assert omega.max() <= TWO_PI * HAT_NEEDLE_RATE / 60.0 * 1.02
    return ks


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


CUSTOM_BUS = """\
format: sewtwin-bus
version: 1
master: {protocol: dbc, heartbeat_ms: 40}
defaults: {heartbeat_ms: 200}
nodes:
  shoulder: {role: arm, index: 1, dbc_slot: 3, sign: -1, zero_offset_rad: 0.25}
  upper:    {role: arm, index: 2, dbc_slot: 1}
  elbow:    {role: arm, index: 3, dbc_slot: 2, zero_offset_rad: -0.5}
  wrist_1:  {role: arm, index: 4, dbc_slot: 6, sign: -1}
  wrist_2:  {role: arm, index: 5, dbc_slot: 5}
  wrist_3:  {role: arm, index: 6, dbc_slot: 4}
  tilt:     {role: positioner, index: 2, dbc_slot: 7, sign: -1, zero_offset_rad: 0.1}
  turn:     {role: positioner, index: 1, dbc_slot: 8}
  shaft:    {role: needle, dbc_slot: 9, penetration_rad: 2.0}
"""


def test_dbc_bus_file_from_docs_slots_signs_offsets(tmp_path):
    """A bus file written from the key table: other names, slots, signs and zero offsets."""
    t, q, theta = write_trajectory(tmp_path / "traj.csv")
    (tmp_path / "bus.yaml").write_text(CUSTOM_BUS)
    sign = np.array([-1, 1, 1, -1, 1, 1, 1, -1, 1], float)        # q1..q6, theta1, theta2, needle
    zero = np.array([0.25, 0, -0.5, 0, 0, 0, 0, 0.1, 0], float)
    slot_of = [2, 0, 1, 5, 4, 3, 7, 6, 8]
    joint0 = np.concatenate([q[0], theta[0], [0.0]])
    initial = np.zeros(9)
    for j in range(9):
        initial[slot_of[j]] = sign[j] * (joint0[j] - zero[j])       # device = sign * (q - zero)
    rc, out, err, ctrl = stream_to("qa-dbc-custom", initial,
                                   [str(tmp_path / "traj.csv"), "--bus", str(tmp_path / "bus.yaml"),
                                    "--buffer", "0", "--log", str(tmp_path / "c.log"),
                                    *UNBUFFERED_DIVIDER])
    assert rc == 0, out + err
    assert ctrl.rec.host_control[0]["BUFFER_DEPTH"] == 0
    _check_nine_axes(tmp_path, ctrl.rec.applied, t, q, theta, sign=sign, zero=zero,
                     slot_of=slot_of, skips=True)
    hc = [h for h in ctrl.rec.host_control]
    assert len(hc) >= 2


def test_dbc_eight_axes_needle_in_a_24_bit_slot(tmp_path):
    """One positioner joint, the needle in slot 8: a seam that turns it past +-8.388 rad is
    refused before anything is sent; a seam of one stitch streams."""
    bus = """\
nodes:
  a1: {role: arm, index: 1, dbc_slot: 1}
  a2: {role: arm, index: 2, dbc_slot: 2}
  a3: {role: arm, index: 3, dbc_slot: 3}
  a4: {role: arm, index: 4, dbc_slot: 4}
  a5: {role: arm, index: 5, dbc_slot: 5}
  a6: {role: arm, index: 6, dbc_slot: 6}
  turn: {role: positioner, dbc_slot: 7}
  needle: {role: needle, dbc_slot: 8}
"""
    (tmp_path / "bus.yaml").write_text(bus)
    t, q, theta = write_trajectory(tmp_path / "long.csv", n_pos=1)
    with can.Bus(interface="virtual", channel="qa-dbc-8") as spy:
        rc, out, err = run_cli(["stream", str(tmp_path / "long.csv"), "--bus",
                                str(tmp_path / "bus.yaml"), "--interface", "virtual",
                                "--channel", "qa-dbc-8", "--no-progress"])
        assert spy.recv(timeout=0.2) is None                        # nothing sent
    assert rc == 2, out + err
    # One line, nothing before it (the default log's note and the default-limits warning
    # used to come first).
    assert len(err.strip().splitlines()) == 1 and "needle" in err
    assert err.startswith("sewtwin stream: error: ") and "does not fit the dbc frame" in err
    t, q, theta = write_trajectory(tmp_path / "short.csv", n_pos=1, needle_rate=210.0,
                                   duration=1.0, seam=(0.3, 0.7))
    initial = list(q[0]) + list(theta[0]) + [0.0]
    rc, out, err, ctrl = stream_to("qa-dbc-8b", initial,
                                   [str(tmp_path / "short.csv"), "--bus", str(tmp_path / "bus.yaml"),
                                    "--log", str(tmp_path / "s.log")])
    assert rc == 0, out + err
    assert ctrl.rec.host_control[0]["N_AXES"] == 8
    dev = np.array([e[2] for e in ctrl.rec.applied])
    assert dev.shape[1] == 8
    assert expected_needle_turns(210.0, 0.4) == 1
    assert abs(dev[-1, 7] - TWO_PI * expected_needle_turns(210.0, 0.4)) < 1e-6
    grid = np.arange(len(t) * 20) / RATE_HZ
    ref = PchipInterpolator(t, np.hstack([q, theta]), axis=0)(np.minimum(grid, t[-1]))
    match_samples(dev[:, :7], t, ref)                   # buffered: ks = 0, 1, 2, ... below
    assert np.max(np.abs(dev[:, :7] - ref[: len(dev)])) <= QUANTUM_TOL


@pytest.mark.parametrize("misbehave, word, reason", [
    ("following", "following", 1),      # ramp to rest, then STOP REASON fault
    ("estop", "estop", None),           # only the stop frames
    ("silent", "feedback-timeout", None),
    ("no-status", "heartbeat", None),
    ("stale-status", "heartbeat", None),  # a repeated STATUS counter is a stale heartbeat
    ("bad-crc", "e2e", 1),
    ("reboot", "reboot", None),
])
def test_dbc_controller_faults_stop_with_exit_1(tmp_path, misbehave, word, reason):
    t, q, theta = write_trajectory(tmp_path / "traj.csv", duration=1.2, seam=(0.3, 0.9))
    initial = list(q[0]) + list(theta[0]) + [0.0]
    rc, out, err, ctrl = stream_to(f"qa-dbc-{misbehave}", initial,
                                   [str(tmp_path / "traj.csv"), "--log", str(tmp_path / "f.log"),
                                    "--buffer", "0", *UNBUFFERED_DIVIDER],
                                   controller_kw={"misbehave": misbehave, "at": 60})
    assert rc == 1, out + err
    assert word in (out + err).lower()
    log = [m for m in can.LogReader(str(tmp_path / "f.log")) if not m.is_rx]
    stops = [m for m in log if m.arbitration_id == 0x020]
    assert stops, "no STOP frame sent"
    if reason is not None:
        assert stops[-1].data[0] == reason
    # The stream ended well before the plan's 301 sets.
    assert len(ctrl.rec.applied) < 250


def test_dbc_controller_not_at_first_command_is_refused(tmp_path):
    """docs: the controller must stand at the first command within 1e-3 rad, else exit 2."""
    t, q, theta = write_trajectory(tmp_path / "traj.csv")
    initial = list(q[0]) + list(theta[0]) + [0.0]
    initial[4] += 2e-3
    rc, out, err, ctrl = stream_to("qa-dbc-off", initial,
                                   [str(tmp_path / "traj.csv"), "--log", str(tmp_path / "o.log")])
    assert rc == 2, out + err
    assert len(err.strip().splitlines()) == 1, err
    assert "0.002 rad" in err and "joint_5" in err
    assert ctrl.rec.first_command_at is None                     # no command frame sent
    assert ctrl.rec.host_control                                 # bring-up was tried


BAD_BUS = [
    # (bus file text, line the error names, field path it names)
    ("nodes:\n  a: {role: arm, dbc_slot: 1}\n  b: {role: elbow, dbc_slot: 2}\n", 3, "nodes.b.role"),
    ("master: {protocol: cia402}\nnodes:\n  a: {role: arm, node_id: 300}\n", 3, "nodes.a.node_id"),
    ("nodes:\n  a: {role: arm, dbc_slot: 1}\n  b: {role: arm, index: 2, dbc_slot: 1}\n", 3,
     "nodes.b.dbc_slot"),
    ("nodes:\n  a: {role: arm, dbc_slot: 1, sign: 2}\n", 2, "nodes.a.sign"),
    ("nodes:\n  a: {role: arm, dbc_slot: 1, colour: red}\n", 2, "nodes.a.colour"),
    ("format: sewtwin-bus\nversion: 2\nnodes:\n  a: {role: arm, dbc_slot: 1}\n", 2, "version"),
    ("master: {protocol: cia402, node_id: 5}\nnodes:\n  a: {role: arm, node_id: 5}\n", 3,
     "nodes.a.node_id"),
    ("nodes:\n  a: {role: arm, dbc_slot: 1}\n  a: {role: arm, index: 2, dbc_slot: 2}\n", 3, "nodes"),
    ("nodes:\n  a: {role: needle, dbc_slot: 1, penetration_rad: 3.1}\n", 2,
     "nodes.a.penetration_rad"),
    ("nodes:\n  a: {role: arm, dbc_slot: 1, counts_per_rad: -5}\n", 2, "nodes.a.counts_per_rad"),
    ("nodes:\n  a: {role: arm, node_id: 1, sdo: [{index: 0x6060, value: 8}]}\n"
     "master: {protocol: cia402}\n", 2, "nodes.a.sdo"),
]


@pytest.mark.parametrize("text, line, field", BAD_BUS)
def test_bad_bus_file_is_one_line_exit_2_nothing_sent(tmp_path, text, line, field):
    """docs/drivers.md: `bus.yaml:27: nodes.joint_3.node_id: expected ...` (exit 2, nothing sent)."""
    t, q, theta = write_trajectory(tmp_path / "traj.csv")
    bus = tmp_path / "bus.yaml"
    bus.write_text(text)
    with can.Bus(interface="virtual", channel="qa-badbus") as spy:
        rc, out, err = run_cli(["stream", str(tmp_path / "traj.csv"), "--bus", str(bus),
                                "--interface", "virtual", "--channel", "qa-badbus",
                                "--no-progress", "--log", str(tmp_path / "x.log")])
        assert spy.recv(timeout=0.05) is None
    assert rc == 2, out + err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert f"bus.yaml:{line}: {field}" in lines[0], lines[0]
    assert not (tmp_path / "x.log").exists()


# ---------------------------------------------------------------------------------------------
# 1b. cia402: drives from docs/drivers.md (canopen LocalNode + the docs' EDS)

CIA_BUS = """\
format: sewtwin-bus
master: {protocol: cia402, node_id: 100, heartbeat_ms: 40}
defaults: {heartbeat_ms: 200, host_loss: {reaction: fault, timeout_ms: 120}}
nodes:
  j1: {role: arm, index: 1, node_id: 21, sign: -1, zero_offset_rad: 0.3}
  j2: {role: arm, index: 2, node_id: 12, counts_per_rad: 2.0e+6}
  j3: {role: arm, index: 3, node_id: 13}
  j4: {role: arm, index: 4, node_id: 14, encoder_counts_per_rev: 131072, gear_ratio: 50}
  j5: {role: arm, index: 5, node_id: 15}
  j6: {role: arm, index: 6, node_id: 16, sign: -1}
  p1: {role: positioner, index: 1, node_id: 17}
  p2: {role: positioner, index: 2, node_id: 18, zero_offset_rad: -0.2}
  sh: {role: needle, node_id: 19, encoder_counts_per_rev: 16384, penetration_rad: 2.0}
"""


# Drives and dbc controllers here are Python threads in the test process: on a loaded
# machine they may answer late. Unbuffered streams therefore run with a feedback divider
# (the allowed acknowledgement lag is 2 + divider - 1 periods), so a late answer is not a
# feedback timeout; the protocol is the same.
UNBUFFERED_DIVIDER = ["--feedback-divider", "5"]


def test_cia402_drives_from_docs(tmp_path):
    from _qa_cia402_drives import OE, SO, Cia402Drives

    t, q, theta = write_trajectory(tmp_path / "traj.csv")
    (tmp_path / "bus.yaml").write_text(CIA_BUS)
    ids = [21, 12, 13, 14, 15, 16, 17, 18, 19]
    sign = np.array([-1, 1, 1, 1, 1, -1, 1, 1, 1], float)
    zero = np.array([0.3, 0, 0, 0, 0, 0, 0, -0.2, 0])
    cpr = np.array([1e7, 2e6, 1e7, 131072 * 50 / TWO_PI, 1e7, 1e7, 1e7, 1e7, 16384 / TWO_PI])
    j0 = np.concatenate([q[0], theta[0], [0.0]])
    counts0 = np.round(sign * (j0 - zero) * cpr)
    for attempt in range(2):
        with Cia402Drives("qa-cia", ids, counts0, host_id=100) as drives:
            rc, out, err = run_cli(["stream", str(tmp_path / "traj.csv"), "--bus",
                                    str(tmp_path / "bus.yaml"), "--interface", "virtual",
                                    "--channel", "qa-cia", "--no-progress", "--max-misses",
                                    "40", "--feedback-divider", "10",
                                    "--log", str(tmp_path / "c.log")])
        if not load_stop(out):
            break
    assert rc == 0, out + err
    # Bring-up, per drive, in the documented order and values.
    for d in drives.drives:
        w = [(i, s, b) for i, s, b in d.sdo_writes]
        idx = [i for i, _, _ in w]
        first = {k: idx.index(k) for k in (0x6060, 0x60C2, 0x1019, 0x1017, 0x1016, 0x6007)}
        assert first[0x6060] < first[0x60C2] < first[0x1019] < first[0x1017]
        val = {(i, s): b for i, s, b in w}
        assert val[(0x6060, 0)] == bytes([8])
        assert val[(0x60C2, 1)] == bytes([4]) and val[(0x60C2, 2)] == struct.pack("<b", -3)
        n1006 = [b for i, s, b in w if i == 0x1006]
        assert n1006[0] == struct.pack("<I", 0) and n1006[-1] == struct.pack("<I", 4000)
        assert idx.index(0x1019) < len(idx) - 1 - idx[::-1].index(0x1006)
        assert val[(0x1019, 0)] == bytes([240])
        assert val[(0x1017, 0)] == struct.pack("<H", 200)
        assert val[(0x1016, 1)] == struct.pack("<I", 100 << 16 | 120)
        assert val[(0x6007, 0)] == struct.pack("<h", 1)             # reaction fault = 1
        assert d.node.data_store[0x1400][2] == bytes([1])            # RPDO1 applied on SYNC
        assert d.node.data_store[0x1800][2] == bytes([10])           # TPDO1 = the divider
        rmap = [struct.unpack("<I", d.node.data_store[0x1600][k])[0] for k in (1, 2)]
        tmap = [struct.unpack("<I", d.node.data_store[0x1A00][k])[0] for k in (1, 2)]
        assert rmap == [0x60400010, 0x607A0020] and tmap == [0x60410010, 0x60640020]
        assert d.controlwords[:3] == [0x06, 0x07, 0x0F]              # shutdown, on, enable
        assert d.state == SO                                          # disable operation at the end
    hb = drives.host_heartbeats                       # 0x700 + master.node_id, state 0x05
    assert len(hb) >= 10 and all(b == bytes([0x05]) for _, b in hb)
    assert np.median(np.diff([ts for ts, _ in hb])) == pytest.approx(0.040, abs=0.005)
    syncs = np.array(drives.sync_count)
    assert syncs.min() >= 1 and syncs.max() <= 240
    assert np.all(np.diff(syncs) % 240 == 1)          # its counter 1..240, +1 per SYNC sent
    # Positions: q = sign * counts / counts_per_rad + zero, the PCHIP of the file.
    n = min(len(d.applied) for d in drives.drives)
    counts = np.array([d.applied[:n] for d in drives.drives]).T.astype(float)   # (n, 9)
    joint = sign * counts / cpr + zero
    grid = np.arange(len(t) * 20) / RATE_HZ
    ref = PchipInterpolator(t, np.hstack([q, theta]), axis=0)(np.minimum(grid, t[-1]))
    tol = float(np.max(0.5 / cpr[:8])) + 1e-9
    ks = match_samples(joint[:, :8], t, ref, tol=tol)
    # Streamed to the end (the file ends held still, so the end is its last value).
    # (under load a missed period skips its sample: fewer sets than the plan's 501)
    assert np.max(np.abs(joint[-1, :8] - ref[-1])) <= tol and len(ks) > 250
    assert abs(joint[-1, 8] - TWO_PI * expected_needle_turns(600.0, 1.2)) <= 0.5 / cpr[8] + 1e-9
    del OE


# ---------------------------------------------------------------------------------------------
# 2. calibrate: a camera file, a views.yaml and marker images written from docs/calibration.md

CAL_K = np.array([[1000.0, 0.0, 641.3], [0.0, 1000.0, 478.9], [0.0, 0.0, 1.0]])
CAL_SIZE = (1280, 960)


@pytest.fixture(scope="module")
def cal_session(tmp_path_factory):
    """12 rendered views of the hat layout, fixed camera; (folder, truth T_world_temp)."""
    import cv2
    import yaml
    from _qa_render import look_at, pose, render
    from scipy.spatial.transform import Rotation

    from sewtwin.cell import load_cell
    from sewtwin.positioner import forward_kinematics

    root = tmp_path_factory.mktemp("cal")
    imgs = root / "imgs"
    imgs.mkdir()
    rng = np.random.default_rng(1234)
    cell = load_cell(None)
    layout = Path(sewtwin_root(), "calibration", "examples", "hat_markers.yaml")
    lay = yaml.safe_load(layout.read_text())
    boards = []
    for b in lay["boards"]:
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, b["dictionary"]))
        ids = np.arange(b["first_id"], b["first_id"] + b["squares"][0] * b["squares"][1] // 2)
        cb = cv2.aruco.CharucoBoard(tuple(b["squares"]), b["square_m"], b["marker_m"], d, ids)
        boards.append((cb, b["square_m"], pose(b["pose"]["position_m"],
                                              b["pose"]["quaternion_xyzw"]), b["margin_m"]))
    off = Rotation.from_euler("xyz", [0.5, -0.3, 0.8], degrees=True).as_quat()
    truth = cell.T_world_temp @ pose([0.004, -0.003, 0.002], off)
    dh, last = cell.positioner.dh, cell.positioner.T_last_pbase
    centre = (truth @ forward_kinematics(dh, [0.0, 0.0], last))[:3, 3]
    T_world_cam = look_at(centre + np.array([-0.35, 0.05, 0.45]), centre)
    views = []
    for k in range(12):
        th = [2 * np.pi * k / 12 - np.pi, 0.4 * np.sin(k)]
        T_world_pbase = truth @ forward_kinematics(dh, th, last)
        img = render(CAL_K, CAL_SIZE, boards, np.linalg.inv(T_world_cam) @ T_world_pbase,
                     s=2, rng=rng)
        cv2.imwrite(str(imgs / f"view{k:02d}.png"), img)
        views.append({"file": f"view{k:02d}.png", "theta_rad": [float(v) for v in th]})
    q = Rotation.from_matrix(T_world_cam[:3, :3]).as_quat()
    cam = {"T_world_cam": {"position_m": [float(v) for v in T_world_cam[:3, 3]],
                           "quaternion_xyzw": [float(v) for v in q]}}
    (imgs / "views.yaml").write_text(yaml.safe_dump({"camera": cam, "views": views},
                                                    sort_keys=False))
    (root / "camera.yaml").write_text(
        "image_size_px: [1280, 960]\n"
        "camera_matrix_px:\n"
        "- [1000.0, 0.0, 641.3]\n- [0.0, 1000.0, 478.9]\n- [0.0, 0.0, 1.0]\n"
        "dist_coeffs: none\n")
    return root, truth


def sewtwin_root():
    import sewtwin.calibration

    return Path(sewtwin.calibration.__file__).resolve().parent.parent


def _error_and_sigma(res: dict, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A calibration result's error [omega, v] (6,) rad and m against the true
    T_world_temp (docs: T_true = (Exp(omega) R, t + v), omega about world axes), and the
    1-sigma (6,) of its reported covariance."""
    from scipy.spatial.transform import Rotation

    R_est = Rotation.from_quat(res["T_world_temp"]["quaternion_xyzw"])
    x = np.concatenate([(Rotation.from_matrix(truth[:3, :3]) * R_est.inv()).as_rotvec(),
                        truth[:3, 3] - np.array(res["T_world_temp"]["position_m"])])
    return x, np.sqrt(np.diag(np.array(res["covariance_rad_m"])))


def test_calibrate_own_images_recovers_truth_within_its_sigma(cal_session, tmp_path):
    import yaml

    root, truth = cal_session
    out = tmp_path / "result.yaml"
    rc, stdout, err = run_cli(["calibrate", "--images", str(root / "imgs"), "--intrinsics",
                               str(root / "camera.yaml"), "--out", str(out)])
    assert rc == 0, stdout + err
    res = yaml.safe_load(out.read_text())
    x, sig = _error_and_sigma(res, truth)
    omega, v = x[:3], x[3:]
    C = np.array(res["covariance_rad_m"])
    assert np.all(np.abs(x) <= 3.5 * sig), (x / sig)
    assert float(x @ np.linalg.solve(C, x)) < 22.5                # chi^2(6) at 99.9 %
    assert np.max(np.abs(v)) < 5e-5 and np.degrees(np.max(np.abs(omega))) < 0.01
    # The sigma block is the covariance's diagonal in mm and deg.
    assert np.allclose(res["T_world_temp_sigma"]["position_mm"], 1e3 * sig[3:], rtol=1e-6)
    assert np.allclose(res["T_world_temp_sigma"]["rotation_deg"], np.degrees(sig[:3]), rtol=1e-6)
    assert res["mode"] == "fixed" and res["intrinsics_mode"] == "fixed"


CAMERA_OK = ("image_size_px: [1280, 960]\ncamera_matrix_px:\n- [1000.0, 0.0, 641.3]\n"
             "- [0.0, 1000.0, 478.9]\n- [0.0, 0.0, 1.0]\ndist_coeffs: none\n")
BAD_CAMERA = [
    (CAMERA_OK.replace("dist_coeffs: none\n", ""), "dist_coeffs"),
    (CAMERA_OK.replace("none", "[0, 0, 0, 0, 0, 0]"), "dist_coeffs"),
    (CAMERA_OK.replace("[1000.0, 0.0, 641.3]", "[.nan, 0.0, 641.3]"), "camera_matrix_px[0][0]"),
    (CAMERA_OK.replace("- [0.0, 0.0, 1.0]\n", ""), "camera_matrix_px"),
    (CAMERA_OK.replace("[1000.0, 0.0, 641.3]", "[-1000.0, 0.0, 641.3]"), "camera_matrix_px"),
    (CAMERA_OK + "focal_mm: 8\n", "focal_mm"),
    (CAMERA_OK.replace("[1280, 960]", "[1280, 720]"), "image_size_px"),
    (CAMERA_OK.replace("none", "[0, 0, 0, 0, 0]") +
     "covariance:\n  params: [fx, fy, cx, cy]\n  matrix: [[1, 0, 0, 0], [0, 1, 0, 0], "
     "[0, 0, 1, 0], [0, 0, 0, 1]]\n", "covariance.params"),
]


@pytest.mark.parametrize("text, field", BAD_CAMERA)
def test_bad_camera_file_is_one_line_exit_2(cal_session, tmp_path, text, field):
    root, _ = cal_session
    cam = tmp_path / "camera.yaml"
    cam.write_text(text)
    out = tmp_path / "result.yaml"
    rc, stdout, err = run_cli(["calibrate", "--images", str(root / "imgs"), "--intrinsics",
                               str(cam), "--out", str(out)])
    assert rc == 2, stdout + err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert re.match(rf"sewtwin calibrate: error: {re.escape(str(cam))}:\d+: ", lines[0]), lines[0]
    assert field in lines[0]
    assert not out.exists()


def _bad_image_folder(root, tmp_path, case):
    import shutil

    imgs = tmp_path / "imgs"
    shutil.copytree(root / "imgs", imgs)
    if case == "text":
        (imgs / "view03.png").write_text("not an image\n")
    elif case == "truncated":
        data = (imgs / "view03.png").read_bytes()
        (imgs / "view03.png").write_bytes(data[: len(data) // 3])
    elif case == "missing":
        (imgs / "view03.png").unlink()
    elif case == "theta":
        text = (imgs / "views.yaml").read_text()
        (imgs / "views.yaml").write_text(text.replace("- -3.14159", "- -9.14159", 1))
    return imgs


@pytest.mark.parametrize("case", ["text", "truncated", "missing", "theta"])
def test_bad_images_are_one_line_exit_2(cal_session, tmp_path, case):
    root, _ = cal_session
    imgs = _bad_image_folder(root, tmp_path, case)
    out = tmp_path / "result.yaml"
    rc, stdout, err = run_cli(["calibrate", "--images", str(imgs), "--intrinsics",
                               str(root / "camera.yaml"), "--out", str(out)])
    assert rc == 2, stdout + err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("sewtwin calibrate: error: "), err
    assert ("view03.png" in lines[0]) if case != "theta" else ("views[0]" in lines[0])
    assert "Traceback" not in err
    assert not out.exists()


# ---------------------------------------------------------------------------------------------
# 3. cells written from README's cell-file table alone: a mesh template (STL in mm), seams on
#    its surface with both kinds of key poses, a turning positioner, a second arm's URDF

DRUM_CELL = """\
name: drum
arm:
  urdf: {urdf}
  base: {{position_m: [0, 0, 0], quaternion_xyzw: [0, 0, 0, 1]}}
  flange_link: {flange}
  tool: {{position_m: [0, 0, 0.2], quaternion_xyzw: [0, 0, 0, 1]}}
  home_rad: {home}
positioner:
  dh:
    - {{alpha_rad: -pi/2, a_m: 0.0, d_m: 0.1, theta_offset_rad: 0.0}}
    - {{alpha_rad: pi/2, a_m: 0.0, d_m: 0.0, theta_offset_rad: 0.0}}
  pbase: {{position_m: [0, 0, 0], quaternion_xyzw: [0, 0, 0, 1]}}
  lower_rad: [-6.5, -1.75]
  upper_rad: [6.5, 1.75]
  max_velocity_rad_per_s: [1.0, 1.0]
T_world_temp: {{position_m: {temp}, quaternion_xyzw: [0, 0, 0, 1]}}
template: {{kind: mesh, mesh: drum_mm.stl, unit: mm}}
process:
  sampling_time_s: 0.1
  stitch_length_m: 0.003
  feed_m_per_s: 0.04
  nurbs_degree: 3
  fit: interpolate
  parametrization: chord
  feed_method: exact
  orientation: spline
  transition_speed_m_per_s: 0.05
segments:
  - name: top
    kind: sew
    on_surface: true
    positioner: {{hold_rad: [0, 0]}}
    points_m:
      - [0.05, 0.0, 0.1005]
      - [0.035, 0.035, 0.0995]
      - [0.0, 0.05, 0.1]
      - [-0.035, 0.035, 0.1]
      - [-0.05, 0.0, 0.1]
    key_poses: {{every_m: 0.03}}
  - name: over
    kind: transition
    positioner: {{hold_rad: previous}}
    lift_m: 0.01
  - name: back
    kind: sew
    on_surface: true
    positioner: {{velocity: {{start_rad: previous, rate_rad_per_s: [0.2, 0]}}}}
    points_m:
      - [-0.03, -0.02, 0.1]
      - [0.0, -0.03, 0.1]
      - [0.03, -0.02, 0.1]
      - [0.045, 0.0, 0.1]
    key_poses:
      - {{point: 0, label: start, normal: [0, 0, 1]}}
      - {{point: 3}}
"""

ARMS = {
    "builtin": dict(urdf="builtin:sewtwin_arm.urdf", flange="flange",
                    home="[-0.4, 0.7, -0.5, 0.0, 1.4, 2.7]", temp="[0.70, -0.30, 0.25]"),
    "xarm6": dict(urdf="pybullet_data:xarm/xarm6_robot.urdf", flange="link6",
                  home="[0.0, -0.3, -0.6, 0.0, 0.9, 0.0]", temp="[0.45, -0.10, 0.0]"),
}


def _drum_cell(folder, arm):
    import trimesh

    mesh = trimesh.creation.cylinder(radius=80.0, height=100.0, sections=128)
    mesh.apply_translation([0.0, 0.0, 50.0])        # mm: the drum stands on pbase z = 0
    mesh.export(folder / "drum_mm.stl")
    cell = folder / f"drum_{arm}.yaml"
    cell.write_text(DRUM_CELL.format(**ARMS[arm]))
    return cell


def _read_csv(path):
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    cols = {k: [r[k] for r in rows] for k in rows[0]}
    num = {k: np.array(v, dtype=float) for k, v in cols.items() if k != "segment"}
    return num, np.array(cols["segment"])


@pytest.mark.parametrize("arm", ["builtin", "xarm6"])
def test_cell_from_readme_table_plans_on_the_mesh(tmp_path, arm):
    from scipy.spatial.transform import Rotation

    from sewtwin.positioner import forward_kinematics

    cell = _drum_cell(tmp_path, arm)
    out = tmp_path / "plan.csv"
    rc, stdout, err = run_cli(["plan", str(cell), "--joints", "--out", str(out)])
    assert rc == 0, stdout + err
    c, seg = _read_csv(out)
    sew = c["sewing"] == 1
    assert set(seg[sew]) == {"top", "back"} and set(seg[~sew]) == {"over"}
    # On the drum's top face (z = 0.1 m; points given 0.5 mm off), needle Z = -normal.
    assert np.max(np.abs(c["pz"][sew] - 0.1)) <= 2e-5
    Rp = Rotation.from_quat(np.column_stack([c["pqx"], c["pqy"], c["pqz"], c["pqw"]]))
    z = Rp.apply([0.0, 0.0, 1.0])
    assert np.degrees(np.max(np.arccos(np.clip(-z[sew, 2], -1, 1)))) < 0.01
    # Constant feed V = 0.04 m/s relative to the template: each sewing step is V T long
    # (a chord of a curve of radius ~5 cm is shorter than its arc by (V T / r)^2 / 24, 3e-4).
    for name in ("top", "back"):
        p = np.column_stack([c["px"], c["py"], c["pz"]])[seg == name]
        step = np.linalg.norm(np.diff(p, axis=0), axis=1)
        assert np.allclose(step[:-1], 0.04 * 0.1, rtol=1e-3), (name, step.min(), step.max())
        assert step[-1] <= 0.04 * 0.1 * (1 + 1e-3)          # the remainder step
    # Positioner: hold [0, 0] on top and through the transition, then 0.2 rad/s on 'back'.
    assert np.all(c["theta1"][seg == "top"] == 0.0) and np.all(c["theta2"] == 0.0)
    tb, thb = c["t"][seg == "back"], c["theta1"][seg == "back"]
    assert np.allclose(np.diff(thb) / np.diff(tb), 0.2, rtol=1e-9)
    # eq. 18: x = T_world_temp FK(theta) T_last_pbase p, world orientation likewise.
    T_wt = np.eye(4)
    T_wt[:3, 3] = [float(v) for v in ARMS[arm]["temp"].strip("[]").split(",")]
    dh = np.array([[-np.pi / 2, 0.0, 0.1, 0.0], [np.pi / 2, 0.0, 0.0, 0.0]])
    T = T_wt @ forward_kinematics(dh, np.column_stack([c["theta1"], c["theta2"]]))
    p_h = np.column_stack([c["px"], c["py"], c["pz"], np.ones(len(c["t"]))])
    x = np.einsum("nij,nj->ni", T, p_h)[:, :3]
    assert np.max(np.abs(x - np.column_stack([c["x"], c["y"], c["z"]]))) < 1e-12
    Rw = Rotation.from_quat(np.column_stack([c["qx"], c["qy"], c["qz"], c["qw"]]))
    d = (Rotation.from_matrix(T[:, :3, :3]) * Rp * Rw.inv()).magnitude()
    assert np.max(d) < 1e-9
    # The arm's joints reach the world pose: pybullet's own FK of q (float32 inside).
    _check_fk_pybullet(cell, arm, c)


def _check_fk_pybullet(cell_path, arm, c):
    import pybullet as pb
    import pybullet_data
    from scipy.spatial.transform import Rotation

    urdf = (Path(sewtwin_root()) / "urdf" / "sewtwin_arm.urdf" if arm == "builtin"
            else Path(pybullet_data.getDataPath()) / "xarm" / "xarm6_robot.urdf")
    flange = ARMS[arm]["flange"]
    cid = pb.connect(pb.DIRECT)
    try:
        rid = pb.loadURDF(str(urdf), useFixedBase=True, physicsClientId=cid)
        joints, link = [], None
        for j in range(pb.getNumJoints(rid, physicsClientId=cid)):
            info = pb.getJointInfo(rid, j, physicsClientId=cid)
            if info[2] != pb.JOINT_FIXED:
                joints.append(j)
            if info[12].decode() == flange:
                link = j
        qcols = np.column_stack([c[f"q{i + 1}"] for i in range(len(joints))])
        worst = 0.0
        for k in range(0, len(qcols), 6):
            for j, v in zip(joints, qcols[k]):
                pb.resetJointState(rid, j, v, physicsClientId=cid)
            st = pb.getLinkState(rid, link, computeForwardKinematics=True, physicsClientId=cid)
            R_f = Rotation.from_quat(st[5])
            tip = np.array(st[4]) + R_f.apply([0.0, 0.0, 0.2])      # T_flange_needle
            worst = max(worst, float(np.linalg.norm(tip - [c["x"][k], c["y"][k], c["z"][k]])))
        assert worst < 1e-5, worst
    finally:
        pb.disconnect(cid)


def test_cell_from_readme_table_checks_reach(tmp_path):
    cell = _drum_cell(tmp_path, "xarm6")
    rc, stdout, err = run_cli(["check", str(cell)])
    assert rc == 0, stdout + err
    far = tmp_path / "far.yaml"
    far.write_text(cell.read_text().replace("[0.45, -0.10, 0.0]", "[1.6, -0.10, 0.0]"))
    rc, stdout, err = run_cli(["check", str(far)])
    assert rc == 1, stdout + err
    assert "reach" in (stdout + err).lower()


def test_dbc_fd_layout_at_1khz(tmp_path):
    """--fd: one 32-byte JOINT_CMD_FD per sample each way; nine axes at 1 kHz (docs table)."""
    t, q, theta = write_trajectory(tmp_path / "traj.csv", duration=1.0, seam=(0.3, 0.7))
    initial = list(q[0]) + list(theta[0]) + [0.0]
    rc, out, err, ctrl = stream_to("qa-dbc-fd", initial,
                                   [str(tmp_path / "traj.csv"), "--fd", "--rate", "1000",
                                    "--log", str(tmp_path / "fd.log")])
    assert rc == 0, out + err
    hc = ctrl.rec.host_control[0]
    assert hc["FD"] == 1 and hc["PERIOD_US"] == 1000 and hc["BUFFER_DEPTH"] == 127
    assert ctrl.rec.e2e_errors == []
    dev = np.array([e[2] for e in ctrl.rec.applied])
    grid = np.arange(len(dev)) / 1000.0
    ref = PchipInterpolator(t, np.hstack([q, theta]), axis=0)(np.minimum(grid, t[-1]))
    assert np.max(np.abs(dev[:, :8] - ref)) <= QUANTUM_TOL
    assert grid[-1] >= t[-1] - 1e-9
    n = expected_needle_turns(600.0, 0.4)
    assert abs(dev[-1, 8] - TWO_PI * n) < 1e-6
    sent = [m for m in can.LogReader(str(tmp_path / "fd.log")) if not m.is_rx]
    cmd = [m for m in sent if m.arbitration_id == 0x108]
    assert len(cmd) == len(dev) and all(m.is_fd and m.bitrate_switch and len(m.data) == 32
                                        for m in cmd)
    assert not any(0x100 <= m.arbitration_id <= 0x104 for m in sent)


def test_dbc_divider_not_known_to_controller(tmp_path):
    """HOST_CONTROL carries no feedback divider: a controller answering every set still works."""
    t, q, theta = write_trajectory(tmp_path / "traj.csv", duration=1.0, seam=(0.3, 0.7))
    initial = list(q[0]) + list(theta[0]) + [0.0]
    rc, out, err, ctrl = stream_to("qa-dbc-div", initial,
                                   [str(tmp_path / "traj.csv"), "--feedback-divider", "2",
                                    "--log", str(tmp_path / "d.log")])
    assert rc == 0, out + err
    assert ctrl.rec.e2e_errors == [] and ctrl.rec.stops == [0]


def test_dbc_user_stop_is_exit_130_with_stop_reason_user(tmp_path):
    t, q, theta = write_trajectory(tmp_path / "traj.csv")
    initial = list(q[0]) + list(theta[0]) + [0.0]
    rc, out, err, ctrl = stream_to("qa-dbc-int", initial,
                                   [str(tmp_path / "traj.csv"), "--log", str(tmp_path / "i.log")],
                                   controller_kw={"misbehave": "sigint", "at": 100})
    assert rc == 130, out + err
    assert ctrl.rec.stops == [2]                                  # STOP REASON user
    assert ctrl.state == 3 and len(ctrl.rec.applied) < 450        # HOLDING, stopped early
    # The ramp to rest: the last applied sets move less and less (within the limits).
    dev = np.array([e[2] for e in ctrl.rec.applied])[:, :8]
    v = np.abs(np.diff(dev, axis=0)).max(axis=1) * RATE_HZ
    assert v[-1] <= 1e-3 and np.max(np.abs(np.diff(v[-20:]))) * RATE_HZ <= 10.0 + 1e-6
    assert list(can.LogReader(str(tmp_path / "i.log")))          # the log is readable


def test_dbc_holding_controller_is_reset_before_enable(tmp_path):
    """docs: RESET (3) first if STATUS says FAULT, ESTOP or HOLDING; then the stream runs."""
    from _qa_dbc_controller import HOLDING

    t, q, theta = write_trajectory(tmp_path / "traj.csv", duration=1.0, seam=(0.3, 0.7))
    initial = list(q[0]) + list(theta[0]) + [0.0]
    with DbcController("qa-dbc-hold", initial) as ctrl:
        ctrl.state = HOLDING
        rc, out, err = run_cli(["stream", str(tmp_path / "traj.csv"), "--interface", "virtual",
                                "--bus", str(slow_hat_bus(tmp_path)),
                                "--channel", "qa-dbc-hold", "--no-progress",
                                "--log", str(tmp_path / "h.log")])
    assert rc == 0, out + err
    cmds = [h["COMMAND"] for h in ctrl.rec.host_control]
    assert 3 in cmds and cmds.index(3) < len(cmds)
    assert ctrl.rec.ignored == 0 and ctrl.rec.stops == [0]


def test_bus_file_limits_override(tmp_path):
    """A bus file's `limits` override the axis's limits: refused (first five listed, exit 2,
    nothing sent), and with --retime a velocity limit streams slower."""
    t, q, theta = write_trajectory(tmp_path / "traj.csv")
    tight = CUSTOM_BUS.replace("  upper:    {role: arm, index: 2, dbc_slot: 1}",
                               "  upper:    {role: arm, index: 2, dbc_slot: 1, "
                               "limits: {upper_rad: -0.3}}")
    (tmp_path / "pos.yaml").write_text(tight)
    slow = CUSTOM_BUS.replace("  upper:    {role: arm, index: 2, dbc_slot: 1}",
                              "  upper:    {role: arm, index: 2, dbc_slot: 1, "
                              "limits: {max_velocity_rad_s: 0.1}}")
    (tmp_path / "vel.yaml").write_text(slow)
    with can.Bus(interface="virtual", channel="qa-lim") as spy:
        for name, word in (("pos", "outside [-6.28319, -0.3]"), ("vel", "exceeds 0.1")):
            rc, out, err = run_cli(["stream", str(tmp_path / "traj.csv"), "--bus",
                                    str(tmp_path / f"{name}.yaml"), "--interface", "virtual",
                                    "--channel", "qa-lim", "--no-progress",
                                    "--log", str(tmp_path / "l.log")])
            assert rc == 2 and len(err.strip().splitlines()) == 1, out + err
            assert word in err and "upper sample" in err
            assert err.count("; ") == 4                          # the first five
        assert spy.recv(timeout=0.05) is None
    assert not (tmp_path / "l.log").exists()


CIA_CASES = {
    # name: (per-drive behaviour, exit code, text of the one outcome line, drive, final state)
    "emcy-warning": ({3: dict(events={50: ("emcy", 0x4210, 0)})}, 0,
                     "warning       drive 3 EMCY 0x4210", 3, 0x33),
    "emcy-following": ({3: dict(events={50: ("emcy", 0x8611, 0x20)})}, 1,
                       "following-error: drive 3 EMCY 0x8611", 3, 0x17),
    "fault-bit": ({4: dict(events={50: ("fault",)})}, 1, "drive 4 in FAULT", 4, 0x08),
    "heartbeat": ({5: dict(events={30: ("silent",)})}, 1, "heartbeat-loss: no drive 5", 5, 0x17),
    "sdo-abort": ({2: dict(abort={0x1019: 0x08000022})}, 2,
                  "drive 2: SDO write 0x1019 = 240 aborted with 0x08000022", 2, 0x40),
    "mode-display": ({6: dict(mode_display=1)}, 2, "drive 6: modes of operation display", 6,
                     0x33),
    "start-states": ({1: dict(start_state=0x08), 2: dict(start_state=0x37),
                      3: dict(start_state=0x17)}, 0, "completed", 1, 0x33),
}


@pytest.mark.parametrize("case", list(CIA_CASES))
def test_cia402_drive_behaviours_from_docs(tmp_path, case):
    """Warnings go on; EMCY, statusword fault and heartbeat loss stop (exit 1, quick stop
    0x0002 to a drive that still follows); an SDO abort and a wrong 0x6061 are one line,
    exit 2, nothing enabled; drives found in FAULT / OPERATION ENABLED / QUICK STOP are
    brought up from there."""
    from _qa_cia402_drives import Cia402Drives

    per, code, text, node, final = CIA_CASES[case]
    t, q, theta = write_trajectory(tmp_path / "traj.csv", duration=1.0, seam=(0.3, 0.7))
    j0 = np.concatenate([q[0], theta[0], [0.0]])
    cpr = np.array([1e7] * 8 + [16384 / TWO_PI])
    for attempt in range(2):
        with Cia402Drives(f"qa-cia-{case}", range(1, 10), np.round(j0 * cpr),
                          per_drive=copy.deepcopy(per)) as drives:
            rc, out, err = run_cli(["stream", str(tmp_path / "traj.csv"), "--protocol",
                                    "cia402", "--bus", str(slow_hat_bus(tmp_path)),
                                    "--interface", "virtual", "--channel", f"qa-cia-{case}",
                                    "--no-progress", "--max-misses", "40",
                                    "--feedback-divider", "10",
                                    "--log", str(tmp_path / "c.log")])
        if not load_stop(out):
            break
    stopped = [ln for ln in (out + err).splitlines() if ln.startswith("STOPPED")]
    assert rc == code, (stopped, out + err)
    assert text in out + err, (stopped, out + err)
    d = drives.drives[node - 1]
    assert d.state == final, hex(d.state)
    if code == 2:
        assert len(err.strip().splitlines()) == 1 and err.startswith("sewtwin stream: error: ")
        assert all(not dd.applied for dd in drives.drives)       # nothing streamed
    if code == 1:
        assert d.controlwords[-1] == 0x0002 or final == 0x08      # quick stop
    if case == "start-states":
        assert drives.drives[0].controlwords[:2] == [0x00, 0x80]  # fault reset
        assert drives.drives[1].controlwords[0] == 0x07           # disable operation first
        assert all(dd.state == 0x33 for dd in drives.drives)


def test_dbc_buffered_feedback_ahead_of_its_stream_status(tmp_path):
    """Regression: buffered, a feedback set read before its STREAM_STATUS (a drain that ends
    between the two, seen under load) was compared with the previous command: the needle,
    0.25 rad per period, stopped the stream as a following error. The controller here sends
    every STREAM_STATUS one set late."""
    t, q, theta = write_trajectory(tmp_path / "traj.csv", duration=1.0, seam=(0.3, 0.7))
    initial = list(q[0]) + list(theta[0]) + [0.0]
    rc, out, err, ctrl = stream_to("qa-dbc-late", initial,
                                   [str(tmp_path / "traj.csv"), "--log", str(tmp_path / "l.log")],
                                   controller_kw={"misbehave": "late-stream-status", "at": 0})
    assert rc == 0, out + err
    assert ctrl.rec.stops == [0] and ctrl.rec.e2e_errors == []


def test_calibrate_write_edits_only_the_pose_block(cal_session, tmp_path):
    """docs/calibration.md "Cell file edits": only T_world_temp (+ its sigma) replaced, the
    original backed up (.bak, then .bak.1), the edited cell loads with the new pose."""
    from sewtwin.cell import BUILTIN_HAT, load_cell

    root, truth = cal_session
    cell = tmp_path / "cell.yaml"
    original = Path(BUILTIN_HAT).read_text()
    cell.write_text(original)
    argv = ["calibrate", "--images", str(root / "imgs"), "--intrinsics",
            str(root / "camera.yaml"), "--cell", str(cell), "--write"]
    rc, out, err = run_cli(argv)
    assert rc == 0, out + err
    assert (tmp_path / "cell.yaml.bak").read_text() == original
    new = cell.read_text()
    kept_old = [ln for ln in original.splitlines() if not ln.startswith(("T_world_temp", "  "))]
    kept_new = [ln for ln in new.splitlines() if not ln.startswith(("T_world_temp", "  "))]
    assert kept_old == kept_new                                  # top-level lines untouched
    assert new.splitlines()[:29] == original.splitlines()[:29]
    T = load_cell(cell).T_world_temp
    assert np.max(np.abs(T[:3, 3] - truth[:3, 3])) < 5e-5
    rc, out, err = run_cli(argv)
    assert rc == 0 and (tmp_path / "cell.yaml.bak.1").read_text() == new
    assert (tmp_path / "cell.yaml.bak").read_text() == original   # first backup kept


def test_calibrate_eye_in_hand_from_docs(tmp_path):
    """views.yaml with T_world_flange per view (camera on the flange, T_flange_cam unknown to
    sewtwin): T_world_temp within its covariance and T_flange_cam recovered."""
    import cv2
    import yaml
    from _qa_render import look_at, pose, render
    from scipy.spatial.transform import Rotation

    from sewtwin.cell import load_cell
    from sewtwin.positioner import forward_kinematics

    rng = np.random.default_rng(1234)
    cell = load_cell(None)
    lay = yaml.safe_load(Path(sewtwin_root(), "calibration", "examples",
                              "hat_markers.yaml").read_text())
    boards = []
    for b in lay["boards"]:
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, b["dictionary"]))
        ids = np.arange(b["first_id"], b["first_id"] + b["squares"][0] * b["squares"][1] // 2)
        cb = cv2.aruco.CharucoBoard(tuple(b["squares"]), b["square_m"], b["marker_m"], d, ids)
        boards.append((cb, b["square_m"], pose(b["pose"]["position_m"],
                                              b["pose"]["quaternion_xyzw"]), b["margin_m"]))
    rot = Rotation.from_euler
    truth = cell.T_world_temp @ pose([0.004, -0.003, 0.002],
                                     rot("xyz", [0.5, -0.3, 0.8], degrees=True).as_quat())
    T_flange_cam = pose([0.03, -0.02, 0.05], rot("xyz", [2, -3, 90], degrees=True).as_quat())
    dh, last = cell.positioner.dh, cell.positioner.T_last_pbase
    centre = (truth @ forward_kinematics(dh, [0.0, 0.0], last))[:3, 3]
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    views = []
    for k in range(12):                      # the recipe: once round, 30 deg apart, rolled
        a = 2 * np.pi * k / 12
        th = [0.3 * k - 1.5, 0.3 * np.sin(2 * k)]
        T_wc = look_at(centre + np.array([0.35 * np.cos(a), 0.35 * np.sin(a), 0.4]), centre)
        T_wc = T_wc @ pose([0, 0, 0], rot("z", 37 * k, degrees=True).as_quat())
        T_wf = T_wc @ np.linalg.inv(T_flange_cam)
        img = render(CAL_K, CAL_SIZE, boards,
                     np.linalg.inv(T_wc) @ truth @ forward_kinematics(dh, th, last), s=2, rng=rng)
        cv2.imwrite(str(imgs / f"view{k:02d}.png"), img)
        q = Rotation.from_matrix(T_wf[:3, :3]).as_quat()
        views.append({"file": f"view{k:02d}.png", "theta_rad": [float(v) for v in th],
                      "T_world_flange": {"position_m": [float(v) for v in T_wf[:3, 3]],
                                         "quaternion_xyzw": [float(v) for v in q]}})
    (imgs / "views.yaml").write_text(yaml.safe_dump({"views": views}, sort_keys=False))
    (tmp_path / "camera.yaml").write_text(CAMERA_OK)
    out = tmp_path / "r.yaml"
    rc, stdout, err = run_cli(["calibrate", "--images", str(imgs), "--intrinsics",
                               str(tmp_path / "camera.yaml"), "--out", str(out)])
    assert rc == 0, stdout + err
    res = yaml.safe_load(out.read_text())
    assert res["mode"] == "eye_in_hand"
    x, sig = _error_and_sigma(res, truth)
    assert np.all(np.abs(x) <= 3.5 * sig), x / sig
    fc = res["T_flange_cam"]
    assert np.max(np.abs(np.array(fc["position_m"]) - T_flange_cam[:3, 3])) < 1e-4
    d = Rotation.from_quat(fc["quaternion_xyzw"]) * Rotation.from_matrix(T_flange_cam[:3, :3]).inv()
    assert np.degrees(d.magnitude()) < 0.02


def test_dbc_pose_space_smallest_three(tmp_path):
    """--space pose: POSE_CMD_1..3 with the smallest three quaternion components and QDROP
    (the largest left out, sent positive); decoded by the docs' controller the stream is the
    samples' PCHIP (position) and Slerp (orientation) to the frames' quanta."""
    from scipy.spatial.transform import Rotation, Slerp

    t = np.round(np.arange(0.0, 1.0 + 1e-9, 0.02), 10)
    s = 0.5 - 0.5 * np.cos(np.pi * np.clip((t - 0.1) / 0.8, 0, 1))
    # 150 deg about a tilted axis: the largest component moves from w to x on the way.
    rot = Rotation.from_rotvec(np.radians(150) * s[:, None] * np.array([0.9, 0.3, 0.1])
                               / np.linalg.norm([0.9, 0.3, 0.1]))
    quat = rot.as_quat()
    pos = np.column_stack([0.5 + 0.05 * s, -0.1 + 0.02 * s, 0.3 - 0.03 * s])
    path = tmp_path / "pose.csv"
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t", "u", "segment", "sewing", "px", "py", "pz", "x", "y", "z",
                    "qx", "qy", "qz", "qw", "theta1", "theta2", "feed", "needle_rate"])
        for k in range(len(t)):
            w.writerow([repr(float(t[k])), 0.0, "move", 0, 0.0, 0.0, 0.0,
                        *map(repr, map(float, pos[k])), *map(repr, map(float, quat[k])),
                        0.0, 0.0, 0.0, 0.0])
    initial = list(pos[0]) + list(quat[0])
    rc, out, err, ctrl = stream_to("qa-dbc-pose", initial,
                                   [str(path), "--space", "pose", "--log", str(tmp_path / "p.log")])
    assert rc == 0, out + err
    assert ctrl.rec.host_control[0]["SPACE"] == 1 and ctrl.rec.e2e_errors == []
    got = np.array([e[2] for e in ctrl.rec.applied])                  # (n, 7)
    tk = np.minimum(np.arange(len(got)) / RATE_HZ, t[-1])
    ref_p = PchipInterpolator(t, pos, axis=0)(tk)
    ref_r = Slerp(t, rot)(tk)
    assert np.max(np.abs(got[:, :3] - ref_p)) <= 0.5e-6 + 1e-9
    ang = (Rotation.from_quat(got[:, 3:]) * ref_r.inv()).magnitude()
    assert np.max(ang) < 1e-6
    drops = {int(np.argmax(np.abs(q))) for q in got[:, 3:]}
    assert {0, 3} <= drops                                            # QDROP changed


@pytest.mark.parametrize("case", ["header", "empty", "nan", "order"])
def test_bad_trajectory_file_one_line_with_line_number(tmp_path, case):
    """A trajectory file written from docs/trajectory.md, broken: exit 2, one line
    `file:line: ...`, nothing sent (the header is line 1, sample k is line k + 2)."""
    write_trajectory(tmp_path / "good.csv")
    lines = (tmp_path / "good.csv").read_text().splitlines()
    if case == "header":
        lines[0] = lines[0].replace(",needle_rate,", ",needle_rpm,")
    elif case == "empty":
        lines = lines[:1]
    elif case == "nan":
        lines[6] = lines[6].replace(lines[6].split(",")[-1], "nan")
    else:
        lines[6], lines[7] = lines[7], lines[6]
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join(lines) + "\n")
    with can.Bus(interface="virtual", channel="qa-badtraj") as spy:
        rc, out, err = run_cli(["stream", str(bad), "--interface", "virtual", "--channel",
                                "qa-badtraj", "--no-progress", "--log", str(tmp_path / "x.log")])
        assert spy.recv(timeout=0.05) is None
    assert rc == 2, out + err
    want = {"header": 1, "empty": 2, "nan": 7, "order": 8}[case]
    assert len(err.strip().splitlines()) == 1
    assert err.startswith(f"sewtwin stream: error: {bad}:{want}: "), err
    assert not (tmp_path / "x.log").exists()


OWN_ARM_URDF = """\
<?xml version="1.0"?>
<robot name="qa_arm">
  <link name="base"><inertial><mass value="5"/><inertia ixx="0.1" iyy="0.1" izz="0.1" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <link name="l1"><inertial><mass value="3"/><inertia ixx="0.05" iyy="0.05" izz="0.05" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <link name="l2"><inertial><mass value="3"/><inertia ixx="0.05" iyy="0.05" izz="0.05" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <link name="l3"><inertial><mass value="2"/><inertia ixx="0.03" iyy="0.03" izz="0.03" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <link name="l4"><inertial><mass value="1"/><inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <link name="l5"><inertial><mass value="1"/><inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <link name="tool0"><inertial><mass value="0.5"/><inertia ixx="0.005" iyy="0.005" izz="0.005" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><origin xyz="0 0 0.35" rpy="0 0 0"/><axis xyz="0 0 1"/><limit lower="-3.0" upper="3.0" velocity="3" effort="200"/></joint>
  <joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/><origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="0 1 0"/><limit lower="-2.0" upper="2.0" velocity="3" effort="200"/></joint>
  <joint name="j3" type="revolute"><parent link="l2"/><child link="l3"/><origin xyz="0 0 0.45" rpy="0 0 0"/><axis xyz="0 1 0"/><limit lower="-2.6" upper="2.6" velocity="3" effort="150"/></joint>
  <joint name="j4" type="revolute"><parent link="l3"/><child link="l4"/><origin xyz="0.42 0 0" rpy="0 0 0"/><axis xyz="1 0 0"/><limit lower="-3.0" upper="3.0" velocity="4" effort="50"/></joint>
  <joint name="j5" type="revolute"><parent link="l4"/><child link="l5"/><origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="0 1 0"/><limit lower="-2.2" upper="2.2" velocity="4" effort="50"/></joint>
  <joint name="j6" type="continuous"><parent link="l5"/><child link="tool0"/><origin xyz="0.08 0 0" rpy="0 1.5707963267948966 0"/><axis xyz="0 0 1"/><limit velocity="5" effort="30"/></joint>
</robot>
"""


def test_cell_with_own_urdf_relative_to_the_cell(tmp_path):
    """arm.urdf as a path relative to the cell file: a 6-axis arm written here (wrist 3
    continuous), its flange link named in arm.flange_link: check passes, plan --joints
    reaches every world pose (pybullet FK is not needed: the check's own)."""
    (tmp_path / "arms").mkdir()
    (tmp_path / "arms" / "myarm.urdf").write_text(OWN_ARM_URDF)
    cell = _drum_cell(tmp_path, "builtin")
    text = (cell.read_text().replace("builtin:sewtwin_arm.urdf", "arms/myarm.urdf")
            .replace("flange_link: flange", "flange_link: tool0")
            .replace("home_rad: [-0.4, 0.7, -0.5, 0.0, 1.4, 2.7]",
                     "home_rad: [0.0, 0.3, 0.9, 0.0, 0.9, 0.0]")
            .replace("[0.70, -0.30, 0.25]", "[0.55, 0.0, 0.0]"))
    mine = tmp_path / "mine.yaml"
    mine.write_text(text)
    rc, out, err = run_cli(["check", str(mine)])
    assert rc == 0, out + err
    assert "arms/myarm.urdf" in out and "OK" in out
    rc, out, err = run_cli(["plan", str(mine), "--joints", "--out", str(tmp_path / "p.csv")])
    assert rc == 0, out + err
    c, _ = _read_csv(tmp_path / "p.csv")
    assert all(f"q{i}" in c for i in range(1, 7)) and "q7" not in c
    # Bad: a flange link the URDF does not have is one line naming the cell's field.
    (tmp_path / "bad.yaml").write_text(text.replace("flange_link: tool0", "flange_link: tool9"))
    rc, out, err = run_cli(["check", str(tmp_path / "bad.yaml")])
    assert rc == 2 and len(err.strip().splitlines()) == 1, out + err
    assert "arm.flange_link" in err and "tool9" in err


def test_calibrate_intrinsics_from_own_board_images(cal_session, tmp_path):
    """`calibrate intrinsics` on 15 rendered images of the documented board (11 x 7 squares of
    20 mm, 15 mm DICT_5X5_100 markers, 10 mm margin): the truth within 3 sigma of what it
    reports, and the camera file it writes (with covariance) drives a refine-mode session
    whose 1-sigma still covers the error."""
    import cv2
    import yaml
    from _qa_render import render
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(1234)
    board = cv2.aruco.CharucoBoard((11, 7), 0.02, 0.015,
                                   cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_5X5_100))
    imgs = tmp_path / "board"
    imgs.mkdir()
    for k in range(15):
        depth = rng.uniform(0.35, 0.55)
        tilt = Rotation.from_euler("xyz", [rng.uniform(-35, 35), rng.uniform(-35, 35),
                                           rng.uniform(-20, 20)], degrees=True)
        u, v = rng.uniform(0.3, 0.7) * CAL_SIZE[0], rng.uniform(0.3, 0.7) * CAL_SIZE[1]
        T = np.eye(4)
        T[:3, :3] = tilt.as_matrix()
        T[:3, 3] = depth * np.linalg.solve(CAL_K, [u, v, 1.0]) - tilt.apply([0.11, 0.07, 0.0])
        cv2.imwrite(str(imgs / f"b{k:02d}.png"),
                    render(CAL_K, CAL_SIZE, [(board, 0.02, np.eye(4), 0.01)], T, s=2, rng=rng))
    cam = tmp_path / "cam.yaml"
    rc, out, err = run_cli(["calibrate", "intrinsics", "--images", str(imgs), "--out", str(cam)])
    assert rc == 0, out + err
    c = yaml.safe_load(cam.read_text())
    K = np.array(c["camera_matrix_px"])
    names = c["covariance"]["params"]
    sig = dict(zip(names, np.sqrt(np.diag(np.array(c["covariance"]["matrix"])))))
    truth = {"fx": 1000.0, "fy": 1000.0, "cx": 641.3, "cy": 478.9}
    est = {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]}
    for k in truth:
        assert abs(est[k] - truth[k]) <= 3 * sig[k], (k, est[k], sig[k])
    for name, value in zip(names[4:], c["dist_coeffs"]):
        assert abs(value) <= 3 * sig[name], (name, value, sig[name])
    assert tuple(c["image_size_px"]) == CAL_SIZE
    # The session with these intrinsics (refine, the default with a covariance).
    root, T_true = cal_session
    res_path = tmp_path / "r.yaml"
    rc, out, err = run_cli(["calibrate", "--images", str(root / "imgs"), "--intrinsics",
                            str(cam), "--out", str(res_path)])
    assert rc == 0, out + err
    res = yaml.safe_load(res_path.read_text())
    assert res["intrinsics_mode"] == "refine"
    x, sig = _error_and_sigma(res, T_true)
    assert np.all(np.abs(x) <= 3.5 * sig), x / sig


def test_marker_sheets_print_at_scale(tmp_path):
    """`calibrate markers`: the PNG carries its DPI and prints the layout at 100 %: markers 0
    and 3 of the 9 x 3 board (20 mm squares) are 6 squares = 120 mm apart, measured by
    OpenCV's own detector."""
    import cv2
    from PIL import Image

    rc, out, err = run_cli(["calibrate", "markers", "--out", str(tmp_path / "sheets")])
    assert rc == 0, out + err
    png = tmp_path / "sheets" / "markers_p1.png"
    dpi = Image.open(png).info["dpi"]
    assert dpi[0] == pytest.approx(300, abs=0.01)
    grey = cv2.imread(str(png), cv2.IMREAD_GRAYSCALE)
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_100))
    corners, ids, _ = det.detectMarkers(grey)
    found = {int(i): c[0] for i, c in zip(ids.ravel(), corners)}
    dist_px = np.linalg.norm(found[0][0] - found[3][0])
    assert dist_px / dpi[0] * 25.4 == pytest.approx(120.0, rel=1e-3)
    assert (tmp_path / "sheets" / "markers.pdf").read_bytes()[:5] == b"%PDF-"


@pytest.mark.parametrize("text, value", [("-pi", -math.pi), ("50/360*pi", 50 / 360 * math.pi),
                                         ("'0'", 0.0), ("2*pi/3 - pi", 2 * math.pi / 3 - math.pi)])
def test_views_angles_are_the_cell_files_expressions(cal_session, tmp_path, text, value):
    """Regression: views.yaml took only `k*pi/d` (README's cell example `50/360*pi` and a
    quoted number were 'expected an angle'); it uses the cell file's angle parser now."""
    import shutil

    import yaml

    from sewtwin.calibration._fields import angle
    from sewtwin.yamlio import load_yaml

    root, _ = cal_session
    imgs = tmp_path / "imgs"
    shutil.copytree(root / "imgs", imgs)
    text_doc = (imgs / "views.yaml").read_text()
    first = repr(yaml.safe_load(text_doc)["views"][0]["theta_rad"][0])     # -pi
    assert text_doc.count(f"- {first}\n") == 1
    (imgs / "views.yaml").write_text(text_doc.replace(f"- {first}\n", f"- {text}\n"))
    d = load_yaml(imgs / "views.yaml", "views")
    assert angle(d, "views[0].theta_rad[0]", d.data["views"][0]["theta_rad"][0]) == \
        pytest.approx(value, abs=1e-15)
    if text == "-pi":                        # the view's true angle: the session solves
        rc, out, err = run_cli(["calibrate", "--images", str(imgs), "--intrinsics",
                                str(root / "camera.yaml")])
        assert rc == 0, out + err


def test_calibrate_with_own_layout_of_single_markers(tmp_path):
    """A marker layout written from docs/calibration.md with single ArUco markers only (another
    dictionary, 30 mm, face up on the plate, 2-bit quiet zone): calibrate --layout solves and
    its covariance covers the error."""
    import cv2
    import yaml
    from _qa_render import look_at, marker_item, pose, render
    from scipy.spatial.transform import Rotation

    from sewtwin.cell import load_cell
    from sewtwin.positioner import forward_kinematics

    dic = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_5X5_50)
    face_up = [1.0, 0.0, 0.0, 0.0]                    # z_marker = -z_pbase
    markers, items = [], []
    for k in range(8):
        a = 2 * np.pi * k / 8
        p = [0.12 * np.cos(a), 0.12 * np.sin(a), 0.005 + 0.002 * (k % 2)]
        markers.append({"id": 5 + k, "dictionary": "DICT_5X5_50", "size_m": 0.03,
                        "pose": {"position_m": [float(v) for v in p], "quaternion_xyzw": face_up}})
        items.append(marker_item(dic, 5 + k, 0.03, pose(p, face_up)))
    (tmp_path / "layout.yaml").write_text(yaml.safe_dump({"name": "ring", "markers": markers},
                                                         sort_keys=False))
    rng = np.random.default_rng(1234)
    cell = load_cell(None)
    truth = cell.T_world_temp @ pose([0.003, 0.002, -0.002], Rotation.from_euler(
        "xyz", [-0.4, 0.6, 1.5], degrees=True).as_quat())
    dh, last = cell.positioner.dh, cell.positioner.T_last_pbase
    centre = (truth @ forward_kinematics(dh, [0.0, 0.0], last))[:3, 3]
    T_wc = look_at(centre + np.array([-0.3, 0.05, 0.5]), centre)
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    views = []
    for k in range(12):
        th = [2 * np.pi * k / 12 - np.pi, 0.35 * np.sin(k)]
        img = render(CAL_K, CAL_SIZE, items,
                     np.linalg.inv(T_wc) @ truth @ forward_kinematics(dh, th, last), s=2, rng=rng)
        cv2.imwrite(str(imgs / f"v{k:02d}.png"), img)
        views.append({"file": f"v{k:02d}.png", "theta_rad": [float(v) for v in th]})
    q = Rotation.from_matrix(T_wc[:3, :3]).as_quat()
    (imgs / "views.yaml").write_text(yaml.safe_dump({
        "camera": {"T_world_cam": {"position_m": [float(v) for v in T_wc[:3, 3]],
                                   "quaternion_xyzw": [float(v) for v in q]}},
        "views": views}, sort_keys=False))
    (tmp_path / "camera.yaml").write_text(CAMERA_OK)
    out = tmp_path / "r.yaml"
    rc, stdout, err = run_cli(["calibrate", "--images", str(imgs), "--intrinsics",
                               str(tmp_path / "camera.yaml"), "--layout",
                               str(tmp_path / "layout.yaml"), "--out", str(out)])
    assert rc == 0, stdout + err
    res = yaml.safe_load(out.read_text())
    x, sig = _error_and_sigma(res, truth)
    assert np.all(np.abs(x) <= 3.5 * sig), x / sig
    assert np.max(np.abs(x[3:])) < 1e-4
