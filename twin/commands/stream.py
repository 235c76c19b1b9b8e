"""``sewtwin stream``: stream a trajectory (or a cell, planned here) to a controller over CAN.

With ``--mock`` a simulated controller runs on python-can's in-process virtual bus (the dbc
stream, or one CiA 402 drive per axis for ``--protocol cia402``), optionally with an injected
fault; afterwards the command prints what the mock received against the resampled plan and
replays the log. Exit codes: 0 streamed to the end, 1 stopped by a fault (reason printed),
2 bad input (unknown interface, unreadable file, limit violation, ...), as everywhere.
"""

from __future__ import annotations

import argparse
import signal
import sys
import time
from pathlib import Path

from sewtwin.errors import ConfigError, SafetyError

__all__ = ["register", "run"]

_FAULT_NAMES = ("drop", "delay", "duplicate", "reorder", "stale", "heartbeat-loss",
                "following-error", "limit-violation", "estop", "reboot", "drop-command",
                "send-error", "bus-off")


def register(sub) -> None:
    """Add the ``stream`` subcommand to an argparse subparsers object."""
    p = sub.add_parser(
        "stream", help="stream a trajectory to a controller over CAN (or to a mock)",
        description="Resample a trajectory to the controller rate, check it against the joint "
                    "limits and the bus load, and stream it over any python-can interface "
                    "(python-can's config files and CAN_* variables fill in what is not given). "
                    "SOURCE is a trajectory file (.csv/.json) or a cell (.yaml, planned here); "
                    "default the built-in hat cell.")
    p.add_argument("source", nargs="?", type=Path, help="trajectory .csv/.json or cell .yaml")
    p.add_argument("--interface", "-i", help="python-can interface (socketcan, pcan, virtual, ...)")
    p.add_argument("--channel", "-c", help="interface channel (can0, PCAN_USBBUS1, ...)")
    p.add_argument("--bitrate", "-b", type=int,
                   help="nominal bit rate, bit/s (default: python-can's configured bit rate, "
                        "else 1000000, for the bus-load check)")
    p.add_argument("--fd", action="store_true", help="open the bus in CAN FD mode")
    p.add_argument("--data-bitrate", type=int, help="CAN FD data bit rate, bit/s")
    p.add_argument("--protocol", choices=("dbc", "cia402"), default="dbc",
                   help="dbc: sewtwin.dbc joint/pose stream; cia402: CiA 402 CSP drives")
    p.add_argument("--space", choices=("joint", "pose"), default=None,
                   help="stream joints q1..qN (default when present) or needle poses x..qw")
    p.add_argument("--rate", type=float, default=250.0, help="controller rate, Hz (250..1000)")
    p.add_argument("--limits", type=Path, help="joint limits YAML (default: the cell's URDF, "
                                               "else built-in defaults)")
    p.add_argument("--max-acceleration", type=float, default=10.0,
                   help="joint acceleration limit, rad/s^2, where the URDF or defaults give none")
    p.add_argument("--time-scale", type=float, default=1.0,
                   help="slow the trajectory down by this factor (>= 1)")
    p.add_argument("--retime", action="store_true",
                   help="slow down locally where a velocity/acceleration limit would be "
                        "exceeded (same path) instead of refusing")
    p.add_argument("--feedback-divider", type=int, default=1,
                   help="controller feedback every N commands (lowers the bus load)")
    p.add_argument("--velocity-feedback", action="store_true",
                   help="dbc: the controller also reports joint speeds (JOINT_VEL), checked "
                        "against the limits")
    p.add_argument("--max-bus-load", type=float, default=0.70, help="refuse above this fraction")
    p.add_argument("--following-error", type=float, default=0.05,
                   help="largest |actual - command| before stopping (rad; m in pose space)")
    p.add_argument("--log", type=Path,
                   help="CAN log of every frame (.log candump, .blf, .asc); without --mock it "
                        "defaults to ./sewtwin-stream-<UTC time>.log")
    p.add_argument("--mock", action="store_true",
                   help="simulated controller on python-can's virtual bus")
    p.add_argument("--fault", choices=_FAULT_NAMES, help="with --mock: inject this fault")
    p.add_argument("--fault-at", type=int, help="command index of the fault (default: midway)")
    p.add_argument("--resume", action="store_true",
                   help="with --mock --fault: clear the fault and resume from the last "
                        "acknowledged sample")
    p.add_argument("--shadow", action="store_true",
                   help="digital shadow: while streaming, the joint feedback drives the PyBullet "
                        "twin of the cell and the actual needle's deviation from the commanded "
                        "one is reported")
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
    traj = plan_cell(cell)
    note = f"cell {cell.path} planned ({len(traj)} samples)"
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
            print(f"sewtwin stream: IK unavailable ({e}); streaming needle poses",
                  file=sys.stderr)
            return traj, None, note, cell
        traj = solve_trajectory(cell, traj)
        note += ", IK solved in the twin"
        from sewtwin.drivers.safety import JointLimits

        limits = JointLimits.from_urdf(resolve_urdf(cell.arm.urdf, cell.path),
                                       acceleration=args.max_acceleration)
    return traj, limits, note, cell


