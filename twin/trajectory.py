"""The Trajectory: the one hand-off type between planner, twin, report and drivers.

File format (design.md; every column with its frame and unit in docs/trajectory.md): CSV
with a header row, one row per sample, SI units::

    t, u, segment, sewing, px, py, pz, x, y, z, qx, qy, qz, qw, theta1..thetaM, feed,
    needle_rate, pqx, pqy, pqz, pqw [, q1..qN after IK]

- ``t`` time since start (s); ``u`` curve parameter of this segment (1); ``segment`` its name;
  ``sewing`` 1 while the needle sews, 0 in transitions.
- ``px, py, pz`` needle position in the template reference frame ``pbase`` (m);
  ``pqx, pqy, pqz, pqw`` needle orientation in pbase, ``R_pbase_needle`` (scalar-last).
- ``x, y, z, qx, qy, qz, qw`` needle pose in the arm base frame ``world`` (m, scalar-last).
- ``theta1..thetaM`` positioner joints (rad); ``feed`` needle speed relative to the template
  (m/s; V while sewing); ``needle_rate`` strokes per minute that keep the stitch length d
  (n = 60 feed / d; 0 in transitions).
- ``q1..qN`` arm joints (rad), present after IK.

JSON carries the same columns plus ``meta`` (cell metadata). Readers ignore unknown columns;
the pbase orientation columns are optional for readers (files written before them load).
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from sewtwin.errors import TrajectoryFileError
from sewtwin.fileio import atomic_write
from sewtwin.transforms import transforms_from_poses

__all__ = ["Trajectory", "BASE_COLUMNS", "PBASE_QUATERNION_COLUMNS", "read_trajectory"]

BASE_COLUMNS = ("t", "u", "segment", "sewing", "px", "py", "pz",
                "x", "y", "z", "qx", "qy", "qz", "qw")
#: Needle orientation in pbase (R_pbase_needle, scalar-last); written after needle_rate,
#: optional to read.
PBASE_QUATERNION_COLUMNS = ("pqx", "pqy", "pqz", "pqw")
_TAIL = ("feed", "needle_rate")
FORMAT_NAME = "sewtwin-trajectory"
FORMAT_VERSION = 1


@dataclass(frozen=True)
class Trajectory:
    """A timed needle trajectory (n samples).

    Attributes
    ----------
    t : (n,) float ndarray, s
        Time since start, strictly increasing.
    u : (n,) float ndarray
        Curve parameter of the sample's segment (transitions: normalised progress 0..1).
    segment : (n,) str ndarray
        Segment name of each sample.
    sewing : (n,) bool ndarray
        True while the needle sews.
    p_pbase : (n, 3) float ndarray, m
        Needle position in the template reference frame.
    p_world : (n, 3) float ndarray, m
        Needle (TCP) position in the arm base frame.
    q_world : (n, 4) float ndarray
        Needle orientation in the arm base frame, scalar-last, sign-continuous.
    theta : (n, m) float ndarray, rad
        Positioner joint angles.
    feed : (n,) float ndarray, m/s
        Needle speed relative to the fabric.
    needle_rate : (n,) float ndarray, strokes/min
        ``60 * feed / d``; 0 in transitions.
    joints : (n, k) float ndarray or None, rad
        Arm joint angles after IK.
    q_pbase : (n, 4) float ndarray or None
        Needle orientation in pbase (``R_pbase_needle``), scalar-last, sign-continuous.
    meta : dict
        Cell metadata (JSON-serialisable): V, T, d, positioner DH, T_world_temp, ...
    """

    t: np.ndarray
    u: np.ndarray
    segment: np.ndarray
    sewing: np.ndarray
    p_pbase: np.ndarray
    p_world: np.ndarray
    q_world: np.ndarray
    theta: np.ndarray
    feed: np.ndarray
    needle_rate: np.ndarray
    joints: np.ndarray | None = None
    meta: dict = field(default_factory=dict)
    q_pbase: np.ndarray | None = None

    def __post_init__(self) -> None:
        conv = {
            "t": (float, (-1,)), "u": (float, (-1,)), "sewing": (bool, (-1,)),
            "p_pbase": (float, (-1, 3)), "p_world": (float, (-1, 3)),
            "q_world": (float, (-1, 4)), "feed": (float, (-1,)),
            "needle_rate": (float, (-1,)),
        }
        for name, (dtype, shape) in conv.items():
            a = np.asarray(getattr(self, name), dtype=dtype)
            if a.ndim != len(shape) or (len(shape) == 2 and a.shape[1] != shape[1]):
                raise ValueError(f"Trajectory.{name}: expected shape {shape}, got {a.shape}")
            object.__setattr__(self, name, a)
        object.__setattr__(self, "segment", np.asarray(self.segment, dtype=str))
        theta = np.asarray(self.theta, dtype=float)
        if theta.ndim == 1:
            theta = theta[:, None]
        object.__setattr__(self, "theta", theta)
        if self.joints is not None:
            object.__setattr__(self, "joints", np.asarray(self.joints, dtype=float))
        n = len(self.t)
        if self.q_pbase is not None:
            qp = np.asarray(self.q_pbase, dtype=float)
            if qp.ndim != 2 or qp.shape[1] != 4:
                raise ValueError(f"Trajectory.q_pbase: expected shape (-1, 4), got {qp.shape}")
            # An optional, derived column (R_pbase_needle follows from q_world and theta): a
            # copy made with dataclasses.replace that re-slices the other columns and not
            # this one drops it instead of failing.
            object.__setattr__(self, "q_pbase", qp if len(qp) == n else None)
        for name in ("u", "segment", "sewing", "p_pbase", "p_world", "q_world", "theta",
                     "feed", "needle_rate") + (("joints",) if self.joints is not None else ()) \
                + (("q_pbase",) if self.q_pbase is not None else ()):
            if len(getattr(self, name)) != n:
                raise ValueError(f"Trajectory.{name}: expected {n} rows, got {len(getattr(self, name))}")

    # ------------------------------------------------------------------ views
    def __len__(self) -> int:
        return len(self.t)

    @property
    def T_world_needle(self) -> np.ndarray:
        """(n, 4, 4) needle poses in the arm base frame."""
        return transforms_from_poses(self.p_world, self.q_world)

    def segment_names(self) -> list[str]:
        """Segment names in order of first appearance."""
        names: list[str] = []
        for s in self.segment:
            if not names or names[-1] != s:
                names.append(str(s))
        return names

    def segment_slice(self, name: str) -> slice:
        """The contiguous sample range of segment ``name``."""
        idx = np.flatnonzero(self.segment == name)
        if idx.size == 0:
            raise KeyError(name)
        return slice(int(idx[0]), int(idx[-1]) + 1)

    def with_joints(self, joints) -> "Trajectory":
        """A copy with arm joint angles ``joints`` (n, k) in rad."""
        return replace(self, joints=np.asarray(joints, dtype=float))

    # --------------------------------------------------------------- columns
    def columns(self) -> dict[str, np.ndarray]:
        """Ordered mapping column name -> (n,) array, as written to files."""
        cols: dict[str, np.ndarray] = {
            "t": self.t, "u": self.u, "segment": self.segment,
            "sewing": self.sewing.astype(int),
            "px": self.p_pbase[:, 0], "py": self.p_pbase[:, 1], "pz": self.p_pbase[:, 2],
            "x": self.p_world[:, 0], "y": self.p_world[:, 1], "z": self.p_world[:, 2],
            "qx": self.q_world[:, 0], "qy": self.q_world[:, 1],
            "qz": self.q_world[:, 2], "qw": self.q_world[:, 3],
        }
        for j in range(self.theta.shape[1]):
            cols[f"theta{j + 1}"] = self.theta[:, j]
        cols["feed"] = self.feed
        cols["needle_rate"] = self.needle_rate
        if self.q_pbase is not None:
            # after the design card's columns, so positional readers of those still work
            for j, c in enumerate(PBASE_QUATERNION_COLUMNS):
                cols[c] = self.q_pbase[:, j]
        if self.joints is not None:
            for j in range(self.joints.shape[1]):
                cols[f"q{j + 1}"] = self.joints[:, j]
        return cols

    # ------------------------------------------------------------------ files
    def write(self, path) -> Path:
        """Write to ``path`` (``.csv`` or ``.json``) atomically; return the path."""
        path = Path(path)
        suffix = path.suffix.lower()
        if suffix not in (".csv", ".json"):
            raise TrajectoryFileError("expected a .csv or .json file name", file=path)
        cols = self.columns()
        if suffix == ".csv":
            with atomic_write(path, "w", newline="") as f:
                w = csv.writer(f)
                w.writerow(list(cols))
                arrays = list(cols.values())
                for i in range(len(self)):
                    w.writerow([_fmt(a[i]) for a in arrays])
        else:
            doc = {
                "format": FORMAT_NAME, "version": FORMAT_VERSION, "meta": self.meta,
                "columns": {k: [_json_value(x) for x in v] for k, v in cols.items()},
            }
            with atomic_write(path, "w") as f:
                json.dump(doc, f)
        return path

    @classmethod
    def read(cls, path) -> "Trajectory":
        """Read a trajectory file written by :meth:`write` (or by hand, same columns)."""
        return read_trajectory(path)


def _fmt(x) -> str:
    if isinstance(x, (str, np.str_)):
        return str(x)
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    return repr(float(x))


def _json_value(x):
    if isinstance(x, (str, np.str_)):
        return str(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    return float(x)


def read_trajectory(path) -> Trajectory:
    """Read and validate a trajectory CSV or JSON file.

    Raises
    ------
    TrajectoryFileError
        Naming the file, the line (CSV) and the column: unreadable file, missing columns,
        non-numeric or non-finite values, time not strictly increasing, non-unit quaternions.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise TrajectoryFileError(f"cannot read trajectory file ({e.__class__.__name__}: {e})",
                                  file=path) from e
    meta: dict = {}
    lines: list[int] | None = None
    if path.suffix.lower() == ".json":
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as e:
            raise TrajectoryFileError(f"not valid JSON: {e.msg}", file=path, line=e.lineno) from e
        if not isinstance(doc, dict) or not isinstance(doc.get("columns"), dict):
            raise TrajectoryFileError("expected a JSON object with a 'columns' mapping",
                                      file=path, field="columns")
        raw = doc["columns"]
        meta = doc.get("meta") or {}
        if not isinstance(meta, dict):
            raise TrajectoryFileError(f"expected 'meta' to be a mapping, got "
                                      f"{type(meta).__name__}", file=path, field="meta")
        for name, col in raw.items():
            if not isinstance(col, list):
                raise TrajectoryFileError(f"expected a list of values, got "
                                          f"{type(col).__name__}", file=path,
                                          field=f"columns.{name}")
        t_len = len(raw.get("t", []))
        for name, col in raw.items():
            if len(col) != t_len:
                raise TrajectoryFileError(f"expected {t_len} values (as many as t), got "
                                          f"{len(col)}", file=path, field=f"columns.{name}")
    else:
        reader = csv.reader(text.splitlines())
        try:
            header = next(reader)
        except StopIteration:
            raise TrajectoryFileError("empty file; expected a CSV header row", file=path,
                                      line=1) from None
        header = [h.strip() for h in header]
        rows = []
        lines = []
        for lineno, row in enumerate(reader, start=2):
            if not row:
                continue
            if len(row) != len(header):
                raise TrajectoryFileError(
                    f"expected {len(header)} values as in the header, got {len(row)}",
                    file=path, line=lineno)
            rows.append(row)
            lines.append(lineno)
        raw = {h: [r[k] for r in rows] for k, h in enumerate(header)}
    missing = [c for c in BASE_COLUMNS + _TAIL if c not in raw]
    if "theta1" not in raw:
        missing.append("theta1")
    csv_file = lines is not None
    if missing:
        # CSV: the header is line 1; JSON: the columns mapping.
        raise TrajectoryFileError(f"missing column(s) {', '.join(missing)}",
                                  file=path, line=1 if csv_file else None,
                                  field="header" if csv_file else "columns")
    n = len(raw["t"])
    if n == 0:
        raise TrajectoryFileError("no samples; expected at least one row",
                                  file=path, line=2 if csv_file else None,
                                  field=None if csv_file else "columns.t")

    def numeric(name: str) -> np.ndarray:
        vals = raw[name]
        if len(vals) != n:                       # never read past a short column
            raise TrajectoryFileError(f"expected {n} values (as many as t), got {len(vals)}",
                                      file=path, field=name)
        out = np.empty(n)
        for i, v in enumerate(vals):
            if isinstance(v, bool):
                raise TrajectoryFileError(f"expected a number, got {v!r}", file=path,
                                          line=lines[i] if lines else None,
                                          field=f"{name}[{i}]")
            try:
                out[i] = float(v)
            except (TypeError, ValueError, OverflowError):
                raise TrajectoryFileError(f"expected a number, got {v!r}", file=path,
                                          line=lines[i] if lines else None,
                                          field=f"{name}[{i}]") from None
            if not math.isfinite(out[i]):
                raise TrajectoryFileError(f"expected a finite number, got {v!r}", file=path,
                                          line=lines[i] if lines else None,
                                          field=f"{name}[{i}]")
        return out

    def count(prefix: str) -> int:
        k = 0
        while f"{prefix}{k + 1}" in raw:
            k += 1
        return k

    t = numeric("t")
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise TrajectoryFileError(f"time must strictly increase; t={t[i]!r} after {t[i - 1]!r}",
                                  file=path, line=lines[i] if lines else None, field=f"t[{i}]")
    sewing = numeric("sewing")
    if not np.all((sewing == 0) | (sewing == 1)):
        i = int(np.flatnonzero((sewing != 0) & (sewing != 1))[0])
        raise TrajectoryFileError("expected 0 or 1", file=path,
                                  line=lines[i] if lines else None, field=f"sewing[{i}]")
    def unit_quaternions(columns, field: str) -> tuple[np.ndarray, np.ndarray]:
        quat = np.column_stack([numeric(c) for c in columns])
        norms = np.linalg.norm(quat, axis=1)
        bad = np.flatnonzero(np.abs(norms - 1) > 1e-6)
        if bad.size:
            i = int(bad[0])
            raise TrajectoryFileError(f"expected a unit quaternion, got norm {norms[i]:.6g}",
                                      file=path, line=lines[i] if lines else None,
                                      field=f"{field}[{i}]")
        return quat, norms

    q, norms = unit_quaternions(("qx", "qy", "qz", "qw"), "qx..qw")
    nq = count("q")
    q_pbase = None
    if all(c in raw for c in PBASE_QUATERNION_COLUMNS):
        q_pbase, pn = unit_quaternions(PBASE_QUATERNION_COLUMNS, "pqx..pqw")
        q_pbase = q_pbase / pn[:, None]
    return Trajectory(
        t=t, u=numeric("u"), segment=np.asarray([str(s) for s in raw["segment"]]),
        sewing=sewing.astype(bool),
        p_pbase=np.column_stack([numeric(c) for c in ("px", "py", "pz")]),
        p_world=np.column_stack([numeric(c) for c in ("x", "y", "z")]),
        q_world=q / norms[:, None],
        theta=np.column_stack([numeric(f"theta{j + 1}") for j in range(count("theta"))]),
        feed=numeric("feed"), needle_rate=numeric("needle_rate"),
        joints=np.column_stack([numeric(f"q{j + 1}") for j in range(nq)]) if nq else None,
        meta=meta, q_pbase=q_pbase,
    )
