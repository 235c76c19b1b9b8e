"""The ``dbc`` protocol: sewtwin's own joint and needle-pose stream, described by sewtwin.dbc.

Layout (``drivers/sewtwin.dbc`` is the reference; cantools reads it in the tests): every frame
is a classic 8-byte CAN frame with an 11-bit identifier; bytes 0..5 carry two signed 24-bit
little-endian values, byte 6 holds a 4-bit rolling COUNTER (low nibble) and a 4-bit MODE or
ACK (high nibble), byte 7 a CRC-8/AUTOSAR over the identifier (2 bytes, little-endian) and
bytes 0..6, so a frame that arrives under the wrong identifier fails its check too (the idea of
the AUTOSAR E2E data ID).

- ``JOINT_CMD_k`` (0x100 + k): axes 2k+1, 2k+2 at 1e-6 rad (range +-8.388 rad); COUNTER is the
  sample index mod 16, the same in every frame of one sample.
- ``JOINT_FB_k`` (0x180 + k): actual angles; ACK = COUNTER of the last command set applied.
- ``JOINT_VEL_k`` (0x1A0 + k): actual joint speeds at 1e-5 rad/s, after the JOINT_FB frames of
  the same set (same COUNTER and ACK), when the host asks for them (HOST_CONTROL VELOCITY_FB).
- ``POSE_CMD_1..3`` (0x110..0x112): needle pose in ``world``: (X, Y), (Z, QA), (QB, QC); metres
  at 1e-6 m; the orientation as the smallest three quaternion components at 1.25e-7, the left-out
  (largest) one named by QDROP (bits 54-55, beside a 2-bit MODE) and sent positive.
- ``POSE_FB_1..3`` (0x190..0x192), ``ESTOP`` (0x010), ``STOP`` (0x020), ``STATUS`` (0x1F0,
  the controller heartbeat, also sent on every state change) and ``HOST_CONTROL`` (0x1F1, the
  host heartbeat and enable/reset commands).

The hot path packs a frame as one ``struct.Struct("<Q")`` word; the CRC uses a 256-entry table
built from crccheck's CRC-8/AUTOSAR (so the parameters are the library's, not typed in here).
"""

from __future__ import annotations

import math
import struct
import time
from pathlib import Path

import can
import numpy as np
from crccheck.crc import Crc8Autosar

from sewtwin.drivers.bus import FrameSpec
from sewtwin.drivers.protocols import (BufferStatus, Capabilities, Feedback, Protocol,
                                       ProtocolFault, Status)

__all__ = [
    "DBC_PATH", "DbcProtocol", "crc8", "pack_pair", "unpack_pair", "pack_bytes",
    "JOINT_CMD", "JOINT_FB", "POSE_CMD", "POSE_FB", "JOINT_VEL", "VELOCITY_SCALE", "ESTOP", "STOP", "STATUS", "HOST_CONTROL",
    "STATES", "FAULTS", "STREAM_STATUS", "MAX_BUFFER", "COMMANDS", "STOP_REASONS", "MODE_TRACK", "MODE_HOLD",
    "JOINT_SCALE", "POSE_SCALES", "MAX_AXES", "DBC_VERSION", "SLOT_RANGE", "pack_wide",
    "unpack_wide", "WIDE_SLOT", "JOINT_CMD_FD", "JOINT_FB_FD", "JOINT_VEL_FD", "FD_LENGTH",
    "pack_fd", "unpack_fd", "pose_to_raw3", "raw3_to_pose", "pose_to_raw", "raw_to_pose", "check_crc",
]

DBC_PATH = Path(__file__).resolve().parent.parent / "sewtwin.dbc"

