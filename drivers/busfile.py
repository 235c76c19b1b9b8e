"""The bus file: every axis of the cell on the CAN bus, configured like a real drive set.

A bus file (YAML; modelled on the conventions of ros2_canopen's ``bus.yml``: a ``master``
section for the host, ``defaults`` inherited by every node, ``nodes`` by name) names each axis
the stream drives: the arm's joints, the positioner's joints and the needle drive, with the
protocol, the node id (``cia402``) or signal slot (``dbc``), the object dictionary, the
scaling to device units, sign, zero offset, limits that override the URDF/cell, SDO writes at
bring-up and the drive's reaction to losing the host. The file for the built-in hat cell ships
as ``drivers/hat_bus.yaml`` and is the default of ``sewtwin stream``.

Every key, its unit and its default are in docs/drivers.md ("The bus file"). A malformed file
raises one :class:`sewtwin.errors.ConfigError` naming file, line, field and what was expected.

Device units
------------
For an axis with ``counts_per_rad = c``, ``sign = s`` and ``zero_offset_rad = z`` the value
sent for a joint angle ``q`` (rad) is ``round(s * (q - z) * c)`` (cia402: position increments
in 0x607A); the ``dbc`` stream carries ``s * (q - z)`` in rad at the DBC signal's resolution.
``counts_per_rad`` may instead be given as ``encoder_counts_per_rev`` and ``gear_ratio``
(motor turns per axis turn): ``c = encoder_counts_per_rev * gear_ratio / (2 pi)``.
"""

from __future__ import annotations

import difflib
import math
from dataclasses import dataclass, field
from pathlib import Path

from sewtwin.errors import ConfigError

__all__ = ["AxisConfig", "BusConfig", "HostLoss", "SdoWrite", "load_bus", "HAT_BUS",
           "default_bus", "ROLES", "HOST_LOSS_REACTIONS", "DBC_SLOTS"]

HAT_BUS = Path(__file__).resolve().parent / "hat_bus.yaml"
ROLES = ("arm", "positioner", "needle")
PROTOCOL_NAMES = ("dbc", "cia402")
#: CiA 402 abort connection option code (0x6007) per reaction name.
HOST_LOSS_REACTIONS = {"none": 0, "fault": 1, "disable_voltage": 2, "quick_stop": 3}
#: dbc slots: 1..8 are 24-bit signals at 1e-6 rad (+-8.388 rad), 9 a 48-bit one (+-1.4e8 rad).
DBC_SLOTS = 9
MAX_BUS_FILE_BYTES = 1 << 20


@dataclass(frozen=True)
class SdoWrite:
    """One SDO download at bring-up: ``index``/``sub_index`` of the drive's dictionary."""

    index: int
    sub_index: int
    value: int | float


@dataclass(frozen=True)
class HostLoss:
    """The drive's own reaction when the host goes silent (cia402).

    Attributes
    ----------
    reaction : str
        One of :data:`HOST_LOSS_REACTIONS` (written to 0x6007 abort connection option code).
    timeout_ms : int
        Heartbeat consumer time for the host's heartbeat (0x1016 sub 1; 0 disables it).
    rpdo_timeout_ms : int
        RPDO1 event timer (0x1400 sub 5) used as a deadline monitor (0: off).
    """

    reaction: str = "quick_stop"
    timeout_ms: int = 150
    rpdo_timeout_ms: int = 0


