"""A mock controller on python-can's in-process virtual bus, with fault injection.

:class:`MockController` opens its own ``can.Bus(interface="virtual", channel=...)`` and runs in
a thread. It simulates the drives (rate- and acceleration-limited servo dynamics that follow
the previous command: one tick of latency), answers every command set with position feedback,
sends its heartbeat, watches the command stream (E2E counter/CRC, watchdog) and can inject the
faults listed in :data:`FAULTS`. ``protocol="dbc"`` speaks the sewtwin.dbc stream;
``protocol="cia402"`` is a CANopen CiA 402 drive per axis built on canopen's ``LocalNode`` (see
:mod:`sewtwin.drivers.mock_cia402`).

Faults on the wire of the streamer's own bus (send errors, bus-off) are injected by wrapping the
streamer's bus in :class:`FaultyBus`.
"""

from __future__ import annotations

import collections
import struct
import threading
import time
from dataclasses import dataclass

import can
import numpy as np

from sewtwin.drivers.protocols import dbc as D
from sewtwin.drivers.safety import JointLimits

__all__ = ["FAULTS", "FaultSpec", "MockController", "FaultyBus", "Servo"]

#: Fault names understood by the mock (and ``sewtwin stream --mock --fault NAME``).
FAULTS = {
    "drop": "one feedback frame is not sent",
    "delay": "one feedback frame is sent 3 cycles late",
    "duplicate": "one feedback frame is sent twice",
    "reorder": "the frames of one feedback set are sent in reverse order",
    "stale": "feedback repeats the same frames from then on (frozen)",
    "heartbeat-loss": "the controller heartbeat stops",
    "following-error": "one axis is pushed 0.2 rad off its command",
    "limit-violation": "the controller trips a joint limit switch (LIMIT fault)",
    "estop": "the controller's e-stop is pressed",
    "reboot": "the controller restarts (boot-up, new boot id)",
    "drop-command": "one command frame is lost on the way to the controller",
    "send-error": "the host's bus send raises CanOperationError",
    "bus-off": "the host's CAN controller goes bus-off",
    "emcy-warning": "cia402: a drive sends an EMCY warning (error register 0); the stream "
                    "must go on",
}


@dataclass
class FaultSpec:
    """A fault to inject.

    Attributes
    ----------
    name : str
        One of :data:`FAULTS`.
    at : int
        Command set (sequence number since enable) at which it happens.
    axis : int
        Axis affected (0-based) where that matters.
    """

    name: str
    at: int
    axis: int = 0

    def __post_init__(self) -> None:
        if self.name not in FAULTS:
            raise ValueError(f"Unknown fault {self.name!r}; expected one of {', '.join(FAULTS)}")


class Servo:
    """Rate- and acceleration-limited position servo (k axes).

    Parameters
    ----------
    q0 : (k,) ndarray
        Initial position (rad or m).
    vmax, amax : (k,) ndarray
        Speed (per s) and acceleration (per s^2) limits.
    """

    def __init__(self, q0, vmax, amax) -> None:
        self.pos = np.array(q0, dtype=float)
        self.vel = np.zeros_like(self.pos)
        self.vmax = np.asarray(vmax, dtype=float)
        self.amax = np.asarray(amax, dtype=float)

    def step(self, target, dt: float) -> None:
        """Move toward ``target`` for ``dt`` seconds within the limits."""
        v_des = np.clip((np.asarray(target, dtype=float) - self.pos) / dt, -self.vmax, self.vmax)
        dv = np.clip(v_des - self.vel, -self.amax * dt, self.amax * dt)
        self.vel = self.vel + dv
        self.pos = self.pos + self.vel * dt

    def brake(self, dt: float) -> None:
        """Decelerate toward rest within the acceleration limit."""
        dv = np.clip(-self.vel, -self.amax * dt, self.amax * dt)
        self.vel = self.vel + dv
        self.pos = self.pos + self.vel * dt


