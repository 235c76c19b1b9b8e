"""Opening a CAN bus through python-can, and the bus-load arithmetic used before streaming.

:func:`open_bus` passes on only what the caller gave, so python-can's own configuration
(``~/can.conf``, ``can.ini``, the ``CAN_INTERFACE``/``CAN_CHANNEL``/``CAN_BITRATE``/... environment
variables) fills in the rest exactly as it does for python-can's own tools. Any failure becomes
one :class:`sewtwin.errors.HardwareInitError` raised ``from`` the original exception.

Bus load (:func:`frame_bits`, :func:`bus_load`) uses the worst-case bit-stuffing bound for
classic CAN frames (Davis, Burns, Bril, Lukkien 2007: ``g + 8 s + 13 + floor((g + 8 s - 1)/4)``
bits with ``g = 34`` for 11-bit and ``g = 54`` for 29-bit identifiers, including the 3-bit
inter-frame space) and a conservative bound for CAN FD frames (arbitration phase at the
nominal rate, data phase at the data rate, dynamic stuffing plus the fixed stuff bits of the
CRC field).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable

import can

from sewtwin.drivers import unixbus as _unixbus
from sewtwin.errors import HardwareInitError

# ``interface="sewtwin_unix"`` (the loopback bus between processes) without relying on the
# package's entry point being installed.
_unixbus.register()

__all__ = ["open_bus", "FrameSpec", "frame_bits", "frame_time", "bus_load",
           "CAN_FD_LENGTHS"]

#: Payload sizes a CAN FD frame can carry (bytes).
CAN_FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


def open_bus(interface: str | None = None, channel: str | int | None = None,
             bitrate: int | None = None, fd: bool | None = None,
             data_bitrate: int | None = None,
             receive_own_messages: bool | None = None) -> can.BusABC:
    """Open a python-can bus.

    Parameters
    ----------
    interface : str, optional
        Any python-can interface name (``socketcan``, ``pcan``, ``kvaser``, ``vector``,
        ``slcan``, ``gs_usb``, ``virtual``, ...). None: from python-can's config / ``CAN_INTERFACE``.
    channel : str or int, optional
        Interface channel (``can0``, ``PCAN_USBBUS1``, a virtual channel name, ...).
    bitrate : int, optional
        Nominal bit rate (bit/s).
    fd : bool, optional
        Open in CAN FD mode.
    data_bitrate : int, optional
        CAN FD data-phase bit rate (bit/s); passed only when given.
    receive_own_messages : bool, optional
        Passed only when given.

    Returns
    -------
    can.BusABC
        The open bus (a context manager; ``shutdown()`` may be called twice).

    Raises
    ------
    HardwareInitError
        Unknown interface, missing interface driver, or a channel that cannot be opened.
    """
    kwargs: dict = {}
    for key, value in (("interface", interface), ("channel", channel), ("bitrate", bitrate),
                       ("fd", fd), ("data_bitrate", data_bitrate),
                       ("receive_own_messages", receive_own_messages)):
        if value is not None:
            kwargs[key] = value
    what = f"interface={interface or '(config)'} channel={channel if channel is not None else '(config)'}"
    try:
        return can.Bus(**kwargs)
    except can.CanInterfaceNotImplementedError as e:
        raise HardwareInitError(f"cannot open CAN bus {what}: interface not available ({e})") from e
    except (can.CanError, OSError, ValueError, TypeError, ImportError) as e:
        raise HardwareInitError(
            f"cannot open CAN bus {what}: {e.__class__.__name__}: {e}") from e


@dataclass(frozen=True)
class FrameSpec:
    """One frame type of a cyclic frame set.

    Attributes
    ----------
    name : str
        For reports.
    length : int
        Payload bytes.
    rate_hz : float
        Frames of this type per second.
    extended : bool
        29-bit identifier.
    fd : bool
        CAN FD frame.
    brs : bool
        CAN FD bit-rate switch (data phase at the data bit rate).
    """

    name: str
    length: int
    rate_hz: float
    extended: bool = False
    fd: bool = False
    brs: bool = False


def frame_bits(length: int, extended: bool = False, fd: bool = False) -> tuple[int, int]:
    """Worst-case bits of one frame, split into (nominal-rate bits, data-phase bits).

    Parameters
    ----------
    length : int
        Payload bytes (0..8 classic, one of :data:`CAN_FD_LENGTHS` for FD).
    extended : bool
        29-bit identifier.
    fd : bool
        CAN FD frame format.

    Returns
    -------
    (int, int)
        Bits sent at the nominal rate, bits of the FD data phase (0 for classic frames;
        these are sent at the data bit rate only with BRS, else add them to the first).
    """
    if not fd:
        if not 0 <= length <= 8:
            raise ValueError(f"Expected a classic CAN payload of 0..8 bytes, got {length}")
        g = 54 if extended else 34
        return g + 8 * length + 13 + (g + 8 * length - 1) // 4, 0
    if length not in CAN_FD_LENGTHS:
        raise ValueError(f"Expected a CAN FD payload length in {CAN_FD_LENGTHS}, got {length}")
    # Arbitration: SOF, ID, (SRR, IDE, ID ext), RRS, IDE/FDF, res, BRS; tail: CRC delimiter,
    # ACK slot+delimiter, EOF 7, IFS 3.
    arb = 1 + 11 + 1 + 1 + 1 + 1 + 1 + (19 if extended else 0)
    arb_total = arb + (arb - 1) // 4 + 13
    crc = 17 if length <= 16 else 21
    dyn = 1 + 4 + 8 * length          # ESI, DLC, data: dynamically stuffed
    fixed = 4 + crc                   # stuff count + CRC: one fixed stuff bit per 4 bits
    data_total = dyn + (dyn - 1) // 4 + fixed + math.ceil(fixed / 4)
    return arb_total, data_total


def frame_time(length: int, bitrate: float, extended: bool = False, fd: bool = False,
               brs: bool = False, data_bitrate: float | None = None) -> float:
    """Worst-case duration of one frame on the wire (s)."""
    nominal, data = frame_bits(length, extended, fd)
    if fd and brs:
        return nominal / bitrate + data / float(data_bitrate or bitrate)
    return (nominal + data) / bitrate


def bus_load(frames: Iterable[FrameSpec], bitrate: float,
             data_bitrate: float | None = None) -> float:
    """Worst-case fraction of bus time a cyclic frame set occupies (0..1, may exceed 1).

    Parameters
    ----------
    frames : iterable of FrameSpec
        Every periodic frame type on the bus (both directions).
    bitrate : float
        Nominal bit rate (bit/s).
    data_bitrate : float, optional
        CAN FD data-phase bit rate (bit/s) for frames with BRS.
    """
    if bitrate <= 0:
        raise ValueError(f"Expected a positive bitrate, got {bitrate}")
    return sum(f.rate_hz * frame_time(f.length, bitrate, f.extended, f.fd, f.brs, data_bitrate)
               for f in frames)
