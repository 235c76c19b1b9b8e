"""The figure of ``sewtwin check --plot DIR``: template, seams, key-pose frames, positioner.

``check_cell.png``: left, pbase (the template's frame): the template surface, every seam
(sewing solid, transitions dashed), the needle frame at every key pose (X red, Y green,
Z blue, 15 mm arrows) and the problem nodes (red crosses). Right, world: the arm base, the
positioner's joint frames as a stick figure at the first sample of each sewing segment, the
template and the seams placed by eq. 18 there. matplotlib Agg, written atomically.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = ["plot_check", "plot_needle_frame"]

_FRAME_LEN = 0.015   # m


def _equal_axes(ax, pts: np.ndarray) -> None:
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    c, r = (lo + hi) / 2, max(float(np.max(hi - lo)) / 2, 1e-3)
    ax.set_xlim(c[0] - r, c[0] + r)
    ax.set_ylim(c[1] - r, c[1] + r)
    ax.set_zlim(c[2] - r, c[2] + r)
    ax.set_box_aspect((1, 1, 1))


def _key_frames(plan):
    """(positions (k, 3), rotations (k,)) of every key pose in pbase."""
    P, R = [], []
    for sp in plan.segments:
        if sp.kind != "sew":
            continue
        s_keys = np.asarray(sp.stats["key_s_m"], float)
        from sewtwin.path.feed import parameters_at_arc_length

        u = parameters_at_arc_length(sp.curve, s_keys)
        P.append(sp.curve.evaluate(u))
        R.append(sp.interp(s_keys))
    if not P:
        return np.zeros((0, 3)), None
    return np.concatenate(P), Rotation.from_quat(np.concatenate(R))


def plot_check(result, cell, out_dir) -> Path:
    """Draw ``check_cell.png`` into ``out_dir``; returns its path.

    Parameters
    ----------
    result : sewtwin.sim.check.CheckResult
    cell : sewtwin.cell.Cell
    out_dir : path-like
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sewtwin.fileio import atomic_write
    from sewtwin.positioner import joint_frames
    from sewtwin.surface import template_surface

    plan = result.plan
    traj = plan.trajectory
    surf = template_surface(cell.template, cell.path)
    V, F = surf.triangles()
    fig = plt.figure(figsize=(13, 6.2))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    ax.plot_trisurf(V[:, 0], V[:, 1], V[:, 2], triangles=F, color="tan", alpha=0.25,
                    linewidth=0)
    for name in traj.segment_names():
        sl = traj.segment_slice(name)
        style = "-" if traj.sewing[sl].all() else "--"
        ax.plot(*traj.p_pbase[sl].T, style, lw=1.6, label=name)
    P, R = _key_frames(plan)
    if R is not None:
        for axis, col in enumerate(("r", "g", "b")):
            d = R.apply(np.eye(3)[axis]) * _FRAME_LEN
            ax.quiver(P[:, 0], P[:, 1], P[:, 2], d[:, 0], d[:, 1], d[:, 2], color=col, lw=0.8)
    bad = sorted({p.node for p in result.problems})
    if bad:
        ax.scatter(*traj.p_pbase[bad].T, color="red", marker="x", s=30, label="problem")
    _equal_axes(ax, np.vstack([V, traj.p_pbase]))
    ax.set_title("pbase: template, seams, key-pose frames (X r, Y g, Z b)")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.legend(loc="upper left", fontsize=7)

    ax2 = fig.add_subplot(1, 2, 2, projection="3d")
    pos = cell.positioner
    starts = [traj.segment_slice(n).start for n in traj.segment_names()
              if traj.sewing[traj.segment_slice(n)].all()] or [0]
    pts = [cell.arm.T_world_base[:3, 3][None], traj.p_world]
    for k, i in enumerate(starts):
        Tj = joint_frames(pos.dh, traj.theta[i][None], pos.T_last_pbase)[0]   # (m + 2, 4, 4) in temp
        Tw = cell.T_world_temp @ Tj
        chain = Tw[:, :3, 3]
        ax2.plot(*chain.T, "o-", color="0.3", lw=2, ms=3,
                 label="positioner (DH frames)" if k == 0 else None)
        T_wp = Tw[-1]
        Vw = V @ T_wp[:3, :3].T + T_wp[:3, 3]
        ax2.plot_trisurf(Vw[:, 0], Vw[:, 1], Vw[:, 2], triangles=F, color="tan", alpha=0.12,
                         linewidth=0)
        pts.append(chain)
    for name in traj.segment_names():
        sl = traj.segment_slice(name)
        style = "-" if traj.sewing[sl].all() else "--"
        ax2.plot(*traj.p_world[sl].T, style, lw=1.2)
    b = cell.arm.T_world_base[:3, 3]
    ax2.scatter(*b, color="orange", s=60, marker="s", label="arm base")
    if bad:
        ax2.scatter(*traj.p_world[bad].T, color="red", marker="x", s=30)
    _equal_axes(ax2, np.vstack(pts))
    ax2.set_title("world: positioner at each seam's start, needle path")
    ax2.set_xlabel("x (m)")
    ax2.set_ylabel("y (m)")
    ax2.set_zlabel("z (m)")
    ax2.legend(loc="upper left", fontsize=7)
    fig.tight_layout()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "check_cell.png"
    with atomic_write(path, "wb") as f:
        fig.savefig(f, format="png", dpi=110)
    plt.close(fig)
    return path


