"""The real-time streamer: plan, check, send on absolute deadlines, watch, stop, resume.

Order of work, and why:

1. :meth:`Streamer.prepare` builds one value per axis of the protocol (arm joints, positioner
   joints, the needle shaft from :mod:`sewtwin.drivers.needle`; :func:`stream_values`),
   refuses samples outside the position limits and plans longer than ``max_commands`` before
   allocating, resamples to the controller period (PCHIP, no overshoot; the needle shaft
   evaluated exactly), checks every command against every axis's position, velocity and
   acceleration limits and what its frame can carry, and the bus load against
   ``max_bus_load`` -- all before the bus is touched, so a refused plan sends nothing.
2. :meth:`Streamer.run` brings the controller up (protocol set-up), checks that it stands at
   the first command, then works period by period on absolute deadlines
   (``t0 + i * period``, on a :mod:`sewtwin.drivers.clock` clock: real, or simulated in
   tests). Each period it first drains the receive queue and evaluates every watchdog: E2E
   errors, the log writer, feedback acknowledgement lag, heartbeat timeout, following error,
   actual limits, controller fault/e-stop/reboot, send errors, bus-off. Then the deadline
   policy: a period reached more than ``miss_fraction`` late is missed -- skipped
   (unbuffered: its sample is never sent, the next one carries its own time) or absorbed
   (a controller-side buffer of K samples, dbc); more than ``max_misses`` (+ K) in a row is
   a controlled stop. Frames are never sent late back to back; with a buffer the host keeps
   K samples ahead and catches up by at most one extra set every second period.
3. On a fault it sends nothing but the hold/stop sequence: a synchronised deceleration ramp
   within the acceleration limits (when the controller still follows and the bus works;
   buffered, only for a user stop -- a fault stop flushes the controller's buffer) and the
   protocol's stop frames on the next period boundary. :class:`StreamResult` gives the
   reason and the last sample the controller acknowledged; :meth:`Streamer.resume` continues
   from there with a quintic move from the held position into the plan's own state
   (position, velocity, acceleration), so there is no jump.

Every frame sent and received goes to the log (:class:`sewtwin.drivers.framelog.FrameLog`, or
the hot loop's log pipe, :mod:`sewtwin.drivers.hotloop`), a sent one before it leaves.
"""

from __future__ import annotations

import collections
import math
import os
import time
from dataclasses import dataclass, field
from typing import Callable

import can
import numpy as np

from sewtwin.drivers.bus import bus_load
from sewtwin.drivers.clock import Clock, RealClock
from sewtwin.drivers.framelog import FrameLog
from sewtwin.drivers.protocols import (BufferStatus, Feedback, Protocol, ProtocolFault,
                                       ProtocolWarning, Status)
from sewtwin.drivers.safety import (JointLimits, approach, check_limits, resample, resample_poses,
                            stop_ramp)
from sewtwin.drivers.safety import retime as retime_fn
from sewtwin.errors import ConfigError, HardwareInitError, SafetyError

__all__ = ["StreamConfig", "CommandPlan", "StreamResult", "Streamer", "POSE_LIMITS",
           "stream_values"]

#: Limits used to check pose streams: x, y, z (m, m/s, m/s^2) and quaternion components.
POSE_LIMITS = JointLimits(np.r_[[-5.0] * 3, [-1.0001] * 4], np.r_[[5.0] * 3, [1.0001] * 4],
                          np.r_[[1.0] * 3, [6.0] * 4], np.r_[[10.0] * 3, [60.0] * 4],
                          names=("x", "y", "z", "qx", "qy", "qz", "qw"),
                          units=("m",) * 3 + ("",) * 4)

# Faults after which the controller still follows and the bus still works: ramp down.
_RAMP_KINDS = {"e2e", "feedback-timeout", "heartbeat-loss", "following-error",
               "limit-violation", "user", "deadline"}


@dataclass
class StreamConfig:
    """Streaming parameters.

    Attributes
    ----------
    rate_hz : float
        Controller rate (250..1000 Hz).
    bitrate, data_bitrate : int
        Nominal and CAN FD data bit rates (bit/s) for the bus-load check.
    max_bus_load : float
        Refuse a frame set above this fraction of the bus (0.70).
    feedback_divider : int
        The controller sends feedback every this many commands.
    max_ack_lag : int
        Periods the acknowledgement may trail the last command (plus ``feedback_divider - 1``).
    heartbeat_timeout : float, s
        Controller heartbeat timeout (2.5 heartbeat periods: loss is caught within 3; right
        after a missed period of the host's own, within 3.5).
    following_error : float
        Largest |actual - commanded| (rad; m in pose space) before stopping.
    start_tolerance : float
        Largest |actual - first command| to start (rad or m).
    limit_margin : float, rad
        Actual positions beyond the position limits by more than this stop the stream.
    max_stop_periods : int
        Upper bound on the stop ramp length (periods).
    bringup_timeout : float, s
    realtime : bool
        Try SCHED_FIFO for the streaming thread (never required).
    spin_s : float, s
        Spin (instead of sleep) for the last ``spin_s`` before each deadline (default 0:
        sleep; a spin costs CPU, 80 % of one at 1 kHz with 0.8 ms; see
        :mod:`sewtwin.drivers.clock` and ``bench/bench_host_jitter.py``).
    max_misses : int
        Missed periods in a row tolerated before a controlled stop (fault ``deadline``); with a
        controller-side buffer of K samples, ``max_misses + K`` missed in one stall.
    miss_fraction : float
        A period is missed when the loop reaches it later than this fraction of a period.
    max_commands : int
        Refuse a plan of more commands than this before allocating it (5 million: 5.5 h at
        250 Hz, 1.4 h at 1 kHz; about 360 MB for nine axes).
    """

    rate_hz: float = 250.0
    bitrate: int = 1_000_000
    data_bitrate: int | None = None
    max_bus_load: float = 0.70
    feedback_divider: int = 1
    max_ack_lag: int = 2
    heartbeat_timeout: float = 0.125
    following_error: float = 0.05
    start_tolerance: float = 1e-3
    limit_margin: float = 1e-3
    max_stop_periods: int = 100
    bringup_timeout: float = 2.0
    realtime: bool = False
    spin_s: float = 0.0
    max_commands: int = 5_000_000
    max_misses: int = 3
    miss_fraction: float = 0.5

    def __post_init__(self) -> None:
        if not 1.0 <= self.rate_hz <= 2000.0:
            raise ValueError(f"Expected a controller rate of 1..2000 Hz, got {self.rate_hz}")
        if self.feedback_divider < 1:
            raise ValueError(f"Expected feedback_divider >= 1, got {self.feedback_divider}")

    @property
    def period(self) -> float:
        return 1.0 / self.rate_hz