class FaultyBus:
    """Wraps the streamer's bus: from the ``at``-th command set on, ``send`` fails.

    Parameters
    ----------
    bus : can.BusABC
    fault : FaultSpec
        ``send-error`` (send raises :class:`can.CanOperationError`) or ``bus-off`` (``state``
        becomes ``BusState.ERROR`` and send raises).
    command_ids : set of int
        Identifiers whose first frame starts a new command set (counted from 0).
    """

    def __init__(self, bus, fault: FaultSpec, command_ids) -> None:
        if fault.name not in ("send-error", "bus-off"):
            raise ValueError(f"FaultyBus injects send-error or bus-off, not {fault.name!r}")
        self._bus = bus
        self.fault = fault
        self._first_id = min(command_ids)
        self._sets = 0
        self.tripped = False

    @property
    def state(self):
        if self.tripped and self.fault.name == "bus-off":
            return can.BusState.ERROR
        return getattr(self._bus, "state", can.BusState.ACTIVE)

    def send(self, msg, timeout=None):
        if msg.arbitration_id == self._first_id:
            if self._sets >= self.fault.at:
                self.tripped = True
            self._sets += 1
        if self.tripped:
            raise can.CanOperationError(
                "bus-off: transmit refused" if self.fault.name == "bus-off" else
                "injected send error (transmit buffer full)")
        return self._bus.send(msg, timeout)

    def recv(self, timeout=None):
        return self._bus.recv(timeout)

    def shutdown(self):
        self._bus.shutdown()

    def __getattr__(self, name):
        return getattr(self._bus, name)


