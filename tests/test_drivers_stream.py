"""End to end on python-can's virtual bus: what the controller receives is the resampled plan.

Oracles: cantools decodes the logged dbc frames with drivers/sewtwin.dbc; for CiA 402, canopen's
own LocalNode (SDO server, PDO maps read from what the host configured) decodes every RPDO.
"""

import can
import canopen
import cantools
import numpy as np
import pytest

from sewtwin.drivers.bus import open_bus
from sewtwin.drivers.clock import SimClock
from sewtwin.drivers.framelog import FrameLog
from sewtwin.drivers.mock import MockController
from sewtwin.drivers.mock_cia402 import MockCia402Controller
from sewtwin.drivers.protocols import dbc as D
from sewtwin.drivers.protocols.cia402 import Cia402Protocol
from sewtwin.drivers.streamer import StreamConfig, Streamer
from sewtwin.drivers.testing import sine_trajectory, stream_to_mock
from sewtwin.cli import main


def _run(channel, proto, mock_cls, traj, log_path, space="joint", rate=250.0):
    clock = SimClock()
    bus = open_bus("virtual", channel)
    log = FrameLog(log_path)
    st = Streamer(bus, proto, None, StreamConfig(rate_hz=rate), log, clock=clock)
    plan = st.prepare(traj)
    mock = mock_cls(channel, n_axes=6, space=space, initial=plan.values[0], rate_hz=rate,
                    clock=clock)
    res = stream_to_mock(st, plan, mock, bus, log)
    return st, plan, res, mock


def test_dbc_joint_stream_arrives_complete_and_equal_within_quantisation(tmp_path):
    traj = sine_trajectory(1.5, amplitude=0.1)
    st, plan, res, mock = _run("stream-dbc", D.DbcProtocol(6), MockController, traj,
                               tmp_path / "s.log")
    assert res.completed, res.reason
    got = np.array([r[3] for r in mock.received])
    assert len(got) == len(plan)                          # no command set lost
    assert [r[1] for r in mock.received] == [i % 16 for i in range(len(plan))]
    assert np.max(np.abs(got - plan.values)) <= 0.5e-6 + 1e-12
    # The candump log replays with python-can, and cantools decodes the same commands.
    db = cantools.database.load_file(str(D.DBC_PATH))
    frames = list(can.LogReader(str(tmp_path / "s.log")))
    sent = [m for m in frames if not m.is_rx]
    assert len(sent) == st.frames_sent and len(frames) - len(sent) == st.frames_received
    cmds = [db.decode_message(m.arbitration_id, m.data) for m in sent
            if D.JOINT_CMD <= m.arbitration_id < D.JOINT_CMD + 3]
    assert len(cmds) == 3 * len(plan)
    merged = [{**cmds[i], **cmds[i + 1], **cmds[i + 2]} for i in range(0, len(cmds), 3)]
    q = np.array([[m[f"Q{j + 1}"] for j in range(6)] for m in merged])
    assert np.max(np.abs(q - plan.values)) <= 0.5e-6 + 1e-12
    stops = [db.decode_message(m.arbitration_id, m.data) for m in sent if m.arbitration_id == D.STOP]
    assert [s["REASON"] for s in stops] == ["END"]


def test_dbc_pose_stream_for_controllers_with_their_own_ik(tmp_path):
    from scipy.spatial.transform import Rotation

    traj = sine_trajectory(1.0)
    st, plan, res, mock = _run("stream-pose", D.DbcProtocol(6, space="pose"), MockController,
                               traj, tmp_path / "p.blf", space="pose")
    assert res.completed, res.reason
    got = np.array([r[3] for r in mock.received])
    assert len(got) == len(plan)
    assert np.max(np.abs(got[:, :3] - plan.values[:, :3])) <= 0.5e-6 + 1e-12
    ang = (Rotation.from_quat(got[:, 3:]).inv() * Rotation.from_quat(plan.values[:, 3:])).magnitude()
    assert np.max(ang) < 2e-6
    assert sum(1 for _ in can.LogReader(str(tmp_path / "p.blf"))) == st.frames_sent + st.frames_received