JOINT_CMD, JOINT_FB, POSE_CMD, POSE_FB, JOINT_VEL = 0x100, 0x180, 0x110, 0x190, 0x1A0
ESTOP, STOP, STATUS, HOST_CONTROL = 0x010, 0x020, 0x1F0, 0x1F1
#: CAN FD layout (``--fd``): every slot of a sample in one 32-byte frame each way.
JOINT_CMD_FD, JOINT_FB_FD, JOINT_VEL_FD = 0x108, 0x188, 0x1A8
#: Payload bytes of the FD frames: slots 1..8 int24 (bytes 0..23), slot 9 int48 (24..29),
#: COUNTER | MODE/ACK << 4 (30), CRC-8 (31).
FD_LENGTH = 32
#: Controller -> host, buffered mode: PLAYED (u16), LEVEL, UNDERRUNS after each applied set.
STREAM_STATUS = 0x1F2
#: Largest controller-side buffer depth (samples): STREAM_STATUS's 16-bit PLAYED names the
#: applied sample unambiguously; the 7-bit BUFFER_DEPTH field carries up to 127.
MAX_BUFFER = 127
MAX_AXES = 9
#: Slot 9 is carried alone in a 48-bit signal (JOINT_CMD_5 / JOINT_FB_5).
WIDE_SLOT = 9
#: DBC version this codec speaks (``VERSION`` line of sewtwin.dbc).
DBC_VERSION = "sewtwin-stream 2"
JOINT_SCALE = 1e-6
VELOCITY_SCALE = 1e-5
#: Scale of x, y, z, qx, qy, qz in the POSE frames (m, 1).
POSE_SCALES = np.array([1e-6, 1e-6, 1e-6, 1.25e-7, 1.25e-7, 1.25e-7])
MODE_IDLE, MODE_TRACK, MODE_HOLD = 0, 1, 2
STATES = ("BOOT", "READY", "TRACKING", "HOLDING", "FAULT", "ESTOP")
FAULTS = ("NONE", "WATCHDOG", "COMMAND_E2E", "LIMIT", "FOLLOWING", "INTERNAL", "UNDERRUN")
COMMANDS = ("NONE", "ENABLE", "DISABLE", "RESET")
STOP_REASONS = ("end", "fault", "user")

_WORD = struct.Struct("<Q")
_I24 = 1 << 24
_I24_MAX = (1 << 23) - 1
_I48 = 1 << 48
_I48_MAX = (1 << 47) - 1
#: Largest |value| (device rad) of slots 1..8 (24 bit) and of slot 9 (48 bit).
SLOT_RANGE = (_I24_MAX * JOINT_SCALE, _I48_MAX * JOINT_SCALE)


def _table() -> tuple[int, ...]:
    # Non-reflected CRC-8: table[b] is the register after shifting in b from 0. crccheck gives
    # calc(b, initvalue=0) = table[b] ^ xorout.
    xorout = Crc8Autosar._xor_output
    return tuple(Crc8Autosar.calc(bytes([b]), initvalue=0) ^ xorout for b in range(256))


_CRC_TABLE = _table()
_CRC_INIT = Crc8Autosar._initvalue
_CRC_XOR = Crc8Autosar._xor_output


def crc8(data: bytes) -> int:
    """CRC-8/AUTOSAR (poly 0x2F, init 0xFF, xorout 0xFF) of ``data``."""
    crc = _CRC_INIT
    table = _CRC_TABLE
    for b in data:
        crc = table[crc ^ b]
    return crc ^ _CRC_XOR


def pack_pair(arbitration_id: int, a: int, b: int, counter: int, nibble: int) -> bytes:
    """The 8 data bytes of a pair frame: raw int24 ``a``, ``b``, COUNTER, MODE/ACK, CRC.

    Raises
    ------
    ValueError
        ``a`` or ``b`` outside the signed 24-bit range.
    """
    if not (-_I24_MAX - 1 <= a <= _I24_MAX and -_I24_MAX - 1 <= b <= _I24_MAX):
        raise ValueError(f"Expected raw values within signed 24 bits, got {a}, {b}")
    word = (a % _I24) | ((b % _I24) << 24) | ((counter & 0xF) << 48) | ((nibble & 0xF) << 52)
    head = _WORD.pack(word)[:7]
    crc = crc8(bytes((arbitration_id & 0xFF, (arbitration_id >> 8) & 0xFF)) + head)
    return head + bytes((crc,))


