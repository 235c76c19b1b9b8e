"""CiA 402 drives written from docs/drivers.md ("The cia402 stream") alone, for the contract
tests: one canopen LocalNode per axis (its SDO server and NMT/heartbeat) with the EDS the docs
name, RPDO1 / TPDO1 and the state machine handled here. Perfect followers in CSP.
"""

from __future__ import annotations

import struct
import threading
from pathlib import Path

import canopen

import sewtwin.drivers

EDS = Path(sewtwin.drivers.__file__).resolve().parent / "cia402_drive.eds"

# Statusword values (bits 0..6; bit 4 voltage enabled and bit 9 remote set as a drive does).
SOD, RTSO, SO, OE, QSA, FAULT = 0x0040, 0x0031, 0x0033, 0x0037, 0x0017, 0x0008
REMOTE = 0x0200


class Drive:
    def __init__(self, network, node_id: int, counts: int, start_state: int = SOD,
                 mode_display: int | None = None, abort: dict | None = None,
                 events: dict | None = None):
        """start_state: statusword state at power-up; mode_display: what 0x6061 reads
        (default the mode set); abort: {index: SDO abort code} for writes; events:
        {sync number: ("emcy", code, register) | ("fault",) | ("silent",)}."""
        self.start_state = start_state
        self.mode_display = mode_display
        self.abort = abort or {}
        self.events = events or {}
        self.node = canopen.LocalNode(node_id, str(EDS))
        self.id = node_id
        self.network = network
        self.state = start_state
        self.position = int(counts)
        self.target = int(counts)
        self.mode = 0
        self.last_cw = 0
        self.pending = None
        self.applied: list[int] = []          # position (counts) after each SYNC in OE
        self.controlwords: list[int] = []
        self.sdo_writes: list[tuple[int, int, bytes]] = []
        self.syncs = 0
        self.node.add_read_callback(self._read)
        self.node.add_write_callback(self._write)
        network.add_node(self.node)
        network.subscribe(0x200 + node_id, self._on_rpdo)

    def _read(self, index, subindex, od):
        if index == 0x6041:
            return self.state | REMOTE
        if index == 0x6064:
            return self.position
        if index == 0x6061:
            return self.mode if self.mode_display is None else self.mode_display
        return None

    def _write(self, index, subindex, od, data):
        if index in self.abort:
            raise canopen.SdoAbortedError(self.abort[index])
        self.sdo_writes.append((index, subindex, bytes(data)))
        if index == 0x6040:
            self._controlword(struct.unpack("<H", data)[0])
        elif index == 0x6060:
            self.mode = struct.unpack("<b", data)[0]

    def _controlword(self, cw: int) -> None:
        self.controlwords.append(cw)
        rising_reset = cw & 0x80 and not self.last_cw & 0x80
        self.last_cw = cw
        s = self.state
        if s == FAULT:
            if rising_reset:
                self.state = SOD
            return
        if not cw & 0x02:                                  # disable voltage
            self.state = SOD
        elif not cw & 0x04:                                # quick stop
            self.state = QSA if s == OE else SOD
        elif cw & 0x0F == 0x06:                            # shutdown
            if s in (SOD, SO, OE):
                self.state = RTSO
        elif cw & 0x0F == 0x07:                            # switch on / disable operation
            if s in (RTSO, OE):
                self.state = SO
        elif cw & 0x0F == 0x0F:                            # enable operation
            if s in (SO, QSA):
                self.target = self.position
                self.state = OE

    def _on_rpdo(self, can_id, data, timestamp):
        cw, target = struct.unpack("<Hi", bytes(data))
        self.pending = (cw, target)

    def on_sync(self) -> None:
        if self.node.nmt.state != "OPERATIONAL":
            return
        self.syncs += 1
        if self.pending is not None:
            cw, target = self.pending
            self.pending = None
            self._controlword(cw)
            if self.state == OE:
                self.target = target
        if self.state == OE:
            self.position = self.target
            self.applied.append(self.position)
        ev = self.events.get(len(self.applied)) if self.state == OE else None
        if ev is not None:
            del self.events[len(self.applied)]
            if ev[0] == "emcy":
                self.node.emcy.send(ev[1], ev[2])
            elif ev[0] == "fault":
                self.state = FAULT
            elif ev[0] == "silent":
                self.node.nmt.stop_heartbeat()
        ttype = self.node.data_store.get(0x1800, {}).get(2)
        divider = ttype[0] if ttype else 1
        if 1 <= divider <= 240 and self.syncs % divider == 0:
            self.network.send_message(0x180 + self.id,
                                      struct.pack("<Hi", self.state | REMOTE, self.position))


class Cia402Drives:
    """Drives on one python-can virtual channel; ``counts`` the initial device positions."""

    def __init__(self, channel: str, node_ids, counts, host_id: int = 127, per_drive=None):
        """per_drive: {node id: Drive keyword arguments} (faults, start states)."""
        self.network = canopen.Network()
        self.network.connect(interface="virtual", channel=channel)
        per_drive = per_drive or {}
        self.drives = [Drive(self.network, i, c, **per_drive.get(i, {}))
                       for i, c in zip(node_ids, counts)]
        self.sync_count: list[int] = []
        self.network.subscribe(0x080, self._on_sync)
        self.host_heartbeats: list[tuple[float, bytes]] = []
        self.network.subscribe(0x700 + host_id, self._on_host_hb)
        self._lock = threading.Lock()

    def _on_host_hb(self, can_id, data, timestamp):
        self.host_heartbeats.append((timestamp, bytes(data)))

    def _on_sync(self, can_id, data, timestamp):
        with self._lock:
            self.sync_count.append(data[0] if len(data) else -1)
            for d in self.drives:
                d.on_sync()

    def __enter__(self):
        for d in self.drives:
            # Boot-up: the drive is in PRE-OPERATIONAL after it.
            d.node.nmt.state = "PRE-OPERATIONAL"
            self.network.send_message(0x700 + d.id, [0])
        return self

    def __exit__(self, *exc):
        for d in self.drives:
            d.node.nmt.stop_heartbeat()
        self.network.disconnect()
