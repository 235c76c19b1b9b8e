"""A dbc controller written from docs/drivers.md ("The dbc stream") alone, for the contract tests.

It knows nothing of sewtwin.drivers: frames are encoded and decoded with cantools from
drivers/sewtwin.dbc, the CRC is crccheck's CRC-8/AUTOSAR, and it runs as a thread on
python-can's virtual bus. A perfect follower: the actual position is the applied command.
"""

from __future__ import annotations

import math
import os
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import can
import cantools
from crccheck.crc import Crc8Autosar

import sewtwin.drivers

# docs/drivers.md: "The dbc stream (`drivers/sewtwin.dbc`)", shipped inside sewtwin.drivers.
DBC_PATH = Path(sewtwin.drivers.__file__).resolve().parent / "sewtwin.dbc"

BOOT, READY, TRACKING, HOLDING, FAULT, ESTOP = range(6)
FAULT_NONE, FAULT_WATCHDOG, FAULT_E2E = 0, 1, 2


def crc8(arbitration_id: int, payload: bytes) -> int:
    """CRC-8/AUTOSAR over the identifier (2 bytes little-endian) and the payload."""
    return Crc8Autosar.calc(arbitration_id.to_bytes(2, "little") + payload)


@dataclass
class Record:
    """What the controller saw."""

    host_control: list = field(default_factory=list)   # decoded HOST_CONTROL dicts
    applied: list = field(default_factory=list)        # (COUNTER, MODE, [device rad per slot])
    stops: list = field(default_factory=list)          # STOP REASON values
    e2e_errors: list = field(default_factory=list)
    first_command_at: float | None = None
    ignored: int = 0                                   # command sets while not READY/TRACKING
    order: list = field(default_factory=list)          # ("host_control"|"command"|"stop", t)