def pack_wide(arbitration_id: int, a: int, counter: int, nibble: int) -> bytes:
    """The 8 data bytes of a wide frame (slot 9): raw int48 ``a``, COUNTER, MODE/ACK, CRC.

    Raises
    ------
    ValueError
        ``a`` outside the signed 48-bit range.
    """
    if not -_I48_MAX - 1 <= a <= _I48_MAX:
        raise ValueError(f"Expected a raw value within signed 48 bits, got {a}")
    word = (a % _I48) | ((counter & 0xF) << 48) | ((nibble & 0xF) << 52)
    head = _WORD.pack(word)[:7]
    crc = crc8(bytes((arbitration_id & 0xFF, (arbitration_id >> 8) & 0xFF)) + head)
    return head + bytes((crc,))


def unpack_wide(arbitration_id: int, data: bytes) -> tuple[int, int, int, bool]:
    """Decode a wide frame into (raw a, COUNTER, MODE/ACK, CRC ok)."""
    word = _WORD.unpack(data)[0]
    a = word & (_I48 - 1)
    a -= (a & (1 << 47)) << 1
    ok = crc8(bytes((arbitration_id & 0xFF, (arbitration_id >> 8) & 0xFF)) + data[:7]) == data[7]
    return a, (word >> 48) & 0xF, (word >> 52) & 0xF, ok


def pack_fd(arbitration_id: int, raw, counter: int, nibble: int) -> bytes:
    """The 32 data bytes of an FD frame: raw slots 1..9 (``raw``, up to 9 ints, missing
    ones 0), COUNTER, MODE/ACK, CRC-8 over the identifier and bytes 0..30.

    Raises
    ------
    ValueError
        A slot 1..8 value outside signed 24 bits or slot 9 outside signed 48 bits.
    """
    raw = list(raw) + [0] * (WIDE_SLOT - len(raw))
    if len(raw) != WIDE_SLOT:
        raise ValueError(f"Expected at most {WIDE_SLOT} raw values, got {len(raw)}")
    out = bytearray()
    for v in raw[:8]:
        if not -_I24_MAX - 1 <= v <= _I24_MAX:
            raise ValueError(f"Expected raw values within signed 24 bits, got {v}")
        out += (v % _I24).to_bytes(3, "little")
    if not -_I48_MAX - 1 <= raw[8] <= _I48_MAX:
        raise ValueError(f"Expected a raw slot-9 value within signed 48 bits, got {raw[8]}")
    out += (raw[8] % _I48).to_bytes(6, "little")
    out.append((counter & 0xF) | ((nibble & 0xF) << 4))
    out.append(crc8(bytes((arbitration_id & 0xFF, (arbitration_id >> 8) & 0xFF)) + out))
    return bytes(out)


def unpack_fd(arbitration_id: int, data: bytes) -> tuple[list[int], int, int, bool]:
    """Decode an FD frame into (raw slots 1..9, COUNTER, MODE/ACK, CRC ok)."""
    data = bytes(data)
    raw = [int.from_bytes(data[3 * k: 3 * k + 3], "little", signed=True) for k in range(8)]
    raw.append(int.from_bytes(data[24:30], "little", signed=True))
    ok = (len(data) == FD_LENGTH and
          crc8(bytes((arbitration_id & 0xFF, (arbitration_id >> 8) & 0xFF)) + data[:31])
          == data[31])
    return raw, data[30] & 0xF, data[30] >> 4, ok


def pack_bytes(arbitration_id: int, payload: bytes, counter: int, high: int = 0) -> bytes:
    """8 data bytes of a non-pair frame: ``payload`` (<= 6 bytes), COUNTER (and ``high`` in
    byte 6's high nibble), CRC."""
    head = payload.ljust(6, b"\0") + bytes(((counter & 0xF) | ((high & 0xF) << 4),))
    crc = crc8(bytes((arbitration_id & 0xFF, (arbitration_id >> 8) & 0xFF)) + head)
    return head + bytes((crc,))


def unpack_pair(arbitration_id: int, data: bytes) -> tuple[int, int, int, int, bool]:
    """Decode a pair frame into (raw a, raw b, COUNTER, MODE/ACK, CRC ok)."""
    word = _WORD.unpack(data)[0]
    a = word & 0xFFFFFF
    b = (word >> 24) & 0xFFFFFF
    a -= (a & 0x800000) << 1
    b -= (b & 0x800000) << 1
    ok = crc8(bytes((arbitration_id & 0xFF, (arbitration_id >> 8) & 0xFF)) + data[:7]) == data[7]
    return a, b, (word >> 48) & 0xF, (word >> 52) & 0xF, ok