def test_cia402_stream_decoded_by_canopen_drives(tmp_path):
    traj = sine_trajectory(1.0, amplitude=0.05)
    proto = Cia402Protocol(6)
    st, plan, res, mock = _run("stream-402", proto, MockCia402Controller, traj, tmp_path / "c.log")
    assert res.completed, res.reason
    got = np.array([r[3] for r in mock.received])
    assert len(got) == len(plan)
    assert np.max(np.abs(got - plan.values)) <= 0.5e-7 + 1e-12
    period_us = round(1e6 / 250)
    for d in mock.drives:
        sdo = d.node.sdo
        assert sdo[0x6060].raw == 8                                  # CSP
        assert sdo[0x60C2][1].raw * 10.0 ** sdo[0x60C2][2].raw == pytest.approx(period_us * 1e-6)
        assert sdo[0x1006].raw == period_us
        assert [sdo[0x1600][i].raw for i in (1, 2)] == [0x60400010, 0x607A0020]
        assert [sdo[0x1A00][i].raw for i in (1, 2)] == [0x60410010, 0x60640020]
        assert d.node.nmt.state == "OPERATIONAL"
        assert d.state == "SWITCHED ON"                              # disable operation at the end
    # The SYNC counter runs 1..240 as configured (0x1019).
    sent = [m for m in can.LogReader(str(tmp_path / "c.log")) if not m.is_rx]
    syncs = [m.data[0] for m in sent if m.arbitration_id == 0x080]
    assert syncs[: len(plan)] == [i % 240 + 1 for i in range(len(plan))]


def test_cia402_rpdo_bytes_decode_with_canopen_pdo_map():
    # A canopen PDO map configured like the drive's RPDO1 decodes our hot-path bytes.
    rng = np.random.default_rng(1234)
    node = canopen.LocalNode(3, canopen.import_od(str(Cia402Protocol(1).eds), 3))
    canopen.Network().add_node(node)                     # no bus: only for subscriptions
    rpdo = node.rpdo[1]
    rpdo.read(from_od=True)
    proto = Cia402Protocol(3)
    q = rng.uniform(-3, 3, 3)
    frame = proto.command_frames(5, q)[2]                            # drive 3
    rpdo.on_message(frame.arbitration_id, frame.data, 0.0)
    assert rpdo[0x6040].raw == 0x000F
    assert rpdo[0x607A].raw == int(np.rint(q[2] * 1e7))


def test_cli_streams_a_trajectory_to_the_mock(tmp_path, capsys):
    path = tmp_path / "t.csv"
    sine_trajectory(1.0, amplitude=0.05).write(path)
    log = tmp_path / "cli.log"
    assert main(["stream", str(path), "--mock", "--mock-clock", "sim", "--no-progress", "--log", str(log)]) == 0
    out = capsys.readouterr().out
    assert "completed" in out and "frames lost 0" in out and "replayed with can.LogReader" in out
    blf = tmp_path / "cli.blf"
    assert main(["stream", str(path), "--mock", "--mock-clock", "sim", "--no-progress", "--fault", "estop",
                 "--log", str(blf)]) == 1
    out = capsys.readouterr().out
    assert "STOPPED       estop" in out
    n = sum(1 for _ in can.LogReader(str(blf)))
    assert f"replayed with can.LogReader" in out and n > 100


def test_cli_fault_names_are_the_mock_faults():
    from sewtwin.drivers.mock import FAULTS
    from sewtwin.commands.stream import _FAULT_NAMES

    assert set(_FAULT_NAMES) == set(FAULTS)


def test_cli_bad_input_exits_2_and_sends_nothing(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)                # the default log of a real-bus stream goes here
    good = tmp_path / "t.csv"
    sine_trajectory(1.0, amplitude=0.05).write(good)
    bad = tmp_path / "bad.csv"
    bad.write_text("t,u\n0,0\n")
    with can.Bus(interface="virtual", channel="cli-bad", receive_own_messages=False) as ear:
        assert main(["stream", str(bad), "--interface", "virtual", "--channel", "cli-bad",
                     "--no-progress"]) == 2
        assert "missing column" in capsys.readouterr().err
        assert main(["stream", str(good), "--interface", "no_such_if", "--channel", "x",
                     "--no-progress"]) == 2
        assert "no_such_if" in capsys.readouterr().err
        assert main(["stream", str(good), "--interface", "socketcan", "--channel",
                     "sewtwin_nosuch0", "--no-progress"]) == 2
        assert "cannot open CAN bus" in capsys.readouterr().err
        slow = tmp_path / "lim.yaml"
        slow.write_text("joints:\n" + "".join(
            f"  - {{name: j{i}, lower_rad: -0.01, upper_rad: 0.01, max_velocity_rad_s: 1, "
            f"max_acceleration_rad_s2: 10}}\n" for i in range(6)))
        assert main(["stream", str(good), "--interface", "virtual", "--channel", "cli-bad",
                     "--limits", str(slow), "--no-progress"]) == 2
        assert "refused before the first frame" in capsys.readouterr().err
        assert ear.recv(timeout=0.05) is None


