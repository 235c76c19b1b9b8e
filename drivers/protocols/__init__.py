"""Streaming protocols, loaded lazily from a registry (like python-can's interface backends).

A protocol turns one control period's command (joint angles or a needle pose) into CAN frames,
decodes what the controller sends back into :class:`Feedback`, :class:`Status` and
:class:`ProtocolFault` events, and knows the frame set it puts on the bus (for the bus-load
check) and its hold/stop sequence. Register a new one by adding ``name -> "module:Class"`` to
:data:`PROTOCOLS`; a protocol whose module fails to import reports a clear error and breaks no
other.
"""

from __future__ import annotations

import importlib
from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import can
import numpy as np

from sewtwin.errors import HardwareInitError

__all__ = ["PROTOCOLS", "get_protocol", "Protocol", "Feedback", "Status", "ProtocolFault",
           "ProtocolWarning", "BufferStatus"]

#: Protocol name -> "module:Class".
PROTOCOLS: dict[str, str] = {
    "dbc": "sewtwin.drivers.protocols.dbc:DbcProtocol",
    "cia402": "sewtwin.drivers.protocols.cia402:Cia402Protocol",
}


def get_protocol(name: str) -> type["Protocol"]:
    """The protocol class registered as ``name``.

    Raises
    ------
    HardwareInitError
        Unknown name, or its module cannot be imported (the original error chained).
    """
    try:
        target = PROTOCOLS[name]
    except KeyError:
        raise HardwareInitError(
            f"unknown protocol {name!r}; expected one of {', '.join(sorted(PROTOCOLS))}") from None
    modname, _, clsname = target.partition(":")
    try:
        return getattr(importlib.import_module(modname), clsname)
    except (ImportError, AttributeError) as e:
        raise HardwareInitError(f"protocol {name!r} ({target}) cannot be loaded: {e}") from e


@dataclass
class Feedback:
    """One complete feedback set from the controller.

    Attributes
    ----------
    values : (n,) ndarray
        Actual joint angles (rad) or actual pose ``x, y, z, qx, qy, qz, qw`` (m, 1).
    ack : int
        Which command the controller last applied, in the protocol's own numbering
        (the 4-bit counter for ``dbc``; the SYNC index mod 256 for ``cia402``).
    timestamp : float
        Receive time (s, ``time.time()`` base) of the last frame of the set.
    """

    values: np.ndarray
    ack: int
    timestamp: float
    velocities: np.ndarray | None = None


@dataclass
class Status:
    """Controller state (heartbeat).

    Attributes
    ----------
    state : str
        ``BOOT``, ``READY``, ``TRACKING``, ``HOLDING``, ``FAULT``, ``ESTOP`` (dbc names; cia402
        maps its state machine onto these).
    fault : str
        ``NONE`` or the controller's fault name.
    boot_id : int
        Changes whenever the controller restarts.
    timestamp : float
        Receive time (s).
    axis : int
        Axis index the fault is about (-1 if none).
    heartbeat : bool
        This event is a heartbeat (resets the heartbeat timeout of ``source``).
    source : int
        Which heartbeat producer (drive index; -1 for a single controller). Each producer has
        its own timeout.
    """

    state: str
    fault: str
    boot_id: int
    timestamp: float
    axis: int = -1
    heartbeat: bool = True
    source: int = -1


@dataclass
class ProtocolFault:
    """Something the protocol layer found wrong in what it received (E2E, EMCY, e-stop...).

    Attributes
    ----------
    kind : str
        Short fault name (``e2e``, ``estop``, ``emcy``, ``reboot``, ...).
    detail : str
        One line for the report.
    """

    kind: str
    detail: str


@dataclass
class BufferStatus:
    """The controller's play-out buffer (dbc buffered mode), after each applied set.

    Attributes
    ----------
    played : int
        Index (low 16 bits) of the sample the controller applied.
    level : int
        Samples buffered after it.
    underruns : int
        Ticks so far (mod 256) at which the buffer was empty.
    """

    played: int
    level: int
    underruns: int


@dataclass
class ProtocolWarning:
    """Something worth showing that does not stop the stream (e.g. an EMCY warning).

    Attributes
    ----------
    detail : str
        One line for the report.
    """

    detail: str


@dataclass
class Capabilities:
    """What the streamer needs to know about a protocol instance."""

    space: str                     # "joint" or "pose"
    n_values: int                  # values per command
    quantum: np.ndarray = field(default_factory=lambda: np.zeros(0))  # per value resolution
    ack_modulus: int = 16          # how the ack numbering wraps