def check_crc(arbitration_id: int, data: bytes) -> bool:
    """True when byte 7 of ``data`` is the CRC of the identifier and bytes 0..6."""
    return (len(data) == 8 and
            crc8(bytes((arbitration_id & 0xFF, (arbitration_id >> 8) & 0xFF)) + bytes(data[:7])) == data[7])


def pose_to_raw(pose: np.ndarray) -> list[int]:
    """Raw integers (6,) of a pose ``x, y, z, qx, qy, qz, qw`` (m, 1), sign chosen so qw >= 0.

    Used for feedback (POSE_FB): qw is implied, so orientation resolution degrades as qw -> 0.
    """
    p = np.asarray(pose, dtype=float)
    q = p[3:7]
    nq = float(np.linalg.norm(q))
    if not (math.isfinite(nq) and nq > 0.5):
        raise ValueError(f"Expected a unit quaternion, got {q}")
    q = q / nq * (1.0 if p[6] >= 0 else -1.0)      # packed components stay within +-1
    vals = np.concatenate([p[:3], q[:3]]) / POSE_SCALES
    _check_raw(vals, "pose feedback")
    return [int(v) for v in np.rint(vals)]


def raw_to_pose(raw) -> np.ndarray:
    """Pose ``x, y, z, qx, qy, qz, qw`` (7,) from the 6 raw integers of a POSE_FB set."""
    v = np.asarray(raw, dtype=float) * POSE_SCALES
    w = math.sqrt(max(0.0, 1.0 - float(v[3] ** 2 + v[4] ** 2 + v[5] ** 2)))
    return np.concatenate([v, [w]])


def pose_to_raw3(pose: np.ndarray) -> tuple[list[int], int]:
    """Raw integers (6,) and QDROP of a pose command, orientation as the smallest three.

    The largest-magnitude quaternion component (>= 1/2) is left out and made positive, so
    rebuilding it from the other three costs at most ~2x their quantisation (1.25e-7).
    """
    p = np.asarray(pose, dtype=float)
    q = p[3:7]
    nq = float(np.linalg.norm(q))
    if not (math.isfinite(nq) and nq > 0.5):
        raise ValueError(f"Expected a unit quaternion, got {q}")
    q = q / nq
    drop = int(np.argmax(np.abs(q)))
    q = q * (1.0 if q[drop] >= 0 else -1.0)
    rest = np.delete(q, drop)
    vals = np.concatenate([p[:3], rest]) / POSE_SCALES
    _check_raw(vals, "pose command")
    return [int(v) for v in np.rint(vals)], drop


def _check_raw(vals: np.ndarray, what: str) -> None:
    """Refuse raw values that do not fit their signed 24-bit signals (never wrap)."""
    big = np.flatnonzero(~(np.abs(np.rint(vals)) <= _I24_MAX))
    if big.size:
        j = int(big[0])
        raise ValueError(f"{what}: value {j} = {float(vals[j]):.6g} raw does not fit a "
                         f"signed 24-bit signal (|raw| <= {_I24_MAX})")


def raw3_to_pose(raw, drop: int) -> np.ndarray:
    """Pose ``x, y, z, qx, qy, qz, qw`` (7,) from a POSE_CMD set (raw integers, QDROP)."""
    v = np.asarray(raw, dtype=float) * POSE_SCALES
    rest = v[3:6]
    big = math.sqrt(max(0.0, 1.0 - float(np.dot(rest, rest))))
    q = np.insert(rest, drop, big)
    return np.concatenate([v[:3], q])


