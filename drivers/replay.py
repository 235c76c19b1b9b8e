"""Commands back from a stream log: what the host told every axis, period by period.

:func:`decode_log` reads any python-can log (``can.LogReader``: .log, .blf, .asc, .csv) and
rebuilds the command sets the host sent, with independent decoders: cantools and
``drivers/sewtwin.dbc`` for the ``dbc`` stream, canopen's PDO maps (RPDO1 = controlword 0x6040
+ target position 0x607A, read from the drive's EDS) for ``cia402``. Device values become
joint values with the bus file's scaling, sign and zero offset. The protocol is recognised
from the frames (SYNC 0x080 and RPDOs 0x200 + id: cia402; JOINT_CMD 0x100..: dbc).

Kinematics, stitches and the report are in :mod:`sewtwin.commands.replay` (the CLI), which
has the cell.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np

from sewtwin.errors import ConfigError

__all__ = ["LoggedCommands", "decode_log"]


@dataclass
class LoggedCommands:
    """Command sets decoded from a log.

    Attributes
    ----------
    protocol : {"dbc", "cia402"}
    values : (m, k) ndarray, rad
        Joint values of each command set, in the bus file's stream order (``columns``).
    columns : list of str
        ``q1..``, ``theta1..``, ``needle`` per value column.
    hold : (m,) bool ndarray
        The set belongs to a stop ramp (dbc MODE HOLD; cia402 not the enable-operation
        controlword).
    timestamp : (m,) ndarray, s
        Log time of the last frame of each set.
    frames : int
        Frames read from the log.
    """

    protocol: str
    values: np.ndarray
    columns: list
    hold: np.ndarray
    timestamp: np.ndarray
    frames: int


def _frames(path: Path) -> list:
    try:
        return [m for m in can.LogReader(str(path)) if not m.is_error_frame]
    except (OSError, ValueError, EOFError, UnicodeDecodeError) as e:
        raise ConfigError(f"cannot read the CAN log ({e.__class__.__name__}: {e})",
                          file=path) from e


def decode_log(path, bus) -> LoggedCommands:
    """Decode the command sets of a stream log.

    Parameters
    ----------
    path : path-like
        python-can log file.
    bus : sewtwin.drivers.busfile.BusConfig
        The bus file the stream used (axes, node ids or slots, scaling).

    Returns
    -------
    LoggedCommands

    Raises
    ------
    ConfigError
        Unreadable log, or no command frame of either protocol in it.
    """
    path = Path(path)
    frames = _frames(path)
    # Frames the host sent; CSV logs carry no direction (every frame kept).
    tx = [m for m in frames if not m.is_rx] if any(m.is_rx for m in frames) else frames
    ids = {m.arbitration_id for m in tx}
    if 0x080 in ids and any(0x200 + a.node_id in ids for a in bus.axes if a.node_id):
        return _decode_cia402(tx, bus.with_protocol("cia402"), len(frames), path)
    if any(0x100 <= i <= 0x104 or i == 0x108 for i in ids):
        return _decode_dbc(tx, bus.with_protocol("dbc"), len(frames), path)
    raise ConfigError("no command frames of the dbc (0x100..0x104, CAN FD 0x108) or cia402 "
                      "(RPDO 0x200 + "
                      "node id with SYNC 0x080) stream in this log", file=path)


def _decode_dbc(tx, bus, n_frames: int, path: Path) -> LoggedCommands:
    import cantools

    from sewtwin.drivers.protocols.dbc import DBC_PATH, JOINT_CMD, JOINT_CMD_FD, WIDE_SLOT

    db = cantools.database.load_file(str(DBC_PATH))
    axes = list(bus.axes)
    n = len(axes)
    frame_ids = [JOINT_CMD + k for k in range((min(n, 8) + 1) // 2)]
    if n == WIDE_SLOT:
        frame_ids.append(JOINT_CMD + 4)
    if any(m.arbitration_id == JOINT_CMD_FD for m in tx):
        frame_ids = [JOINT_CMD_FD]                 # CAN FD: one frame carries every slot
    want = set(frame_ids)
    sign = np.array([a.sign for a in axes], dtype=float)
    zero = np.array([a.zero_offset_rad for a in axes])
    rows, hold, stamps = [], [], []
    part: dict = {}
    counter = None
    for m in tx:
        if m.arbitration_id not in want:
            continue
        sig = db.decode_message(m.arbitration_id, m.data, decode_choices=False)
        if counter is not None and sig["COUNTER"] != counter:
            part = {}
        counter = sig["COUNTER"]
        part[m.arbitration_id] = sig
        if len(part) == len(want):
            merged = {k: v for s in part.values() for k, v in s.items()}
            dev = np.array([merged[f"Q{a.dbc_slot}"] for a in axes], dtype=float)
            rows.append(sign * dev + zero)
            hold.append(merged["MODE"] == 2)
            stamps.append(m.timestamp)
            part = {}
            counter = None
    if not rows:
        raise ConfigError("no complete dbc command set in this log", file=path)
    return LoggedCommands("dbc", np.array(rows), [a.column for a in axes], np.array(hold),
                          np.array(stamps), n_frames)


def _decode_cia402(tx, bus, n_frames: int, path: Path) -> LoggedCommands:
    import canopen

    axes = list(bus.axes)
    network = canopen.Network()                   # no bus: PDO maps only decode
    maps = {}
    for k, a in enumerate(axes):
        node = canopen.LocalNode(a.node_id, canopen.import_od(str(a.eds), a.node_id))
        network.add_node(node)
        rpdo = node.rpdo[1]
        rpdo.read(from_od=True)
        if [v.index for v in rpdo.map] != [0x6040, 0x607A]:
            rpdo.clear()
            rpdo.add_variable(0x6040)
            rpdo.add_variable(0x607A)
        maps[0x200 + a.node_id] = (k, rpdo)
    counts = np.array([a.counts_per_rad for a in axes])
    sign = np.array([a.sign for a in axes], dtype=float)
    zero = np.array([a.zero_offset_rad for a in axes])
    latest: dict[int, tuple[int, int]] = {}
    rows, hold, stamps = [], [], []
    for m in tx:
        hit = maps.get(m.arbitration_id)
        if hit is not None:
            k, rpdo = hit
            rpdo.on_message(m.arbitration_id, bytes(m.data), m.timestamp)
            latest[k] = (int(rpdo[0x6040].raw), int(rpdo[0x607A].raw))
        elif m.arbitration_id == 0x080 and len(latest) == len(axes):
            dev = np.array([latest[k][1] for k in range(len(axes))], dtype=float) / counts
            rows.append(sign * dev + zero)
            hold.append(any(latest[k][0] != 0x000F for k in range(len(axes))))
            stamps.append(m.timestamp)
            latest = {}
    if not rows:
        raise ConfigError("no complete cia402 command set (an RPDO from every drive, then "
                          "SYNC) in this log", file=path)
    return LoggedCommands("cia402", np.array(rows), [a.column for a in axes], np.array(hold),
                          np.array(stamps), n_frames)