@dataclass(frozen=True)
class AxisConfig:
    """One axis of the stream.

    Attributes
    ----------
    name : str
        Node name in the bus file (e.g. ``joint_1``, ``needle``).
    role : {"arm", "positioner", "needle"}
    index : int
        1-based joint number within its role (arm q1..qN, positioner theta1..thetaM; 1 for
        the needle).
    protocol : {"dbc", "cia402"}
    node_id : int or None
        CANopen node id 1..127 (cia402).
    dbc_slot : int or None
        Signal slot 1..9 (dbc).
    eds : Path
        EDS/DCF object dictionary of the drive.
    counts_per_rad : float
        Device position increments per radian (cia402).
    sign : int
        +1 or -1: direction of the device against the joint.
    zero_offset_rad : float, rad
        Joint angle at device position 0.
    limits : dict
        Overrides ``lower_rad``, ``upper_rad``, ``max_velocity_rad_s``,
        ``max_acceleration_rad_s2`` (rad, rad/s, rad/s^2) where given.
    sdo : tuple of SdoWrite
        Written at bring-up after sewtwin's own writes.
    host_loss : HostLoss
    heartbeat_ms : int
        Producer heartbeat time written to the drive (0x1017), ms.
    penetration_rad : float, rad
        Needle only: shaft angle at which the needle point enters the fabric (0 = needle at
        its top dead centre; the needle is out of the fabric for shaft angles within
        +-penetration_rad of 0 mod 2 pi).
    emcy_warnings : tuple of int
        EMCY error codes treated as warnings (logged and shown, the stream goes on) even with
        a non-zero error register.
    """

    name: str
    role: str
    index: int
    protocol: str
    node_id: int | None = None
    dbc_slot: int | None = None
    eds: Path | None = None
    counts_per_rad: float = 1e7
    sign: int = 1
    zero_offset_rad: float = 0.0
    limits: dict = field(default_factory=dict)
    sdo: tuple = ()
    host_loss: HostLoss = field(default_factory=HostLoss)
    heartbeat_ms: int = 50
    penetration_rad: float = 2.0
    emcy_warnings: tuple = ()

    @property
    def column(self) -> str:
        """Trajectory column of this axis (``q3``, ``theta1``, ``needle``)."""
        return {"arm": f"q{self.index}", "positioner": f"theta{self.index}",
                "needle": "needle"}[self.role]

    def to_device(self, q: float) -> float:
        """Joint value (rad) -> device value before rounding (counts for cia402)."""
        return self.sign * (q - self.zero_offset_rad)

    def from_device(self, v: float) -> float:
        """Device value (rad, after dividing counts by ``counts_per_rad``) -> joint value."""
        return self.sign * v + self.zero_offset_rad


@dataclass(frozen=True)
class BusConfig:
    """A whole bus file.

    Attributes
    ----------
    path : Path or None
    protocol : str
        The stream's protocol (every axis uses it; see :attr:`AxisConfig.protocol`).
    axes : tuple of AxisConfig
        In stream order: arm joints, positioner joints, needle.
    host_node_id : int
        The host's own CANopen node id (its heartbeat 0x700 + id, consumed by the drives).
    host_heartbeat_ms : int
        Host heartbeat period, ms (cia402 heartbeat, dbc HOST_CONTROL).
    bitrate : int or None
        Nominal bit rate for the bus-load check when the command line gives none, bit/s.
    """

    path: Path | None
    protocol: str
    axes: tuple
    host_node_id: int = 127
    host_heartbeat_ms: int = 50
    bitrate: int | None = None

    def of_role(self, role: str) -> list[AxisConfig]:
        return [a for a in self.axes if a.role == role]

    @property
    def n_arm(self) -> int:
        return len(self.of_role("arm"))

    @property
    def n_positioner(self) -> int:
        return len(self.of_role("positioner"))

    @property
    def has_needle(self) -> bool:
        return bool(self.of_role("needle"))

    def with_protocol(self, protocol: str) -> "BusConfig":
        """The same axes streamed with ``protocol`` (checked: node ids or slots present)."""
        from dataclasses import replace

        for a in self.axes:
            if protocol == "cia402" and a.node_id is None:
                raise ConfigError(f"axis {a.name} has no node_id for the cia402 protocol",
                                  file=self.path, field=f"nodes.{a.name}.node_id")
            if protocol == "dbc" and a.dbc_slot is None:
                raise ConfigError(f"axis {a.name} has no dbc_slot for the dbc protocol",
                                  file=self.path, field=f"nodes.{a.name}.dbc_slot")
        return replace(self, protocol=protocol,
                       axes=tuple(replace(a, protocol=protocol) for a in self.axes))

    def subset(self, n_arm: int, n_positioner: int, needle: bool) -> "BusConfig":
        """Only the axes a trajectory has (refused if the file lacks one of them)."""
        from dataclasses import replace

        want = [("arm", i) for i in range(1, n_arm + 1)] + \
               [("positioner", i) for i in range(1, n_positioner + 1)] + \
               ([("needle", 1)] if needle else [])
        have = {(a.role, a.index): a for a in self.axes}
        missing = [f"{r} {i}" for r, i in want if (r, i) not in have]
        if missing:
            raise ConfigError(f"the bus file names no axis for {', '.join(missing)} "
                              f"(the trajectory has {n_arm} arm joints, {n_positioner} "
                              f"positioner joints{', a needle' if needle else ''})",
                              file=self.path, field="nodes")
        return replace(self, axes=tuple(have[w] for w in want))