class DbcProtocol(Protocol):
    """Host side of the ``dbc`` stream.

    Parameters
    ----------
    n_axes : int
        Arm joints, 1..8 (joint space).
    space : {"joint", "pose"}
        Joint angles (JOINT_CMD) or needle poses (POSE_CMD).
    heartbeat_period : float
        Host heartbeat period (s).
    velocity_feedback : bool
        Ask the controller for JOINT_VEL frames too (joint space; more bus load).
    """

    name = "dbc"

    def __init__(self, n_axes: int, space: str = "joint", heartbeat_period: float = 0.05,
                 velocity_feedback: bool = False, axes=None, buffer_depth: int = 0,
                 fd: bool = False) -> None:
        if not 0 <= int(buffer_depth) <= MAX_BUFFER:
            raise ValueError(f"Expected a buffer depth of 0..{MAX_BUFFER} samples, got "
                             f"{buffer_depth}")
        #: Controller-side buffer (samples): 0 applies each set on arrival (version 1).
        self.buffer_depth = int(buffer_depth)
        if space == "joint" and int(n_axes) > MAX_AXES:
            raise ValueError(f"Expected at most {MAX_AXES} axes for the dbc protocol, got {n_axes}")
        super().__init__(n_axes, space, axes)
        self.velocity_feedback = bool(velocity_feedback) and space == "joint"
        self.heartbeat_period = float(heartbeat_period)
        # Stream value j travels in slot self._slot[j] (0-based); slots 0..n-1 are all used.
        self._slot = ([a.dbc_slot - 1 for a in self.axes] if self.axes is not None
                      else list(range(self.n_axes)))
        if space == "joint" and sorted(self._slot) != list(range(self.n_axes)):
            raise ValueError(f"Expected dbc slots 1..{self.n_axes}, got "
                             f"{sorted(s + 1 for s in self._slot)}")
        #: CAN FD layout: one JOINT_CMD_FD / JOINT_FB_FD (/ JOINT_VEL_FD) frame per sample
        #: (joint space; pose streams keep their classic frames).
        self.fd = bool(fd) and space == "joint"
        if self.fd:
            self._n_frames = 1
            self._cmd_base, self._fb_base = JOINT_CMD_FD, JOINT_FB_FD
            self._n_values = self.n_axes
        elif space == "joint":
            self._n_frames = (min(self.n_axes, 8) + 1) // 2 + (self.n_axes == WIDE_SLOT)
            self._cmd_base, self._fb_base = JOINT_CMD, JOINT_FB
            self._n_values = self.n_axes
        else:
            self._n_frames = 3
            self._cmd_base, self._fb_base = POSE_CMD, POSE_FB
            self._n_values = 7
        self._cmd_ids = [self._cmd_base + k for k in range(self._n_frames)]
        # Feedback slots of one set, in sending order: positions, then (optionally) speeds.
        self._fb_ids = {self._fb_base + k: k for k in range(self._n_frames)}
        if self.velocity_feedback:
            vel = JOINT_VEL_FD if self.fd else JOINT_VEL
            self._fb_ids.update({vel + k: self._n_frames + k for k in range(self._n_frames)})
        self._n_slots = len(self._fb_ids)
        self._fb_counter: dict[int, int] = {}
        self._fb_raw = [None] * self._n_slots
        self._fb_meta = [None] * self._n_slots
        self._ctl_counter = 0
        self._stop_counter = 0
        self._next_keepalive = 0.0
        self._status_counter: int | None = None
        self._ctl_command = 0
        self._period_us = 0

    @property
    def capabilities(self) -> Capabilities:
        if self.space == "joint":
            quantum = np.full(self.n_axes, JOINT_SCALE)
        else:
            quantum = np.concatenate([POSE_SCALES, [POSE_SCALES[3]]])
        return Capabilities(self.space, self._n_values, quantum, 16)

    def value_range(self):
        if self.space != "joint":
            return super().value_range()
        lim = np.array([SLOT_RANGE[1] if s == WIDE_SLOT - 1 else SLOT_RANGE[0]
                        for s in self._slot])
        a, b = self.from_device(-lim), self.from_device(lim)
        return np.minimum(a, b), np.maximum(a, b)

    def _raw_slots(self, values) -> list[int]:
        """Raw integers per slot (slot order) of joint values (rad, stream order)."""
        dev = self.to_device(values)
        raw = [0] * (WIDE_SLOT if self.fd else self._n_frames * 2)
        for j, s in enumerate(self._slot):
            raw[s] = int(np.rint(dev[j] / JOINT_SCALE))
        return raw

    def _values_of_slots(self, raw) -> np.ndarray:
        dev = np.array([raw[s] for s in self._slot], dtype=float) * JOINT_SCALE
        return self.from_device(dev)

    # ------------------------------------------------------------------ host frames
    def _control(self, command: int) -> can.Message:
        payload = struct.pack("<BBBHB", command, self.n_axes, 0 if self.space == "joint" else 1,
                              min(self._period_us, 0xFFFF),
                              int(self.velocity_feedback) | (self.buffer_depth << 1))
        data = pack_bytes(HOST_CONTROL, payload, self._ctl_counter, int(self.fd))
        self._ctl_counter = (self._ctl_counter + 1) & 0xF
        return can.Message(arbitration_id=HOST_CONTROL, data=data, is_extended_id=False)

    def bring_up(self, bus, period, link, timeout):
        from sewtwin.errors import HardwareInitError, HardwareTimeoutError

        self._period_us = int(round(period * 1e6))
        self._fb_counter.clear()
        self._fb_meta = [None] * self._n_slots
        self._status_counter = None
        deadline = link.clock.now() + timeout
        have_fb = False
        state = None
        resets = 0
        while link.clock.now() < deadline:
            cmd = 1
            if state in ("FAULT", "ESTOP", "HOLDING") and resets < 3:
                cmd = 3
                resets += 1
            for ev in link.exchange([self._control(cmd)], min(0.05, self.heartbeat_period)):
                if isinstance(ev, Status):
                    state = ev.state
                elif isinstance(ev, Feedback):
                    have_fb = True
                elif isinstance(ev, ProtocolFault) and ev.kind == "estop":
                    raise HardwareInitError(f"controller reports an e-stop: {ev.detail}")
            if state in ("READY", "TRACKING") and have_fb:
                return
        raise HardwareTimeoutError(
            f"dbc controller did not become ready within {timeout:g} s "
            f"(last state {state or 'none received'}, feedback {'yes' if have_fb else 'none'})")

    def command_frames(self, sample, values, hold=False):
        mode = MODE_HOLD if hold else MODE_TRACK
        counter = sample & 0xF
        if self.space == "joint":
            raw = self._raw_slots(values)
        else:
            raw, drop = pose_to_raw3(values)
            mode |= drop << 2
        if self.fd:
            fid = self._cmd_ids[0]
            return [can.Message(arbitration_id=fid, is_extended_id=False, is_fd=True,
                                bitrate_switch=True, data=pack_fd(fid, raw, counter, mode))]
        out = []
        for k, fid in enumerate(self._cmd_ids):
            if k == 4:
                data = pack_wide(fid, raw[8], counter, mode)
            else:
                data = pack_pair(fid, raw[2 * k], raw[2 * k + 1], counter, mode)
            out.append(can.Message(arbitration_id=fid, is_extended_id=False, data=data))
        return out

    def stop_frames(self, reason):
        data = pack_bytes(STOP, bytes((STOP_REASONS.index(reason),)), self._stop_counter)
        self._stop_counter = (self._stop_counter + 1) & 0xF
        return [can.Message(arbitration_id=STOP, data=data, is_extended_id=False)]

    def resume_frames(self):
        return [self._control(3), self._control(1)]

    def keepalive_frames(self, now):
        if now < self._next_keepalive:
            return []
        self._next_keepalive = now + self.heartbeat_period
        return [self._control(0)]

    # ------------------------------------------------------------------ decoding
    def decode(self, msg):
        fid = msg.arbitration_id
        if msg.is_extended_id or msg.is_error_frame:
            return []
        k = self._fb_ids.get(fid)
        if k is not None:
            return self._decode_feedback(k, msg)
        if fid == STATUS:
            if not check_crc(fid, msg.data):
                return [ProtocolFault("e2e", f"STATUS 0x{fid:03X}: CRC mismatch")]
            d = msg.data
            counter = d[6] & 0xF
            if counter == self._status_counter:
                return [ProtocolFault("e2e", "STATUS repeated with the same counter (stale heartbeat)")]
            self._status_counter = counter
            state = STATES[d[0]] if d[0] < len(STATES) else f"STATE{d[0]}"
            fault = FAULTS[d[1]] if d[1] < len(FAULTS) else f"FAULT{d[1]}"
            axis = d[2] if d[2] != 0xFF else -1
            return [Status(state, fault, d[3], msg.timestamp, axis)]
        if fid == ESTOP:
            return [ProtocolFault("estop", f"controller e-stop (source {msg.data[0]})")]
        if fid == STREAM_STATUS:
            if not check_crc(fid, msg.data):
                return [ProtocolFault("e2e", "STREAM_STATUS: CRC mismatch")]
            played, level, under = struct.unpack_from("<HBB", bytes(msg.data))
            return [BufferStatus(played, level, under)]
        return []

    def _decode_feedback(self, k: int, msg) -> list:
        fid = msg.arbitration_id
        size = FD_LENGTH if self.fd else 8
        if len(msg.data) != size:
            return [ProtocolFault("e2e", f"feedback 0x{fid:03X}: {len(msg.data)} bytes, "
                                         f"expected {size}")]
        if self.fd:
            a, counter, ack, ok = unpack_fd(fid, bytes(msg.data))
            b = None
        elif fid in (JOINT_FB + 4, JOINT_VEL + 4):
            a, counter, ack, ok = unpack_wide(fid, bytes(msg.data))
            b = 0
        else:
            a, b, counter, ack, ok = unpack_pair(fid, bytes(msg.data))
        if not ok:
            return [ProtocolFault("e2e", f"feedback 0x{fid:03X}: CRC mismatch")]
        prev = self._fb_counter.get(fid)
        self._fb_counter[fid] = counter
        if prev is not None and counter != (prev + 1) & 0xF:
            what = ("repeated (stale or duplicated)" if counter == prev else
                    "out of order or a frame was lost")
            return [ProtocolFault("e2e", f"feedback 0x{fid:03X}: counter {counter} after {prev}, "
                                         f"expected {(prev + 1) & 0xF}: {what}")]
        self._fb_raw[k] = tuple(a) if self.fd else (a, b)
        self._fb_meta[k] = (counter, ack)
        if k != self._n_slots - 1:
            return []
        metas = set(self._fb_meta)
        if len(metas) != 1 or None in metas:
            self._fb_meta = [None] * self._n_slots
            return [ProtocolFault("e2e", "feedback set incomplete or mixed: frames of different "
                                         "cycles (a frame was lost, delayed or reordered)")]
        if self.fd:                          # one frame holds every slot
            raw, rv = list(self._fb_raw[0]), (list(self._fb_raw[1]) if self._n_slots > 1
                                              else None)
        else:
            raw = [v for pair in self._fb_raw[: self._n_frames] for v in pair]
            rv = [v for pair in self._fb_raw[self._n_frames:] for v in pair]
        self._fb_meta = [None] * self._n_slots
        velocities = None
        if self.space == "joint":
            values = self._values_of_slots(raw)
            if self.velocity_feedback:
                velocities = (self._sign * np.array([rv[s] for s in self._slot], dtype=float)
                              * VELOCITY_SCALE)
        else:
            values = raw_to_pose(raw[:6])
        return [Feedback(values, ack, msg.timestamp, velocities)]

    def frame_set(self, rate_hz, feedback_divider):
        hb = 1.0 / self.heartbeat_period
        # Buffered: after a late period the host catches up with at most one extra set every
        # second period (1.5x the command frames), and the controller adds STREAM_STATUS.
        catch_up = 1.5 if self.buffer_depth else 1.0
        extra = ([FrameSpec("stream status", 8, rate_hz / feedback_divider)]
                 if self.buffer_depth else [])
        size = FD_LENGTH if self.fd else 8
        return extra + [FrameSpec("command", size, rate_hz * self._n_frames * catch_up,
                                  fd=self.fd, brs=self.fd),
                FrameSpec("feedback", size, rate_hz * self._n_slots / feedback_divider,
                          fd=self.fd, brs=self.fd),
                FrameSpec("host heartbeat", 8, hb),
                FrameSpec("controller status", 8, max(hb, 20.0))]
