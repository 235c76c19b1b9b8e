"""Fiducial marker layout on the template: which ChArUco boards and ArUco markers sit where.

A layout file (YAML) lists ChArUco boards and single ArUco markers, each with its pose in the
template reference frame pbase. Every detectable point (a ChArUco chessboard corner or an
ArUco marker corner) gets a global point index into :attr:`MarkerLayout.points_pbase`, so a
detection in an image becomes a list of ``(point index, pixel)`` pairs for the solver.

Frames (OpenCV's own conventions, so object points come straight from OpenCV):

- a ChArUco board frame has its origin at the board's outer top-left corner, x along the
  columns, y along the rows (down the printed sheet), z into the board (away from a viewer);
- a single marker frame has its origin at the marker centre with the same axes (x right,
  y down, z into the marker); its corners are in OpenCV's clockwise order, top-left first.

A board lying face up on a plate whose normal is pbase +z therefore has z_board = -z_pbase.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from sewtwin.calibration import _fields as F
from sewtwin.errors import ConfigError
from sewtwin.transforms import apply_transform
from sewtwin.yamlio import load_yaml

__all__ = [
    "BoardSpec", "MarkerSpec", "MarkerLayout", "load_layout", "layout_to_yaml",
    "DEFAULT_LAYOUT", "aruco_dictionary",
]

DEFAULT_LAYOUT = Path(__file__).with_name("examples") / "hat_markers.yaml"


def aruco_dictionary(name: str, *, file=None, field: str | None = None):
    """The predefined OpenCV ArUco dictionary called ``name`` (e.g. ``"DICT_4X4_100"``).

    Raises
    ------
    sewtwin.errors.ConfigError
        Unknown dictionary name.
    """
    import cv2

    code = getattr(cv2.aruco, str(name), None)
    if not str(name).startswith("DICT_") or not isinstance(code, int):
        raise ConfigError(f"expected an OpenCV ArUco dictionary name like DICT_4X4_100, "
                          f"got {name!r}", file=file, field=field)
    return cv2.aruco.getPredefinedDictionary(code)


@dataclass(frozen=True)
class BoardSpec:
    """One ChArUco board.

    Attributes
    ----------
    name : str
    dictionary : str
        OpenCV dictionary name.
    squares : (int, int)
        Columns (board x) and rows (board y). Use an odd row count: OpenCV changed the
        pattern of even-row boards in 4.6 and a mismatch silently yields no corners.
    square_m, marker_m : float
        Chessboard square side and marker side, m.
    first_id : int
        Marker ids are ``first_id .. first_id + n_markers - 1`` in OpenCV's board order.
    T_pbase_board : (4, 4) ndarray
        Board frame (see module doc) in pbase, m.
    margin_m : float
        White margin printed around the squares, m (sheets and renderers only).
    """

    name: str
    dictionary: str
    squares: tuple[int, int]
    square_m: float
    marker_m: float
    first_id: int
    T_pbase_board: np.ndarray
    margin_m: float = 0.005

    @property
    def n_markers(self) -> int:
        return (self.squares[0] * self.squares[1]) // 2

    @property
    def ids(self) -> np.ndarray:
        """Marker ids (k,) in OpenCV's board order."""
        return np.arange(self.first_id, self.first_id + self.n_markers)

    @property
    def size_m(self) -> tuple[float, float]:
        """Printed width and height of the squares area, m."""
        return self.squares[0] * self.square_m, self.squares[1] * self.square_m

    def cv_board(self):
        """The :class:`cv2.aruco.CharucoBoard` of this board."""
        import cv2

        return cv2.aruco.CharucoBoard(self.squares, self.square_m, self.marker_m,
                                      aruco_dictionary(self.dictionary),
                                      self.ids.astype(np.int32))

    def corners_board(self) -> np.ndarray:
        """Chessboard (ChArUco) corners in the board frame, (c, 3) m, in ChArUco id order."""
        return np.asarray(self.cv_board().getChessboardCorners(), dtype=float).reshape(-1, 3)


@dataclass(frozen=True)
class MarkerSpec:
    """One single ArUco marker.

    Attributes
    ----------
    id : int
    dictionary : str
    size_m : float
        Side of the black square, m.
    T_pbase_marker : (4, 4) ndarray
        Marker frame (centre, x right, y down, z into the marker) in pbase, m.
    """

    id: int
    dictionary: str
    size_m: float
    T_pbase_marker: np.ndarray

    def corners_marker(self) -> np.ndarray:
        """The 4 corners (4, 3) in the marker frame, OpenCV's clockwise order, m."""
        h = self.size_m / 2
        return np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], dtype=float)


