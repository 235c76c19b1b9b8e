"""What the coordinated-motion benches share: the example cells, the arm's peak joint
speeds and accelerations, and saving a figure."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sewtwin.cell import BUILTIN_HAT
from sewtwin.fileio import atomic_write

#: The example cells by the name the benches' ``--cell(s)`` options take.
CELLS = {"hat": BUILTIN_HAT, "tilt_rotate": BUILTIN_HAT.with_name("tilt_rotate.yaml")}


def peaks(traj, n: int = 40001) -> dict:
    """Peak joint speed / acceleration (rad/s, rad/s^2) of the twin's joint spline through a
    trajectory, over the whole program (``qd``, ``qdd``) and while sewing (``qd_sew``,
    ``qdd_sew``), on ``n`` times."""
    from sewtwin.sim.feasibility import joint_spline

    sp = joint_spline(traj.t, traj.joints, traj.sewing)
    tt = np.linspace(traj.t[0], traj.t[-1], n)
    i = np.clip(np.searchsorted(traj.t, tt, side="right") - 1, 0, len(traj.t) - 2)
    sew = traj.sewing[i] & traj.sewing[i + 1]
    qd, qdd = np.abs(sp(tt, 1)), np.abs(sp(tt, 2))
    return dict(qd=qd.max(), qdd=qdd.max(), qd_sew=qd[sew].max(), qdd_sew=qdd[sew].max())


def save_figure(fig, path: Path) -> Path:
    """Write ``fig`` as a PNG at ``path`` (whole or absent), creating its folder; close it."""
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path, "wb") as f:
        fig.savefig(f, format="png", dpi=110)
    plt.close(fig)
    return path