class Protocol(ABC):
    """Base of streaming protocols (host side).

    Parameters
    ----------
    n_axes : int
        Number of arm joints (joint space) — ignored in pose space except for set-up.
    space : {"joint", "pose"}
        Stream joint angles or Cartesian needle poses.
    """

    name: str = ""

    def __init__(self, n_axes: int, space: str = "joint", axes=None) -> None:
        if space not in ("joint", "pose"):
            raise ValueError(f"Expected space 'joint' or 'pose', got {space!r}")
        if int(n_axes) < 1:
            raise ValueError(f"Expected at least one axis, got {n_axes}")
        self.n_axes = int(n_axes)
        self.space = space
        #: Per-axis bus-file settings (:class:`sewtwin.drivers.busfile.AxisConfig`), stream
        #: order; None: axes 1..n with unit sign, no offset, the protocol's default scaling.
        self.axes = list(axes) if axes is not None else None
        if self.axes is not None and space == "joint" and len(self.axes) != self.n_axes:
            raise ValueError(f"Expected {self.n_axes} axis settings, got {len(self.axes)}")
        n = self.n_axes if space == "joint" else 0
        self._sign = np.array([a.sign for a in self.axes][:n] if self.axes else [1.0] * n,
                              dtype=float)
        self._zero = np.array([a.zero_offset_rad for a in self.axes][:n] if self.axes
                              else [0.0] * n, dtype=float)

    # Joint values (rad, stream order) <-> device values (rad, after sign and zero offset).
    def to_device(self, values: np.ndarray) -> np.ndarray:
        """Device-side values (rad) of joint values ``values`` (k,) rad."""
        v = np.asarray(values, dtype=float)
        if self.space != "joint":
            return v
        return self._sign * (v - self._zero)

    def from_device(self, values: np.ndarray) -> np.ndarray:
        """Joint values (rad) of device-side values (k,) rad."""
        v = np.asarray(values, dtype=float)
        if self.space != "joint":
            return v
        return self._sign * v + self._zero

    def value_range(self) -> tuple[np.ndarray, np.ndarray]:
        """Joint values (rad, stream order) the frames can carry: (lower, upper) (k,)."""
        n = self.capabilities.n_values
        return np.full(n, -np.inf), np.full(n, np.inf)

    def columns(self) -> list[str]:
        """Trajectory column of each stream value (``q1``.., ``theta1``.., ``needle``)."""
        if self.space == "pose":
            return ["x", "y", "z", "qx", "qy", "qz", "qw"]
        if self.axes is not None:
            return [a.column for a in self.axes]
        return [f"q{j + 1}" for j in range(self.n_axes)]

    def axis_names(self) -> list[str]:
        """Names of the stream's values (bus-file node names where known)."""
        if self.axes is not None and self.space == "joint":
            return [a.name for a in self.axes]
        if self.space == "pose":
            return ["x", "y", "z", "qx", "qy", "qz", "qw"]
        return [f"q{j + 1}" for j in range(self.n_axes)]

    @property
    @abstractmethod
    def capabilities(self) -> Capabilities:
        """Value count, quantisation and ack numbering."""

    @abstractmethod
    def bring_up(self, bus: can.BusABC, period: float, link, timeout: float) -> "Feedback | None":
        """Take the controller to the state in which it follows cyclic commands.

        Returns the actual position read during set-up, if the protocol reads it there (else
        the streamer waits for the first feedback frame).

        ``link`` is the streamer: ``link.exchange(frames, wait_s)`` sends frames (logged) and
        returns the events decoded during ``wait_s`` s; ``link.send(msg)`` sends one frame;
        ``link.received(msg)`` logs and decodes a frame received by another thread (returns
        its events); ``link.feedback_divider`` is the feedback decimation.
        """

    @abstractmethod
    def command_frames(self, sample: int, values: np.ndarray, hold: bool = False) -> list[can.Message]:
        """Frames for one control period carrying ``values`` (rad or m/1), sample index ``sample``."""

    @abstractmethod
    def stop_frames(self, reason: str) -> list[can.Message]:
        """The frames that end a stream (``reason`` ``end``, ``fault`` or ``user``)."""

    @abstractmethod
    def keepalive_frames(self, now: float) -> list[can.Message]:
        """Host heartbeat frames due at ``now`` (s, perf_counter base), possibly none."""

    @abstractmethod
    def decode(self, msg: can.Message) -> list:
        """Events (:class:`Feedback`, :class:`Status`, :class:`ProtocolFault`) in ``msg``."""

    @abstractmethod
    def frame_set(self, rate_hz: float, feedback_divider: int) -> list:
        """The :class:`sewtwin.drivers.bus.FrameSpec` list this protocol puts on the bus."""

    def ack_of(self, sample: int) -> int:
        """The ack value the controller reports after applying ``sample``."""
        return sample % self.capabilities.ack_modulus

    def heartbeat_sources(self) -> list[int]:
        """Heartbeat producers the host must hear (``Status.source`` values; -1: one
        controller)."""
        return [-1]

    def missing_feedback(self) -> str | None:
        """Why the feedback of the last period is incomplete, or None (checked before sending)."""
        return None

    def resume_frames(self) -> list[can.Message]:
        """Frames that clear a stop so streaming may resume (default none)."""
        return []

    def shutdown(self) -> None:
        """Release what :meth:`bring_up` acquired (safe to call twice)."""