@dataclass
class CommandPlan:
    """Commands at the controller period, checked and ready to stream.

    Attributes
    ----------
    t : (m,) ndarray, s
        Trajectory time of each command (command i leaves at ``i * period``).
    values : (m, k) ndarray
        Joint angles (rad) or poses ``x, y, z, qx, qy, qz, qw``.
    space : {"joint", "pose"}
    period : float, s
    bus_load : float
        Worst-case fraction of the bus.
    speed : (m,) ndarray
        Speed factor against the plan (1; less where retimed).
    """

    t: np.ndarray
    values: np.ndarray
    space: str
    period: float
    bus_load: float
    speed: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.t)


@dataclass
class StreamResult:
    """What happened in one :meth:`Streamer.run` or :meth:`Streamer.resume`.

    Attributes
    ----------
    completed : bool
        Every command was sent and acknowledged and the stream was closed normally.
    reason : str or None
        Fault kind and detail, one line (None when completed).
    fault_kind : str or None
    first_index, next_index : int
        Plan index streamed first, and the first plan index not sent.
    last_acked : int
        Last plan index the controller acknowledged (-1: none).
    fault_seq : int or None
        Stream sequence number (commands sent since the controller was enabled) at which the
        fault was detected: the first command not sent.
    seq_start : int
        Sequence number of the first command of this run.
    lateness : (c,) ndarray, s
        Send time minus deadline of every period.
    frames_sent, frames_received : int
    hold : (k,) ndarray or None
        Last command sent (the hold position after a stop).
    feedback : (k,) ndarray or None
        Last actual values received.
    sent : list of (seq, plan index or -1, values, hold flag)
        Every command sent, in order (plan index -1: approach move; hold flag: stop ramp).
    stop_sent : bool
        The protocol's stop frames went out.
    realtime : str
        Scheduling used (``SCHED_FIFO`` or why not).
    start_feedback : (k,) ndarray or None
        Actual values when the run started (after set-up).
    feedback_log : list of (seq, values, velocities or None)
        Every complete feedback set during the run and the command it acknowledged (for a
        digital shadow).
    warnings : list of str
        Warnings received (EMCY warnings...), in order.
    missed, max_missed_in_a_row : int
        Periods the loop reached later than ``miss_fraction`` of a period (deadline policy),
        and the longest run of them.
    buffer_depth : int
        Controller-side buffer (dbc buffered mode; 0 otherwise).
    buffer_min_level, underruns : int or None, int
        Lowest buffer level the controller reported while streaming, and its underrun count.
    """

    completed: bool = False
    reason: str | None = None
    fault_kind: str | None = None
    first_index: int = 0
    next_index: int = 0
    last_acked: int = -1
    fault_seq: int | None = None
    seq_start: int = 0
    lateness: np.ndarray = field(default_factory=lambda: np.zeros(0))
    frames_sent: int = 0
    frames_received: int = 0
    hold: np.ndarray | None = None
    feedback: np.ndarray | None = None
    sent: list = field(default_factory=list)
    stop_sent: bool = False
    realtime: str = "SCHED_OTHER"
    start_feedback: np.ndarray | None = None
    feedback_log: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    missed: int = 0
    max_missed_in_a_row: int = 0
    buffer_depth: int = 0
    buffer_min_level: int | None = None
    underruns: int = 0


def stream_values(trajectory, protocol: Protocol) -> tuple[np.ndarray, dict]:
    """The values a protocol streams, from a trajectory: (n, k) samples and exact columns.

    Joint space: one column per axis of the protocol (:meth:`Protocol.columns`): arm joints
    ``q1..qN``, positioner joints ``theta1..thetaM``, the needle shaft (``needle``, from
    :func:`sewtwin.drivers.needle.needle_profile`, returned in ``exact`` as a function of
    trajectory time). Pose space: ``x, y, z, qx, qy, qz, qw``.

    Raises
    ------
    ConfigError
        A column the protocol needs is missing from the trajectory.
    """
    caps = protocol.capabilities
    if caps.space != "joint":
        return np.hstack([trajectory.p_world, trajectory.q_world]), {}
    n_arm = trajectory.joints.shape[1] if trajectory.joints is not None else 0
    cols = []
    exact = {}
    for j, name in enumerate(protocol.columns()):
        if name.startswith("q"):
            k = int(name[1:])
            if trajectory.joints is None:
                raise ConfigError("trajectory has no joint columns q1..qN; plan with "
                                  "`sewtwin plan --joints` or stream in pose space",
                                  field="q1..qN")
            if k > n_arm:
                raise ConfigError(f"trajectory has {n_arm} joint columns (q1..q{n_arm}), the "
                                  f"controller expects {name}", field="q1..qN")
            cols.append(trajectory.joints[:, k - 1])
        elif name.startswith("theta"):
            k = int(name[5:])
            if k > trajectory.theta.shape[1]:
                raise ConfigError(f"trajectory has {trajectory.theta.shape[1]} positioner "
                                  f"columns, the bus names {name}", field="theta1..thetaM")
            cols.append(trajectory.theta[:, k - 1])
        else:
            from sewtwin.drivers.needle import needle_profile, stitch_length_of

            axis = protocol.axes[j] if protocol.axes is not None else None
            pen = axis.penetration_rad if axis is not None else 2.0
            try:
                d = stitch_length_of(trajectory)
            except ValueError:
                d = 1.0
            try:
                prof = needle_profile(trajectory.t, trajectory.sewing, trajectory.needle_rate,
                                      trajectory.segment, penetration=pen, d=d)
            except ValueError as e:
                raise ConfigError(f"cannot build the needle shaft angle: {e}",
                                  field="needle_rate") from e
            exact[j] = prof
            cols.append(prof(trajectory.t))
    if protocol.axes is None and n_arm != caps.n_values:
        raise ConfigError(f"trajectory has {n_arm} joint columns (q1..q{n_arm}), the "
                          f"controller expects {caps.n_values}", field="q1..qN")
    return np.column_stack(cols), exact