def default_bus() -> BusConfig:
    """The shipped bus file of the built-in hat cell."""
    return load_bus(HAT_BUS)


# ---------------------------------------------------------------------------- reading
class _Reader:
    def __init__(self, path: Path, lines: dict) -> None:
        self.path = path
        self.lines = lines

    def err(self, fieldpath: str, msg: str, key: bool = False) -> ConfigError:
        line = self.lines.get(fieldpath + ":key") if key else None
        p = fieldpath
        while line is None and p:
            line = self.lines.get(p)
            p = p.rsplit(".", 1)[0] if "." in p else ""
        return ConfigError(msg, file=self.path, line=line or self.lines.get(""),
                           field=fieldpath or None)

    def mapping(self, v, fp: str, allowed) -> dict:
        if v is None:
            v = {}
        if not isinstance(v, dict):
            raise self.err(fp, f"expected a mapping, got {type(v).__name__}")
        for k in v:
            if not isinstance(k, str) or k not in allowed:
                close = difflib.get_close_matches(str(k), list(allowed), n=1)
                hint = f"; did you mean '{close[0]}'?" if close else \
                    f"; expected one of {', '.join(allowed)}"
                raise self.err(f"{fp}.{k}" if fp else str(k), f"unknown key '{k}'{hint}",
                               key=True)
        return v

    def number(self, v, fp: str, lo: float | None = None, hi: float | None = None,
               positive: bool = False) -> float:
        if isinstance(v, str):
            try:
                v = _angle(v)
            except ValueError:
                raise self.err(fp, f"expected a number, got {v!r}") from None
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise self.err(fp, f"expected a number, got {type(v).__name__} {v!r}")
        try:
            x = float(v)
        except OverflowError:
            raise self.err(fp, "expected a finite number, got a huge integer") from None
        if not math.isfinite(x):
            raise self.err(fp, f"expected a finite number, got {v!r}")
        if positive and x <= 0:
            raise self.err(fp, f"expected a number > 0, got {x!r}")
        if (lo is not None and x < lo) or (hi is not None and x > hi):
            raise self.err(fp, f"expected a number in [{lo if lo is not None else '-inf'}, "
                               f"{hi if hi is not None else 'inf'}], got {x!r}")
        return x

    def integer(self, v, fp: str, lo: int, hi: int) -> int:
        if isinstance(v, str):
            try:
                v = int(v, 0)
            except ValueError:
                raise self.err(fp, f"expected an integer, got {v!r}") from None
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.err(fp, f"expected an integer, got {type(v).__name__} {v!r}")
        if not lo <= v <= hi:
            raise self.err(fp, f"expected an integer in {lo}..{hi}, got {v}")
        return int(v)

    def choice(self, v, fp: str, choices) -> str:
        if not isinstance(v, str) or v not in choices:
            raise self.err(fp, f"expected one of {', '.join(choices)}, got {v!r}")
        return v


def _angle(text: str) -> float:
    """``pi``, ``-pi/2``, ``2*pi/3``, plain numbers (no other names, no calls)."""
    import ast
    import operator

    ops = {ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul,
           ast.Div: operator.truediv}
    if len(text) > 64:
        raise ValueError(text)

    def ev(n):
        if isinstance(n, ast.Expression):
            return ev(n.body)
        if isinstance(n, ast.Constant) and type(n.value) in (int, float):
            return float(n.value)
        if isinstance(n, ast.Name) and n.id == "pi":
            return math.pi
        if isinstance(n, ast.UnaryOp) and isinstance(n.op, (ast.USub, ast.UAdd)):
            return -ev(n.operand) if isinstance(n.op, ast.USub) else ev(n.operand)
        if isinstance(n, ast.BinOp) and type(n.op) in ops:
            return ops[type(n.op)](ev(n.left), ev(n.right))
        raise ValueError(text)
    try:
        return ev(ast.parse(text.strip(), mode="eval"))
    except (SyntaxError, ZeroDivisionError, OverflowError, RecursionError):
        raise ValueError(text) from None


