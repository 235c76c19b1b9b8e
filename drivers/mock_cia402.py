"""A mock CiA 402 servo drive per axis on python-can's virtual bus, built on canopen.

Each axis is a ``canopen.LocalNode`` with the shipped ``cia402_drive.eds``: canopen's own SDO
server answers the host's set-up, canopen's NMT slave produces the heartbeat, and canopen's
PDO maps -- read from the mapping the host wrote over SDO -- decode every RPDO the host sends
and encode the TPDOs. So what the streamer sends is checked by an independent CANopen stack.
The drive model adds the CiA 402 state machine (controlword -> statusword), cyclic
synchronous position with one SYNC of latency, rate- and acceleration-limited dynamics, an
RPDO watchdog (EMCY 0x8250), and the faults of :data:`sewtwin.drivers.mock.FAULTS`.
"""

from __future__ import annotations

import threading
import time

import can
import canopen
import numpy as np

from sewtwin.drivers.mock import FaultSpec, Servo
from sewtwin.drivers.protocols.cia402 import EDS_PATH
from sewtwin.drivers.safety import JointLimits

__all__ = ["MockCia402Controller"]

_SW = {"NOT READY TO SWITCH ON": 0x0000, "SWITCH ON DISABLED": 0x0040,
       "READY TO SWITCH ON": 0x0021, "SWITCHED ON": 0x0023, "OPERATION ENABLED": 0x0027,
       "QUICK STOP ACTIVE": 0x0007, "FAULT": 0x0008}


class _Drive:
    def __init__(self, node: canopen.LocalNode, state: str = "SWITCH ON DISABLED") -> None:
        self.node = node
        self.state = state
        self.cw = 0
        self.rx: tuple[int, int] | None = None      # (controlword, target) since last SYNC
        self.target: int | None = None
        self.flags = 0

    def apply_cw(self, cw: int) -> None:
        """CiA 402 device control: the controlword transitions."""
        s = self.state
        rising_reset = (cw & 0x80) and not (self.cw & 0x80)
        self.cw = cw
        if s == "FAULT":
            if rising_reset:
                self.state = "SWITCH ON DISABLED"
                self.flags = 0
            return
        if cw & 0x0002 == 0:                                   # disable voltage
            self.state = "SWITCH ON DISABLED"
        elif cw & 0x0004 == 0:                                 # quick stop
            self.state = "QUICK STOP ACTIVE" if s == "OPERATION ENABLED" else "SWITCH ON DISABLED"
        elif cw & 0x8F == 0x06:                                # shutdown
            if s in ("SWITCH ON DISABLED", "SWITCHED ON", "OPERATION ENABLED"):
                self.state = "READY TO SWITCH ON"
        elif cw & 0x8F == 0x07:                                # switch on / disable operation
            if s in ("READY TO SWITCH ON", "OPERATION ENABLED"):
                self.state = "SWITCHED ON"
        elif cw & 0x8F == 0x0F:                                # enable operation
            if s in ("SWITCHED ON", "QUICK STOP ACTIVE"):
                self.state = "OPERATION ENABLED"

    @property
    def statusword(self) -> int:
        return _SW[self.state] | 0x0010 * (self.state not in ("SWITCH ON DISABLED", "FAULT")) | self.flags


