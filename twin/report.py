"""The simulate report: metrics JSON and PNG figures (matplotlib, Agg backend).

:func:`write_report` takes a :class:`sewtwin.sim.simulate.SimResult` and writes into a folder:

- ``metrics.json``: every number and every check (pass/fail, value, limit, unit);
- ``speed.png``: TCP speed magnitude from the arm Jacobian in world (paper Fig. 10) beside
  the needle speed relative to the template (Jacobian and measured);
- ``quaternion.png``: needle orientation quaternion components in world (paper Fig. 11);
- ``joints.png``: arm joint positions and speeds against their URDF limits;
- ``tracking.png``: needle tracking error of the execution (actual vs commanded);
- ``stitch.png``: measured stitch length along each seam against d;
- ``path3d.png``: the needle path on the template (pbase) with the key frames;
- ``snapshot.png``: the cell rendered by the twin's camera;
- ``trajectory.csv``: the executed (time-scaled) trajectory with q1..qN.

The folder is whole or absent: it is built as a temporary sibling and renamed into place
(:func:`sewtwin.fileio.atomic_folder`); an older report there is replaced as a whole, and a
folder holding anything else is refused (:func:`is_report_folder`).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from sewtwin.fileio import atomic_folder, atomic_write

__all__ = ["write_report", "is_report_folder", "FIGURES", "REPORT_FILES"]

FIGURES = ("speed.png", "quaternion.png", "joints.png", "tracking.png", "stitch.png",
           "path3d.png", "snapshot.png")
#: Every file a report folder may hold.
REPORT_FILES = ("metrics.json", "trajectory.csv") + FIGURES


def is_report_folder(path) -> bool:
    """Whether the folder ``path`` is empty or holds only an older report's files.

    Only such a folder may be replaced by a new report (``--out .`` must never remove the
    files of the current folder).
    """
    names = {p.name for p in Path(path).iterdir()}
    return not names or ("metrics.json" in names and names <= set(REPORT_FILES))


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _shade(ax, traj) -> None:
    """Grey bands over the transitions (needle lifted)."""
    for name in traj.segment_names():
        sl = traj.segment_slice(name)
        if not traj.sewing[sl].any():
            ax.axvspan(traj.t[sl.start], traj.t[sl.stop - 1], color="0.9", zorder=0)


def _save(fig, path: Path) -> Path:
    with atomic_write(path, "wb") as f:
        fig.savefig(f, format="png", dpi=110)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


def _key_nodes(traj) -> list[tuple[int, str]]:
    """Node index and label of every key pose, from the plan's key arc lengths."""
    out = []
    for seg in traj.meta.get("segments", []):
        if seg.get("kind") != "sew" or "key_s_m" not in seg:
            continue
        sl = traj.segment_slice(seg["name"])
        p = traj.p_pbase[sl]
        s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))]
        for lab, ks in zip(seg.get("key_labels", []), seg["key_s_m"]):
            out.append((sl.start + int(np.argmin(np.abs(s - ks))), str(lab)))
    return out


def _json_plain(x):
    """numpy arrays and scalars in the metrics -> lists and plain numbers (json's hook)."""
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def write_report(result, out_dir) -> list[Path]:
    """Write the metrics and figures of a simulate run.

    Parameters
    ----------
    result : sewtwin.sim.simulate.SimResult
    out_dir : path-like
        Created if missing (with its parents); an older report there is replaced whole.

    Returns
    -------
    list of Path
        The files written (in ``out_dir``).

    Raises
    ------
    sewtwin.errors.OutputError
        ``out_dir`` is a file or a folder holding other files, or it cannot be written;
        ``out_dir`` is then left as it was.
    """
    final = Path(out_dir)
    with atomic_folder(final, replaceable=is_report_folder) as tmp:
        written = _write_files(result, tmp)
    return [final / f.name for f in written]