def _read_yaml(path: Path) -> tuple[dict, dict]:
    """Parsed document and field -> line map, through the shared safe reader (size, nesting
    and alias-expansion caps, duplicate keys refused)."""
    from sewtwin.yamlio import load_yaml

    doc = load_yaml(path, what="bus", max_bytes=MAX_BUS_FILE_BYTES)
    if not isinstance(doc.data, dict):
        raise ConfigError("expected a mapping with 'nodes' (and optionally 'format', "
                          "'master', 'defaults')", file=path, line=1)
    return doc.data, doc.lines


_TOP = ("format", "version", "master", "defaults", "nodes")
_MASTER = ("protocol", "node_id", "heartbeat_ms", "bitrate")
_NODE = ("role", "index", "protocol", "node_id", "dbc_slot", "eds", "dcf", "counts_per_rad",
         "encoder_counts_per_rev", "gear_ratio", "sign", "zero_offset_rad", "limits", "sdo",
         "host_loss", "heartbeat_ms", "penetration_rad", "emcy_warnings")
_LIMITS = ("lower_rad", "upper_rad", "max_velocity_rad_s", "max_acceleration_rad_s2")
_HOST_LOSS = ("reaction", "timeout_ms", "rpdo_timeout_ms")
_SDO = ("index", "sub_index", "value")


def load_bus(path) -> BusConfig:
    """Read and validate a bus file.

    Parameters
    ----------
    path : path-like

    Returns
    -------
    BusConfig

    Raises
    ------
    ConfigError
        One line: file, line, field path and what was expected.
    """
    path = Path(path)
    doc, lines = _read_yaml(path)
    r = _Reader(path, lines)
    r.mapping(doc, "", _TOP)
    if "format" in doc and doc["format"] != "sewtwin-bus":
        raise r.err("format", f"expected 'sewtwin-bus', got {doc['format']!r}")
    if "version" in doc and doc["version"] != 1:
        raise r.err("version", f"expected 1, got {doc['version']!r}")
    master = r.mapping(doc.get("master"), "master", _MASTER)
    protocol = r.choice(master.get("protocol", "dbc"), "master.protocol", PROTOCOL_NAMES)
    host_id = r.integer(master.get("node_id", 127), "master.node_id", 1, 127)
    host_hb = r.integer(master.get("heartbeat_ms", 50), "master.heartbeat_ms", 1, 10000)
    bitrate = (r.integer(master["bitrate"], "master.bitrate", 10_000, 8_000_000)
               if "bitrate" in master else None)
    defaults = r.mapping(doc.get("defaults"), "defaults", _NODE)
    nodes = doc.get("nodes")
    if not isinstance(nodes, dict) or not nodes:
        raise r.err("nodes", "expected a mapping of axis name -> settings (at least one)")
    axes = []
    for name, raw in nodes.items():
        fp = f"nodes.{name}"
        r.mapping(raw, fp, _NODE)
        merged = dict(defaults)
        own = raw or {}
        # A node's own scaling replaces the inherited one, whichever form either uses.
        if "counts_per_rad" in own or "encoder_counts_per_rev" in own or "gear_ratio" in own:
            for k in ("counts_per_rad", "encoder_counts_per_rev", "gear_ratio"):
                merged.pop(k, None)
        if "eds" in own or "dcf" in own:
            merged.pop("eds", None)
            merged.pop("dcf", None)
        merged.update(own)

        def where(key, fp=fp, raw=raw):
            return f"{fp}.{key}" if key in (raw or {}) else f"defaults.{key}"
        axes.append(_axis(r, str(name), merged, where, protocol, path))
    _check_axes(r, axes, host_id)
    order = {"arm": 0, "positioner": 1, "needle": 2}
    axes.sort(key=lambda a: (order[a.role], a.index))
    return BusConfig(path, protocol, tuple(axes), host_id, host_hb, bitrate)


