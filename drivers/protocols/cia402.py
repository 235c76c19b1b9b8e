"""The ``cia402`` protocol: CiA 402 cyclic synchronous position (CSP) through ``canopen``.

Set-up (:meth:`Cia402Protocol.bring_up`) uses the canopen package for every service, one
drive (node) per axis, node ids ``1..n`` by default, object dictionary ``cia402_drive.eds``:

1. NMT pre-operational; SDO: modes of operation 0x6060 = 8 (CSP), interpolation time period
   0x60C2 (value, 10^index s), communication cycle period 0x1006 (us), SYNC counter overflow
   0x1019 = 240, producer heartbeat 0x1017.
2. PDO mapping through canopen's PDO maps: RPDO1 = controlword 0x6040 + target position 0x607A
   (applied on SYNC, transmission type 1), TPDO1 = statusword 0x6041 + position actual value
   0x6064 (sent after every ``feedback_divider``-th SYNC).
3. NMT operational; the CiA 402 state machine through the controlword (fault reset, shutdown,
   switch on, enable operation) until every statusword reads "operation enabled", with the
   target position first set to the actual position so that enabling does not move the joint.

Cyclic traffic (hot path, precompiled ``struct`` codecs): per period one RPDO per drive, then
SYNC with a counter (1..240). The SYNC counter serves as the acknowledgement: a complete TPDO
set received after SYNC c acknowledges the command applied on SYNC c. Heartbeats (0x700 + id,
consumer side here), boot-up messages and EMCY (0x080 + id) are decoded into events. Positions
travel in drive increments, ``counts_per_rad`` per radian (default 1e7: 1e-7 rad resolution).
"""

from __future__ import annotations

import struct
import time
from pathlib import Path

import can
import numpy as np

from sewtwin.drivers.bus import FrameSpec
from sewtwin.drivers.protocols import (Capabilities, Feedback, Protocol, ProtocolFault,
                                       ProtocolWarning, Status)

__all__ = ["EDS_PATH", "Cia402Protocol", "CW", "SW_MASK", "SW_STATES", "sw_state",
           "NMT_HEARTBEAT_STATES"]

EDS_PATH = Path(__file__).resolve().parent.parent / "cia402_drive.eds"

#: Controlword commands (CiA 402).
CW = {"shutdown": 0x0006, "switch_on": 0x0007, "enable_operation": 0x000F,
      "disable_voltage": 0x0000, "quick_stop": 0x0002, "disable_operation": 0x0007,
      "fault_reset": 0x0080}
SW_MASK = 0x006F
#: Statusword (masked with 0x6F; "switch on disabled" and "not ready" use mask 0x4F).
SW_STATES = {0x0021: "READY TO SWITCH ON", 0x0023: "SWITCHED ON", 0x0027: "OPERATION ENABLED",
             0x0007: "QUICK STOP ACTIVE", 0x000F: "FAULT REACTION ACTIVE", 0x0008: "FAULT"}
NMT_HEARTBEAT_STATES = {0x00: "BOOT-UP", 0x04: "STOPPED", 0x05: "OPERATIONAL",
                        0x7F: "PRE-OPERATIONAL"}
_PDO = struct.Struct("<Hi")
SYNC_ID = 0x080
#: EMCY error codes (CiA 301/402) with a fault kind of their own; others are "emcy".
EMCY_KINDS = {0x8611: ("following-error", "following error"),
              0x8612: ("limit-violation", "reference limit"),
              0x8250: ("controller-fault", "RPDO timeout"),
              0x8130: ("heartbeat-loss", "life guard / heartbeat error"),
              0x9000: ("estop", "external error (e-stop input)")}


def SdoAbortText(code: int) -> str:
    """CiA 301 text of an SDO abort code (canopen's table)."""
    import canopen

    return canopen.SdoAbortedError.CODES.get(code, "unknown abort code")


def sw_state(sw: int) -> str:
    """Name of the CiA 402 state a statusword reports."""
    if sw & 0x004F == 0x0040:
        return "SWITCH ON DISABLED"
    if sw & 0x004F == 0x0000:
        return "NOT READY TO SWITCH ON"
    if sw & 0x004F == 0x0008:
        return "FAULT"
    return SW_STATES.get(sw & SW_MASK, f"UNKNOWN 0x{sw:04X}")