def run(args: argparse.Namespace) -> int:
    """Stream and report. Returns the exit code."""
    import numpy as np

    from sewtwin.drivers.bus import open_bus
    from sewtwin.drivers.framelog import FrameLog
    from sewtwin.drivers.mock import FaultSpec, FaultyBus
    from sewtwin.drivers.protocols import get_protocol
    from sewtwin.drivers.safety import JointLimits
    from sewtwin.drivers.streamer import StreamConfig, Streamer

    if args.fault and not args.mock:
        raise ConfigError("--fault needs --mock", field="--fault")
    if args.log is None and not args.mock:
        # Toward a real controller every frame is logged, asked for or not.
        args.log = Path(time.strftime("sewtwin-stream-%Y%m%d-%H%M%S.log", time.gmtime()))
        print(f"log           {args.log} (every frame; --log FILE to choose)", file=sys.stderr)
    if not 250.0 <= args.rate <= 1000.0:
        raise ConfigError(f"expected a controller rate of 250..1000 Hz, got {args.rate:g}",
                          field="--rate")
    traj, limits, note, cell = _load_source(args)
    space = args.space or ("joint" if traj.joints is not None else "pose")
    if args.shadow and (cell is None or space != "joint"):
        raise ConfigError("--shadow needs a cell (SOURCE .yaml or the built-in hat) streamed "
                          "in joint space", field="--shadow")
    if space == "joint" and traj.joints is None:
        raise ConfigError("the trajectory has no joint columns q1..qN (run `sewtwin plan "
                          "--joints`) ; or stream needle poses with --space pose",
                          file=args.source, field="q1..qN")
    n_axes = traj.joints.shape[1] if space == "joint" else 6
    if args.limits is not None:
        limits = JointLimits.from_yaml(args.limits)
    elif limits is None and space == "joint":
        d = JointLimits.default(n_axes)
        limits = JointLimits(d.lower, d.upper, d.velocity, np.full(n_axes, args.max_acceleration))
        print(f"sewtwin stream: no limits given: using defaults (+-2 pi rad, 2 rad/s, "
              f"{args.max_acceleration:g} rad/s^2)", file=sys.stderr)
    if space == "joint" and len(limits) != n_axes:
        raise ConfigError(f"the limits give {len(limits)} joints, the trajectory has {n_axes}",
                          file=args.limits, field="joints")
    proto_cls = get_protocol(args.protocol)
    try:
        if args.velocity_feedback:
            if args.protocol != "dbc" or space != "joint":
                raise ValueError("--velocity-feedback is for the dbc protocol in joint space")
            protocol = proto_cls(n_axes, space, velocity_feedback=True)
        else:
            protocol = proto_cls(n_axes, space)
    except ValueError as e:
        raise ConfigError(str(e), field="--protocol") from e
    bitrate = args.bitrate or (None if args.mock else _configured_bitrate(args)) or 1_000_000
    cfg = StreamConfig(rate_hz=args.rate, bitrate=bitrate,
                       data_bitrate=args.data_bitrate, max_bus_load=args.max_bus_load,
                       feedback_divider=args.feedback_divider, realtime=args.realtime,
                       following_error=args.following_error)

    # Plan and check before any bus is opened: a refused plan sends nothing.
    planner = Streamer(_NullBus(), protocol, limits if space == "joint" else None, cfg)
    try:
        plan = planner.prepare(traj, time_scale=args.time_scale, retime=args.retime)
    except SafetyError as e:
        hint = ("" if args.retime or space != "joint" or
                not ("velocity" in e.message or "acceleration" in e.message)
                else " (--retime slows down locally instead)")
        raise SafetyError(e.message + hint) from e
    print(f"source        {note}")
    print(f"plan          {len(plan)} commands at {args.rate:g} Hz ({plan.t[-1] - plan.t[0]:.3f} s "
          f"of trajectory, {len(plan) / args.rate:.3f} s streamed), {space} space, "
          f"{args.protocol}; limits checked")
    if args.retime:
        i = int(np.argmin(plan.speed))
        print(f"retimed       slowest {100 * plan.speed[i]:.0f} % of planned speed at trajectory "
              f"t = {plan.t[i]:.3f} s; {np.count_nonzero(plan.speed < 0.999)} commands slowed")
    print(f"bus load      {100 * plan.bus_load:.1f} % worst case at {cfg.bitrate} bit/s "
          f"(limit {100 * cfg.max_bus_load:.0f} %)")

    mock = None
    interface, channel = args.interface, args.channel
    if args.mock:
        interface = interface or "virtual"
        if interface != "virtual":
            raise ConfigError("--mock runs on python-can's virtual interface", field="--interface")
        channel = channel or f"sewtwin-mock-{id(args)}"
        fault = None
        if args.fault:
            fault = FaultSpec(args.fault, args.fault_at if args.fault_at is not None
                              else len(plan) // 2)
        mock_kwargs = dict(n_axes=n_axes, space=space, initial=plan.values[0],
                           limits=limits if space == "joint" else None, rate_hz=args.rate,
                           feedback_divider=args.feedback_divider,
                           fault=None if fault and fault.name in ("send-error", "bus-off") else fault)
        if args.protocol == "cia402":
            from sewtwin.drivers.mock_cia402 import MockCia402Controller
            mock = MockCia402Controller(channel, **mock_kwargs)
            mock.start()
        else:
            from sewtwin.drivers.mock import MockController
            mock = MockController(channel, **mock_kwargs)
            mock.start()
    bus = None
    log = None
    shadow = None
    try:
        bus = open_bus(interface, channel, args.bitrate if not args.mock else None,
                       True if args.fd else None, args.data_bitrate)
        if args.mock and args.fault in ("send-error", "bus-off"):
            ids = ({0x200 + i for i in protocol.node_ids} if args.protocol == "cia402" else
                   set(getattr(protocol, "_cmd_ids")))
            bus = FaultyBus(bus, fault, ids)
        if args.log is not None:
            log = FrameLog(args.log, channel=str(channel or "can0"))
        streamer = Streamer(bus, protocol, limits if space == "joint" else None, cfg, log)
        if args.shadow:
            shadow = _LiveShadow(cell)
            streamer.feedback_sink = shadow.sink
        result = _stream(streamer, plan, args, shadow=shadow)
        code = 0 if result.completed else 1
        results = [result]
        if not result.completed and args.resume and mock is not None:
            mock.clear_fault()
            if isinstance(bus, FaultyBus):
                bus = bus._bus
                streamer.bus = bus
            print(f"resume        from acknowledged sample {result.last_acked}")
            r2 = _stream(streamer, plan, args, previous=result, shadow=shadow)
            results.append(r2)
            code = 0 if r2.completed else 1
    finally:
        if shadow is not None:
            shadow.close()
        if log is not None:
            log.close()
        if bus is not None:
            bus.shutdown()
        if mock is not None:
            mock.close()
    if mock is not None:
        _mock_report(mock, plan, protocol, results)
    if shadow is not None:
        shadow.report()
    if args.log is not None:
        _replay_report(args.log, log)
    return code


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


def _stream(streamer, plan, args, previous=None, shadow=None):
    import numpy as np

    bar = None
    if not args.no_progress:
        from tqdm import tqdm

        bar = tqdm(total=len(plan), unit="cmd", file=sys.stderr, leave=False,
                   desc="resume" if previous is not None else "stream")
    last = [0]

    def progress(idx, total, late):
        if bar is not None and idx >= 0:
            dev = f" needle dev {1e3 * shadow.dp[-1]:.3f} mm" if shadow is not None and shadow.dp else ""
            bar.set_postfix_str(f"sample {idx} late {1e6 * late:.0f} us "
                                f"load {100 * plan.bus_load:.0f}%{dev}", refresh=False)
            bar.update(max(0, idx - last[0]))
            last[0] = idx

    def on_sigint(signum, frame):
        streamer.stop_requested = True

    old = signal.signal(signal.SIGINT, on_sigint)
    try:
        t0 = time.perf_counter()
        if previous is None:
            res = streamer.run(plan, progress=progress)
        else:
            res = streamer.resume(plan, previous, progress=progress)
        wall = time.perf_counter() - t0
    finally:
        signal.signal(signal.SIGINT, old)
        streamer.stop_requested = False
        if bar is not None:
            bar.close()
    late = res.lateness * 1e6 if res.lateness.size else np.zeros(1)
    print(f"{'resumed' if previous is not None else 'streamed'}      "
          f"{res.next_index - res.first_index}/{len(plan) - res.first_index} plan commands "
          f"(from {res.first_index}) in {wall:.3f} s; frames sent {res.frames_sent}, "
          f"received {res.frames_received}; {res.realtime}")
    print(f"lateness      p50 {np.percentile(late, 50):.0f} us  p99 {np.percentile(late, 99):.0f} us"
          f"  max {late.max():.0f} us")
    if res.completed:
        print("status        completed; stop sequence sent (controller holds the last pose)")
    else:
        ramp = sum(1 for s in res.sent if s[3])
        print(f"STOPPED       {res.reason}")
        print(f"              detected before command {res.fault_seq - res.seq_start} of this run; "
              f"stop ramp {ramp} periods, stop frames {'sent' if res.stop_sent else 'NOT sent'}; "
              f"last acknowledged plan sample {res.last_acked}")
    return res


def _mock_report(mock, plan, protocol, results) -> None:
    import numpy as np

    q = protocol.capabilities.quantum
    received = [r[3] for r in mock.received]
    print(f"mock          received {len(received)} command sets; events: "
          f"{', '.join(mock.events[-4:]) or 'none'}")
    # The mock's command sets, in order, against what was sent and against the plan itself.
    sent_all = [(idx, v, hold) for res in results for _, idx, v, hold in res.sent]
    n = min(len(sent_all), len(received))
    if n:
        rec = np.asarray(received[:n])[:, : plan.values.shape[1]]
        err = np.max(np.abs(rec - np.asarray([v for _, v, _ in sent_all[:n]])), axis=0)
        track = [(k, idx) for k, (idx, _, hold) in enumerate(sent_all[:n]) if idx >= 0 and not hold]
        vs_plan = (np.max(np.abs(rec[[k for k, _ in track]] - plan.values[[i for _, i in track]]))
                   if track else float("nan"))
        lost = len(sent_all) - len(received)
        print(f"mock check    max |received - sent| per value {np.array2string(err, precision=2)}"
              f" (quantum {q[0]:.0e}); frames lost {max(lost, 0)}")
        print(f"              max |received - resampled plan| over {len(track)} plan commands: "
              f"{vs_plan:.2e}")


class _LiveShadow:
    """The digital shadow while streaming: joint feedback drives the cell's PyBullet twin.

    The streamer hands every feedback set (with the command it acknowledges and the one
    before) to a queue; this thread puts the twin's arm at the actual joints and measures the
    actual needle against the commanded one (float64 chain of the twin).
    """

    def __init__(self, cell) -> None:
        import queue
        import threading

        self.cell = cell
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
                scene.set_arm(act)
                T_act = scene.T_world_needle(act)
                for ref, dp, da in ((cmd, self.dp, self.da), (prev, self.dp_prev, self.da_prev)):
                    T = scene.T_world_needle(ref)
                    dp.append(float(np.linalg.norm(T_act[:3, 3] - T[:3, 3])))
                    da.append(float((Rotation.from_matrix(T_act[:3, :3]).inv() *
                                     Rotation.from_matrix(T[:3, :3])).magnitude()))
        finally:
            scene.close()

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
