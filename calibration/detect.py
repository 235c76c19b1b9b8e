"""Find the layout's points in an image: ChArUco corners and ArUco marker corners.

Markers of each dictionary are detected once per image (:class:`cv2.aruco.ArucoDetector`),
then each ChArUco board interpolates and sub-pixel refines its chessboard corners from its
own markers (:meth:`cv2.aruco.CharucoDetector.detectBoard`). The result maps every found
point to its global index in :attr:`sewtwin.calibration.layout.MarkerLayout.points_pbase`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sewtwin.calibration.layout import MarkerLayout, aruco_dictionary

__all__ = ["Detection", "Detector", "detect"]


@dataclass(frozen=True)
class Detection:
    """Points of a layout found in one image.

    Attributes
    ----------
    point_idx : (k,) int ndarray
        Global point indices into ``layout.points_pbase``, sorted.
    uv : (k, 2) float ndarray
        Pixel coordinates (OpenCV: pixel centres on integers).
    marker_ids : dict
        Dictionary name -> (j,) ids of the markers seen (also those not in the layout).
    image_size : (int, int)
        Width, height of the image, px.
    """

    point_idx: np.ndarray
    uv: np.ndarray
    marker_ids: dict
    image_size: tuple[int, int]

    def __len__(self) -> int:
        return len(self.point_idx)


class Detector:
    """Reusable detector for one layout (builds the OpenCV detectors once).

    Parameters
    ----------
    layout : MarkerLayout
    camera_matrix, dist : optional
        Intrinsics: let ChArUco interpolation use the approximate pose rather than local
        homographies (more robust under strong distortion).
    min_board_corners : int
        Boards with fewer corners found are dropped (too few to be trusted).
    """

    def __init__(self, layout: MarkerLayout, camera_matrix=None, dist=None,
                 min_board_corners: int = 4) -> None:
        import cv2

        self.layout = layout
        self.min_board_corners = int(min_board_corners)
        params = cv2.aruco.DetectorParameters()
        # Sub-pixel refined marker corners: the single markers use them directly.
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        params.cornerRefinementWinSize = 4
        params.cornerRefinementMinAccuracy = 0.01
        self._aruco = {name: cv2.aruco.ArucoDetector(aruco_dictionary(name), params)
                       for name in layout.dictionaries}
        self._boards = []
        for b, off in zip(layout.boards, layout.board_offsets):
            cp = cv2.aruco.CharucoParameters()
            if camera_matrix is not None:
                cp.cameraMatrix = np.asarray(camera_matrix, float)
                cp.distCoeffs = np.zeros(5) if dist is None else np.asarray(dist, float)
            cp.minMarkers = 2
            det = cv2.aruco.CharucoDetector(b.cv_board(), cp)
            self._boards.append((b, off, det, set(int(i) for i in b.ids)))
        self._markers = {(m.dictionary, m.id): off
                         for m, off in zip(layout.markers, layout.marker_offsets)}

    def __call__(self, image) -> Detection:
        """Detect the layout's points in a grey (h, w) or BGR (h, w, 3) uint8 image."""
        import cv2

        img = np.asarray(image)
        if img.ndim == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        if img.ndim != 2:
            raise ValueError(f"Expected a grey (h, w) or BGR (h, w, 3) image, got {img.shape}")
        if img.dtype != np.uint8:
            raise ValueError(f"Expected a uint8 image, got {img.dtype}")
        found_idx: list[np.ndarray] = []
        found_uv: list[np.ndarray] = []
        seen: dict[str, np.ndarray] = {}
        for name, det in self._aruco.items():
            corners, ids, _ = det.detectMarkers(img)
            ids = np.zeros(0, int) if ids is None else ids.ravel().astype(int)
            seen[name] = ids
            for b, off, cdet, bids in self._boards:
                if b.dictionary != name:
                    continue
                sel = [i for i, mid in enumerate(ids) if mid in bids]
                if len(sel) < 2:
                    continue
                cc, ci, _, _ = cdet.detectBoard(
                    img, markerCorners=tuple(corners[i] for i in sel),
                    markerIds=ids[sel].reshape(-1, 1).astype(np.int32))
                if ci is None or len(ci) < self.min_board_corners:
                    continue
                found_idx.append(off + ci.ravel().astype(int))
                found_uv.append(cc.reshape(-1, 2).astype(float))
            for i, mid in enumerate(ids):
                off = self._markers.get((name, int(mid)))
                if off is not None:
                    found_idx.append(off + np.arange(4))
                    found_uv.append(np.asarray(corners[i], float).reshape(4, 2))
        if found_idx:
            idx = np.concatenate(found_idx)
            uv = np.concatenate(found_uv)
            order = np.argsort(idx, kind="stable")
            idx, uv = idx[order], uv[order]
        else:
            idx, uv = np.zeros(0, int), np.zeros((0, 2))
        return Detection(point_idx=idx, uv=uv, marker_ids=seen,
                         image_size=(int(img.shape[1]), int(img.shape[0])))


def detect(layout: MarkerLayout, image, camera_matrix=None, dist=None) -> Detection:
    """One-shot :class:`Detector` call; see there."""
    return Detector(layout, camera_matrix, dist)(image)