def plot_needle_frame(path) -> Path:
    """Draw the needle frame on a curved piece of fabric (docs/img/needle_frame.png).

    A patch of a 75 mm cylinder (pbase), a seam across it and, at one seam point, the
    outward fabric normal n, the motion t and the needle frame: Z = -n, X = -t, Y = Z x X.
    ``python -m sewtwin.check_plots docs/img/needle_frame.png`` draws it.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sewtwin.fileio import atomic_write
    from sewtwin.path.orientation import frame_from_tangent_normal

    r = 0.075
    phi, z = np.meshgrid(np.linspace(-0.6, 0.6, 30), np.linspace(-0.04, 0.04, 12))
    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    ax.plot_surface(r * np.cos(phi), r * np.sin(phi), z, color="tan", alpha=0.35, lw=0)
    s = np.linspace(-0.5, 0.5, 100)
    seam = np.c_[r * np.cos(s), r * np.sin(s), 0.03 * s]
    ax.plot(*seam.T, color="k", lw=2, label="seam (sewing direction ->)")
    p = seam[50]
    t = seam[51] - seam[49]
    n = np.array([p[0], p[1], 0.0]) / np.hypot(p[0], p[1])
    t = t - np.dot(t, n) * n
    R = Rotation.from_quat(frame_from_tangent_normal(t, n)).as_matrix()
    L = 0.03
    for k, (lab, col) in enumerate((("X = -t", "r"), ("Y = Z x X", "g"), ("Z = -n", "b"))):
        d = R[:, k] * L
        ax.quiver(*p, *d, color=col, lw=2.5, arrow_length_ratio=0.15)
        ax.text(*(p + d * 1.2), lab, color=col, fontsize=11)
    ax.quiver(*p, *(n * L), color="0.4", lw=1.2, linestyle="--", arrow_length_ratio=0.15)
    ax.text(*(p + n * L * 1.25), "n (outward normal)", color="0.3", fontsize=9)
    tt = t / np.linalg.norm(t) * L
    ax.quiver(*p, *tt, color="0.4", lw=1.2, linestyle=":", arrow_length_ratio=0.15)
    ax.text(*(p + tt * 1.2), "t (motion)", color="0.3", fontsize=9)
    ax.set_title("The needle frame: Z = -n (into the fabric), X = -t, Y = Z x X")
    ax.view_init(elev=22, azim=-25)
    lim = 0.06
    ax.set_xlim(r - lim, r + lim)
    ax.set_ylim(-lim, lim)
    ax.set_zlim(-lim, lim)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.legend(loc="upper left", fontsize=8)
    path = Path(path)
    with atomic_write(path, "wb") as f:
        fig.savefig(f, format="png", dpi=100)
    plt.close(fig)
    return path


if __name__ == "__main__":  # pragma: no cover
    import sys

    print(plot_needle_frame(sys.argv[1] if len(sys.argv) > 1 else "needle_frame.png"))
