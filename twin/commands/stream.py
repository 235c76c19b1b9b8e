"""``sewtwin stream``: stream a trajectory (or a cell, planned here) to a controller over CAN.

With ``--mock`` a simulated controller runs on python-can's in-process virtual bus (the dbc
stream, or one CiA 402 drive per axis for ``--protocol cia402``), optionally with an injected
fault; afterwards the command prints what the mock received against the resampled plan and
replays the log. Exit codes: 0 streamed to the end, 1 stopped by a fault (reason printed),
2 bad input (unknown interface, unreadable file, limit violation, ...), 130 stopped by the
user (Ctrl-C, SIGTERM or SIGHUP: the same controlled stop), as everywhere.
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import time
from pathlib import Path

from sewtwin.errors import ConfigError, SafetyError

#: CAN FD data-phase bit rate assumed by the bus-load check when --fd has no --data-bitrate.
FD_DATA_BITRATE = 2_000_000

__all__ = ["register", "run"]

_FAULT_NAMES = ("drop", "delay", "duplicate", "reorder", "stale", "heartbeat-loss",
                "following-error", "limit-violation", "estop", "reboot", "drop-command",
                "send-error", "bus-off", "emcy-warning")


def _number(lo=None, hi=None, *, integer=False, lo_open=False, what="a number"):
    """argparse type: a finite number within bounds, else one clear line."""
    def conv(text: str):
        try:
            v = int(text, 10) if integer else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if not integer and not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
        if lo is not None and (v <= lo if lo_open else v < lo):
            raise argparse.ArgumentTypeError(
                f"expected {what} {'>' if lo_open else '>='} {lo:g}, got {text}")
        if hi is not None and v > hi:
            raise argparse.ArgumentTypeError(f"expected {what} <= {hi:g}, got {text}")
        return v
    return conv


def _one_line_error(parser):
    """Argument errors as one line (no usage block), exit 2, as every bad input."""
    def error(message: str):
        parser.exit(2, f"{parser.prog}: error: {message} (see --help)\n")
    return error


EXIT_CODES = ("exit codes: 0 streamed to the end and acknowledged; 1 stopped by a fault (the "
              "reason and the last acknowledged sample are printed); 2 bad input, nothing sent; "
              "130 stopped by the user (Ctrl-C, SIGTERM or SIGHUP: deceleration ramp and stop "
              "frames, the log closed)")


def register(sub) -> None:
    """Add the ``stream`` subcommand to an argparse subparsers object."""
    p = sub.add_parser(
        "stream", help="stream a trajectory to a controller over CAN (or to a mock)",
        description="Resample a trajectory to the controller rate, check every axis (arm, "
                    "positioner, needle) against its limits and the bus load, and stream it "
                    "over any python-can interface (python-can's config files and CAN_* "
                    "variables fill in what is not given). SOURCE is a trajectory file "
                    "(.csv/.json) or a cell (.yaml, planned here); default the built-in hat "
                    "cell. The axes, their node ids or dbc slots and scaling come from the bus "
                    "file (--bus; default the hat's).",
        epilog=EXIT_CODES)
    p.error = _one_line_error(p)
    pos = _number(0, lo_open=True, what="a number")
    p.add_argument("source", nargs="?", type=Path, help="trajectory .csv/.json or cell .yaml")
    p.add_argument("--bus", type=Path,
                   help="bus file naming every axis (default: the built-in hat's "
                        "drivers/hat_bus.yaml)")
    p.add_argument("--interface", "-i", help="python-can interface (socketcan, pcan, virtual, ...)")
    p.add_argument("--channel", "-c", help="interface channel (can0, PCAN_USBBUS1, ...)")
    p.add_argument("--bitrate", "-b", type=_number(10_000, 8_000_000, integer=True,
                                                  what="a bit rate in bit/s"),
                   help="nominal bit rate, bit/s (default: python-can's configured bit rate, "
                        "else the bus file's, else 1000000, for the bus-load check)")
    p.add_argument("--fd", action="store_true",
                   help="CAN FD: open the bus in FD mode; dbc sends one 32-byte frame per "
                        "sample each way (JOINT_CMD_FD/JOINT_FB_FD, bit-rate switch), so "
                        "nine axes fit 1 kHz")
    p.add_argument("--data-bitrate", type=_number(10_000, 16_000_000, integer=True,
                                                 what="a bit rate in bit/s"),
                   help="CAN FD data bit rate, bit/s (bus-load check default with --fd: "
                        "2000000; passed to python-can only when given)")
    p.add_argument("--protocol", choices=("dbc", "cia402"), default=None,
                   help="dbc: sewtwin.dbc stream; cia402: CiA 402 CSP drives "
                        "(default: the bus file's master.protocol)")
    p.add_argument("--space", choices=("joint", "pose"), default=None,
                   help="stream joints (default when present) or needle poses x..qw")
    p.add_argument("--rate", type=_number(250, 1000, what="a rate in Hz"), default=250.0,
                   help="controller rate, Hz (250..1000)")
    p.add_argument("--plan-step", type=_number(1e-3, 1.0, what="a time step in s"),
                   default=0.02, help="a cell SOURCE is planned at this sampling time, s, "
                                      "when finer than its own (default 0.02)")
    p.add_argument("--limits", type=Path, help="arm joint limits YAML (default: the cell's "
                                               "URDF, else built-in defaults)")
    p.add_argument("--max-acceleration", type=pos, default=10.0,
                   help="joint acceleration limit, rad/s^2, where the URDF or bus file give none")
    p.add_argument("--time-scale", type=_number(1.0, 1e6, what="a factor"), default=1.0,
                   help="slow the trajectory down by this factor (>= 1)")
    p.add_argument("--retime", action="store_true",
                   help="slow down locally where a velocity/acceleration limit would be "
                        "exceeded (same path) instead of refusing")
    p.add_argument("--feedback-divider", type=_number(1, 240, integer=True, what="an integer"),
                   default=1, help="controller feedback every N commands (lowers the bus load)")
    p.add_argument("--buffer", type=_number(0, 127, integer=True, what="a sample count"),
                   default=None,
                   help="dbc: controller-side buffer of K samples played on the controller's "
                        "own clock (0: apply on arrival; default: 200 ms worth, at most 127)")
    p.add_argument("--max-misses", type=_number(0, 1000, integer=True, what="a period count"),
                   default=3, help="missed periods in a row tolerated before a controlled "
                                   "stop (default 3)")
    p.add_argument("--velocity-feedback", action="store_true",
                   help="dbc: the controller also reports joint speeds (JOINT_VEL), checked "
                        "against the limits")
    p.add_argument("--max-bus-load", type=_number(0, 1, lo_open=True, what="a fraction"),
                   default=0.70, help="refuse above this fraction of the bus (0..1)")
    p.add_argument("--following-error", type=pos, default=0.05,
                   help="largest |actual - command| before stopping (rad; m in pose space)")
    p.add_argument("--log", type=Path,
                   help="CAN log of every frame (.log candump, .blf, .asc, .csv); without "
                        "--mock it defaults to ./sewtwin-stream-<UTC time>.log")
    p.add_argument("--mock", action="store_true",
                   help="simulated controller on python-can's virtual bus")
    p.add_argument("--mock-clock", choices=("real", "sim"), default="real",
                   help="with --mock: real time (default), or simulated time (deterministic, "
                        "as fast as the CPU allows; for tests and quick checks)")
    p.add_argument("--fault", choices=_FAULT_NAMES, help="with --mock: inject this fault")
    p.add_argument("--fault-at", type=_number(0, integer=True, what="a command index"),
                   help="command index of the fault (default: midway)")
    p.add_argument("--resume", action="store_true",
                   help="with --mock --fault: clear the fault and resume from the last "
                        "acknowledged sample")
    p.add_argument("--shadow", action="store_true",
                   help="digital shadow: while streaming, the feedback drives the arm and "
                        "positioner of the PyBullet twin and the actual needle's deviation "
                        "from the commanded one (in the template frame) is reported")
    p.add_argument("--realtime", action="store_true", help="try SCHED_FIFO (never required)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def _load_source(args):
    """(trajectory, limits or None, note, cell or None) from the SOURCE argument."""
    from sewtwin.trajectory import Trajectory

    src = args.source
    if src is not None and src.suffix.lower() in (".csv", ".json"):
        return Trajectory.read(src), None, f"trajectory {src}", None
    from sewtwin.cell import load_cell

    cell = load_cell(src)
    try:
        from sewtwin.plan import plan_cell
    except ImportError as e:
        raise ConfigError(f"cannot plan a cell here (planner unavailable: {e}); give a "
                          f"trajectory file", file=src) from e
    import dataclasses

    step = min(cell.process.T, args.plan_step)
    # The same plan (curve, feed, schedule), sampled finer: the streamer interpolates between
    # samples, and joint interpolation between 0.1 s samples bends the seam (the hat: 0.28 mm).
    planned = dataclasses.replace(cell, process=dataclasses.replace(cell.process, T=step))
    traj = plan_cell(planned)
    cell = planned
    note = f"cell {cell.path} planned ({len(traj)} samples at {step:g} s)"
    limits = None
    want_joints = args.space in (None, "joint")
    if want_joints:
        try:
            from sewtwin.sim.ik import solve_trajectory
            from sewtwin.sim.scene import resolve_urdf
        except ImportError as e:
            if args.space == "joint":
                raise ConfigError(f"joint streaming needs the twin's IK, which is unavailable "
                                  f"({e}); use --space pose") from e
            args.notes.append(f"sewtwin stream: IK unavailable ({e}); streaming needle poses")
            return traj, None, note, cell
        traj = solve_trajectory(cell, traj)
        note += ", IK solved in the twin"
        from sewtwin.drivers.safety import JointLimits

        limits = JointLimits.from_urdf(resolve_urdf(cell.arm.urdf, cell.path),
                                       acceleration=args.max_acceleration)
    return traj, limits, note, cell


def _stream_limits(args, bus, limits, cell, traj, space):
    """JointLimits for every streamed axis: arm (URDF / --limits), positioner (cell), needle
    (the process's needle rate), each overridden by the bus file's ``limits``."""
    import numpy as np

    from sewtwin.drivers.safety import JointLimits

    if space != "joint":
        return None
    n_arm = bus.n_arm
    if limits is None:
        d = JointLimits.default(n_arm)
        limits = JointLimits(d.lower, d.upper, d.velocity, np.full(n_arm, args.max_acceleration))
        # Printed once the stream is accepted: a refused one is its one error line.
        args.notes.append(f"sewtwin stream: no arm limits given: using defaults (+-2 pi rad, "
                          f"2 rad/s, {args.max_acceleration:g} rad/s^2)")
    if len(limits) != n_arm:
        raise ConfigError(f"the limits give {len(limits)} arm joints, the bus file and the "
                          f"trajectory have {n_arm}", file=args.limits or bus.path, field="joints")
    rows = {}
    for j in range(n_arm):
        rows[f"q{j + 1}"] = [limits.lower[j], limits.upper[j], limits.velocity[j],
                             limits.acceleration[j]]
    pos = cell.positioner if cell is not None else None
    for j in range(bus.n_positioner):
        if pos is not None and j < len(pos.lower):
            acc = getattr(pos, "max_acceleration", None)
            acc = (float(np.broadcast_to(np.asarray(acc, dtype=float), (len(pos.lower),))[j])
                   if acc is not None else args.max_acceleration)
            rows[f"theta{j + 1}"] = [pos.lower[j], pos.upper[j], pos.max_velocity[j], acc]
        else:
            rows[f"theta{j + 1}"] = [-2 * math.pi, 2 * math.pi, 2.0, args.max_acceleration]
    if bus.has_needle:
        n = (cell.process.n if cell is not None else
             float(np.max(traj.needle_rate)) if len(traj.needle_rate) else 0.0)
        # +2 %: the plan's own feed tolerance; the shaft never turns faster than its rate.
        rows["needle"] = [-1e8, 1e8, max(2 * math.pi * n / 60 * 1.02, 1e-3), 2e4]
    keys = ("lower_rad", "upper_rad", "max_velocity_rad_s", "max_acceleration_rad_s2")
    cols, names = [], []
    for a in bus.axes:
        row = list(rows[a.column])
        for k, key in enumerate(keys):
            if key in a.limits:
                row[k] = a.limits[key]
        cols.append(row)
        names.append(a.name)
    arr = np.array(cols, dtype=float)
    try:
        return JointLimits(arr[:, 0], arr[:, 1], arr[:, 2], arr[:, 3], names=tuple(names))
    except ValueError as e:
        raise ConfigError(str(e), file=bus.path, field="nodes.*.limits") from e


def _make_protocol(args, bus, space, n_axes):
    from sewtwin.drivers.protocols import get_protocol

    proto_cls = get_protocol(bus.protocol)
    hb = bus.host_heartbeat_ms / 1000.0
    try:
        if args.velocity_feedback and (bus.protocol != "dbc" or space != "joint"):
            raise ValueError("--velocity-feedback is for the dbc protocol in joint space")
        if bus.protocol == "dbc":
            depth = (args.buffer if args.buffer is not None
                     else min(127, math.ceil(0.2 * args.rate - 1e-9)))
            return proto_cls(n_axes, space, heartbeat_period=hb,
                             velocity_feedback=args.velocity_feedback,
                             axes=list(bus.axes) if space == "joint" else None,
                             buffer_depth=depth, fd=bool(args.fd))
        if args.buffer:
            raise ValueError("--buffer is for the dbc protocol (cia402 keeps CSP: SYNC every "
                             "period, no buffer)")
        return proto_cls(n_axes, space, axes=list(bus.axes), host_node_id=bus.host_node_id,
                         host_heartbeat_period=hb)
    except ValueError as e:
        raise ConfigError(str(e), field="--protocol") from e


def _check_args(args) -> None:
    if args.fault and not args.mock:
        raise ConfigError("--fault needs --mock", field="--fault")
    if args.resume and not args.fault:
        raise ConfigError("--resume needs --mock --fault", field="--resume")
    if args.mock_clock == "sim" and not args.mock:
        raise ConfigError("--mock-clock needs --mock", field="--mock-clock")
    if args.data_bitrate is not None and not args.fd:
        raise ConfigError("--data-bitrate needs --fd", field="--data-bitrate")


def _bus_file(args):
    from sewtwin.drivers.busfile import HAT_BUS, load_bus

    bus = load_bus(args.bus if args.bus is not None else HAT_BUS)
    return bus.with_protocol(args.protocol) if args.protocol else bus


def run(args: argparse.Namespace) -> int:
    """Stream and report. Returns the exit code (0, 1, 2 or 130; see EXIT_CODES)."""
    import numpy as np

    from sewtwin.drivers.streamer import StreamConfig, Streamer

    _check_args(args)
    # Notes for stderr, printed once everything is checked: bad input is one line alone.
    args.notes = []
    bus_cfg = _bus_file(args)
    if args.log is None and not args.mock:
        # Toward a real controller every frame is logged, asked for or not.
        args.log = Path(time.strftime("sewtwin-stream-%Y%m%d-%H%M%S.log", time.gmtime()))
        args.notes.append(f"log           {args.log} (every frame; --log FILE to choose)")
    traj, limits, note, cell = _load_source(args)
    if args.limits is not None:
        from sewtwin.drivers.safety import JointLimits

        limits = JointLimits.from_yaml(args.limits)
    space = args.space or ("joint" if traj.joints is not None else "pose")
    if args.shadow and (cell is None or space != "joint"):
        raise ConfigError("--shadow needs a cell (SOURCE .yaml or the built-in hat) streamed "
                          "in joint space", field="--shadow")
    if space == "joint" and traj.joints is None:
        raise ConfigError("the trajectory has no joint columns q1..qN (run `sewtwin plan "
                          "--joints`) ; or stream needle poses with --space pose",
                          file=args.source, field="q1..qN")
    if space == "joint":
        n_arm, n_pos = traj.joints.shape[1], traj.theta.shape[1]
        if bus_cfg.n_arm != n_arm or bus_cfg.n_positioner != n_pos:
            raise ConfigError(f"the bus file names {bus_cfg.n_arm} arm and "
                              f"{bus_cfg.n_positioner} positioner axes, the trajectory has "
                              f"{n_arm} joints q1..q{n_arm} and {n_pos} positioner joints",
                              file=bus_cfg.path, field="nodes")
    n_axes = len(bus_cfg.axes) if space == "joint" else 6
    limits = _stream_limits(args, bus_cfg, limits, cell, traj, space)
    protocol = _make_protocol(args, bus_cfg, space, n_axes)
    bitrate = (args.bitrate or (None if args.mock else _configured_bitrate(args))
               or bus_cfg.bitrate or 1_000_000)
    # CAN FD: the data phase's rate for the load check; python-can's configuration (or the
    # interface's default) sets the real one when --data-bitrate is not given.
    data_bitrate = args.data_bitrate or (FD_DATA_BITRATE if args.fd else None)
    cfg = StreamConfig(rate_hz=args.rate, bitrate=bitrate,
                       data_bitrate=data_bitrate, max_bus_load=args.max_bus_load,
                       feedback_divider=args.feedback_divider, realtime=args.realtime,
                       following_error=args.following_error, max_misses=args.max_misses,
                       heartbeat_timeout=2.5 * max([a.heartbeat_ms for a in bus_cfg.axes] +
                                                   [bus_cfg.host_heartbeat_ms]) / 1000.0)

    # Plan and check before any bus is opened: a refused plan sends nothing.
    planner = Streamer(_NullBus(), protocol, limits, cfg)
    try:
        plan = planner.prepare(traj, time_scale=args.time_scale, retime=args.retime)
    except SafetyError as e:
        hint = ("" if args.retime or space != "joint" or
                not ("velocity" in e.message or "acceleration" in e.message)
                else " (--retime slows down locally instead)")
        raise SafetyError(e.message + hint) from e
    # On stdout with the plan: stderr stays the one error line of a stream refused later
    # (bring-up, a controller away from the first command).
    for line in args.notes:
        print(line)
    _print_plan(args, note, plan, space, protocol, bus_cfg, cfg)
    return _run_stream(args, plan, protocol, limits, cfg, cell, space, n_axes)


def _print_plan(args, note, plan, space, protocol, bus_cfg, cfg) -> None:
    import numpy as np

    print(f"source        {note}")
    print(f"bus file      {bus_cfg.path}: {', '.join(protocol.axis_names())} ({protocol.name})")
    print(f"plan          {len(plan)} commands at {args.rate:g} Hz ({plan.t[-1] - plan.t[0]:.3f} s "
          f"of trajectory, {len(plan) / args.rate:.3f} s streamed), {space} space, "
          f"{protocol.name}; limits checked for every axis")
    if args.retime:
        i = int(np.argmin(plan.speed))
        print(f"retimed       slowest {100 * plan.speed[i]:.0f} % of planned speed at trajectory "
              f"t = {plan.t[i]:.3f} s; {np.count_nonzero(plan.speed < 0.999)} commands slowed")
    fd = (f", CAN FD data phase {cfg.data_bitrate} bit/s"
          f"{'' if args.data_bitrate else ' (assumed; --data-bitrate)'}" if args.fd else "")
    print(f"bus load      {100 * plan.bus_load:.1f} % worst case at {cfg.bitrate} bit/s{fd} "
          f"(limit {100 * cfg.max_bus_load:.0f} %)")


def _mock_spec(args, plan, protocol, limits, space, n_axes):
    """What the hot loop's child needs to run the mock controller (and the injected fault)."""
    import numpy as np

    from sewtwin.drivers.mock import FaultSpec
    from sewtwin.drivers.safety import JointLimits

    fault = None
    if args.fault:
        fault = FaultSpec(args.fault, args.fault_at if args.fault_at is not None
                          else len(plan) // 2)
    dev_limits = None
    if space == "joint":
        # The mock is a controller: it knows its axes in its own (device) terms.
        dev_limits = JointLimits(np.full(n_axes, -1e9), np.full(n_axes, 1e9),
                                 limits.velocity, limits.acceleration)
    kwargs = dict(n_axes=n_axes, space=space, initial=protocol.to_device(plan.values[0]),
                  limits=dev_limits, rate_hz=args.rate, feedback_divider=args.feedback_divider,
                  fault=None if fault and fault.name in ("send-error", "bus-off") else fault)
    if protocol.name == "cia402":
        kwargs.update(counts_per_rad=protocol.counts, node_ids=protocol.node_ids)
    return {"kind": protocol.name, "kwargs": kwargs, "clock": args.mock_clock}, fault


def _run_stream(args, plan, protocol, limits, cfg, cell, space, n_axes) -> int:
    """Run the hot loop in its own process; progress, shadow and the log stay here."""
    import types

    from sewtwin.drivers.framelog import FrameLog
    from sewtwin.drivers.hotloop import HotLoopSpec, start

    interface, channel = args.interface, args.channel
    mock_spec = fault = None
    if args.mock:
        interface = interface or "virtual"
        if interface != "virtual":
            raise ConfigError("--mock runs on python-can's virtual interface",
                              field="--interface")
        channel = channel or f"sewtwin-mock-{os.getpid()}-{id(args)}"
        mock_spec, fault = _mock_spec(args, plan, protocol, limits, space, n_axes)
    spec = HotLoopSpec(plan, protocol, limits, cfg, interface, channel,
                       args.bitrate if not args.mock else None, True if args.fd else None,
                       args.data_bitrate, resume=args.resume, mock=mock_spec,
                       faulty=fault if fault is not None and fault.name in ("send-error",
                                                                             "bus-off") else None,
                       realtime=args.realtime, feedback=args.shadow)
    if spec.faulty is not None:
        spec.extra["command_ids"] = ({0x200 + i for i in protocol.node_ids}
                                     if protocol.name == "cia402" else set(protocol._cmd_ids))
    log = FrameLog(args.log, channel=str(channel or "can0")) if args.log is not None else None
    shadow = _LiveShadow(cell, protocol.columns()) if args.shadow else None
    ui = _Ui(args, plan, shadow)

    def on_frame(m):
        if log is not None:
            log.rx(m) if m.is_rx else log.tx(m, m.timestamp)
    # python-can's virtual interface lives inside one process: a stream to other users of
    # this process's virtual bus (no --mock) stays in it.
    hot = start(spec, on_frame, ui.item, inline=(interface == "virtual" and not args.mock))
    sigs = [signal.SIGINT, signal.SIGTERM] + ([signal.SIGHUP] if hasattr(signal, "SIGHUP") else [])
    # SIGINT (Ctrl-C), SIGTERM and SIGHUP all ask the hot loop for the same controlled stop.
    old = {sg: signal.signal(sg, lambda signum, frame: hot.request_stop(signum)) for sg in sigs}
    try:
        out = hot.wait()
    finally:
        for sg, handler in old.items():
            signal.signal(sg, handler)
        ui.close()
        if shadow is not None:
            shadow.close()
    log_error = None
    if log is not None:
        try:
            log.close()
        except Exception as e:              # reported below
            log_error = e
    if out["error"] is not None:
        raise out["error"]
    results = out["results"]
    for k, res in enumerate(results):
        if k:
            print(f"resume        from acknowledged sample {results[k - 1].last_acked}")
        _print_result(res, plan, k > 0, cfg, ", ".join(
            x for x in (out.get("memory", ""), out.get("tuning", "")) if x))
    if out["host_loss"]:
        print(f"host loss     {out['host_loss'][0]}"
              + (f" (and {len(out['host_loss']) - 1} more drives alike)"
                 if len(out["host_loss"]) > 1 else ""))
    if log_error is not None:
        print(f"sewtwin stream: error: {log_error.one_line()}", file=sys.stderr)
    if out["mock"] is not None:
        _mock_report(types.SimpleNamespace(**out["mock"]), plan, protocol, results)
    if shadow is not None:
        shadow.report()
    if args.log is not None and log_error is None:
        _replay_report(args.log, log)
    last = results[-1]
    if log_error is not None:
        return 1
    if last.completed:
        return 0
    return 130 if last.fault_kind == "user" else 1


class _Ui:
    """Progress bar, shadow feed and warnings from the hot loop's UI pipe (a reader thread)."""

    def __init__(self, args, plan, shadow) -> None:
        self.bar = None
        self.plan = plan
        self.shadow = shadow
        self.last = 0
        if not args.no_progress:
            from tqdm import tqdm

            self.bar = tqdm(total=len(plan), unit="cmd", file=sys.stderr, leave=False,
                            desc="stream")

    def item(self, item) -> None:
        kind = item[0]
        if kind == "progress" and self.bar is not None:
            _, idx, total, late = item
            if idx >= 0:
                sh = self.shadow
                dev = f" needle dev {1e3 * sh.dp[-1]:.3f} mm" if sh is not None and sh.dp else ""
                self.bar.set_postfix_str(f"sample {idx} late {1e6 * late:.0f} us "
                                         f"load {100 * self.plan.bus_load:.0f}%{dev}",
                                         refresh=False)
                self.bar.update(max(0, idx - self.last))
                self.last = idx
        elif kind == "feedback" and self.shadow is not None:
            _, seq, actual, command, previous = item
            self.shadow.sink(seq, actual, command, previous)
        elif kind == "warning":
            print(f"warning       {item[1]}", file=sys.stderr)
        elif kind == "resume" and self.bar is not None:
            self.bar.reset()
            self.last = 0

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _print_result(res, plan, resumed: bool, cfg, memory: str) -> None:
    import numpy as np

    late = res.lateness * 1e6 if res.lateness.size else np.zeros(1)
    sched = res.realtime + (f", {memory}" if memory else "")
    print(f"{'resumed' if resumed else 'streamed'}      "
          f"{res.next_index - res.first_index}/{len(plan) - res.first_index} plan commands "
          f"(from {res.first_index}); frames sent {res.frames_sent}, received "
          f"{res.frames_received}; hot loop in its own process, {sched}")
    print(f"lateness      p50 {np.percentile(late, 50):.0f} us  p99 {np.percentile(late, 99):.0f} us"
          f"  max {late.max():.0f} us")
    buf = (f"; buffer {res.buffer_depth} samples, lowest level "
           f"{res.buffer_min_level if res.buffer_min_level is not None else '-'}, underruns "
           f"{res.underruns}" if res.buffer_depth else
           "; missed periods skipped (no buffer)")
    print(f"deadline      {res.missed} periods missed, at most {res.max_missed_in_a_row} in a row "
          f"(allowed {cfg.max_misses + res.buffer_depth}){buf}")
    for w in res.warnings:
        print(f"warning       {w}")
    if res.completed:
        print("status        completed; stop sequence sent (the controller holds the last "
              "pose: dbc HOLDING, cia402 drives SWITCHED ON)")
    else:
        ramp = sum(1 for s in res.sent if s[3])
        print(f"STOPPED       {res.reason}")
        print(f"              detected before command {res.fault_seq - res.seq_start} of this run; "
              f"stop ramp {ramp} periods, stop frames {'sent' if res.stop_sent else 'NOT sent'}; "
              f"last acknowledged plan sample {res.last_acked}")


def _configured_bitrate(args) -> int | None:
    """The bit rate python-can's config files / CAN_* variables give, if any."""
    import can

    given = {k: v for k, v in (("interface", args.interface), ("channel", args.channel))
             if v is not None}
    try:
        value = can.util.load_config(config=given).get("bitrate")
    except (can.CanError, ValueError, TypeError):
        return None
    try:
        return int(value) if value else None
    except (TypeError, ValueError):
        return None


def _mock_report(mock, plan, protocol, results) -> None:
    """What the mock applied against what was sent, per run (paired by sequence number)."""
    import numpy as np

    q = protocol.capabilities.quantum
    print(f"mock          received {len(mock.received)} command sets; events: "
          f"{', '.join(mock.events[-4:]) or 'none'}")
    # The mock numbers the sets it applies from 0 at every enable, as the streamer does.
    runs, cur = [], []
    for r in mock.received:
        if r[0] == 0 and cur:
            runs.append(cur)
            cur = []
        cur.append(r)
    if cur:
        runs.append(cur)
    runs = runs[-len(results):]
    errs, track_err, lost = [], [], 0
    for res, rec in zip(results, runs):
        sent = {seq - res.seq_start: (idx, v, hold) for seq, idx, v, hold in res.sent}
        for s, _, _, values in rec:
            if s not in sent:
                continue
            idx, v, hold = sent[s]
            got = protocol.from_device(values)[: len(v)].copy()
            if plan.space == "pose" and np.dot(got[3:], v[3:]) < 0:
                got[3:] *= -1                # q and -q: one orientation
            errs.append(np.abs(got - v))
            if idx >= 0 and not hold:
                track_err.append(np.abs(got - plan.values[idx]))
        if res.completed:
            lost += max(0, len(res.sent) - len(rec))
    if errs:
        err = np.max(errs, axis=0)
        vs_plan = np.max(np.array(track_err) / q) if track_err else float("nan")
        print(f"mock check    max |received - sent| / quantum per axis "
              f"{np.array2string(err / q, precision=2)} (quantum {np.array2string(q, precision=2)}"
              f"); frames lost {lost}")
        # Pose streams send the smallest three quaternion components; the fourth is rebuilt
        # from them, within about twice their quantum.
        tol = 0.5 * q * (1 + 1e-6) + 1e-12
        if plan.space == "pose":
            tol[3:] = 2.0 * q[3:]
        print(f"              every axis within half its quantum: "
              f"{'yes' if np.all(err <= tol) else 'NO'}"
              + (" (quaternion components: within 2 quanta, the rebuilt one)"
                 if plan.space == "pose" else ""))
        print(f"              max |received - resampled plan| over {len(track_err)} plan "
              f"commands: {vs_plan:.2f} quantum")


class _LiveShadow:
    """The digital shadow while streaming: joint feedback drives the cell's PyBullet twin.

    The streamer hands every feedback set (with the command it acknowledges and the one
    before) to a queue; this thread puts the twin's arm and positioner at the actual joints
    (stream columns ``q1..qN``, ``theta1..thetaM``; the needle shaft is not drawn) and
    measures the actual needle against the commanded one in the template frame pbase
    (float64 chains of the twin), where the seam is.
    """

    def __init__(self, cell, columns=None) -> None:
        import queue
        import threading

        self.cell = cell
        cols = list(columns) if columns is not None else None
        self._arm = [i for i, c in enumerate(cols or []) if c.startswith("q")] or None
        self._pos = [i for i, c in enumerate(cols or []) if c.startswith("theta")]
        self.q: "queue.SimpleQueue" = queue.SimpleQueue()
        self.dp: list[float] = []
        self.da: list[float] = []
        self.dp_prev: list[float] = []
        self.da_prev: list[float] = []
        self.error: BaseException | None = None
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sewtwin-shadow", daemon=True)
        self._thread.start()
        self._ready.wait(30.0)
        if self.error is not None:
            raise self.error

    def sink(self, seq, actual, command, previous) -> None:
        if command is not None:
            self.q.put((actual, command, previous if previous is not None else command))

    def _run(self) -> None:
        import numpy as np
        from scipy.spatial.transform import Rotation

        from sewtwin.sim.scene import Scene

        try:
            scene = Scene(self.cell)            # pybullet lives in this thread only
        except BaseException as e:               # reported to the caller
            self.error = e
            self._ready.set()
            return
        self._ready.set()
        try:
            while True:
                item = self.q.get()
                if item is None:
                    break
                act, cmd, prev = (np.asarray(x, dtype=float) for x in item)
                T_act = self._needle(scene, act, move=True)
                for ref, dp, da in ((cmd, self.dp, self.da), (prev, self.dp_prev, self.da_prev)):
                    T = self._needle(scene, ref)
                    dp.append(float(np.linalg.norm(T_act[:3, 3] - T[:3, 3])))
                    da.append(float((Rotation.from_matrix(T_act[:3, :3]).inv() *
                                     Rotation.from_matrix(T[:3, :3])).magnitude()))
        finally:
            scene.close()

    def _needle(self, scene, values, move: bool = False):
        """T_pbase_needle (4, 4) of stream values (the world frame when no positioner)."""
        import numpy as np

        q = values if self._arm is None else values[self._arm]
        T = scene.T_world_needle(q)
        if move:
            scene.set_arm(q)
        if self._pos:
            th = values[self._pos]
            if move:
                scene.set_positioner(th)
            T = np.linalg.inv(scene.T_world_pbase(th)) @ T
        return T

    def close(self) -> None:
        self.q.put(None)
        self._thread.join(60.0)

    def report(self) -> None:
        import numpy as np

        if not self.dp:
            print("shadow        no feedback reached the twin")
            return
        dp, da = np.array(self.dp), np.array(self.da)
        print(f"shadow        live: {len(dp)} feedback sets drove the twin ({self.cell.name}); "
              f"actual needle vs the acknowledged command: position p50 "
              f"{1e3 * np.median(dp):.3f} mm, max {1e3 * dp.max():.3f} mm, orientation max "
              f"{1e3 * da.max():.3f} mrad")
        print(f"              vs the command one period earlier (a drive one tick late): position "
              f"max {1e3 * max(self.dp_prev):.4f} mm, orientation max "
              f"{1e3 * max(self.da_prev):.4f} mrad")


def _replay_report(path, log) -> None:
    import can

    n_t = n_r = 0
    for msg in can.LogReader(str(path)):
        if msg.is_rx:
            n_r += 1
        else:
            n_t += 1
    print(f"log           {path}: {n_t} sent + {n_r} received frames replayed with "
          f"can.LogReader (logged {log.sent} + {log.received})")


class _NullBus:
    """Stands in for a bus while planning: it is never sent to."""

    state = None

    def send(self, msg, timeout=None):  # pragma: no cover - planning never sends
        raise RuntimeError("planning must not send")

    def recv(self, timeout=None):
        return None

    def shutdown(self):
        pass