@dataclass(frozen=True)
class MarkerLayout:
    """All fiducials on the template and the global point table.

    Attributes
    ----------
    name : str
    boards : tuple of BoardSpec
    markers : tuple of MarkerSpec
    points_pbase : (N, 3) ndarray, m
        Every detectable point in pbase: first each board's ChArUco corners (board order,
        then ChArUco id order), then 4 corners per single marker.
    board_offsets : tuple of int
        Index of each board's first point in ``points_pbase``.
    marker_offsets : tuple of int
        Index of each single marker's first corner in ``points_pbase``.
    path : Path or None
    """

    name: str
    boards: tuple[BoardSpec, ...]
    markers: tuple[MarkerSpec, ...]
    points_pbase: np.ndarray
    board_offsets: tuple[int, ...]
    marker_offsets: tuple[int, ...]
    path: Path | None = None
    point_labels: tuple[str, ...] = field(default_factory=tuple)

    @property
    def dictionaries(self) -> tuple[str, ...]:
        """Dictionary names used, in first-use order."""
        seen: list[str] = []
        for item in (*self.boards, *self.markers):
            if item.dictionary not in seen:
                seen.append(item.dictionary)
        return tuple(seen)

    def is_planar(self, tol_m: float = 1e-6) -> bool:
        """True if all points lie in one plane (then a single view has two IPPE poses)."""
        p = self.points_pbase - self.points_pbase.mean(axis=0)
        return bool(np.linalg.svd(p, compute_uv=False)[-1] / np.sqrt(len(p)) < tol_m)


def build_layout(name: str, boards, markers, path=None) -> MarkerLayout:
    """Assemble a :class:`MarkerLayout` and its point table; checks ids are unique.

    Raises
    ------
    sewtwin.errors.ConfigError
        The same (dictionary, id) used twice, an id outside its dictionary, or a board whose
        markers are larger than its squares.
    """
    used: dict[tuple[str, int], str] = {}
    pts, labels, b_off, m_off = [], [], [], []
    n = 0
    for i, b in enumerate(boards):
        where = f"boards[{i}]"
        if b.marker_m >= b.square_m:
            raise ConfigError(f"expected marker_m < square_m, got {b.marker_m} >= {b.square_m}",
                              file=path, field=where)
        if min(b.squares) < 2:
            raise ConfigError(f"expected at least 2x2 squares, got {list(b.squares)}",
                              file=path, field=f"{where}.squares")
        if b.squares[1] % 2 == 0:
            raise ConfigError(f"expected an odd number of rows, got {b.squares[1]}: OpenCV "
                              f"changed the pattern of even-row ChArUco boards in 4.6, so a "
                              f"board printed by one version gives no corners in another",
                              file=path, field=f"{where}.squares")
        dict_size = len(aruco_dictionary(b.dictionary, file=path,
                                         field=f"{where}.dictionary").bytesList)
        for mid in b.ids:
            key = (b.dictionary, int(mid))
            if key in used:
                raise ConfigError(f"duplicate marker id {mid} ({b.dictionary}): also used by "
                                  f"{used[key]}", file=path, field=where)
            if mid >= dict_size:
                raise ConfigError(f"marker id {mid} outside {b.dictionary} (0..{dict_size - 1})",
                                  file=path, field=where)
            used[key] = where
        c = apply_transform(b.T_pbase_board, b.corners_board())
        b_off.append(n)
        pts.append(c)
        labels += [f"{b.name}:c{j}" for j in range(len(c))]
        n += len(c)
    for i, m in enumerate(markers):
        where = f"markers[{i}]"
        dict_size = len(aruco_dictionary(m.dictionary, file=path,
                                         field=f"{where}.dictionary").bytesList)
        key = (m.dictionary, int(m.id))
        if key in used:
            raise ConfigError(f"duplicate marker id {m.id} ({m.dictionary}): also used by "
                              f"{used[key]}", file=path, field=where)
        if not 0 <= m.id < dict_size:
            raise ConfigError(f"marker id {m.id} outside {m.dictionary} (0..{dict_size - 1})",
                              file=path, field=f"{where}.id")
        used[key] = where
        m_off.append(n)
        pts.append(apply_transform(m.T_pbase_marker, m.corners_marker()))
        labels += [f"m{m.id}:k{j}" for j in range(4)]
        n += 4
    if n == 0:
        raise ConfigError("expected at least one board or marker", file=path, field="boards")
    return MarkerLayout(name=name, boards=tuple(boards), markers=tuple(markers),
                        points_pbase=np.concatenate(pts, axis=0), board_offsets=tuple(b_off),
                        marker_offsets=tuple(m_off), path=None if path is None else Path(path),
                        point_labels=tuple(labels))