class MockController(threading.Thread):
    """Simulated controller speaking the ``dbc`` stream (or ``cia402``) on a virtual bus.

    Parameters
    ----------
    channel : str
        Virtual bus channel (the streamer opens the same one).
    n_axes : int
        Joints (joint space).
    space : {"joint", "pose"}
    initial : (k,) ndarray, optional
        Starting joint angles (rad) or pose (7,). Default zeros / identity pose at origin.
    limits : JointLimits, optional
        Servo speed/acceleration are 1.5 x these (so that a command within limits is followed
        exactly one tick late); default :meth:`JointLimits.default`.
    rate_hz : float
        Expected command rate (tick length for the dynamics; HOST_CONTROL may override).
    heartbeat_period : float, s
    watchdog_periods : int
        Commands may pause this many periods (at least 20 ms: Python threads jitter) while
        tracking before a WATCHDOG fault.
    feedback_divider : int
        Feedback after every this many command sets.
    fault : FaultSpec, optional
    """

    def __init__(self, channel: str, n_axes: int = 6, space: str = "joint",
                 initial=None, limits: JointLimits | None = None, rate_hz: float = 250.0,
                 heartbeat_period: float = 0.05, watchdog_periods: int = 5,
                 feedback_divider: int = 1, fault: FaultSpec | None = None,
                 clock=None, bus=None) -> None:
        super().__init__(name=f"sewtwin-mock-{channel}", daemon=True)
        from sewtwin.drivers.clock import RealClock

        self.clock = clock or RealClock()
        self.channel = channel
        self.n_axes = int(n_axes)
        self.space = space
        k = self.n_axes if space == "joint" else 7
        if initial is None:
            initial = np.zeros(k) if space == "joint" else np.array([0, 0, 0, 0, 0, 0, 1.0])
        limits = limits or (JointLimits.default(k) if space == "joint" else None)
        if limits is not None:
            vmax, amax = 1.5 * limits.velocity, 1.5 * limits.acceleration
        else:
            vmax, amax = np.full(k, 10.0), np.full(k, 100.0)
        self.servo = Servo(initial, vmax, amax)
        self.period = 1.0 / rate_hz
        self.heartbeat_period = heartbeat_period
        self.watchdog_periods = watchdog_periods
        self.feedback_divider = feedback_divider
        self.fault = fault
        self.injected_at: int | None = None
        self.received: list[tuple[int, int, int, np.ndarray]] = []   # (set, counter, mode, values)
        self.stops: list[int] = []
        #: Controller time (s) at which each received set was applied (timing benches).
        self.applied_at: list[float] = []
        #: Sender's timestamp (s, the bus's ``msg.timestamp``) of the frame that completed
        #: each received command set: when it went out on the wire (timing benches).
        self.wire_at: list[float] = []
        self.events: list[str] = []
        self.state = "BOOT"
        self.fault_code = "NONE"
        self.fault_axis = -1
        self.boot_id = 1
        self.estop_latched = False
        self._quit = threading.Event()
        self._ready = threading.Event()
        self._lock = threading.Lock()
        self.bus = bus if bus is not None else can.Bus(interface="virtual", channel=channel,
                                                       receive_own_messages=False)
        self._reset_stream()
        self._status_counter = 0
        self._fb_counter = 0
        self._estop_counter = 0
        self._next_hb = 0.0
        self._last_cmd = None
        self._prev_cmd = None
        self._held: list[tuple[int, list]] = []
        self._stale_frames: list | None = None
        self._offset = np.zeros(k)
        self.velocity_fb = False
        #: Buffered play-out depth from HOST_CONTROL (0: apply on arrival).
        self.depth = 0
        #: CAN FD layout (JOINT_CMD_FD / JOINT_FB_FD), from HOST_CONTROL's FD flag.
        self.fd = False
        self.underruns = 0
        #: Sets played so far at each underrun (one after the last set is the end of a
        #: stream: the tick between the last sample and the host's STOP).
        self.underrun_at: list[int] = []
        self._ss_counter = 0

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> "MockController":
        self.start()
        self._ready.wait(2.0)
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def start(self) -> None:
        """Run in a thread on real time, or on a SimClock's steps (no thread)."""
        if self.clock.simulated:
            self._begin()
            self.clock.add(self.poll)
        else:
            super().start()

    def close(self) -> None:
        """Stop the thread and close its bus (safe to call twice)."""
        self._quit.set()
        if self.clock.simulated:
            self.clock.remove(self.poll)
        elif self.is_alive():
            self.join(2.0)
        self.bus.shutdown()

    def clear_fault(self) -> None:
        """Take the injected fault away (the operator fixed it), so a reset can succeed."""
        with self._lock:
            self.fault = None
            self.estop_latched = False
            self._stale_frames = None
            self._offset[:] = 0

    @property
    def command_ids(self) -> set[int]:
        if self.fd and self.space == "joint":
            return {D.JOINT_CMD_FD}
        n = ((min(self.n_axes, 8) + 1) // 2 + (self.n_axes == D.WIDE_SLOT)
             if self.space == "joint" else 3)
        base = D.JOINT_CMD if self.space == "joint" else D.POSE_CMD
        return {base + i for i in range(n)}

    def _reset_stream(self) -> None:
        self._buf: collections.deque = collections.deque()
        self._playing = False
        self._stop_pending = False
        self._under_row = 0
        self._sets = 0
        self._expect: dict[int, int] = {}
        self._partial: dict[int, tuple] = {}

    # ------------------------------------------------------------------ frames out
    def _send(self, fid: int, data: bytes) -> None:
        fd = len(data) > 8
        try:
            self.bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False,
                                      is_fd=fd, bitrate_switch=fd))
        except can.CanError:
            pass

    def _send_status(self) -> None:
        if self.fault is not None and self.fault.name == "heartbeat-loss" and self.injected_at is not None:
            return
        payload = bytes((D.STATES.index(self.state), D.FAULTS.index(self.fault_code),
                         self.fault_axis & 0xFF, self.boot_id & 0xFF))
        self._send(D.STATUS, D.pack_bytes(D.STATUS, payload, self._status_counter))
        self._status_counter = (self._status_counter + 1) & 0xF

    def _set_state(self, state: str, fault: str = "NONE", axis: int = -1) -> None:
        if (state, fault) != (self.state, self.fault_code):
            self.state, self.fault_code, self.fault_axis = state, fault, axis
            self.events.append(f"{state}:{fault}")
            self._send_status()

    def _feedback_frames(self, ack: int) -> list[tuple[int, bytes]]:
        vals = self.servo.pos + self._offset
        if self.space == "joint":
            raw = [int(v) for v in np.rint(vals / D.JOINT_SCALE)]
            base = D.JOINT_FB
        else:
            # The servo moves the four quaternion components independently: renormalise
            # before packing, as a controller reporting its pose would (a component above 1
            # does not fit the signal).
            vals = vals.copy()
            vals[3:7] /= np.linalg.norm(vals[3:7])
            raw = D.pose_to_raw(vals)
            base = D.POSE_FB
        c = self._fb_counter
        self._fb_counter = (c + 1) & 0xF
        frames = self._pack_set(base, raw, c, ack)
        if self.velocity_fb and self.space == "joint":
            lim = (1 << 23) - 1
            rv = [int(v) for v in np.rint(self.servo.vel / D.VELOCITY_SCALE)]
            rv = [r if k == 8 else max(-lim, min(lim, r)) for k, r in enumerate(rv)]
            frames += self._pack_set(D.JOINT_VEL, rv, c, ack)
        return frames

    def _pack_set(self, base: int, raw: list, c: int, ack: int) -> list[tuple[int, bytes]]:
        raw = list(raw)
        if self.fd and self.space == "joint":
            fid = D.JOINT_FB_FD if base == D.JOINT_FB else D.JOINT_VEL_FD
            return [(fid, D.pack_fd(fid, raw, c, ack))]
        out = []
        for k in range((min(len(raw), 8) + 1) // 2):
            a = raw[2 * k]
            b = raw[2 * k + 1] if 2 * k + 1 < min(len(raw), 8) else 0
            out.append((base + k, D.pack_pair(base + k, a, b, c, ack)))
        if len(raw) == D.WIDE_SLOT:
            out.append((base + 4, D.pack_wide(base + 4, raw[8], c, ack)))
        return out

    def _emit_feedback(self, ack: int, set_index: int) -> None:
        f = self.fault if self.injected_at is not None else None
        if f is not None and f.name == "stale":
            for fid, data in self._stale_frames or []:
                self._send(fid, data)
            return
        frames = self._feedback_frames(ack)
        if f is not None and set_index == self.injected_at:
            if f.name == "drop":
                frames = frames[:1] + frames[2:] if len(frames) > 1 else []
            elif f.name == "duplicate":
                frames = frames[:1] + frames
            elif f.name == "reorder":
                frames = frames[::-1]
            elif f.name == "delay":
                self._held.append((set_index + 3, [frames[0]]))
                frames = frames[1:]
        for due, held in list(self._held):
            if set_index >= due:
                frames = held + frames
                self._held.remove((due, held))
        if f is None or f.name != "stale":
            self._stale_frames = frames
        for fid, data in frames:
            self._send(fid, data)

    # ------------------------------------------------------------------ frames in
    def _counter_ok(self, fid: int, counter: int) -> bool:
        """E2E alive counter of a command frame: the next of the last one seen on this id
        (4 bits); a wrong one faults the controller (COMMAND_E2E)."""
        exp = self._expect.get(fid)
        if exp is not None and counter != exp:
            self.events.append(f"e2e 0x{fid:03X} counter {counter} expected {exp}")
            self._set_state("FAULT", "COMMAND_E2E")
            return False
        self._expect[fid] = (counter + 1) & 0xF
        return True

    def _on_command(self, msg) -> None:
        fid = msg.arbitration_id
        data = bytes(msg.data)
        f = self.fault
        if (f is not None and f.name == "drop-command" and self._sets == f.at
                and fid == min(self.command_ids) and self.injected_at is None):
            self.injected_at = self._sets
            return
        if self.state not in ("READY", "TRACKING"):
            return
        if fid == D.JOINT_CMD_FD:
            raw, counter, mode, ok = D.unpack_fd(fid, data)
            if not ok:
                self._set_state("FAULT", "COMMAND_E2E")
                return
            if not self._counter_ok(fid, counter):
                return
            self.wire_at.append(float(msg.timestamp))
            self._complete(np.asarray(raw[: self.n_axes], dtype=float) * D.JOINT_SCALE,
                           counter, mode)
            return
        if len(data) != 8 or not D.check_crc(fid, data):
            self._set_state("FAULT", "COMMAND_E2E")
            return
        if fid == D.JOINT_CMD + 4 and self.space == "joint":
            a, counter, mode, _ = D.unpack_wide(fid, data)
            b = 0
        else:
            a, b, counter, mode, _ = D.unpack_pair(fid, data)
        if not self._counter_ok(fid, counter):
            return
        self._partial[fid] = (a, b, counter, mode)
        if len(self._partial) < len(self.command_ids):
            return
        parts = [self._partial[i] for i in sorted(self._partial)]
        self._partial = {}
        self.wire_at.append(float(msg.timestamp))
        if len({(p[2], p[3]) for p in parts}) != 1:
            self._set_state("FAULT", "COMMAND_E2E")
            return
        raw = [v for p in parts for v in p[:2]]
        if self.space == "joint":
            values = np.asarray(raw[: self.n_axes], dtype=float) * D.JOINT_SCALE
        else:
            values = D.raw3_to_pose(raw[:6], mode >> 2)
            mode &= 0x3
        self._complete(values, counter, mode)

    def _complete(self, values: np.ndarray, counter: int, mode: int) -> None:
        """A complete command set arrived: buffer it (buffered mode) or apply it."""
        if self.depth:
            # Buffered: keep it for the controller's own clock (played in _play).
            self._buf.append((values, counter, mode))
            self._last_cmd_time = self.clock.now()
            return
        self._tick(values, counter, mode)

    def _play(self, now: float) -> None:
        """Buffered mode: one sample per period on the controller's clock."""
        if self.state not in ("READY", "TRACKING"):
            return
        if not self._playing:
            if len(self._buf) < self.depth:
                return
            self._playing = True
            self._next_tick = now
        if now < self._next_tick:
            return
        # Keep the phase; a tick that came late (this thread was away) plays once, not twice.
        self._next_tick = max(self._next_tick + self.period, now - 0.5 * self.period)
        if self._buf:
            self._under_row = 0
            values, counter, mode = self._buf.popleft()
            self._tick(values, counter, mode)
            self._send_stream_status()
        else:
            self.underruns += 1
            self.underrun_at.append(self._sets)
            self._under_row += 1
            if self._prev_cmd is not None:
                self.servo.step(self._prev_cmd, self.period)   # hold the last target
            if self._stop_pending:
                self._stop_pending = False
                self._set_state("HOLDING")
            elif self._under_row > 3:
                self._set_state("FAULT", "UNDERRUN")

    def _send_stream_status(self) -> None:
        s = self._sets - 1
        payload = struct.pack("<HBB", s & 0xFFFF, min(len(self._buf), 255), self.underruns & 0xFF)
        self._send(D.STREAM_STATUS, D.pack_bytes(D.STREAM_STATUS, payload, self._ss_counter))
        self._ss_counter = (self._ss_counter + 1) & 0xF

    def _tick(self, values: np.ndarray, counter: int, mode: int) -> None:
        s = self._sets
        self._sets += 1
        self.received.append((s, counter, mode, values))
        self.applied_at.append(self.clock.now())
        self._last_cmd_time = self.clock.now()
        if self.state == "READY":
            self._set_state("TRACKING")
        # One tick of latency: follow the previous command.
        target = self._prev_cmd if self._prev_cmd is not None else values
        self.servo.step(target, self.period)
        self._prev_cmd = values
        self._inject(s)
        if self.state in ("TRACKING", "READY") and (s + 1) % self.feedback_divider == 0:
            self._emit_feedback(counter, s)

    def _inject(self, s: int) -> None:
        f = self.fault
        if f is None or self.injected_at is not None or s != f.at:
            return
        if f.name in ("send-error", "bus-off", "drop-command"):
            return
        self.injected_at = s
        self.events.append(f"inject {f.name} at set {s}")
        if f.name == "following-error":
            self._offset[f.axis] = 0.2
        elif f.name == "limit-violation":
            self._set_state("FAULT", "LIMIT", f.axis)
        elif f.name == "estop":
            self.estop_latched = True
            self._send(D.ESTOP, D.pack_bytes(D.ESTOP, bytes((1,)), self._estop_counter))
            self._estop_counter = (self._estop_counter + 1) & 0xF
            self._set_state("ESTOP")
        elif f.name == "reboot":
            self.boot_id = (self.boot_id + 1) & 0xFF
            self._reset_stream()
            self._set_state("BOOT")
            self._set_state("READY")

    def _on_control(self, msg) -> None:
        data = bytes(msg.data)
        if len(data) != 8 or not D.check_crc(msg.arbitration_id, data):
            return
        command, n_axes, space, period_us, flags = struct.unpack("<BBBHB", data[:6])
        if period_us:
            self.period = period_us * 1e-6
        self.velocity_fb = bool(flags & 1)
        depth = flags >> 1
        if depth != self.depth and self.state != "TRACKING":
            self.depth = depth
        fd = bool(data[6] & 0x10) and self.space == "joint"
        if fd != self.fd and self.state != "TRACKING":
            self.fd = fd
            self._partial = {}
            self._expect = {}
        if command == 1 and self.state in ("READY", "HOLDING"):
            self._reset_stream()
            self._prev_cmd = None
            self._set_state("READY")
        elif command == 3 and self.state in ("FAULT", "HOLDING", "ESTOP") and not self.estop_latched:
            self._reset_stream()
            self._prev_cmd = None
            self._set_state("READY")
        self._last_cmd_time = self.clock.now()

    def _on_stop(self, msg) -> None:
        if not D.check_crc(msg.arbitration_id, bytes(msg.data)):
            return
        self.stops.append(self._sets)
        if self.state in ("READY", "TRACKING"):
            reason = msg.data[0]
            if self.depth and self._playing and reason != 1 and self._buf:
                self._stop_pending = True       # end / user: play the buffered ramp out
                return
            self._buf.clear()                   # fault: flush and brake now
            self._set_state("HOLDING")

    # ------------------------------------------------------------------ thread
    def _begin(self) -> None:
        self._last_cmd_time = self.clock.now()
        self._last_poll = self._last_cmd_time
        self._send_status()        # BOOT
        self._set_state("READY")
        self._ready.set()

    def _on_frame(self, msg) -> None:
        if msg is None or msg.is_error_frame:
            return
        fid = msg.arbitration_id
        if fid in self.command_ids:
            self._on_command(msg)
        elif fid == D.HOST_CONTROL:
            self._on_control(msg)
        elif fid == D.STOP:
            self._on_stop(msg)

    def _timers(self, now: float) -> None:
        if self.depth:
            self._play(now)
        if self.state != "TRACKING":
            self.servo.brake(now - self._last_poll)
        elif (not self.depth and
              now - self._last_cmd_time > max(self.watchdog_periods * self.period, 0.02)):
            self._set_state("FAULT", "WATCHDOG")
        if now >= self._next_hb:
            self._next_hb = now + self.heartbeat_period
            self._send_status()
            if self.state != "TRACKING":
                self._emit_idle_feedback()
        self._last_poll = now

    def poll(self, now: float) -> None:
        """Handle every frame queued so far, then the timers (SimClock steps)."""
        with self._lock:
            while (msg := self.bus.recv(timeout=0)) is not None:
                self._on_frame(msg)
            self._timers(now)

    def run(self) -> None:
        self._begin()
        while not self._quit.is_set():
            # Wake for the next play-out tick on time (buffered mode), else within 1 ms.
            wait = 0.001
            if self.depth and self._playing:
                wait = min(wait, max(0.0, self._next_tick - self.clock.now()))
            msg = self.bus.recv(timeout=wait)
            now = self.clock.now()
            with self._lock:
                self._on_frame(msg)
                self._timers(now)

    def _emit_idle_feedback(self) -> None:
        ack = self.received[-1][1] if self.received else 0
        for fid, data in self._feedback_frames(ack):
            self._send(fid, data)