class _HookBus:
    """What canopen sees as its bus: sends go through the streamer (logged, counted)."""

    def __init__(self, bus, send) -> None:
        self._bus = bus
        self._send = send

    def send(self, msg, timeout=None) -> None:
        self._send(msg)

    def __getattr__(self, name):
        return getattr(self._bus, name)


class _Listener(can.Listener):
    def __init__(self, network, on_frame) -> None:
        self.network = network
        self.on_frame = on_frame

    def on_message_received(self, msg: can.Message) -> None:
        self.on_frame(msg)
        if not (msg.is_error_frame or msg.is_remote_frame):
            self.network.notify(msg.arbitration_id, msg.data, msg.timestamp)


class Cia402Protocol(Protocol):
    """Host side of CiA 402 CSP streaming (one drive per axis).

    Parameters
    ----------
    n_axes : int
        Number of drives.
    space : {"joint"}
        CiA 402 drives take joint positions only.
    node_ids : sequence of int, optional
        CANopen node ids, default ``1..n_axes`` (the bus file's ``node_id`` when ``axes``).
    counts_per_rad : float
        Drive position increments per radian (every drive; ``axes`` give one per drive).
    heartbeat_period : float, s
        Producer heartbeat time written to each drive (0x1017).
    eds : path, optional
        Object dictionary (default the shipped ``cia402_drive.eds``; ``axes`` give one each).
    axes : sequence of AxisConfig, optional
        Bus-file settings per drive: node id, EDS, scaling, sign, zero offset, SDO writes,
        heartbeat, host-loss reaction, EMCY warning codes.
    host_node_id : int
        The host's node id: it produces a heartbeat (0x700 + id) that the drives consume
        (0x1016) to detect a lost host.
    host_heartbeat_period : float, s
    """

    name = "cia402"

    def __init__(self, n_axes: int, space: str = "joint", node_ids=None,
                 counts_per_rad: float = 1e7, heartbeat_period: float = 0.05,
                 eds=None, axes=None, host_node_id: int = 127,
                 host_heartbeat_period: float = 0.05) -> None:
        if space != "joint":
            raise ValueError("cia402 streams joint positions only; use the dbc protocol for "
                             "Cartesian needle poses")
        super().__init__(n_axes, space, axes)
        if self.axes is not None:
            node_ids = [a.node_id for a in self.axes]
        self.node_ids = list(node_ids) if node_ids is not None else list(range(1, self.n_axes + 1))
        if len(self.node_ids) != self.n_axes or not all(1 <= i <= 127 for i in self.node_ids):
            raise ValueError(f"Expected {self.n_axes} node ids in 1..127, got {self.node_ids}")
        if not 1 <= int(host_node_id) <= 127 or host_node_id in self.node_ids:
            raise ValueError(f"Expected a host node id in 1..127 not used by a drive, got "
                             f"{host_node_id}")
        self.host_node_id = int(host_node_id)
        self.host_heartbeat_period = float(host_heartbeat_period)
        self.counts = (np.array([a.counts_per_rad for a in self.axes]) if self.axes is not None
                       else np.full(self.n_axes, float(counts_per_rad)))
        self.counts_per_rad = float(self.counts[0])
        self.heartbeat_period = float(heartbeat_period)
        if self.axes is not None:
            self.heartbeat_period = max(a.heartbeat_ms for a in self.axes) / 1000.0
        self.eds = Path(eds) if eds is not None else EDS_PATH
        self._eds_of = ([Path(a.eds) for a in self.axes] if self.axes is not None
                        else [self.eds] * self.n_axes)
        self._rpdo_ids = [0x200 + i for i in self.node_ids]
        self._tpdo_index = {0x180 + i: k for k, i in enumerate(self.node_ids)}
        self._hb_index = {0x700 + i: k for k, i in enumerate(self.node_ids)}
        self._emcy_index = {0x080 + i: k for k, i in enumerate(self.node_ids)}
        self._sync = 0
        self._reset_cycles()
        #: Feedback sets a drive's TPDOs may trail the SYNCs by before it counts as missing
        #: (0: the previous cycle must be complete; more over a relay with latency).
        self.tpdo_lag = 0
        self._last_targets = [0] * self.n_axes
        self._feedback_divider = 1
        self._sent_syncs = 0
        self._next_keepalive = 0.0
        self.network = None
        self._heard: set[int] | None = None
        self.nodes: list = []
        #: What the drives were told to do on losing the host (per drive, for reports).
        self.host_loss_setup: list[str] = []

    @property
    def capabilities(self) -> Capabilities:
        return Capabilities("joint", self.n_axes, 1.0 / self.counts, 240)

    def ack_of(self, sample: int) -> int:
        return sample % 240 + 1

    def value_range(self):
        lim = (2 ** 31 - 1) / self.counts
        a, b = self.from_device(-lim), self.from_device(lim)
        return np.minimum(a, b), np.maximum(a, b)

    def heartbeat_sources(self) -> list[int]:
        """Heartbeat producers the host must hear (drive indices)."""
        return list(range(self.n_axes))

    def _axis(self, k: int):
        return self.axes[k] if self.axes is not None else None

    # ------------------------------------------------------------------ set-up
    def bring_up(self, bus, period, link, timeout):
        import canopen
        from sewtwin.errors import HardwareInitError, HardwareTimeoutError

        self._sync = 0
        self._sent_syncs = 0
        self._reset_cycles()
        self._feedback_divider = getattr(link, "feedback_divider", 1)
        self._clock = link.clock
        self._link = link
        self._next_keepalive = 0.0
        network = canopen.Network(_HookBus(bus, link.send))
        listener = _Listener(network, link.received)
        notifier = can.Notifier(bus, [listener], timeout=0.01)
        self.network = network
        self._heard: set[int] = set()
        try:
            self.nodes = []
            for k, nid in enumerate(self.node_ids):
                node = canopen.RemoteNode(nid, canopen.import_od(str(self._eds_of[k]), nid))
                node.sdo.RESPONSE_TIMEOUT = min(timeout, 0.5)
                network.add_node(node)
                self.nodes.append(node)
            self.host_loss_setup = []
            for k, node in enumerate(self.nodes):
                self._configure(k, node, period)
            for node in self.nodes:
                node.nmt.state = "OPERATIONAL"
            self._wait_heartbeats(link, timeout)
            for k, node in enumerate(self.nodes):
                self._enable(k, node, timeout)
            actual = self.from_device(np.array(self._last_targets, dtype=float) / self.counts)
            return Feedback(actual, -1, link.clock.wall())
        except canopen.SdoCommunicationError as e:
            raise HardwareTimeoutError(f"cia402 set-up: no SDO answer ({e}); is every drive "
                                       f"(node ids {self.node_ids}) powered and on the bus?") from e
        finally:
            notifier.stop()

    def _bringup_keepalive(self) -> None:
        # The host's heartbeat runs during set-up too: drives enabled early consume it.
        for f in self.keepalive_frames(self._clock.now()):
            self._link.send(f)

    def _wait_heartbeats(self, link, timeout: float) -> None:
        """Every drive must produce its heartbeat before it is enabled (loss = fault later)."""
        from sewtwin.errors import HardwareInitError

        end = link.clock.now() + min(timeout, max(0.3, 4 * self.heartbeat_period))
        while link.clock.now() < end:
            if len(self._heard) == self.n_axes:
                return
            self._bringup_keepalive()
            link.clock.sleep(0.005)
        silent = [self.node_ids[k] for k in range(self.n_axes) if k not in self._heard]
        raise HardwareInitError(f"drive(s) {silent} send no heartbeat (0x700 + node id) after "
                                f"0x1017 = {round(self.heartbeat_period * 1000)} ms was written")

    def _sdo_write(self, node, index: int, sub: int | None, value) -> None:
        """One SDO download; an abort names the drive, the object and the abort code."""
        import canopen
        from sewtwin.errors import HardwareInitError

        where = f"0x{index:04X}" + (f" sub {sub}" if sub is not None else "")
        try:
            var = node.sdo[index] if sub is None else node.sdo[index][sub]
            var.raw = int(value) if isinstance(value, float) and value.is_integer() else value
        except canopen.SdoAbortedError as e:
            raise HardwareInitError(f"drive {node.id}: SDO write {where} = {value} aborted with "
                                    f"0x{e.code:08X} ({SdoAbortText(e.code)})") from e
        except KeyError as e:
            raise HardwareInitError(f"drive {node.id}: object {where} is not in its object "
                                    f"dictionary ({e})") from e

    def _sdo_read(self, node, index: int, sub: int | None = None) -> int:
        import canopen
        from sewtwin.errors import HardwareInitError

        where = f"0x{index:04X}" + (f" sub {sub}" if sub is not None else "")
        try:
            var = node.sdo[index] if sub is None else node.sdo[index][sub]
            return var.raw
        except canopen.SdoAbortedError as e:
            raise HardwareInitError(f"drive {node.id}: SDO read {where} aborted with "
                                    f"0x{e.code:08X} ({SdoAbortText(e.code)})") from e

    def _configure(self, k: int, node, period: float) -> None:
        axis = self._axis(k)
        w = self._sdo_write
        node.nmt.state = "PRE-OPERATIONAL"
        w(node, 0x6060, None, 8)                          # cyclic synchronous position
        # Interpolation period = value * 10^index s; choose the coarsest exact index.
        us = int(round(period * 1e6))
        for index, unit in ((-3, 1000), (-4, 100), (-5, 10), (-6, 1)):
            if us % unit == 0 and us // unit <= 255:
                w(node, 0x60C2, 1, us // unit)
                w(node, 0x60C2, 2, index)
                break
        # CiA 301: 0x1019 may only change while 0x1006 is 0.
        w(node, 0x1006, None, 0)
        w(node, 0x1019, None, 240)
        w(node, 0x1006, None, us)
        hb_ms = axis.heartbeat_ms if axis is not None else int(round(self.heartbeat_period * 1000))
        w(node, 0x1017, None, hb_ms)
        hl = axis.host_loss if axis is not None else None
        from sewtwin.drivers.busfile import HOST_LOSS_REACTIONS, HostLoss

        hl = hl or HostLoss()
        w(node, 0x1016, 1, (self.host_node_id << 16) | hl.timeout_ms)
        w(node, 0x6007, None, HOST_LOSS_REACTIONS[hl.reaction])
        self.host_loss_setup.append(
            f"drive {node.id}: host heartbeat 0x{0x700 + self.host_node_id:03X} consumed "
            f"({hl.timeout_ms} ms), then {hl.reaction} (0x6007 = "
            f"{HOST_LOSS_REACTIONS[hl.reaction]})"
            + (f", RPDO deadline {hl.rpdo_timeout_ms} ms" if hl.rpdo_timeout_ms else ""))
        rpdo = node.rpdo[1]
        rpdo.clear()
        rpdo.add_variable(0x6040)
        rpdo.add_variable(0x607A)
        rpdo.cob_id = 0x200 + node.id
        rpdo.trans_type = 1
        rpdo.event_timer = hl.rpdo_timeout_ms
        rpdo.enabled = True
        self._pdo_save(node, rpdo, "RPDO1 (0x1400/0x1600)")
        tpdo = node.tpdo[1]
        tpdo.clear()
        tpdo.add_variable(0x6041)
        tpdo.add_variable(0x6064)
        tpdo.cob_id = 0x180 + node.id
        tpdo.trans_type = self._feedback_divider
        tpdo.enabled = True
        self._pdo_save(node, tpdo, "TPDO1 (0x1800/0x1A00)")
        for sdo in (axis.sdo if axis is not None else ()):
            w(node, sdo.index, sdo.sub_index if sdo.sub_index else None, sdo.value)

    def _pdo_save(self, node, pdo, what: str) -> None:
        import canopen
        from sewtwin.errors import HardwareInitError

        try:
            pdo.save()
        except canopen.SdoAbortedError as e:
            raise HardwareInitError(f"drive {node.id}: writing the {what} mapping aborted with "
                                    f"0x{e.code:08X} ({SdoAbortText(e.code)})") from e

    def _wait_state(self, node, want: tuple[str, ...], timeout: float) -> int:
        from sewtwin.errors import HardwareTimeoutError
        end = self._clock.now() + timeout
        while True:
            sw = self._sdo_read(node, 0x6041)
            if sw_state(sw) in want:
                return sw
            self._bringup_keepalive()
            if self._clock.now() > end:
                raise HardwareTimeoutError(f"drive {node.id} stays in {sw_state(sw)} "
                                           f"(statusword 0x{sw:04X}), expected "
                                           f"{' or '.join(want)}")
            self._clock.sleep(0.002)

    def _enable(self, k: int, node, timeout: float) -> None:
        """CiA 402 state machine from whatever state the drive is in to OPERATION ENABLED."""
        from sewtwin.errors import HardwareInitError

        w = self._sdo_write
        sw = self._sdo_read(node, 0x6041)
        state = sw_state(sw)
        if state == "FAULT REACTION ACTIVE":
            sw = self._wait_state(node, ("FAULT",), timeout)
            state = "FAULT"
        if state == "FAULT":
            w(node, 0x6040, None, 0)                       # fault reset acts on a rising edge
            w(node, 0x6040, None, CW["fault_reset"])
            self._wait_state(node, ("SWITCH ON DISABLED",), timeout)
            state = "SWITCH ON DISABLED"
        if state == "NOT READY TO SWITCH ON":             # leaves by itself (self-test)
            self._wait_state(node, ("SWITCH ON DISABLED",), timeout)
            state = "SWITCH ON DISABLED"
        if state in ("OPERATION ENABLED", "QUICK STOP ACTIVE"):
            # Hold where it stands, then step back so that enabling starts from SWITCHED ON.
            w(node, 0x607A, None, self._sdo_read(node, 0x6064))
            w(node, 0x6040, None, CW["disable_voltage"] if state == "QUICK STOP ACTIVE"
              else CW["disable_operation"])
            state = sw_state(self._wait_state(node, ("SWITCHED ON", "SWITCH ON DISABLED"),
                                              timeout))
        if state == "SWITCH ON DISABLED":
            w(node, 0x6040, None, CW["shutdown"])
            self._wait_state(node, ("READY TO SWITCH ON",), timeout)
            state = "READY TO SWITCH ON"
        if state == "READY TO SWITCH ON":
            w(node, 0x6040, None, CW["switch_on"])
            self._wait_state(node, ("SWITCHED ON",), timeout)
        mode = self._sdo_read(node, 0x6061)
        if mode != 8:
            raise HardwareInitError(f"drive {node.id}: modes of operation display 0x6061 reads "
                                    f"{mode}, expected 8 (cyclic synchronous position) after "
                                    f"0x6060 = 8; not enabled")
        actual = self._sdo_read(node, 0x6064)
        w(node, 0x607A, None, actual)                     # enabling must not move the joint
        self._last_targets[k] = actual
        w(node, 0x6040, None, CW["enable_operation"])
        self._wait_state(node, ("OPERATION ENABLED",), timeout)

    def shutdown(self) -> None:
        self.network = None
        self.nodes = []

    # ------------------------------------------------------------------ cyclic frames
    def _reset_cycles(self) -> None:
        # TPDOs carry no counter: drive k's j-th TPDO answers the j-th SYNC that asked for
        # feedback (they arrive in order), so latency longer than a period does not confuse
        # which command they acknowledge.
        import collections

        self._queues = [collections.deque() for _ in range(self.n_axes)]
        self._acks: collections.deque = collections.deque()
        self._expected = 0
        self._done = 0

    def _sync_sent(self) -> None:
        self._sent_syncs += 1
        if self._sent_syncs % self._feedback_divider == 0:
            self._expected += 1
            self._acks.append(self._sync)

    def _sync_frame(self) -> can.Message:
        return can.Message(arbitration_id=SYNC_ID, data=bytes((self._sync,)), is_extended_id=False)

    def command_frames(self, sample, values, hold=False):
        counts = np.rint(self.to_device(values) * self.counts).astype(np.int64)
        out = []
        for k, fid in enumerate(self._rpdo_ids):
            c = int(counts[k])
            self._last_targets[k] = c
            out.append(can.Message(arbitration_id=fid, is_extended_id=False,
                                   data=_PDO.pack(CW["enable_operation"], c)))
        self._sync = self.ack_of(sample)
        self._sync_sent()
        out.append(self._sync_frame())
        return out

    def missing_feedback(self) -> str | None:
        if self._expected - self._done > self.tpdo_lag:
            have = self._done
            miss = [self.node_ids[k] for k in range(self.n_axes)
                    if have + len(self._queues[k]) < self._expected - self.tpdo_lag]
            if miss:
                return f"no TPDO from drive(s) {miss} after SYNC {self._sync}"
        return None

    def stop_frames(self, reason):
        cw = CW["quick_stop"] if reason == "fault" else CW["disable_operation"]
        out = [can.Message(arbitration_id=fid, is_extended_id=False,
                           data=_PDO.pack(cw, self._last_targets[k]))
               for k, fid in enumerate(self._rpdo_ids)]
        self._sync = self._sync % 240 + 1
        self._sync_sent()
        out.append(self._sync_frame())
        return out

    def keepalive_frames(self, now):
        # The host's own heartbeat (NMT state operational), consumed by the drives (0x1016).
        if now < self._next_keepalive:
            return []
        self._next_keepalive = now + self.host_heartbeat_period
        return [can.Message(arbitration_id=0x700 + self.host_node_id, data=b"\x05",
                            is_extended_id=False)]

    # ------------------------------------------------------------------ decoding
    def decode(self, msg):
        fid = msg.arbitration_id
        if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            return []
        k = self._tpdo_index.get(fid)
        if k is not None:
            if len(msg.data) != 6:
                return [ProtocolFault("e2e", f"TPDO 0x{fid:03X}: {len(msg.data)} bytes, expected 6")]
            sw, pos = _PDO.unpack(bytes(msg.data))
            nid = self.node_ids[k]
            if self._done + len(self._queues[k]) >= self._expected:
                return [ProtocolFault("e2e", f"drive {nid}: second TPDO after SYNC {self._sync} "
                                             f"(more TPDOs than SYNCs: duplicated)")]
            self._queues[k].append(pos)
            if sw & 0x0008:
                return [ProtocolFault("controller-fault", f"drive {nid} in FAULT (statusword 0x{sw:04X})")]
            if sw & 0x2000:
                return [ProtocolFault("following-error", f"drive {nid} reports a following error "
                                                         f"(statusword bit 13, 0x{sw:04X})")]
            if sw & 0x0800:
                return [ProtocolFault("limit-violation", f"drive {nid} reports an internal limit "
                                                         f"active (statusword bit 11, 0x{sw:04X})")]
            if sw & SW_MASK != 0x0027:
                return [ProtocolFault("controller-fault", f"drive {nid} left OPERATION ENABLED: "
                                                          f"{sw_state(sw)} (0x{sw:04X})")]
            if all(self._queues):
                vals = np.array([q.popleft() for q in self._queues], dtype=float)
                ack = self._acks.popleft()
                self._done += 1
                return [Feedback(self.from_device(vals / self.counts), ack, msg.timestamp)]
            return []
        k = self._hb_index.get(fid)
        if k is not None and len(msg.data) >= 1:
            nid = self.node_ids[k]
            state = msg.data[0] & 0x7F
            if state == 0:
                return [ProtocolFault("reboot", f"drive {nid} sent a boot-up message (restarted)")]
            if getattr(self, "_heard", None) is not None:
                self._heard.add(k)
            return [Status("TRACKING", "NONE", 0, msg.timestamp, source=k)]
        k = self._emcy_index.get(fid)
        if k is not None and len(msg.data) >= 3:
            code, reg = struct.unpack_from("<HB", bytes(msg.data))
            nid = self.node_ids[k]
            if code == 0:
                return [ProtocolWarning(f"drive {nid} EMCY 0x0000: error reset / no error")]
            axis = self._axis(k)
            warn_codes = axis.emcy_warnings if axis is not None else ()
            kind, what = EMCY_KINDS.get(code, ("emcy", "error"))
            if reg == 0 or code in warn_codes:
                # Error register 0: the drive reports no error state, only a condition.
                return [ProtocolWarning(f"drive {nid} EMCY 0x{code:04X} warning (error "
                                        f"register 0x{reg:02X}); the stream goes on")]
            return [ProtocolFault(kind, f"drive {nid} EMCY 0x{code:04X} {what} "
                                        f"(error register 0x{reg:02X})")]
        return []

    def frame_set(self, rate_hz, feedback_divider):
        n = self.n_axes
        return [FrameSpec("RPDO", 6, rate_hz * n), FrameSpec("SYNC", 1, rate_hz),
                FrameSpec("TPDO", 6, rate_hz * n / feedback_divider),
                FrameSpec("heartbeat", 1, n / self.heartbeat_period),
                FrameSpec("host heartbeat", 1, 1.0 / self.host_heartbeat_period)]