def _axis(r: _Reader, name: str, m: dict, where, protocol: str, path: Path) -> AxisConfig:
    if "role" not in m:
        raise r.err(f"nodes.{name}", "missing required key 'role' (arm, positioner or needle)")
    role = r.choice(m["role"], where("role"), ROLES)
    index = r.integer(m.get("index", 1), where("index"), 1, 64)
    proto = r.choice(m.get("protocol", protocol), where("protocol"), PROTOCOL_NAMES)
    node_id = r.integer(m["node_id"], where("node_id"), 1, 127) if "node_id" in m else None
    slot = r.integer(m["dbc_slot"], where("dbc_slot"), 1, DBC_SLOTS) if "dbc_slot" in m else None
    if "eds" in m and "dcf" in m:
        raise r.err(where("dcf"), "expected either 'eds' or 'dcf', not both")
    eds = _resolve("builtin:cia402_drive.eds", path)
    key = "eds" if "eds" in m else ("dcf" if "dcf" in m else None)
    if key is not None:
        if not isinstance(m[key], str) or not m[key].strip():
            raise r.err(where(key), f"expected a file name, got {m[key]!r}")
        eds = _resolve(m[key], path)
        if not eds.is_file():
            raise r.err(where(key), f"expected an existing EDS/DCF file, {eds} not found")
    if "counts_per_rad" in m and ("encoder_counts_per_rev" in m or "gear_ratio" in m):
        raise r.err(where("counts_per_rad"), "expected counts_per_rad or encoder_counts_per_rev "
                                             "(with gear_ratio), not both")
    if "encoder_counts_per_rev" in m or "gear_ratio" in m:
        enc = r.number(m.get("encoder_counts_per_rev", 0), where("encoder_counts_per_rev"),
                       positive=True)
        gear = r.number(m.get("gear_ratio", 1.0), where("gear_ratio"), positive=True)
        cpr = enc * gear / (2 * math.pi)
        cpr_field = where("encoder_counts_per_rev")
    else:
        cpr = r.number(m.get("counts_per_rad", 1e7), where("counts_per_rad"), positive=True)
        cpr_field = where("counts_per_rad")
    if not 1e-3 <= cpr <= 1e12:
        raise r.err(cpr_field, f"expected a scaling of 1e-3..1e12 counts per rad, got {cpr:.6g}")
    sign = m.get("sign", 1)
    if sign not in (1, -1) or isinstance(sign, bool):
        raise r.err(where("sign"), f"expected 1 or -1, got {sign!r}")
    zero = r.number(m.get("zero_offset_rad", 0.0), where("zero_offset_rad"), -1e6, 1e6)
    lim_raw = r.mapping(m.get("limits"), where("limits"), _LIMITS)
    limits = {}
    for k in _LIMITS:
        if k in lim_raw:
            positive = k.startswith("max_")
            limits[k] = r.number(lim_raw[k], f"{where('limits')}.{k}", -1e7, 1e7,
                                 positive=positive)
    if "lower_rad" in limits and "upper_rad" in limits and limits["lower_rad"] >= limits["upper_rad"]:
        raise r.err(f"{where('limits')}.upper_rad",
                    f"expected upper_rad > lower_rad ({limits['lower_rad']!r}), "
                    f"got {limits['upper_rad']!r}")
    sdo_raw = m.get("sdo", [])
    if not isinstance(sdo_raw, list):
        raise r.err(where("sdo"), "expected a list of {index, sub_index, value}")
    sdo = []
    for i, s in enumerate(sdo_raw):
        sp = f"{where('sdo')}[{i}]"
        r.mapping(s, sp, _SDO)
        if "index" not in s or "value" not in s:
            raise r.err(sp, "expected index and value (sub_index defaults to 0)")
        idx = r.integer(s["index"], f"{sp}.index", 0x1000, 0xFFFF)
        sub = r.integer(s.get("sub_index", 0), f"{sp}.sub_index", 0, 255)
        val = s["value"]
        if isinstance(val, bool) or not isinstance(val, (int, float)):
            raise r.err(f"{sp}.value", f"expected a number, got {val!r}")
        if isinstance(val, float) and not math.isfinite(val):
            raise r.err(f"{sp}.value", f"expected a finite number, got {val!r}")
        if idx in (0x6040, 0x6060, 0x1400, 0x1600, 0x1800, 0x1A00, 0x1006, 0x1019, 0x1017,
                   0x1016, 0x6007):
            raise r.err(f"{sp}.index", f"0x{idx:04X} is written by sewtwin itself (set it "
                                       f"through its own bus-file key); expected another object")
        sdo.append(SdoWrite(idx, sub, val))
    hl_raw = r.mapping(m.get("host_loss"), where("host_loss"), _HOST_LOSS)
    hl = HostLoss(
        r.choice(hl_raw.get("reaction", "quick_stop"), f"{where('host_loss')}.reaction",
                 tuple(HOST_LOSS_REACTIONS)),
        r.integer(hl_raw.get("timeout_ms", 150), f"{where('host_loss')}.timeout_ms", 0, 65535),
        r.integer(hl_raw.get("rpdo_timeout_ms", 0), f"{where('host_loss')}.rpdo_timeout_ms",
                  0, 65535))
    hb = r.integer(m.get("heartbeat_ms", 50), where("heartbeat_ms"), 1, 65535)
    pen = r.number(m.get("penetration_rad", 2.0), where("penetration_rad"), 0.1, math.pi - 0.1)
    warn_raw = m.get("emcy_warnings", [])
    if not isinstance(warn_raw, list):
        raise r.err(where("emcy_warnings"), "expected a list of EMCY error codes")
    warns = tuple(r.integer(c, f"{where('emcy_warnings')}[{i}]", 1, 0xFFFF)
                  for i, c in enumerate(warn_raw))
    return AxisConfig(name, role, index, proto, node_id, slot, eds, cpr, int(sign), zero,
                      limits, tuple(sdo), hl, hb, pen, warns)