def _write_files(result, out: Path) -> list[Path]:
    """Write every report file into the folder ``out``; return their paths."""
    from scipy.spatial.transform import Rotation

    plt = _plt()
    tr, s, rec = result.trajectory, result.series, result.recording
    V = result.cell.process.V
    d = result.cell.process.d
    files: list[Path] = []

    with atomic_write(out / "metrics.json", "w") as f:
        json.dump(result.metrics, f, indent=2, default=_json_plain)
    files.append(out / "metrics.json")
    files.append(tr.write(out / "trajectory.csv"))

    # ---- speed (paper Fig. 10)
    fig, ax = plt.subplots(figsize=(9, 4.2))
    _shade(ax, tr)
    ax.plot(tr.t, s["v_tcp"] * 100, ".-", ms=3, label="TCP speed in world, |J(q) q'|")
    ax.plot(tr.t, s["v_rel_jac"] * 100, ".-", ms=3, label="needle speed relative to template")
    tm = 0.5 * (tr.t[:-1] + tr.t[1:])
    iv = s["iv"]
    ax.plot(tm[iv], s["v_rel_meas"][iv] * 100, "k+", ms=4,
            label=f"measured relative speed ({rec.mode}), sewing")
    ax.axhline(V * 100, color="r", lw=0.8, ls="--", label=f"V = {V * 100:g} cm/s")
    for i, lab in _key_nodes(tr):
        ax.annotate(lab, (tr.t[i], s["v_tcp"][i] * 100), fontsize=7, xytext=(0, 6),
                    textcoords="offset points", ha="center")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("speed (cm/s)")
    ax.set_title("Needle speed at each node (grey: transition, needle lifted)")
    ax.legend(fontsize=7, loc="upper right")
    files.append(_save(fig, out / "speed.png"))

    # ---- quaternion (paper Fig. 11)
    fig, ax = plt.subplots(figsize=(9, 4))
    _shade(ax, tr)
    for j, name in enumerate("xyzw"):
        ax.plot(tr.t, tr.q_world[:, j], label=f"q{name}")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("component")
    ax.set_title("Needle orientation in world (scalar-last quaternion, sign-continuous)")
    ax.legend(fontsize=8, ncol=4)
    files.append(_save(fig, out / "quaternion.png"))

    # ---- joints against limits
    names, lo, hi = s["joint_names"], s["lower"], s["upper"]
    from sewtwin.sim.feasibility import joint_spline

    qd = joint_spline(tr.t, result.ik.q, tr.sewing)(tr.t, 1)
    vlim = result.timing.qd_limit
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for j, n in enumerate(names):
        span = hi[j] - lo[j]
        a1.plot(tr.t, (result.ik.q[:, j] - lo[j]) / span if np.isfinite(span)
                else result.ik.q[:, j], label=n)
        a2.plot(tr.t, qd[:, j] / vlim[j], label=n)
    a1.axhline(0, color="r", lw=0.8)
    a1.axhline(1, color="r", lw=0.8)
    a1.set_ylabel("(q - lower) / range")
    a1.set_title("Arm joints against their URDF limits (red: limits)")
    a2.axhline(1, color="r", lw=0.8)
    a2.axhline(-1, color="r", lw=0.8)
    a2.set_ylabel("q' / velocity limit")
    a2.set_xlabel("t (s)")
    a1.legend(fontsize=7, ncol=len(names))
    for a in (a1, a2):
        _shade(a, tr)
    files.append(_save(fig, out / "joints.png"))

    # ---- tracking
    fig, ax = plt.subplots(figsize=(9, 3.8))
    _shade(ax, tr)
    ax.semilogy(rec.t, np.maximum(s["track"], 1e-12) * 1e3, lw=0.6,
                label="|p actual - p commanded|")
    ax.axhline(0.1, color="r", lw=0.8, ls="--", label="0.1 mm")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("needle tracking error (mm)")
    ax.set_title(f"Tracking in {rec.mode} mode at {1 / (rec.t[1] - rec.t[0]):.0f} Hz")
    ax.legend(fontsize=8)
    files.append(_save(fig, out / "tracking.png"))

    # ---- stitch length along each seam
    fig, ax = plt.subplots(figsize=(9, 3.8))
    for name in tr.segment_names():
        sl = tr.segment_slice(name)
        if not tr.sewing[sl].any():
            continue
        m = np.zeros(len(iv), dtype=bool)
        m[sl.start:sl.stop - 1] = iv[sl.start:sl.stop - 1]
        ds = s["v_rel_meas"][m] * np.diff(tr.t)[m]
        ax.plot(np.cumsum(ds) - ds / 2, s["stitch"][m] * 1e3, ".-", ms=3, label=name)
    ax.axhline(d * 1e3, color="r", lw=0.8, ls="--", label=f"d = {d * 1e3:g} mm")
    for k in (-1, 1):
        ax.axhline(d * 1e3 * (1 + 0.01 * k), color="r", lw=0.5, ls=":")
    ax.set_ylim(d * 1e3 * 0.98, d * 1e3 * 1.02)   # the +-1 % check band in view
    ax.ticklabel_format(axis="y", useOffset=False)
    ax.set_xlabel("arc length along the seam (m)")
    ax.set_ylabel("stitch length (mm)")
    ax.set_title("Measured stitch length: relative speed x 60 / needle rate (dotted: +-1 %)")
    ax.legend(fontsize=8)
    files.append(_save(fig, out / "stitch.png"))

    # ---- 3D path on the template with key frames
    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    tpl = result.cell.template
    a, b = tpl.semi_axes
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 40), np.linspace(0, np.pi / 2, 10))
    ax.plot_wireframe(a * np.cos(u) * np.cos(v), b * np.sin(u) * np.cos(v),
                      tpl.brim_z + tpl.height * np.sin(v), color="0.8", lw=0.4)
    P = tr.p_pbase
    for name in tr.segment_names():
        sl = tr.segment_slice(name)
        ax.plot(*P[sl].T, lw=1.5 if tr.sewing[sl].any() else 0.8,
                ls="-" if tr.sewing[sl].any() else "--", label=name)
    # key frames: needle axes in pbase = R_pbase_world R_world_needle
    pos = result.cell.positioner
    from sewtwin.positioner import forward_kinematics

    T_wp = result.cell.T_world_temp @ forward_kinematics(pos.dh, tr.theta, pos.T_last_pbase)
    R_pn = np.einsum("nji,njk->nik", T_wp[:, :3, :3], Rotation.from_quat(tr.q_world).as_matrix())
    L = 0.03
    for i, lab in _key_nodes(tr):
        for k, col in enumerate("rgb"):
            ax.quiver(*P[i], *(R_pn[i][:, k] * L), color=col, lw=1)
        ax.text(*(P[i] + [0, 0, 0.008]), lab, fontsize=8)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.set_title("Needle path on the template (pbase); key frames X red, Y green, Z blue")
    ax.legend(fontsize=7)
    try:
        ax.set_box_aspect((2 * a, 2 * b, tpl.brim_z + tpl.height))
    except AttributeError:  # older matplotlib
        pass
    files.append(_save(fig, out / "path3d.png"))

    # ---- snapshot
    snap = s.get("snapshot")
    if isinstance(snap, np.ndarray):
        with atomic_write(out / "snapshot.png", "wb") as f:
            plt.imsave(f, snap, format="png")
        files.append(out / "snapshot.png")
    return files
