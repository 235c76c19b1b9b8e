"""A rendered view of the cell from a pybullet camera (headless tiny renderer)."""

from __future__ import annotations

import numpy as np

__all__ = ["render_cell"]


def render_cell(scene, *, width: int = 800, height: int = 600, target=None,
                distance: float = 1.5, yaw: float = 150.0, pitch: float = -20.0,
                fov: float = 45.0) -> np.ndarray:
    """RGB image (height, width, 3) uint8 of the scene in its current state.

    Parameters
    ----------
    scene : sewtwin.sim.scene.Scene
    width, height : int, pixels
    target : (3,) array_like, optional
        Point the camera looks at (world, m); the midpoint of the arm base and the
        positioner by default.
    distance : float, m
    yaw, pitch : float, degrees
        pybullet's orbit-camera angles.
    fov : float, degrees
    """
    import pybullet as p

    if target is None:
        target = 0.5 * (scene.T_world_base[:3, 3] + scene.T_world_temp[:3, 3])
        target = np.asarray(target) + [0, 0, 0.3]
    view = p.computeViewMatrixFromYawPitchRoll(list(map(float, target)), distance, yaw, pitch,
                                               0.0, 2, physicsClientId=scene.client)
    proj = p.computeProjectionMatrixFOV(fov, width / height, 0.05, 10.0,
                                        physicsClientId=scene.client)
    img = p.getCameraImage(width, height, view, proj, renderer=p.ER_TINY_RENDERER,
                           lightDirection=[1, 1, 2], shadow=1, physicsClientId=scene.client)
    rgba = np.reshape(np.asarray(img[2], dtype=np.uint8), (height, width, 4))
    return rgba[:, :, :3].copy()
