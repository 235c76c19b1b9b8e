"""Figures for ``sewtwin plan --plot DIR``: the paper's methods beside the corrected ones.

matplotlib with the Agg backend (headless). Each function writes one PNG and returns its path.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sewtwin.fileio import atomic_write

__all__ = ["plot_feed_methods", "plot_orientation_methods", "plot_plan"]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _seam_figure(cell, out_dir, filename: str, variants, draw, decorate) -> Path:
    """One panel per sewing seam, one curve per planning variant, saved as a PNG.

    variants : sequence of (label, line style, keyword arguments of make_plan)
    draw(ax, seam_plan, label, style) and decorate(ax, seam_name) fill each panel.
    """
    from sewtwin.plan import make_plan

    plt = _plt()
    sews = [s.name for s in cell.segments if s.kind == "sew"]
    fig, axes = plt.subplots(len(sews), 1, figsize=(9, 3.2 * len(sews)), squeeze=False,
                             layout="constrained")
    for label, style, kwargs in variants:
        plan = make_plan(cell, **kwargs)
        for ax, name in zip(axes[:, 0], sews):
            draw(ax, next(s for s in plan.segments if s.name == name), label, style)
    for ax, name in zip(axes[:, 0], sews):
        decorate(ax, name)
        ax.legend(loc="best")
    path = Path(out_dir) / filename
    with atomic_write(path, "wb") as f:  # whole or absent
        fig.savefig(f, format="png", dpi=110)
    plt.close(fig)
    return path


def plot_feed_methods(cell, out_dir) -> Path:
    """Relative step-length error |dS_i - V T| / (V T) along each seam for exact, taylor1
    and taylor2 (dS from Gauss-Legendre arc length; the last clamped step excluded).

    Parameters
    ----------
    cell : sewtwin.cell.Cell
    out_dir : path-like
        Existing folder.

    Returns
    -------
    Path of ``feed_methods.png``.
    """
    V, T = cell.process.V, cell.process.T

    def draw(ax, sp, label, style):
        err = np.abs(np.diff(sp.samples.s)[:-1] - V * T) / (V * T)
        ax.semilogy(sp.samples.t[1:-1], np.maximum(err, 1e-17), style, label=label)

    def decorate(ax, name):
        ax.set_title(f"seam '{name}': step length error (V = {V * 100:g} cm/s, T = {T:g} s)")
        ax.set_xlabel("time in seam (s)")
        ax.set_ylabel("|dS - VT| / VT")
        ax.axhline(1e-10, color="k", lw=0.6)
        ax.grid(True, which="both", alpha=0.3)

    variants = [(m, st, {"feed_method": m})
                for m, st in (("exact", "-"), ("taylor1", "--"), ("taylor2", ":"))]
    return _seam_figure(cell, out_dir, "feed_methods.png", variants, draw, decorate)


def plot_orientation_methods(cell, out_dir) -> Path:
    """Angular speed |omega| (rad/s, pbase) of the needle along each seam for slerp and the
    C2 spline, with the key poses marked: slerp's rate jumps at every key.

    Returns
    -------
    Path of ``orientation_methods.png``.
    """
    V = cell.process.V

    def draw(ax, sp, label, style):
        s = np.linspace(0.0, sp.samples.length, 2000)
        w = np.linalg.norm(sp.interp.angular_velocity(s, V), axis=1)
        ax.plot(s / V, w, style, label=label)
        if label == "spline":
            for lab, sk in zip(sp.stats["key_labels"], sp.stats["key_s_m"]):
                ax.axvline(sk / V, color="0.7", lw=0.6)
                ax.text(sk / V, 1.0, f"key {lab}", fontsize=7, ha="center", va="bottom",
                        transform=ax.get_xaxis_transform())

    def decorate(ax, name):
        ax.set_title(f"seam '{name}': needle angular speed between key poses", pad=14)
        ax.set_xlabel("time in seam (s)")
        ax.set_ylabel("|omega| (rad/s)")
        ax.grid(True, alpha=0.3)

    variants = [(m, "-", {"orientation": m}) for m in ("slerp", "spline")]
    return _seam_figure(cell, out_dir, "orientation_methods.png", variants, draw, decorate)


def plot_plan(plan, out_dir) -> Path:
    """The planned needle path in pbase with the calibrated points and key frames (X red,
    Y green, Z blue), seams solid and transitions dashed.

    Returns
    -------
    Path of ``plan_pbase.png``.
    """
    from scipy.spatial.transform import Rotation

    from sewtwin.path.feed import parameters_at_arc_length

    plt = _plt()
    fig = plt.figure(figsize=(8, 7))
    ax = fig.add_subplot(projection="3d")
    for sp, seg in zip(plan.segments, plan.cell.segments):
        p = sp.p_pbase
        ax.plot(p[:, 0], p[:, 1], p[:, 2], "-" if sp.kind == "sew" else "--", label=sp.name)
        if sp.kind != "sew":
            continue
        ax.scatter(*seg.points.T, s=10, color="k")
        s_keys = np.asarray(sp.stats["key_s_m"])
        q = sp.interp(s_keys)
        # keys by arc length: the same for key points, every_m keys and refitted seams
        pk = sp.curve.evaluate(parameters_at_arc_length(sp.curve, s_keys))
        R = Rotation.from_quat(q).as_matrix()
        for c, color in enumerate("rgb"):
            ax.quiver(*pk.T, *R[:, :, c].T, length=0.02, color=color, linewidth=0.8)
        for lab, x in zip(sp.stats["key_labels"], pk):
            ax.text(*x, lab, fontsize=8)
    ax.set_xlabel("x pbase (m)")
    ax.set_ylabel("y pbase (m)")
    ax.set_zlabel("z pbase (m)")
    ax.set_box_aspect((1, 1, 1))
    lim = np.ptp(plan.trajectory.p_pbase, axis=0).max() / 2
    c = plan.trajectory.p_pbase.mean(axis=0)
    ax.set_xlim(c[0] - lim, c[0] + lim)
    ax.set_ylim(c[1] - lim, c[1] + lim)
    ax.set_zlim(c[2] - lim, c[2] + lim)
    ax.legend(loc="upper left")
    ax.set_title(f"cell '{plan.cell.name}': needle path and key frames in pbase")
    path = Path(out_dir) / "plan_pbase.png"
    with atomic_write(path, "wb") as f:  # whole or absent
        fig.savefig(f, format="png", dpi=110)
    plt.close(fig)
    return path