def test_cli_load_check_uses_python_can_configured_bitrate(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    good = tmp_path / "t.csv"
    sine_trajectory(1.0, amplitude=0.05).write(good)
    monkeypatch.setenv("CAN_BITRATE", "125000")
    with can.Bus(interface="virtual", channel="cli-rate", receive_own_messages=False) as ear:
        assert main(["stream", str(good), "--interface", "virtual", "--channel", "cli-rate",
                     "--no-progress"]) == 2
        err = capsys.readouterr().err
        # nine axes (the hat bus file: arm, positioner, needle) on the buffered dbc stream
        assert "bus load 368.8 %" in err and "125000 bit/s" in err and "--retime" not in err
        assert ear.recv(timeout=0.05) is None


def test_builtin_hat_is_checked_against_the_urdf_limits_and_retimed(tmp_path):
    # The built-in hat, planned and solved by the twin as `sewtwin stream` does it: its
    # transition blends the positioner and the needle's rates, so it streams as planned.
    # The paper's linear transition steps the positioner's speed; the wrist then needs far
    # more than 10 rad/s^2, which is refused, and --retime slows it down instead.
    from sewtwin.cell import load_cell
    from sewtwin.plan import plan_cell
    from sewtwin.sim.ik import solve_trajectory
    from sewtwin.sim.scene import resolve_urdf
    from sewtwin.drivers.safety import JointLimits, limit_violations
    from sewtwin.errors import SafetyError

    cell = load_cell()
    traj = solve_trajectory(cell, plan_cell(cell))
    limits = JointLimits.from_urdf(resolve_urdf(cell.arm.urdf, cell.path))
    paper = tmp_path / "hat_linear.yaml"
    paper.write_text(cell.path.read_text().replace("{blend_rad:", "{linear_rad:"))
    cell_l = load_cell(paper)
    traj_l = solve_trajectory(cell_l, plan_cell(cell_l))
    bus = open_bus("virtual", "stream-hat")
    with bus:
        st = Streamer(bus, D.DbcProtocol(traj.joints.shape[1]), limits, StreamConfig(rate_hz=250))
        plan = st.prepare(traj)
        assert limit_violations(plan.values, plan.period, limits) == []
        with pytest.raises(SafetyError, match="acceleration"):
            st.prepare(traj_l)
        plan = st.prepare(traj_l, retime=True)
        assert limit_violations(plan.values, plan.period, limits) == []
        assert np.allclose(plan.values[0], traj_l.joints[0])
        assert np.allclose(plan.values[-1], traj_l.joints[-1])
        assert st.frames_sent == 0


def test_cli_resume_after_a_fault_completes(tmp_path, capsys):
    path = tmp_path / "t.csv"
    sine_trajectory(1.0, amplitude=0.05).write(path)
    assert main(["stream", str(path), "--mock", "--mock-clock", "sim", "--no-progress", "--fault", "drop",
                 "--resume"]) == 0
    out = capsys.readouterr().out
    assert "STOPPED       e2e" in out and "resume        from acknowledged sample" in out
    assert "completed" in out and "frames lost 0" in out


def test_shadow_compares_the_twin_needle_with_the_commands(capsys):
    # Feedback equal to the previous command (a drive one tick late): zero deviation against
    # that command, and against the acknowledged one the chain's FK step between them.
    from sewtwin.cell import load_cell
    from sewtwin.commands.stream import _LiveShadow
    from sewtwin.sim.run import needle_poses
    from sewtwin.sim.scene import Scene

    cell = load_cell()
    rng = np.random.default_rng(1234)
    home = np.asarray(cell.arm.home, dtype=float)
    q = home + np.cumsum(rng.normal(0, 1e-3, (20, len(home))), axis=0)
    shadow = _LiveShadow(cell)
    for i in range(1, 20):
        shadow.sink(i, q[i - 1], q[i], q[i - 1])
    shadow.sink(20, q[19], None, None)            # an unknown command is ignored
    shadow.close()
    shadow.report()
    out = capsys.readouterr().out
    assert "19 feedback sets drove the twin" in out
    assert "earlier (a drive one tick late): position max 0.0000 mm" in out
    with Scene(cell) as scene:
        T = needle_poses(scene, q)
    dp = np.linalg.norm(T[1:, :3, 3] - T[:-1, :3, 3], axis=1)
    assert f"max {1e3 * dp.max():.3f} mm" in out
    assert np.allclose(shadow.dp, dp)


@pytest.mark.parametrize("sig, suffix", [("SIGINT", ".log"), ("SIGTERM", ".blf"),
                                         ("SIGHUP", ".asc"), ("SIGTERM", ".csv")])
def test_signals_give_a_controlled_stop_and_a_readable_log(sig, suffix, tmp_path):
    # Ctrl-C, SIGTERM and SIGHUP: the same ramp and stop frames, exit 130, and every log
    # format closed and readable. Simulated time: streaming has begun when the signal comes,
    # whatever the machine's load.
    import signal
    import subprocess
    import sys
    import time

    path = tmp_path / "t.csv"
    sine_trajectory(120.0, amplitude=0.1, T=0.5).write(path)
    log = tmp_path / f"int{suffix}"
    proc = subprocess.Popen([sys.executable, "-m", "sewtwin.cli", "stream", str(path), "--mock",
                             "--mock-clock", "sim", "--no-progress", "--log", str(log)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        for line in proc.stdout:             # wait until streaming has begun
            if line.startswith("bus load"):
                break
        time.sleep(1.0)
        proc.send_signal(getattr(signal, sig))
        out, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 130, err
    want = "Ctrl-C" if sig == "SIGINT" else sig
    assert f"STOPPED       user: stop requested ({want})" in out
    db = cantools.database.load_file(str(D.DBC_PATH))
    frames = list(can.LogReader(str(log)))
    sent = [m for m in frames if not m.is_rx] if suffix != ".csv" else frames
    modes = [db.decode_message(m.arbitration_id, m.data, decode_choices=False)["MODE"]
             for m in sent if m.arbitration_id == D.JOINT_CMD]
    first_hold = modes.index(D.MODE_HOLD)
    assert 0 < first_hold and all(m == D.MODE_HOLD for m in modes[first_hold:])
    stops = [db.decode_message(m.arbitration_id, m.data)["REASON"] for m in sent
             if m.arbitration_id == D.STOP]
    assert stops == ["USER"]


def test_dbc_velocity_feedback_decodes_with_cantools(tmp_path):
    traj = sine_trajectory(1.0, amplitude=0.05)
    proto = D.DbcProtocol(6, velocity_feedback=True)
    st, plan, res, mock = _run("stream-vel", proto, MockController, traj, tmp_path / "v.log")
    assert res.completed, res.reason
    # cantools decodes the speed frames as logged.
    db = cantools.database.load_file(str(D.DBC_PATH))
    rx = [m for m in can.LogReader(str(tmp_path / "v.log")) if m.is_rx]
    vel = [db.decode_message(m.arbitration_id, m.data) for m in rx
           if D.JOINT_VEL <= m.arbitration_id < D.JOINT_VEL + 3]
    assert len(vel) >= 3 * len(plan) and all("V1_ACT" in v or "V3_ACT" in v or "V5_ACT" in v
                                             for v in vel)
    # The mock servo follows the previous command: speed after command i = (q[i-1] - q[i-2]) / P
    # (of the quantised commands, so within 2 quanta / P).
    P = plan.period
    sent = {seq: v for seq, _, v, _ in res.sent}
    first = {}
    for s, _, vel_i in res.feedback_log:     # idle feedback after the end repeats the last ack
        first.setdefault(s, vel_i)
    pairs = [(vel_i, (sent[s - 1] - sent[s - 2]) / P) for s, vel_i in first.items() if s >= 2]
    assert len(pairs) == len(plan) - 2
    got = np.array([p[0] for p in pairs])
    want = np.array([p[1] for p in pairs])
    assert np.max(np.abs(got - want)) <= 0.5e-5 + 2e-6 / P
    assert np.max(np.abs(want)) > 0.05


@pytest.mark.parametrize("proto", [D.DbcProtocol(6), Cia402Protocol(6)], ids=["dbc", "cia402"])
def test_no_controller_on_the_bus_is_a_timeout_before_any_command(proto, tmp_path):
    from sewtwin.errors import HardwareTimeoutError

    traj = sine_trajectory(1.0, amplitude=0.05)
    with open_bus("virtual", f"stream-empty-{proto.name}") as bus:
        log = FrameLog(tmp_path / "e.log")
        st = Streamer(bus, proto, None, StreamConfig(rate_hz=250, bringup_timeout=0.3), log)
        plan = st.prepare(traj)
        with pytest.raises(HardwareTimeoutError):
            st.run(plan)
        log.close()
    sent = [m for m in can.LogReader(str(tmp_path / "e.log")) if not m.is_rx]
    # Only set-up traffic went out: no command frame, no SYNC.
    cmd_ids = set(range(D.JOINT_CMD, D.JOINT_CMD + 3)) | {0x200 + i for i in range(1, 7)} | {0x080}
    assert sent and not any(m.arbitration_id in cmd_ids for m in sent)


def test_cli_logs_every_frame_toward_a_real_controller_without_being_asked(
        tmp_path, capsys, monkeypatch):
    """No --mock and no --log: the frames that left are still logged, in the working folder,
    and the log holds exactly what a listener on the bus saw."""
    monkeypatch.chdir(tmp_path)
    good = tmp_path / "t.csv"
    sine_trajectory(1.0, amplitude=0.05).write(good)
    with can.Bus(interface="virtual", channel="cli-deflog", receive_own_messages=False) as ear:
        code = main(["stream", str(good), "--interface", "virtual", "--channel", "cli-deflog",
                     "--no-progress"])
        heard = []
        while (m := ear.recv(timeout=0.05)) is not None:
            heard.append(m)
    assert code == 2  # nobody answers on this bus: a timeout during bring-up
    logs = list(tmp_path.glob("sewtwin-stream-*.log"))
    assert len(logs) == 1
    # The note is on stdout: stderr is the one error line of the refused bring-up.
    cap = capsys.readouterr()
    assert f"log           {logs[0].name}" in cap.out
    assert len(cap.err.strip().splitlines()) == 1
    sent = [m for m in can.LogReader(str(logs[0])) if not m.is_rx]
    assert heard and [(m.arbitration_id, bytes(m.data)) for m in sent] == \
        [(m.arbitration_id, bytes(m.data)) for m in heard]


def test_hat_pose_stream_completes_regression_24_bit_quaternion_overflow(capsys):
    # Issue 8: the dbc pose-stream mock crashed at command 4126 packing a quaternion
    # component > 1 in its feedback; every packed value is range-checked now, and the mock
    # renormalises its pose before reporting it.
    assert main(["stream", "--mock", "--mock-clock", "sim", "--space", "pose",
                 "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "completed" in out and "every axis within half its quantum: yes" in out


def test_packing_refuses_values_that_do_not_fit_instead_of_wrapping():
    with pytest.raises(ValueError, match="24-bit"):
        D.pose_to_raw(np.array([9.0, 0, 0, 0, 0, 0, 1]))       # x beyond +-8.388 m
    with pytest.raises(ValueError, match="48 bits"):
        D.pack_wide(D.JOINT_CMD + 4, 1 << 47, 0, 0)
    raw = D.pose_to_raw(np.array([0.1, 0, 0, 0.6, 0.0, 0.0, 0.9]))   # not unit: normalised
    assert max(abs(r) for r in raw[3:]) * D.POSE_SCALES[3] <= 1.0


@pytest.mark.parametrize("argv, expect", [
    (["--bitrate", "abc"], "--bitrate/-b: expected a bit rate in bit/s, got 'abc'"),
    (["--bitrate", "-500000"], "expected a bit rate in bit/s >= 10000"),
    (["--bitrate", "0"], ">= 10000"),
    (["--feedback-divider", "0"], "--feedback-divider: expected an integer >= 1"),
    (["--time-scale", "0.5"], "--time-scale: expected a factor >= 1"),
    (["--following-error", "-1"], "--following-error: expected a number > 0"),
    (["--following-error", "nan"], "expected a finite number"),
    (["--rate", "5000"], "--rate: expected a rate in Hz <= 1000"),
    (["--max-bus-load", "0"], "--max-bus-load: expected a fraction > 0"),
    (["--fault-at", "-3"], "--fault-at: expected a command index >= 0"),
    (["--data-bitrate", "2000000"], "--data-bitrate needs --fd"),
])
def test_every_option_is_validated_in_one_line_before_anything_is_sent(argv, expect, tmp_path,
                                                                       capsys):
    good = tmp_path / "t.csv"
    sine_trajectory(1.0, amplitude=0.05).write(good)
    with can.Bus(interface="virtual", channel="cli-opt", receive_own_messages=False) as ear:
        try:
            code = main(["stream", str(good), "--interface", "virtual", "--channel", "cli-opt",
                         "--no-progress", "--log", str(tmp_path / "x.log")] + argv)
        except SystemExit as e:
            code = e.code
        assert ear.recv(timeout=0.05) is None
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and expect in err[0], err


def test_help_and_docs_give_the_same_exit_codes(capsys):
    from pathlib import Path

    from sewtwin.commands.stream import EXIT_CODES

    with pytest.raises(SystemExit):
        main(["stream", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "130 stopped by the user" in out and "1 stopped by a fault" in out
    root = Path(__file__).resolve().parent.parent
    docs = " ".join((root / "docs" / "drivers.md").read_text().split())
    readme = " ".join((root / "README.md").read_text().split())
    assert "130" in EXIT_CODES
    assert "Exit 130: stopped by the user" in docs and "130 interrupted" in readme