def load_layout(path=None) -> MarkerLayout:
    """Load and validate a marker layout YAML file (``None``: the built-in hat layout).

    Parameters
    ----------
    path : str or path-like, optional

    Returns
    -------
    MarkerLayout

    Raises
    ------
    sewtwin.errors.ConfigError
        Unreadable file, malformed fields, duplicate ids (message names file and field).
    """
    path = DEFAULT_LAYOUT if path is None else Path(path)
    doc = load_yaml(path, "marker layout")
    d = F.mapping(doc, "", doc.data, "a mapping with boards and/or markers")
    F.known_keys(doc, "", d, ("name", "boards", "markers"))
    boards = [_board(doc, f"boards[{i}]", node) for i, node in enumerate(
        _list(doc, "boards", d.get("boards")))]
    markers = [_marker(doc, f"markers[{i}]", node) for i, node in enumerate(
        _list(doc, "markers", d.get("markers")))]
    try:
        return build_layout(str(d.get("name", path.stem)), boards, markers, path=path)
    except ConfigError as e:
        if e.line is None and e.field:
            raise doc.error(e.field, e.message) from None
        raise


BOARD_KEYS = ("name", "dictionary", "squares", "square_m", "marker_m", "first_id", "margin_m",
              "pose")
MARKER_KEYS = ("id", "dictionary", "size_m", "pose")


def _list(doc, path, v) -> list:
    if v is None:
        return []
    if not isinstance(v, list):
        raise doc.error(path, f"expected a list, got {v!r}"[:200])
    return v


def _int(doc, path, v, lo: int) -> int:
    if not isinstance(v, int) or isinstance(v, bool) or v < lo:
        raise doc.error(path, f"expected a whole number >= {lo}, got {v!r}")
    return v


def _board(doc, where, node) -> BoardSpec:
    node = F.mapping(doc, where, node, "a board mapping (squares, square_m, marker_m, pose)")
    F.known_keys(doc, where, node, BOARD_KEYS, need=("squares", "square_m", "marker_m",
                                                     "pose"))
    sq = node["squares"]
    if not (isinstance(sq, list) and len(sq) == 2):
        raise doc.error(f"{where}.squares", "expected squares: [columns, rows] (integers)")
    cols, rows = (_int(doc, f"{where}.squares[{j}]", v, 2) for j, v in enumerate(sq))
    return BoardSpec(
        name=str(node.get("name", where)),
        dictionary=str(node.get("dictionary", "DICT_4X4_100")),
        squares=(cols, rows),
        square_m=F.number(doc, f"{where}.square_m", node["square_m"], positive=True),
        marker_m=F.number(doc, f"{where}.marker_m", node["marker_m"], positive=True),
        first_id=_int(doc, f"{where}.first_id", node.get("first_id", 0), 0),
        T_pbase_board=F.pose(doc, f"{where}.pose", node["pose"]),
        margin_m=F.number(doc, f"{where}.margin_m", node.get("margin_m", 0.005), lo=0.0))


def _marker(doc, where, node) -> MarkerSpec:
    node = F.mapping(doc, where, node, "a marker mapping (id, size_m, pose)")
    F.known_keys(doc, where, node, MARKER_KEYS, need=("id", "size_m", "pose"))
    return MarkerSpec(
        id=_int(doc, f"{where}.id", node["id"], 0),
        dictionary=str(node.get("dictionary", "DICT_4X4_100")),
        size_m=F.number(doc, f"{where}.size_m", node["size_m"], positive=True),
        T_pbase_marker=F.pose(doc, f"{where}.pose", node["pose"]))


def _pose_node(T) -> dict:
    from sewtwin.transforms import pose_from_transform

    p, q = pose_from_transform(T)
    return {"position_m": [round(float(v), 9) for v in p],
            "quaternion_xyzw": [round(float(v), 12) for v in q]}


def layout_to_yaml(layout: MarkerLayout, header: str = "") -> str:
    """YAML text of a layout (inverse of :func:`load_layout`)."""
    doc = {"name": layout.name, "boards": [
        {"name": b.name, "dictionary": b.dictionary, "squares": list(b.squares),
         "square_m": b.square_m, "marker_m": b.marker_m, "first_id": b.first_id,
         "margin_m": b.margin_m, "pose": _pose_node(b.T_pbase_board)} for b in layout.boards],
        "markers": [{"id": m.id, "dictionary": m.dictionary, "size_m": m.size_m,
                     "pose": _pose_node(m.T_pbase_marker)} for m in layout.markers]}
    return header + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None)