class _Fault(Exception):
    def __init__(self, kind: str, detail: str) -> None:
        super().__init__(f"{kind}: {detail}")
        self.kind = kind
        self.detail = detail


def _first_per_axis(mask: np.ndarray) -> list[tuple[int, int]]:
    """(sample, axis) of each axis's first True in ``mask`` (m, k), first in time first.

    An axis out of its frame is so for a stretch of samples: one line per axis says more
    than five neighbouring samples of the same axis.
    """
    firsts = [(int(np.argmax(mask[:, j])), j) for j in range(mask.shape[1]) if mask[:, j].any()]
    return sorted(firsts)


class Streamer:
    """Streams a :class:`CommandPlan` through a protocol on an open bus.

    Parameters
    ----------
    bus : can.BusABC
        Open bus (see :func:`sewtwin.drivers.bus.open_bus`).
    protocol : Protocol
        Host side of the protocol (``dbc`` or ``cia402``).
    limits : JointLimits
        Joint limits (joint space), one per axis; ignored in pose space (:data:`POSE_LIMITS`).
    config : StreamConfig
    log : FrameLog, optional
        Where every frame goes.
    clock : Clock, optional
        Real time by default; a :class:`sewtwin.drivers.clock.SimClock` runs the protocol on
        time a test controls.
    """

    def __init__(self, bus: can.BusABC, protocol: Protocol, limits: JointLimits | None = None,
                 config: StreamConfig | None = None, log: FrameLog | None = None,
                 clock: Clock | None = None) -> None:
        self.bus = bus
        self.protocol = protocol
        #: Controller play-out buffer depth, samples (dbc buffered mode; 0: none). Read
        #: once: the hot loop's watchdog and feedback paths use it every period.
        self._depth = int(getattr(protocol, "buffer_depth", 0) or 0)
        self.config = config or StreamConfig()
        self.log = log
        #: Time base (:class:`sewtwin.drivers.clock.RealClock`, or a SimClock in tests).
        self.clock = clock or RealClock(self.config.spin_s)
        caps = protocol.capabilities
        if caps.space == "joint":
            self.limits = limits if limits is not None else JointLimits.default(caps.n_values)
            if len(self.limits) != caps.n_values:
                raise ConfigError(f"joint limits give {len(self.limits)} joints, the "
                                  f"{protocol.name} stream has {caps.n_values} axes")
        else:
            self.limits = POSE_LIMITS
        self._seq = 0
        self._sent_hist: collections.deque = collections.deque(maxlen=512)
        self._frames_sent = 0
        self._frames_received = 0
        #: Frames logged whose ``send`` raised (they never left).
        self.frames_failed = 0
        self.stop_requested = False
        #: Called as ``sink(seq, actual, command, previous_command)`` for every feedback set
        #: while streaming (from the streaming thread: keep it quick, e.g. a queue put).
        self.feedback_sink: Callable | None = None
        #: Optional ``() -> None or a signal name``, asked every period (another process's
        #: stop request, see :mod:`sewtwin.drivers.hotloop`).
        self.stop_source: Callable | None = None
        #: Called with each warning line (EMCY warnings...) as it arrives.
        self.warning_sink: Callable | None = None
        #: Every warning of this streamer's runs, in order.
        self.warnings: list[str] = []
        self._reset_watch()

    # ------------------------------------------------------------------ planning
    def prepare(self, trajectory, time_scale: float = 1.0, ease: bool = True,
                retime: bool = False) -> CommandPlan:
        """Resample and check a :class:`sewtwin.trajectory.Trajectory`; nothing is sent.

        Raises
        ------
        ConfigError
            No joint columns (joint space) or the wrong number of joints.
        SafetyError
            A command violates a limit, or the frame set exceeds the bus-load limit.
        """
        values, exact = stream_values(trajectory, self.protocol)
        return self.prepare_values(trajectory.t, values, time_scale, ease, retime, exact=exact)

    def prepare_values(self, t: np.ndarray, values: np.ndarray, time_scale: float = 1.0,
                       ease: bool = True, retime: bool = False,
                       exact: dict | None = None) -> CommandPlan:
        """Like :meth:`prepare` for raw samples ``t`` (n,) s and ``values`` (n, k).

        ``time_scale`` >= 1 slows the whole trajectory down (speed override 1/time_scale);
        ``ease`` lets a trajectory that starts or ends in motion start and end at rest along
        the same path (see :func:`sewtwin.drivers.safety.resample`); ``retime`` (joint space) slows the
        trajectory down locally where it would exceed a velocity or acceleration limit
        (:func:`sewtwin.drivers.safety.retime`) instead of refusing it. ``exact`` maps a
        value index to a function of trajectory time (s) evaluated at the commands' times
        instead of interpolating (the needle shaft, :mod:`sewtwin.drivers.needle`).
        """
        caps = self.protocol.capabilities
        t = np.asarray(t, dtype=float)
        values = np.asarray(values, dtype=float)
        if values.ndim != 2 or values.shape[1] != caps.n_values:
            raise ConfigError(f"expected {caps.n_values} values per sample, got array "
                              f"of shape {values.shape}")
        if not (np.all(np.isfinite(values)) and np.all(np.isfinite(t))):
            i = int(np.argwhere(~np.isfinite(np.column_stack([t, values])))[0][0])
            raise ConfigError(f"sample {i} is not finite (NaN or inf); nothing sent")
        if len(t) < 2 or np.any(np.diff(t) <= 0):
            raise ConfigError("expected at least 2 samples with strictly increasing time")
        if not (time_scale >= 1.0 and math.isfinite(time_scale)):
            raise ValueError(f"Expected time_scale >= 1, got {time_scale}")
        span = (float(t[-1]) - float(t[0])) * time_scale
        n_cmd = span * self.config.rate_hz
        if not n_cmd <= self.config.max_commands:
            raise ConfigError(f"the trajectory lasts {span:.6g} s: {n_cmd:.3g} commands at "
                              f"{self.config.rate_hz:g} Hz, more than the cap of "
                              f"{self.config.max_commands} (StreamConfig.max_commands); "
                              f"nothing sent", field="t")
        t0_traj = float(t[0])
        # Samples outside the position limits are refused before resampling (PCHIP keeps
        # every command between its two samples, so the samples bound the commands).
        lim = self.limits
        outside = (values < lim.lower - 1e-9) | (values > lim.upper + 1e-9)
        for j, fn in (exact or {}).items():
            outside[:, j] = False
        if outside.any():
            # The first five, first in time, as check_limits lists them (docs/drivers.md).
            bad = [f"{lim.names[j]} sample {i} (t={t[i]:.6g} s): position {values[i, j]:.6g} "
                   f"{lim.units[j]} outside [{lim.lower[j]:.6g}, {lim.upper[j]:.6g}]"
                   for i, j in np.argwhere(outside)[:5]]
            raise SafetyError("refused before the first frame: " + "; ".join(bad))
        t = t[0] + (t - t[0]) * time_scale
        period = self.config.period
        speed = None
        if caps.space == "joint" and retime:
            tt, q, speed = retime_fn(t, values, period, self.limits, ease=ease)
        elif caps.space == "joint":
            tt, q = resample(t, values, period, acceleration=self.limits.acceleration, ease=ease)
        else:
            tt, q = resample_poses(t, values, period, acceleration=self.limits.acceleration,
                                   ease=ease)
        for j, fn in (exact or {}).items():
            q[:, j] = fn(t0_traj + (tt - t0_traj) / time_scale)
        check_limits(q, period, self.limits)
        lo, hi = self.protocol.value_range()
        out = (q < lo) | (q > hi)
        if out.any():
            names = self.protocol.axis_names()
            bad = [f"{names[j]} sample {i} = {q[i, j]:.6g} does not fit the "
                   f"{self.protocol.name} frame ([{lo[j]:.6g}, {hi[j]:.6g}] after sign and "
                   f"zero offset)" for i, j in _first_per_axis(out)[:5]]
            raise SafetyError("refused before the first frame: " + "; ".join(bad))
        load = self.bus_load()
        if load > self.config.max_bus_load:
            raise SafetyError(self._load_refusal(load))
        plan = CommandPlan(tt, q, caps.space, period, load)
        plan.speed = np.ones(len(tt)) if speed is None else speed
        return plan

    def _load_refusal(self, load: float) -> str:
        cfg = self.config
        fd = bool(getattr(self.protocol, "fd", False))
        head = (f"refused: worst-case bus load {100 * load:.1f} % at {cfg.rate_hz:g} Hz "
                f"and {cfg.bitrate} bit/s exceeds {100 * cfg.max_bus_load:.0f} %")
        if fd:
            return (head + f" (CAN FD, data phase {cfg.data_bitrate or cfg.bitrate} bit/s; "
                           f"lower --rate, raise --data-bitrate, or feed back less often)")
        # Classic CAN: 8 bytes a frame, at most 1 Mbit/s (ISO 11898-1).
        n = self.protocol.capabilities.n_values
        fd_ok = hasattr(self.protocol, "fd") and self.protocol.capabilities.space == "joint"
        return (head + f": classic CAN (8-byte frames, at most 1 Mbit/s) cannot carry {n} "
                       f"values at this rate" +
                ("; CAN FD can: --fd (one 32-byte frame per sample each way)" if fd_ok else
                 "") + "; or lower --rate, raise --bitrate, or feed back less often "
                       "(--feedback-divider)")

    @property
    def frames_sent(self) -> int:
        """Frames this streamer has sent since it was made (all runs, set-up included)."""
        return self._frames_sent

    @property
    def frames_received(self) -> int:
        """Frames this streamer has received since it was made."""
        return self._frames_received

    def bus_load(self) -> float:
        """Worst-case bus load of the protocol's frame set at the configured rate (0..1)."""
        frames = self.protocol.frame_set(self.config.rate_hz, self.config.feedback_divider)
        return bus_load(frames, self.config.bitrate, self.config.data_bitrate)

    # ------------------------------------------------------------------ I/O helpers
    def _send(self, msg: can.Message) -> None:
        msg.timestamp = self.clock.wall()
        if self.log is not None:
            self.log.tx(msg, msg.timestamp)           # logged before it leaves
        try:
            self.bus.send(msg)
        except can.CanError:
            self.frames_failed += 1                   # in the log, but it did not leave
            raise
        self._frames_sent += 1
        self.clock.delivered()

    def _drain(self, timeout: float = 0.0, until: Callable[[], bool] | None = None) -> list:
        """Receive for ``timeout`` s (0: what is queued), or until ``until()`` holds."""
        events = []
        clock = self.clock
        end = clock.now() + timeout
        while True:
            if until is not None and until():
                return events
            rem = end - clock.now()
            msg = self.bus.recv(timeout=0.0 if clock.simulated else max(0.0, rem))
            if msg is None:
                if rem <= 0:
                    return events
                if clock.simulated:
                    clock.sleep_until(min(end, clock.now() + clock.step))
                continue
            events += self.received(msg)

    # The link a protocol uses during set-up (see Protocol.bring_up).
    def send(self, msg: can.Message) -> None:
        """Send one frame and log it (for protocols' set-up)."""
        self._send(msg)

    def received(self, msg: can.Message) -> list:
        """Log, count and decode one received frame; return its events."""
        self._frames_received += 1
        if self.clock.simulated:
            msg.timestamp = self.clock.wall()      # one time base in the log
        if self.log is not None:
            self.log.rx(msg)
        events = self.protocol.decode(msg)
        for ev in events:
            self._absorb(ev)
        return events

    def exchange(self, frames, wait_s: float) -> list:
        """Send ``frames`` (logged), then collect events for ``wait_s`` seconds."""
        for f in frames:
            self._send(f)
        return self._drain(wait_s)

    @property
    def feedback_divider(self) -> int:
        return self.config.feedback_divider

    def _wait_until(self, deadline: float) -> None:
        self.clock.sleep_until(deadline)

    # ------------------------------------------------------------------ watchdogs
    def _reset_watch(self) -> None:
        self._last_acked_seq = -1
        self._last_fb: Feedback | None = None
        self._last_hb: dict[int, float] = {}
        self._boot_id = None
        self._pending: list[_Fault] = []
        self._fb_log: list | None = None
        self._res: StreamResult | None = None
        self._feeding = False
        self._fb_wait: Feedback | None = None
        #: When the loop last came back from a missed period (its own stall), host clock.
        self._resumed_at = -math.inf

    def _absorb(self, ev) -> None:
        """Update the watch state from one event (faults are queued, raised by _check)."""
        if isinstance(ev, Feedback):
            self._last_fb = ev
            if self._depth:
                # Buffered: the 4-bit ACK is ambiguous with many sets in flight; the
                # STREAM_STATUS that follows names the applied sample (16-bit PLAYED).
                self._fb_wait = ev
                return
            seq = self._seq_of_ack(ev.ack)
            if seq is not None:
                self._acked(seq, ev)
        elif isinstance(ev, Status):
            if ev.heartbeat:
                self._last_hb[ev.source] = self.clock.now()
            if self._boot_id is not None and ev.boot_id != self._boot_id:
                self._pending.append(_Fault("reboot", f"controller restarted (boot id "
                                                      f"{self._boot_id} -> {ev.boot_id})"))
            self._boot_id = ev.boot_id
            if ev.state == "BOOT":
                self._pending.append(_Fault("reboot", "controller reports BOOT state"))
            elif ev.state in ("FAULT", "ESTOP"):
                axis = f" on axis {ev.axis + 1}" if ev.axis >= 0 else ""
                kind = "estop" if ev.state == "ESTOP" else "controller-fault"
                if ev.fault == "LIMIT":
                    kind = "limit-violation"
                self._pending.append(_Fault(kind, f"controller state {ev.state}, fault "
                                                  f"{ev.fault}{axis}"))
        elif isinstance(ev, ProtocolFault):
            self._pending.append(_Fault(ev.kind, ev.detail))
        elif isinstance(ev, BufferStatus):
            seq = self._seq_of_played(ev.played)
            fb, self._fb_wait = self._fb_wait, None
            if seq is not None and fb is not None:
                self._acked(seq, fb)
            if self._res is not None and self._last_acked_seq >= 0 and self._feeding:
                r = self._res
                r.buffer_min_level = (ev.level if r.buffer_min_level is None
                                      else min(r.buffer_min_level, ev.level))
                r.underruns = ev.underruns
        elif isinstance(ev, ProtocolWarning):
            self.warnings.append(ev.detail)
            if self.warning_sink is not None:
                self.warning_sink(ev.detail)

    def _command_of(self, seq: int):
        for s, _, v in reversed(self._sent_hist):
            if s == seq:
                return v
        return None

    def _acked(self, seq: int, ev: Feedback) -> None:
        self._last_acked_seq = max(self._last_acked_seq, seq)
        if self._fb_log is not None:
            self._fb_log.append((seq, ev.values, ev.velocities))
        if self.feedback_sink is not None and self._fb_log is not None:
            self.feedback_sink(seq, ev.values, self._command_of(seq), self._command_of(seq - 1))

    def _seq_of_played(self, played: int) -> int | None:
        """The stream sequence number a 16-bit PLAYED index names (the latest such, sent)."""
        last = self._seq - 1
        if last < 0:
            return None
        seq = last - ((last - played) % 65536)
        return seq if seq >= 0 else None

    def _seq_of_ack(self, ack: int) -> int | None:
        for seq, _, _ in reversed(self._sent_hist):
            if self.protocol.ack_of(seq) == ack:
                return seq
        return None

    def _check(self, now: float, streaming: bool) -> None:
        cfg = self.config
        if self._pending:
            raise self._pending[0]
        err = getattr(self.log, "error", None) if self.log is not None else None
        if err is not None:
            # Every frame is logged before it is sent, or the stream stops.
            raise _Fault("log-error", f"the CAN log cannot be written ({err.__class__.__name__}: "
                                      f"{err}); stopping: no frame leaves unlogged")
        state = getattr(self.bus, "state", can.BusState.ACTIVE)
        if state == can.BusState.ERROR:
            raise _Fault("bus-off", "the CAN controller reports bus-off (BusState.ERROR)")
        if self._last_hb:
            src, last = min(self._last_hb.items(), key=lambda kv: kv[1])
            # Right after the host's own stall (a missed period) the producer gets one more
            # heartbeat period (timeout / 2.5) to be heard: on a shared host the stall may
            # have held the controller's process too. Bounded: never past timeout + grace.
            grace = cfg.heartbeat_timeout / 2.5
            age = now - last
            if age > cfg.heartbeat_timeout and (age > cfg.heartbeat_timeout + grace or
                                                now - self._resumed_at >= grace):
                who = "controller" if src < 0 else f"drive {src + 1}"
                raise _Fault("heartbeat-loss", f"no {who} heartbeat for "
                                               f"{1e3 * (now - last):.0f} ms "
                                               f"(timeout {1e3 * cfg.heartbeat_timeout:.0f} ms)")
        if not streaming or not self._sent_hist:
            return
        missing = self.protocol.missing_feedback()
        if missing:
            # Give a starved controller thread/process up to one period before calling it lost.
            self._drain(cfg.period, until=lambda: bool(self._pending)
                        or self.protocol.missing_feedback() is None)
            if self._pending:
                raise self._pending[0]
            missing = self.protocol.missing_feedback()
            if missing:
                raise _Fault("feedback-timeout", missing)
        K = self._depth
        allowed = cfg.max_ack_lag + cfg.feedback_divider - 1 + (K + 1 if K else 0)
        lag = (self._seq - 1) - self._last_acked_seq
        if lag > allowed:
            self._drain(cfg.period, until=lambda: bool(self._pending) or
                        (self._seq - 1) - self._last_acked_seq <= allowed)
            if self._pending:
                raise self._pending[0]
            lag = (self._seq - 1) - self._last_acked_seq
            if lag > allowed:
                raise _Fault("feedback-timeout", f"last acknowledged command is {lag} periods "
                                                 f"old (allowed {allowed})")
        fb = self._last_fb
        if fb is None:
            return
        caps = self.protocol.capabilities
        n = caps.n_values if caps.space == "joint" else 3
        act = fb.values[:n]
        if caps.space == "joint":
            over = (act < self.limits.lower - cfg.limit_margin) | (act > self.limits.upper + cfg.limit_margin)
            if over.any():
                j = int(np.flatnonzero(over)[0])
                raise _Fault("limit-violation", f"actual {self.limits.names[j]} = {act[j]:.6g} rad "
                                                f"outside [{self.limits.lower[j]:.6g}, "
                                                f"{self.limits.upper[j]:.6g}]")
        if caps.space == "joint" and fb.velocities is not None:
            fast = np.abs(fb.velocities) > self.limits.velocity * 1.05 + 1e-3
            if fast.any():
                j = int(np.flatnonzero(fast)[0])
                raise _Fault("limit-violation", f"actual {self.limits.names[j]} speed "
                                                f"{fb.velocities[j]:.4g} rad/s exceeds "
                                                f"{self.limits.velocity[j]:.4g}")
        # Following error against the commands around the acknowledged one (a drive may lag
        # its command by a tick or two). Buffered, the acknowledgement is STREAM_STATUS, sent
        # after its feedback set: a drain that ends between the two holds a feedback set
        # ahead of the last PLAYED read (seen on a loaded host: the needle 0.25 rad "off").
        # The set's own 4-bit ACK names its command: the first sent one from the acknowledged
        # one on (two back for a lagging drive) with that counter.
        ref = self._last_acked_seq
        if K and caps.space == "joint":
            for cand in range(max(0, ref - 2), min(ref + 15, self._seq - 1) + 1):
                if cand % 16 == fb.ack % 16:
                    ref = max(ref, cand)
                    break
        near = [v for seq, _, v in self._sent_hist if ref - 2 <= seq <= ref]
        if near:
            errs = [float(np.max(np.abs(act - v[:n]))) for v in near]
            err = min(errs)
            if err > cfg.following_error:
                j = int(np.argmax(np.abs(act - near[int(np.argmin(errs))][:n])))
                raise _Fault("following-error", f"|actual - command| = {err:.4g} on "
                                                f"{self.limits.names[j]} exceeds "
                                                f"{cfg.following_error:g}")

    # ------------------------------------------------------------------ running
    def run(self, plan: CommandPlan, start_index: int = 0,
            progress: Callable[[int, int, float], None] | None = None) -> StreamResult:
        """Bring the controller up and stream ``plan[start_index:]``.

        Parameters
        ----------
        plan : CommandPlan
        start_index : int
            First plan sample (the controller must stand at it within ``start_tolerance``).
        progress : callable, optional
            ``progress(index, total, lateness_s)`` called every few periods.

        Returns
        -------
        StreamResult
            ``completed`` or the fault that stopped it (faults are reported, not raised).

        Raises
        ------
        HardwareInitError, HardwareTimeoutError
            The controller cannot be brought up (nothing streamed).
        SafetyError
            The controller does not stand at the first command (nothing streamed).
        """
        self._bring_up()
        fb = self._last_fb
        first = plan.values[start_index]
        here = fb.values[: len(first)].copy()
        if plan.space == "pose" and np.dot(here[3:], first[3:]) < 0:
            here[3:] *= -1                       # q and -q: the same orientation
        off = np.abs(here - first)
        err = float(np.max(off))
        if err > self.config.start_tolerance:
            # Name the axis and the unit: the user has to move that axis or fix its zero.
            j = int(np.argmax(off))
            names = list(self.protocol.axis_names()) if hasattr(self.protocol, "axis_names") else []
            axis = names[j] if j < len(names) else f"value {j + 1}"
            unit = "rad" if plan.space == "joint" else ("m" if j < 3 else "(quaternion)")
            raise SafetyError(f"controller stands {err:.4g} {unit} away from the first command "
                              f"on {axis} (tolerance {self.config.start_tolerance:g}); "
                              f"nothing streamed")
        items = [(i, plan.values[i]) for i in range(start_index, len(plan))]
        return self._stream(plan, items, progress)

    def resume(self, plan: CommandPlan, previous: StreamResult,
               progress: Callable[[int, int, float], None] | None = None) -> StreamResult:
        """Continue ``plan`` after a stop, from the last acknowledged sample, without a jump.

        The controller is reset and enabled again; a quintic move within the limits takes it
        from where it holds into the plan's position, velocity and acceleration at the last
        acknowledged sample, and the plan continues from there.
        """
        for f in self.protocol.resume_frames():
            self._send(f)
        self._bring_up()
        i0 = max(previous.last_acked, 0)
        q = plan.values
        P = plan.period
        v = (q[min(i0 + 1, len(q) - 1)] - q[max(i0 - 1, 0)]) / (2 * P) if len(q) > 2 else 0 * q[0]
        a = ((q[min(i0 + 1, len(q) - 1)] - 2 * q[i0] + q[max(i0 - 1, 0)]) / P ** 2
             if 0 < i0 < len(q) - 1 else 0 * q[0])
        here = self._last_fb.values[: q.shape[1]].copy()
        if plan.space == "pose" and np.dot(here[3:], q[i0][3:]) < 0:
            here[3:] *= -1                       # the same rotation, on the plan's side
        move = approach(here, q[i0], v, a, P, self.limits)
        if plan.space == "pose":
            move[:, 3:] /= np.linalg.norm(move[:, 3:], axis=1, keepdims=True)
        items = [(-1, row) for row in move] + [(i, q[i]) for i in range(i0, len(q))]
        check_limits(np.vstack([here] + [r for _, r in items]), P, self.limits)
        return self._stream(plan, items, progress)

    def _bring_up(self) -> None:
        self._reset_watch()
        self._sent_hist.clear()
        self._seq = 0
        initial = self.protocol.bring_up(self.bus, self.config.period, self,
                                         self.config.bringup_timeout)
        if initial is not None:
            self._absorb(initial)
        deadline = self.clock.now() + self.config.bringup_timeout
        while self._last_fb is None and self.clock.now() < deadline:
            self._drain(0.01)
        if self._last_fb is None:
            raise HardwareInitError("controller sends no feedback after set-up")
        self._pending.clear()
        # Every expected heartbeat producer is watched from now on, heard yet or not: one that
        # never sends one is a heartbeat loss after the timeout, not a silent success.
        now = self.clock.now()
        for src in getattr(self.protocol, "heartbeat_sources", lambda: [-1])():
            self._last_hb.setdefault(src, now)

    def _stream(self, plan: CommandPlan, items, progress=None) -> StreamResult:
        cfg = self.config
        P = cfg.period
        res = StreamResult(first_index=items[0][0] if items[0][0] >= 0 else
                           next(i for i, _ in items if i >= 0), seq_start=self._seq)
        res.next_index = res.first_index
        if self._last_fb is not None:
            res.start_feedback = self._last_fb.values.copy()
        f0 = self._frames_sent
        r0 = self._frames_received
        w0 = len(self.warnings)
        lateness: list[float] = []
        self._fb_log = res.feedback_log
        self._res = res
        res.realtime = self._enter_realtime()
        t0 = self.clock.now() + P
        c = 0
        last_values = None
        prev_values = None
        K = self._depth
        late_limit = cfg.miss_fraction * P
        pos = 0
        in_a_row = 0
        res.buffer_depth = K
        self._feeding = True
        try:
            try:
                while pos < len(items):
                    deadline = t0 + c * P
                    self._wait_until(deadline)
                    now = self.clock.now()
                    late = now - deadline
                    lateness.append(late)
                    c += 1
                    if late > late_limit:
                        self._resumed_at = now
                    self._drain()
                    if not self.stop_requested and self.stop_source is not None:
                        self.stop_requested = self.stop_source() or False
                    if self.stop_requested:
                        why = (self.stop_requested if isinstance(self.stop_requested, str)
                               else "SIGINT")
                        raise _Fault("user", f"stop requested ({'Ctrl-C' if why == 'SIGINT' else why})")
                    self._check(now, streaming=True)
                    if late > late_limit:
                        # Deadline policy: a missed period is never made up by late frames
                        # back to back. Unbuffered (cia402 SYNC, dbc version 1): it is
                        # skipped, its sample never sent (the next SYNC carries the sample of
                        # its own time). Buffered (dbc): the controller's buffer absorbs it.
                        missed = 1 + int((late - late_limit) // P)
                        res.missed += missed
                        # Unbuffered, consecutive missed periods are consecutive skipped
                        # SYNCs: they add up. Buffered, a late period still sends its set
                        # (the controller plays on from its buffer); what must not exceed
                        # the buffer is one stall (a deficit that builds up over many shows
                        # as the controller's underrun).
                        in_a_row = in_a_row + missed if not K else missed
                        res.max_missed_in_a_row = max(res.max_missed_in_a_row, in_a_row)
                        c += missed - 1
                        # Buffered, the controller's K samples cover K more of them.
                        allowed = cfg.max_misses + K
                        if in_a_row > allowed:
                            raise _Fault("deadline", f"{in_a_row} periods missed in a row "
                                                     f"(allowed {allowed}; the host was "
                                                     f"{1e3 * late:.1f} ms late)")
                        if not K:
                            pos += missed
                            continue
                    else:
                        in_a_row = 0
                    n_send = 1
                    if K:
                        # Keep the controller K samples ahead: one extra set when short (at
                        # most every second period), none when ahead.
                        lead = (self._seq - 1) - self._last_acked_seq
                        if lead < K - 1 and not (c % 2 and self._last_acked_seq >= 0):
                            n_send = 2
                        elif lead > K + 1:
                            n_send = 0
                    keep = self.protocol.keepalive_frames(now)
                    for k in range(n_send):
                        if pos >= len(items):
                            break
                        idx, values = items[pos]
                        pos += 1
                        frames = self.protocol.command_frames(self._seq, values)
                        self._send_all(frames + (keep if k == 0 else []))
                        res.sent.append((self._seq, idx, values, False))
                        self._sent_hist.append((self._seq, idx, values))
                        self._seq += 1
                        prev_values, last_values = last_values, values
                        if idx >= 0:
                            res.next_index = idx + 1
                    if n_send == 0 and keep:
                        self._send_all(keep)
                    if progress is not None and c % 25 == 0:
                        progress(items[max(min(pos, len(items)) - 1, 0)][0], len(plan),
                                 float(lateness[-1]))
                self._feeding = False      # the buffer drains from here: not a low level
                # Wait for the last acknowledgement (wall time: the loop may run late). With
                # feedback every d commands, the last one answered may be up to d - 1 earlier.
                last_fb = self._seq - cfg.feedback_divider
                self._drain((cfg.max_ack_lag + cfg.feedback_divider + 1 + 2 * K) * P,
                            until=lambda: bool(self._pending) or
                            self._last_acked_seq >= last_fb)
                self._check(self.clock.now(), streaming=False)
                if self._last_acked_seq < last_fb:
                    raise _Fault("feedback-timeout", "last command never acknowledged")
                self._wait_slot(t0)
                self._send_stop(res, "end")
                res.completed = True
            except _Fault as fault:
                res.fault_kind = fault.kind
                res.reason = f"{fault.kind}: {fault.detail}"
                res.fault_seq = self._seq
                # Buffered: a fault stop flushes the controller's buffer and it brakes at once
                # (STOP REASON fault); a user stop ramps after the buffered samples.
                ramp = fault.kind in _RAMP_KINDS and (not K or fault.kind == "user")
                if ramp and last_values is not None:
                    c = self._ramp(res, t0, c, last_values, prev_values)
                self._wait_slot(t0)
                self._send_stop(res, "user" if fault.kind == "user" else "fault")
            # Collect what the controller says after the stop (logged), a few periods.
            self._drain(3 * P)
        finally:
            self._leave_realtime()
            self._fb_log = None
            self._res = None
            self._feeding = False
        res.lateness = np.asarray(lateness)
        res.frames_sent = self._frames_sent - f0
        res.frames_received = self._frames_received - r0
        res.hold = None if last_values is None else np.array(last_values, dtype=float)
        if res.sent:
            res.hold = np.array(res.sent[-1][2], dtype=float)
        res.feedback = None if self._last_fb is None else self._last_fb.values.copy()
        res.warnings = self.warnings[w0:]
        acked = [idx for seq, idx, _, hold in res.sent if seq <= self._last_acked_seq and idx >= 0]
        res.last_acked = max(acked) if acked else -1
        return res

    def _wait_slot(self, t0: float) -> None:
        """Wait for the next period boundary: stop frames (a SYNC for cia402) keep the rhythm
        instead of following the last command back to back."""
        P = self.config.period
        now = self.clock.now()
        self._wait_until(t0 + (math.floor((now - t0) / P + 1e-9) + 1) * P)

    def _send_all(self, frames) -> None:
        try:
            for f in frames:
                self._send(f)
        except can.CanError as e:
            if getattr(self.bus, "state", None) == can.BusState.ERROR:
                raise _Fault("bus-off", f"send failed and the CAN controller "
                                        f"reports bus-off ({e})") from e
            raise _Fault("send-error", f"{e.__class__.__name__}: {e}") from e

    def _ramp(self, res: StreamResult, t0: float, c: int, last, prev) -> int:
        P = self.config.period
        v = np.zeros_like(last) if prev is None else (np.asarray(last) - np.asarray(prev)) / P
        ramp = stop_ramp(last, v, P, self.limits.acceleration, self.config.max_stop_periods)
        if self.protocol.capabilities.space == "pose":
            ramp[:, 3:] /= np.linalg.norm(ramp[:, 3:], axis=1, keepdims=True)
        for row in ramp:
            self._wait_until(t0 + c * P)
            c += 1
            self._drain()
            try:
                for f in self.protocol.command_frames(self._seq, row, hold=True):
                    self._send(f)
            except can.CanError:
                break
            res.sent.append((self._seq, -1, row, True))
            self._sent_hist.append((self._seq, -1, row))
            self._seq += 1
        return c

    def _send_stop(self, res: StreamResult, reason: str) -> None:
        try:
            for f in self.protocol.stop_frames(reason):
                self._send(f)
            res.stop_sent = True
        except can.CanError as e:
            res.stop_sent = False
            res.reason = (res.reason or "") + f"; stop frame not sent ({e}): the controller's " \
                                              f"command watchdog must hold"

    def _enter_realtime(self) -> str:
        self._old_sched = None
        if not self.config.realtime:
            return "SCHED_OTHER (not requested)"
        if not hasattr(os, "sched_setscheduler"):
            return "SCHED_OTHER (not supported here)"
        try:
            self._old_sched = (os.sched_getscheduler(0), os.sched_getparam(0))
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
            return "SCHED_FIFO 50"
        except (PermissionError, OSError) as e:
            self._old_sched = None
            return f"SCHED_OTHER (SCHED_FIFO not permitted: {e.strerror or e})"

    def _leave_realtime(self) -> None:
        if self._old_sched is not None:
            try:
                os.sched_setscheduler(0, self._old_sched[0], self._old_sched[1])
            except OSError:
                pass
            self._old_sched = None