class MockCia402Controller:
    """n simulated CiA 402 drives (node ids 1..n) on a virtual bus channel.

    Parameters match :class:`sewtwin.drivers.mock.MockController` (``space`` must be ``"joint"``).
    A drive in operation that sees no SYNC for ``max(watchdog_periods, 20 ms)`` faults and
    stops (EMCY 0x8100), as a drive's SYNC monitoring would. Each drive also consumes the
    host's heartbeat as configured in 0x1016 and reacts as 0x6007 says (EMCY 0x8130; 1 fault,
    2 disable voltage, 3 quick stop), enforces CiA 301's rule that 0x1019 changes only while
    0x1006 is 0 (abort 0x08000022), and reports in 0x6061 the mode written to 0x6060 (unless
    ``refuse_csp``). ``initial_state`` is the CiA 402 state every drive starts in.

    ``initial`` and ``limits`` are in the drives' own terms (device rad: after the bus file's
    sign and zero offset); ``counts_per_rad`` may be one number or one per drive.
    """

    def __init__(self, channel: str, n_axes: int = 6, space: str = "joint", initial=None,
                 limits: JointLimits | None = None, rate_hz: float = 250.0,
                 heartbeat_period: float = 0.05, watchdog_periods: int = 5,
                 feedback_divider: int = 1, fault: FaultSpec | None = None,
                 counts_per_rad=1e7, node_ids=None, eds=None,
                 initial_state: str = "SWITCH ON DISABLED", refuse_csp: bool = False,
                 bus=None, clock=None, silent=()) -> None:
        from sewtwin.drivers.clock import RealClock

        self.clock = clock or RealClock()
        if space != "joint":
            raise ValueError("the CiA 402 mock drives joints only")
        self.channel = channel
        self.n_axes = int(n_axes)
        self.counts_per_rad = np.broadcast_to(np.asarray(counts_per_rad, dtype=float),
                                              (self.n_axes,)).copy()
        self.refuse_csp = refuse_csp
        #: Node ids that never send a heartbeat (a drive whose producer is broken).
        self.silent = set(silent)
        limits = limits or JointLimits.default(self.n_axes)
        self.servo = Servo(np.zeros(self.n_axes) if initial is None else initial,
                           1.5 * limits.velocity, 1.5 * limits.acceleration)
        self.period = 1.0 / rate_hz
        self.fault = fault
        self.injected_at: int | None = None
        self.received: list[tuple[int, int, int, np.ndarray]] = []
        self.events: list[str] = []
        self.stops: list[int] = []
        #: Time (s) of each SYNC that applied a command set (timing benches).
        self.applied_at: list[float] = []
        #: Sender's timestamp (s, ``msg.timestamp``) of each SYNC: when it went out.
        self.wire_at: list[float] = []
        self._offset = np.zeros(self.n_axes)
        #: (node id, 0x6007 code) of every host-loss reaction taken.
        self.host_loss_reactions: list[tuple[int, int]] = []
        self._sets = 0
        self._held: list[tuple[int, int, bytes]] = []
        self._lock = threading.RLock()
        self.bus = bus if bus is not None else can.Bus(interface="virtual", channel=channel,
                                                       receive_own_messages=False)
        self.network = canopen.Network(self.bus)
        ids = list(node_ids) if node_ids is not None else list(range(1, self.n_axes + 1))
        self.drives: list[_Drive] = []
        self._host_hb: dict[int, float] = {}
        for nid in ids:
            node = canopen.LocalNode(nid, canopen.import_od(str(eds or EDS_PATH), nid))
            self.network.add_node(node)
            drive = _Drive(node, initial_state)
            # Heartbeats on the mock's own clock (SimClock steps or its watch thread), not
            # canopen's periodic-send thread: the producer time is what 0x1017 says.
            drive.hb_ms = 0
            drive.next_hb = 0.0
            node.nmt.start_heartbeat = self._hb_starter(drive)
            node.nmt.stop_heartbeat = self._hb_stopper(drive)
            node.add_read_callback(self._reader(len(self.drives)))
            node.add_write_callback(self._writer(len(self.drives)))
            self.drives.append(drive)
        self.network.subscribe(0x080, self._on_sync)
        self.network.subscribe(0x000, self._on_nmt)
        for hid in range(1, 128):
            if hid not in ids:
                self.network.subscribe(0x700 + hid, self._on_host_heartbeat)
        self.notifier = None
        self.watchdog = max(watchdog_periods * self.period, 0.02)
        self._last_sync = None
        self._quit = threading.Event()
        self._watch = threading.Thread(target=self._watchdog, name=f"mock402-watch-{channel}",
                                       daemon=True)

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> "MockCia402Controller":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @staticmethod
    def _hb_starter(drive):
        def start(ms: int) -> None:
            drive.hb_ms = int(ms)
            drive.next_hb = 0.0
        return start

    @staticmethod
    def _hb_stopper(drive):
        def stop() -> None:
            drive.hb_ms = 0
        return stop

    def poll(self, now: float) -> None:
        """Handle every queued frame, then the timers (SimClock steps)."""
        while (msg := self.bus.recv(timeout=0)) is not None:
            if not (msg.is_error_frame or msg.is_remote_frame):
                self.network.notify(msg.arbitration_id, msg.data, msg.timestamp)
        self._timers(now)

    def _timers(self, now: float) -> None:
        with self._lock:
            for d in self.drives:
                if d.state == "NOT READY TO SWITCH ON":
                    # The drive's self-test: it leaves by itself after 50 ms.
                    d.boot_t = getattr(d, "boot_t", now)
                    if now - d.boot_t > 0.05:
                        d.state = "SWITCH ON DISABLED"
                if d.hb_ms and now >= d.next_hb and d.node.id not in self.silent:
                    d.next_hb = now + d.hb_ms / 1000.0
                    try:
                        self.network.send_message(0x700 + d.node.id, [d.node.nmt._state])
                    except can.CanError:
                        pass
                self._host_loss(d, now)
            last = self._last_sync
            if last is not None and now - last > self.watchdog:
                for d in self.drives:
                    if d.state == "OPERATION ENABLED":
                        d.state = "FAULT"
                        d.node.emcy.send(0x8100, 0x11)     # communication: SYNC lost
                        self.events.append(f"drive {d.node.id}: SYNC lost, stopped")
                self._last_sync = None

    def start(self) -> None:
        """Start receiving (canopen's notifier thread) and send boot-up messages."""
        if self.clock.simulated:
            self.clock.add(self.poll)
        else:
            self.notifier = can.Notifier(self.bus, self.network.listeners, 0.01)
            self._watch.start()
        for d in self.drives:
            d.node.nmt.state = "PRE-OPERATIONAL"
            self.network.send_message(0x700 + d.node.id, [0])

    def close(self) -> None:
        """Stop heartbeats and the notifier, close the bus (safe to call twice)."""
        self._quit.set()
        if self.clock.simulated:
            self.clock.remove(self.poll)
        if self._watch.is_alive():
            self._watch.join(1.0)
        for d in self.drives:
            d.node.nmt.stop_heartbeat()
        if self.notifier is not None:
            self.notifier.stop()
            self.notifier = None
        self.bus.shutdown()

    def clear_fault(self) -> None:
        """Take the injected fault away so that a fault reset can succeed."""
        with self._lock:
            self.fault = None
            self._offset[:] = 0
            for d in self.drives:
                d.flags = 0
                if d.hb_ms == 0 and d.node.nmt.state != "INITIALISING":
                    d.node.nmt.start_heartbeat(d.node.sdo[0x1017].raw)

    # ------------------------------------------------------------------ OD access
    def _reader(self, k: int):
        def read(index, subindex, od):
            with self._lock:
                if index == 0x6041:
                    return self.drives[k].statusword
                if index == 0x6064:
                    return self._counts(k)
                if index == 0x6061:
                    mode = self.drives[k].node.data_store.get(0x6060, {}).get(0)
                    mode = int.from_bytes(mode, "little", signed=True) if mode else 0
                    return 0 if self.refuse_csp else mode
            return None
        return read

    def _writer(self, k: int):
        def write(index, subindex, od, data):
            if index == 0x1019:
                cycle = self.drives[k].node.data_store.get(0x1006, {}).get(0)
                if cycle and int.from_bytes(cycle, "little"):
                    # CiA 301: the SYNC counter overflow value changes only while 0x1006 = 0.
                    raise canopen.SdoAbortedError(0x08000022)
            if index == 0x6040:
                with self._lock:
                    self.drives[k].apply_cw(int.from_bytes(bytes(data), "little"))
            elif index == 0x607A:
                with self._lock:
                    self.drives[k].target = int.from_bytes(bytes(data), "little", signed=True)
        return write

    def _counts(self, k: int) -> int:
        return int(round((self.servo.pos[k] + self._offset[k]) * self.counts_per_rad[k]))

    # ------------------------------------------------------------------ NMT / PDO
    def _on_nmt(self, can_id, data, timestamp) -> None:
        if len(data) >= 1 and data[0] == 0x01:
            # Operational: load the PDO mapping the host wrote over SDO (canopen decodes).
            with self._lock:
                for k, d in enumerate(self.drives):
                    if data[1] not in (0, d.node.id):
                        continue
                    d.node.rpdo.read()
                    d.node.tpdo.read()
                    d.node.rpdo[1].callbacks.clear()
                    d.node.rpdo[1].add_callback(self._rpdo_cb(k))
                self._sets = 0
                self._last_sync = None        # SYNC monitoring arms at the first SYNC

    def _rpdo_cb(self, k: int):
        def on_rpdo(pdo_map) -> None:
            with self._lock:
                f = self.fault
                if (f is not None and f.name == "drop-command" and f.axis == k and
                        self._sets == f.at and self.injected_at is None):
                    self.injected_at = self._sets
                    return
                self.drives[k].rx = (int(pdo_map[0x6040].raw), int(pdo_map[0x607A].raw))
        return on_rpdo

    def _on_host_heartbeat(self, can_id, data, timestamp) -> None:
        with self._lock:
            self._host_hb[can_id - 0x700] = self.clock.now()

    def _host_loss(self, d: _Drive, now: float) -> None:
        """Heartbeat consumer (0x1016 sub 1) and the abort connection reaction (0x6007)."""
        raw = d.node.data_store.get(0x1016, {}).get(1)
        if not raw or d.state != "OPERATION ENABLED":
            return
        word = int.from_bytes(raw, "little")
        host, ms = (word >> 16) & 0x7F, word & 0xFFFF
        last = self._host_hb.get(host)
        if ms == 0 or last is None or now - last <= ms / 1000.0:
            return
        opt = d.node.data_store.get(0x6007, {}).get(0)
        code = int.from_bytes(opt, "little", signed=True) if opt else 1
        d.node.emcy.send(0x8130, 0x11)
        self.events.append(f"drive {d.node.id}: host heartbeat lost, reaction {code}")
        d.state = {0: d.state, 1: "FAULT", 2: "SWITCH ON DISABLED",
                   3: "QUICK STOP ACTIVE"}.get(code, "FAULT")
        self.host_loss_reactions.append((d.node.id, code))

    def _watchdog(self) -> None:
        """Real-time driver of the timers: heartbeats, host loss, SYNC monitoring (0x1006)."""
        while not self._quit.wait(0.002):
            self._timers(self.clock.now())

    def _on_sync(self, can_id, data, timestamp) -> None:
        with self._lock:
            self._last_sync = self.clock.now()
            counter = data[0] if len(data) else 0
            s = self._sets
            self._sets += 1
            targets = []
            lost = []
            for k, d in enumerate(self.drives):
                rx, d.rx = d.rx, None
                if rx is None:
                    if d.state == "OPERATION ENABLED":
                        lost.append(k)
                    targets.append(d.target)
                    continue
                cw, target = rx
                d.apply_cw(cw)
                targets.append(target)
            for k in lost:
                d = self.drives[k]
                d.state = "FAULT"
                d.node.emcy.send(0x8250, 0x11)
                self.events.append(f"drive {d.node.id}: RPDO timeout at SYNC {counter}")
            if any(d.state == "OPERATION ENABLED" for d in self.drives):
                self.applied_at.append(self._last_sync)
                self.wire_at.append(float(timestamp))
                self.received.append((s, counter, 1, np.array(
                    [np.nan if t is None else t for t in targets], dtype=float) / self.counts_per_rad))

            prev = getattr(self, "_prev_targets", None)
            goal = np.array([self.servo.pos[k] if (prev is None or prev[k] is None or
                                                    self.drives[k].state != "OPERATION ENABLED")
                             else prev[k] / self.counts_per_rad[k] for k in range(self.n_axes)])
            if all(d.state == "OPERATION ENABLED" for d in self.drives):
                self.servo.step(goal, self.period)
            else:
                self.servo.brake(self.period)
            self._prev_targets = [d.target if t is None else t for d, t in zip(self.drives, targets)]
            for d, t in zip(self.drives, targets):
                if t is not None:
                    d.target = t
            self._inject(s)
            self._transmit(s)

    def _inject(self, s: int) -> None:
        f = self.fault
        if f is None or self.injected_at is not None or s != f.at or f.name == "drop-command":
            return
        self.injected_at = s
        d = self.drives[f.axis]
        self.events.append(f"inject {f.name} at set {s}")
        if f.name == "heartbeat-loss":
            for dd in self.drives:
                if dd is d:
                    dd.node.nmt.stop_heartbeat()
        elif f.name == "following-error":
            self._offset[f.axis] = 0.2
            d.flags |= 0x2000
        elif f.name == "limit-violation":
            d.flags |= 0x0800
            d.state = "FAULT"
            d.node.emcy.send(0x8612, 0x21)
        elif f.name == "estop":
            for dd in self.drives:
                dd.state = "FAULT"
            d.node.emcy.send(0x9000, 0x01)
        elif f.name == "emcy-warning":
            d.node.emcy.send(0x4210, 0x00)          # temperature warning, no error state
        elif f.name == "reboot":
            d.state = "SWITCH ON DISABLED"
            d.node.nmt.stop_heartbeat()
            self.network.send_message(0x700 + d.node.id, [0])
            d.node.nmt.state = "PRE-OPERATIONAL"

    def _transmit(self, s: int) -> None:
        f = self.fault if self.injected_at is not None else None
        out: list[tuple[int, bytes]] = []
        for k, d in enumerate(self.drives):
            tp = d.node.tpdo[1]
            if not tp.enabled or d.node.nmt.state != "OPERATIONAL":
                continue
            trans = tp.trans_type or 1
            if trans <= 240 and self._sets % trans != 0:
                continue
            tp[0x6041].raw = d.statusword
            tp[0x6064].raw = self._counts(k)
            frame = (tp.cob_id, bytes(tp.data))
            if f is not None and k == f.axis:
                if f.name == "stale":
                    continue
                if s == self.injected_at:
                    if f.name == "drop":
                        continue
                    if f.name == "duplicate":
                        out += [frame, frame]
                        continue
                    if f.name in ("delay", "reorder"):
                        self._held.append((s + (3 if f.name == "delay" else 1), k, frame))
                        continue
            out.append(frame)
        for item in list(self._held):
            due, k, frame = item
            if s >= due:
                out.append(frame)
                self._held.remove(item)
        for cob_id, data in out:
            try:
                self.network.send_message(cob_id, data)
            except can.CanError:
                pass