def _resolve(name: str, bus_path: Path) -> Path:
    if name.startswith("builtin:"):
        return Path(__file__).resolve().parent / name[len("builtin:"):]
    p = Path(name).expanduser()
    return p if p.is_absolute() else (bus_path.parent / p)


def _check_axes(r: _Reader, axes: list[AxisConfig], host_id: int) -> None:
    protos = {a.protocol for a in axes}
    if len(protos) > 1:
        by = {p: [a.name for a in axes if a.protocol == p] for p in sorted(protos)}
        raise r.err("nodes", "expected one protocol for the whole stream (mixing in one "
                             "stream is not supported); got " +
                    "; ".join(f"{p}: {', '.join(n)}" for p, n in by.items()))
    seen: dict = {}
    for a in axes:
        key = (a.role, a.index)
        if key in seen:
            raise r.err(f"nodes.{a.name}.index", f"{a.role} joint {a.index} is already "
                                                 f"axis {seen[key]}")
        seen[key] = a.name
    for role in ("arm", "positioner"):
        idx = sorted(a.index for a in axes if a.role == role)
        if idx != list(range(1, len(idx) + 1)):
            raise r.err("nodes", f"expected {role} joints numbered 1..{len(idx)}, got {idx}")
    if sum(a.role == "needle" for a in axes) > 1:
        raise r.err("nodes", "expected at most one needle axis")
    for attr, what in (("node_id", "node id"), ("dbc_slot", "dbc slot")):
        used: dict = {}
        for a in axes:
            v = getattr(a, attr)
            if v is None:
                continue
            if v in used:
                raise r.err(f"nodes.{a.name}.{attr}", f"{what} {v} is already used by "
                                                      f"{used[v]}")
            used[v] = a.name
    for a in axes:
        if a.node_id is not None and a.node_id == host_id:
            raise r.err(f"nodes.{a.name}.node_id", f"node id {a.node_id} is the host's "
                                                   f"(master.node_id)")
        if a.protocol == "cia402" and a.node_id is None:
            raise r.err(f"nodes.{a.name}", "missing required key 'node_id' (cia402)")
        if a.protocol == "dbc" and a.dbc_slot is None:
            raise r.err(f"nodes.{a.name}", "missing required key 'dbc_slot' (dbc)")
    slots = sorted(a.dbc_slot for a in axes if a.dbc_slot is not None)
    if slots and slots != list(range(1, len(slots) + 1)):
        raise r.err("nodes", f"expected dbc slots 1..{len(slots)} (each once), got {slots}")
