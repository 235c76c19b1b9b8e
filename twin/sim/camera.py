"""A pinhole camera in the pybullet twin, in OpenCV's conventions, and calibration sessions.

pybullet's camera is OpenGL's: it looks along its -z with y up, and the projection maps the
view frustum to normalised device coordinates whose [-1, 1] span the image edges. OpenCV's
camera looks along +z with y down and puts pixel centres on integers. So

- ``T_world_camGL = T_world_cam @ diag(1, -1, -1, 1)`` and the view matrix is its inverse
  (column-major, as pybullet takes it);
- the projection matrix is built from the camera matrix K directly: with ``u_edge = u + 0.5``
  (pixel edges at integers) ``x_ndc = 2 u_edge / w - 1`` and ``y_ndc = 1 - 2 v_edge / h``.

Rendering uses ``ER_TINY_RENDERER`` (headless, no GPU). TinyRenderer has no antialiasing, so
:func:`render` can render ``supersample`` times larger (with K scaled accordingly) and
area-average back to the requested size.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sewtwin.transforms import invert_transform

__all__ = ["view_matrix", "projection_matrix", "render", "render_calibration_session",
           "twin_calibration_views"]

_GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])
TINY_SAMPLE_OFFSET_PX = (0.5, -0.5)   # where TinyRenderer samples, relative to pixel centres


def view_matrix(T_world_cam) -> list[float]:
    """pybullet view matrix (16 floats, column-major) of an OpenCV camera at ``T_world_cam``."""
    T_camGL_world = invert_transform(np.asarray(T_world_cam, float) @ _GL_FROM_CV)
    return [float(v) for v in T_camGL_world.T.ravel()]


def projection_matrix(K, size, near: float = 0.05, far: float = 5.0) -> list[float]:
    """pybullet projection matrix (16 floats, column-major) equivalent to camera matrix K.

    Parameters
    ----------
    K : (3, 3) array_like, px (skew must be 0)
    size : (int, int)
        Width, height, px.
    near, far : float, m
        Clipping planes.
    """
    K = np.asarray(K, float)
    w, h = size
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5
    P = np.zeros((4, 4))
    # OpenGL eye coords (x right, y up, looking along -z): u = fx x / -z + cx, v = -fy y / -z + cy
    P[0, 0] = 2 * fx / w
    P[0, 2] = 1 - 2 * cx / w
    P[1, 1] = 2 * fy / h
    P[1, 2] = 2 * cy / h - 1
    P[2, 2] = -(far + near) / (far - near)
    P[2, 3] = -2 * far * near / (far - near)
    P[3, 2] = -1.0
    return [float(v) for v in P.T.ravel()]


def render(client: int, T_world_cam, K, size, *, supersample: int = 2,
           near: float = 0.05, far: float = 5.0) -> np.ndarray:
    """Grey image (h, w) uint8 seen by an OpenCV pinhole camera in a pybullet world.

    Parameters
    ----------
    client : int
        pybullet client.
    T_world_cam : (4, 4) array_like
        OpenCV camera frame (z forward, y down) in world, m.
    K : (3, 3) array_like
        Camera matrix of the output image, px.
    size : (int, int)
        Output width, height, px.
    supersample : int
        Render s times larger and area-average (TinyRenderer does not antialias).
    """
    import pybullet as p

    s = int(supersample)
    w, h = int(size[0]), int(size[1])
    Ks = np.asarray(K, float).copy()
    # Pixel (u, v) of the output covers sub-pixels s*u .. s*u + s - 1 of the big image.
    Ks[0, 0] *= s
    Ks[1, 1] *= s
    Ks[0, 2] = s * (Ks[0, 2] + 0.5) - 0.5
    Ks[1, 2] = s * (Ks[1, 2] + 0.5) - 0.5
    # TinyRenderer samples each pixel at its corner, not its centre (measured: corners came
    # out +0.5 px in u and -0.5 px in v at supersample 1); shift the projection to cancel it.
    Ks[0, 2] -= TINY_SAMPLE_OFFSET_PX[0]
    Ks[1, 2] -= TINY_SAMPLE_OFFSET_PX[1]
    _, _, rgba, _, _ = p.getCameraImage(w * s, h * s, viewMatrix=view_matrix(T_world_cam),
                                        projectionMatrix=projection_matrix(Ks, (w * s, h * s),
                                                                           near, far),
                                        renderer=p.ER_TINY_RENDERER, shadow=0,
                                        lightDirection=[0.2, 0.3, 1.0],
                                        physicsClientId=client)
    rgb = np.asarray(rgba, np.uint8).reshape(h * s, w * s, 4)[..., :3].astype(float)
    grey = rgb @ np.array([0.299, 0.587, 0.114])
    grey = grey.reshape(h, s, w, s).mean(axis=(1, 3))
    return np.clip(np.rint(grey), 0, 255).astype(np.uint8)


def twin_calibration_views(cell, n: int, rng: np.random.Generator):
    """A fixed camera and n positioner angles for rendering calibration views of the cell.

    The camera stands 0.08 m along world x, 0.33 m behind and 0.45 m above the pbase origin
    at theta = 0, looking at it; joint 1 is spread over its whole turn (jittered by up to
    0.3 rad), joint 2 uniform in +-0.6 rad, so the boards stay in view.

    Parameters
    ----------
    cell : sewtwin.cell.Cell
    n : int
        Number of views.
    rng : numpy Generator

    Returns
    -------
    T_world_cam : (4, 4) ndarray, m
        OpenCV camera frame in world.
    thetas : (n, 2) ndarray, rad
    """
    from sewtwin.calibration.synthetic import look_at
    from sewtwin.transforms import apply_transform

    centre = apply_transform(cell.T_world_temp, [0.0, 0.0, 0.1])
    T_world_cam = look_at(centre + np.array([0.08, -0.33, 0.45]), centre)
    thetas = np.column_stack([np.linspace(-np.pi, np.pi, n, endpoint=False)
                              + rng.uniform(0, 0.3, n), rng.uniform(-0.6, 0.6, n)])
    return T_world_cam, thetas


def render_calibration_session(cell, layout, thetas, T_world_cam, K, size, out_dir, *,
                               use_scene: bool = True, supersample: int = 2,
                               noise_sigma: float = 0.0, rng=None) -> dict:
    """Render calibration images of the twin and write them with ``views.yaml``.

    The markers are posed by pybullet itself: at the positioner's ``pbase`` link when the
    full scene (:class:`sewtwin.sim.scene.Scene`) loads, else by the cell's DH chain. Either
    way the truth is ``cell.T_world_temp``.

    Parameters
    ----------
    cell : sewtwin.cell.Cell
    layout : sewtwin.calibration.layout.MarkerLayout
    thetas : (n, m) array_like, rad
    T_world_cam : (4, 4) array_like
        Fixed OpenCV camera in world.
    K : (3, 3) array_like, px
    size : (int, int)
    out_dir : path-like
        Created if missing; gets ``view00.png`` ... and ``views.yaml``.
    use_scene : bool
        Load the whole cell (arm, positioner, template); False: markers only.

    Returns
    -------
    dict
        ``files`` (list of str), ``used_scene`` (bool), ``T_world_pbase`` ((n, 4, 4)).
    """
    import cv2
    import pybullet as p

    from sewtwin.calibration.viewsfile import write_views_yaml
    from sewtwin.positioner import forward_kinematics

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    thetas = np.atleast_2d(np.asarray(thetas, float))
    scene = None
    if use_scene:
        from sewtwin.sim.scene import Scene

        scene = Scene(cell)
        client = scene.client
    else:
        client = p.connect(p.DIRECT)
    from sewtwin.sim.markers import MarkerBodies

    bodies = MarkerBodies(client, layout)
    files, poses = [], []
    try:
        for k, th in enumerate(thetas):
            if scene is not None:
                scene.set_positioner(th)
                ls = p.getLinkState(scene.positioner_id, scene.pbase_link_index,
                                    computeForwardKinematics=True, physicsClientId=client)
                T = np.eye(4)
                T[:3, :3] = np.array(p.getMatrixFromQuaternion(ls[5])).reshape(3, 3)
                T[:3, 3] = ls[4]
            else:
                T = np.asarray(cell.T_world_temp) @ forward_kinematics(
                    cell.positioner.dh, th, cell.positioner.T_last_pbase)
            bodies.place(T)
            img = render(client, T_world_cam, K, size, supersample=supersample)
            if noise_sigma > 0:
                img = np.clip(np.rint(img + rng.normal(0, noise_sigma, img.shape)), 0,
                              255).astype(np.uint8)
            f = f"view{k:02d}.png"
            cv2.imwrite(str(out / f), img)
            files.append(f)
            poses.append(T)
    finally:
        bodies.close()
        if scene is not None:
            scene.close()
        else:
            p.disconnect(client)
    write_views_yaml(out, files, thetas, T_world_cam=T_world_cam,
                     comment="rendered by the pybullet twin (sewtwin.sim.camera)")
    return {"files": files, "used_scene": scene is not None, "T_world_pbase": np.array(poses)}