class DbcController:
    """The controller of docs/drivers.md, "What a dbc controller must send".

    Parameters
    ----------
    channel : str
        python-can virtual channel.
    initial : sequence of float
        Device values (rad, after the bus file's sign and zero offset) per slot 1..n.
    """

    def __init__(self, channel: str, initial, status_period_s: float = 0.02,
                 misbehave: str | None = None, at: int = 100):
        self.db = cantools.database.load_file(str(DBC_PATH))
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.actual = [float(v) for v in initial]
        self.n_axes = len(self.actual)
        self.state = READY
        self.fault = FAULT_NONE
        self.boot_id = 7
        self.status_counter = 0
        self.fb_counter = 0
        self.last_ack = 0
        self.period_s = 0.004
        self.buffer_depth = 0
        self.fd = False
        self.space = 0                     # 0 joint, 1 pose (HOST_CONTROL SPACE)
        self.divider_count = 0
        self.status_period_s = status_period_s
        # misbehave: "estop" (ESTOP frame, state ESTOP), "silent" (heartbeat stops),
        # "no-status" (STATUS stops, feedback goes on), "following" (axis 1 reported 0.2 rad off) after `at` applied sets.
        self.misbehave = misbehave
        self.at = at
        self._silent = False
        self._no_status = False
        self._signalled = False
        self._held_status = None
        self._stale = False
        self._bad_crc = False
        self.rec = Record()
        self._pending: dict[int, tuple[int, int, list]] = {}
        self._last_counter: dict[int, int] = {}
        self._buffer: list = []
        self._playing = False
        self._draining = False
        self._next_tick = None
        self._empty_ticks = 0
        self._played = -1
        self._arrived = 0
        self._underruns = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    # -- frames ---------------------------------------------------------------
    def _send(self, name: str, signals: dict) -> None:
        if self._silent:
            return
        msg = self.db.get_message_by_name(name)
        data = bytearray(msg.encode({**signals, "CRC": 0}, strict=False))
        data[-1] = crc8(msg.frame_id, bytes(data[:-1]))
        if self._bad_crc and name.startswith("JOINT_FB"):
            data[-1] ^= 0x01
        fd = len(data) > 8
        self.bus.send(can.Message(arbitration_id=msg.frame_id, data=bytes(data),
                                  is_extended_id=False, is_fd=fd, bitrate_switch=fd))

    def _cmd_frames(self) -> list[int]:
        n = self.n_axes
        ids = [0x100 + k for k in range(math.ceil(min(n, 8) / 2))]
        if n == 9:
            ids.append(0x104)
        return ids

    def _send_status(self) -> None:
        if self._no_status:
            return
        if not self._stale:                            # stale: the counter stops advancing
            self.status_counter = (self.status_counter + 1) % 16
        self._send("STATUS", {"STATE": self.state, "FAULT": self.fault, "FAULT_AXIS": 0,
                              "BOOT_ID": self.boot_id, "COUNTER": self.status_counter})

    def _send_feedback(self) -> None:
        self.fb_counter = (self.fb_counter + 1) % 16
        if self.space == 1:
            x, y, z, qx, qy, qz, qw = self.actual[:7]
            if qw < 0:                                  # QW >= 0 implied
                qx, qy, qz = -qx, -qy, -qz
            base = {"COUNTER": self.fb_counter, "ACK": self.last_ack}
            self._send("POSE_FB_1", {**base, "X_ACT": x, "Y_ACT": y})
            self._send("POSE_FB_2", {**base, "Z_ACT": z, "QX_ACT": qx})
            self._send("POSE_FB_3", {**base, "QY_ACT": qy, "QZ_ACT": qz})
            return
        if self.fd:
            sig = {"COUNTER": self.fb_counter, "ACK": self.last_ack}
            for j in range(9):
                sig[f"Q{j + 1}_ACT"] = self.actual[j] if j < self.n_axes else 0.0
            self._send("JOINT_FB_FD", sig)
            return
        for fid in self._cmd_frames():
            k = fid - 0x100
            msg = self.db.get_message_by_frame_id(0x180 + k)
            sig = {"COUNTER": self.fb_counter, "ACK": self.last_ack}
            if k == 4:
                sig["Q9_ACT"] = self.actual[8]
            else:
                for j in (2 * k, 2 * k + 1):
                    sig[f"Q{j + 1}_ACT"] = self.actual[j] if j < self.n_axes else 0.0
            self._send(msg.name, sig)

    def _set_state(self, state: int) -> None:
        if state != self.state:
            self.state = state
            self._send_status()

    # -- protocol -------------------------------------------------------------
    def _on_frame(self, m: can.Message) -> None:
        fid = m.arbitration_id
        try:
            msg = self.db.get_message_by_frame_id(fid)
        except KeyError:
            return
        if msg.senders != ["HOST"]:
            return
        data = bytes(m.data)
        if crc8(fid, data[:-1]) != data[-1]:
            self.rec.e2e_errors.append(("crc", fid))
            self._fault(FAULT_E2E)
            return
        sig = msg.decode(data, decode_choices=False, scaling=True)
        now = time.monotonic()
        if msg.name == "HOST_CONTROL":
            self.rec.host_control.append(dict(sig))
            self.rec.order.append(("host_control", now))
            self.period_s = sig["PERIOD_US"] * 1e-6 or self.period_s
            self.buffer_depth = int(sig["BUFFER_DEPTH"])
            self.fd = bool(sig["FD"])
            self.space = int(sig["SPACE"])
            if sig["COMMAND"] == 3 and self.state in (FAULT, ESTOP, HOLDING):
                self.fault = FAULT_NONE
                self._set_state(READY)
            return
        if msg.name == "STOP":
            self.rec.stops.append(int(sig["REASON"]))
            self.rec.order.append(("stop", now))
            if sig["REASON"] == 1:
                self._buffer.clear()
                self._set_state(HOLDING)
            elif self.buffer_depth and (self._buffer or self._playing):
                self._draining = True
                self._playing = True
            else:
                self._set_state(HOLDING)
            return
        if msg.name.startswith("POSE_CMD_") and self.space == 1:
            self._on_pose_command(fid, sig, now)
        elif msg.name == "JOINT_CMD_FD" and self.fd:
            self._on_fd_command(fid, sig, now)
        elif msg.name.startswith("JOINT_CMD_") and msg.name != "JOINT_CMD_FD" and not self.fd:
            self._on_command(fid, sig, now)

    def _counted(self, fid: int, sig: dict, now: float) -> int | None:
        """A command frame's COUNTER, checked +1 mod 16 against the frame's last one (the
        first command is recorded); None after an E2E fault."""
        counter = int(sig["COUNTER"])
        prev = self._last_counter.get(fid)
        if prev is not None and counter != (prev + 1) % 16:
            self.rec.e2e_errors.append(("counter", fid, prev, counter))
            self._fault(FAULT_E2E)
            return None
        self._last_counter[fid] = counter
        if self.rec.first_command_at is None:
            self.rec.first_command_at = now
            self.rec.order.append(("command", now))
        return counter

    def _on_command(self, fid: int, sig: dict, now: float) -> None:
        counter = self._counted(fid, sig, now)
        if counter is None:
            return
        k = fid - 0x100
        values = ([sig["Q9"]] if k == 4 else [sig[f"Q{2 * k + 1}"], sig[f"Q{2 * k + 2}"]])
        self._pending[fid] = (counter, int(sig["MODE"]), values)
        ids = self._cmd_frames()
        if fid != ids[-1] or any(i not in self._pending for i in ids):
            return
        sets = [self._pending.pop(i) for i in ids]
        if len({s[0] for s in sets}) != 1:
            self.rec.e2e_errors.append(("mixed set", [s[0] for s in sets]))
            self._fault(FAULT_E2E)
            return
        flat = [v for s in sets for v in s[2]][: self.n_axes]
        self._accept((counter, sets[0][1], flat), now)

    def _on_pose_command(self, fid: int, sig: dict, now: float) -> None:
        """Pose space: POSE_CMD_1..3 = (X, Y), (Z, QA), (QB, QC); QDROP names the left-out
        largest quaternion component, sent positive (docs/drivers.md, DBC comments)."""
        counter = self._counted(fid, sig, now)
        if counter is None:
            return
        self._pending[fid] = (counter, sig)
        if fid != 0x112 or any(i not in self._pending for i in (0x110, 0x111, 0x112)):
            return
        (c1, s1), (c2, s2), (c3, s3) = (self._pending.pop(i) for i in (0x110, 0x111, 0x112))
        if not c1 == c2 == c3 or not s1["QDROP"] == s2["QDROP"] == s3["QDROP"]:
            self.rec.e2e_errors.append(("mixed pose set", c1, c2, c3))
            self._fault(FAULT_E2E)
            return
        others = [s2["QA"], s3["QB"], s3["QC"]]
        drop = int(s1["QDROP"])
        big = math.sqrt(max(0.0, 1.0 - sum(v * v for v in others)))
        quat = others[:drop] + [big] + others[drop:]
        self._accept((c1, int(s1["MODE"]), [s1["X"], s1["Y"], s2["Z"], *quat]), now)

    def _on_fd_command(self, fid: int, sig: dict, now: float) -> None:
        """CAN FD layout: every slot of one sample in JOINT_CMD_FD (a set in one frame)."""
        counter = self._counted(fid, sig, now)
        if counter is None:
            return
        values = [sig[f"Q{j + 1}"] for j in range(self.n_axes)]
        self._accept((counter, int(sig["MODE"]), values), now)

    def _accept(self, entry, now: float) -> None:
        if self.state not in (READY, TRACKING):
            self.rec.ignored += 1
            return
        if self.buffer_depth:
            self._buffer.append((self._arrived, entry))
            self._arrived += 1
            if not self._playing and len(self._buffer) >= self.buffer_depth:
                self._playing = True
                self._next_tick = now
        else:
            self._apply(entry)
            self._after_apply()

    def _apply(self, entry) -> None:
        counter, mode, values = entry
        self.actual = list(values)
        self.last_ack = counter
        self.rec.applied.append(entry)
        self._set_state(TRACKING)
        if self.misbehave and len(self.rec.applied) >= self.at:
            if self.misbehave == "following":
                self.actual[0] += 0.2
            elif self.misbehave == "silent":
                self._silent = True
            elif self.misbehave == "no-status":
                self._no_status = True
            elif self.misbehave == "stale-status":
                self._stale = True
            elif self.misbehave == "bad-crc":
                self._bad_crc = True
            elif self.misbehave == "reboot" and self.boot_id == 7:
                self.boot_id = 8                       # a restart: new BOOT_ID
                self._send_status()
            elif self.misbehave == "sigint" and not self._silent and not self._signalled:
                # The user's Ctrl-C, while the stream certainly runs.
                self._signalled = True
                os.kill(os.getpid(), signal.SIGINT)
            elif self.misbehave == "estop" and self.state != ESTOP:
                self._send("ESTOP", {"SOURCE": 1, "COUNTER": 0})
                self._set_state(ESTOP)

    def _after_apply(self, played=None) -> None:
        self.divider_count += 1
        divider = 1
        if self.divider_count % divider == 0:
            self._send_feedback()
            if self.buffer_depth:
                status = {"PLAYED": played % 65536, "LEVEL": len(self._buffer),
                          "UNDERRUNS": self._underruns % 256, "COUNTER": self.fb_counter}
                if self.misbehave == "late-stream-status":
                    # Each STREAM_STATUS one set late (after the next feedback set): what a
                    # host sees when its drain ends between a feedback set and its status.
                    status, self._held_status = self._held_status, status
                    if status is None:
                        return
                self._send("STREAM_STATUS", status)

    def _tick(self, now: float) -> None:
        while self._playing and self._next_tick is not None and now >= self._next_tick:
            self._next_tick += self.period_s
            if self._buffer:
                self._empty_ticks = 0
                number, entry = self._buffer.pop(0)
                self._apply(entry)
                self._after_apply(played=number)
            else:
                if self._draining:
                    if self._held_status is not None:
                        self._send("STREAM_STATUS", self._held_status)
                        self._held_status = None
                    self._playing = False
                    self._draining = False
                    self._set_state(HOLDING)
                    return
                if self._held_status is not None:          # late by a tick at most
                    self._send_feedback()                      # a status follows a set
                    self._held_status["COUNTER"] = self.fb_counter
                    self._send("STREAM_STATUS", self._held_status)
                    self._held_status = None
                    continue
                self._underruns += 1
                self._empty_ticks += 1

    def _fault(self, code: int) -> None:
        self.fault = code
        self._buffer.clear()
        self._playing = False
        self._set_state(FAULT)

    def _run(self) -> None:
        next_status = time.monotonic()
        while not self._stop.is_set():
            m = self.bus.recv(timeout=0.0005)
            now = time.monotonic()
            while m is not None:
                self._on_frame(m)
                m = self.bus.recv(timeout=0)
            self._tick(now)
            if now >= next_status:
                next_status = now + self.status_period_s
                self._send_status()
                if self.state != TRACKING:
                    self._send_feedback()

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(5)
        self.bus.shutdown()
