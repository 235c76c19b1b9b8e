"""Executing a joint trajectory in the twin: physics (position control at 1 kHz) or kinematic.

Physics mode: the arm joints under pybullet ``POSITION_CONTROL`` (target positions from the
joint spline of :mod:`sewtwin.sim.feasibility` (exact per seam, C1 throughout), force capped
at the URDF effort), the positioner's joints under the same control following its schedule (linear
between the nodes: exact for hold, linear and constant-velocity schedules), gravity on,
stepping at ``1 / rate``. The run starts with the joints at the first node and moving at the
spline's initial speed (the controller already in motion, as the plan's feed starts at V).
The joint states pybullet reports after every step are recorded, and the needle pose is
computed from them by the float64 chain (pybullet's own link state is single precision).

Kinematic mode: the joints are set exactly to the spline at the same rate; no dynamics.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from sewtwin.sim.feasibility import joint_spline

__all__ = ["Recording", "run", "needle_poses"]


@dataclass(frozen=True)
class Recording:
    """What the twin did, sample by sample.

    Attributes
    ----------
    mode : str
        ``"physics"`` or ``"kinematic"``.
    t : (N,) ndarray, s
    q, q_cmd : (N, k) ndarray, rad
        Measured and commanded arm joints.
    qd : (N, k) ndarray, rad/s
        Measured arm joint speeds.
    theta, theta_cmd : (N, m) ndarray, rad
        Measured and commanded positioner joints.
    node_sample : (n,) int ndarray
        Sample index at (the first sample at or after) each node time.
    """

    mode: str
    t: np.ndarray
    q: np.ndarray
    q_cmd: np.ndarray
    qd: np.ndarray
    theta: np.ndarray
    theta_cmd: np.ndarray
    node_sample: np.ndarray


def _pace(start: float, t_run: float) -> None:
    """Sleep until ``t_run`` seconds of wall clock have passed since ``start``."""
    wait = start + t_run - time.perf_counter()
    if wait > 0:
        time.sleep(wait)


def needle_poses(scene, q) -> np.ndarray:
    """Needle poses (N, 4, 4) in world for arm joints ``q`` (N, k), float64 chain (m)."""
    q = np.asarray(q, dtype=float)
    return scene.T_world_base @ scene.chain.forward_batch(q) @ scene.T_flange_needle


def run(scene, traj, q_nodes, *, mode: str = "physics", rate: float = 1000.0,
        position_gain: float = 1.0, velocity_gain: float = 1.0, efforts=None,
        progress=None, realtime: bool = False) -> Recording:
    """Run a timed joint path in the scene.

    Parameters
    ----------
    scene : sewtwin.sim.scene.Scene
    traj : sewtwin.trajectory.Trajectory
        Node times ``t`` (s) and positioner joints ``theta`` (n, m).
    q_nodes : (n, k) array_like, rad
        Arm joints at the nodes.
    mode : {"physics", "kinematic"}
    rate : float, Hz
        Control and recording rate; in physics mode also the physics step rate.
    position_gain, velocity_gain : float
        pybullet's motor gains (the joint motor's error-reduction terms).
    efforts : (k,) array_like, optional, N m
        Motor force caps; the URDF efforts by default.
    progress : callable, optional
        Called with the number of samples done since the last call (a tqdm ``update``).
    realtime : bool
        Pace the run to the wall clock and, in kinematic mode, show every 10th sample in
        pybullet (for the GUI).

    Returns
    -------
    Recording
    """
    import pybullet as p

    if mode not in ("physics", "kinematic"):
        raise ValueError(f"Expected mode 'physics' or 'kinematic', got {mode!r}")
    q_nodes = np.asarray(q_nodes, dtype=float)
    t_nodes = traj.t
    dt = 1.0 / float(rate)
    N = int(np.floor((t_nodes[-1] - t_nodes[0]) / dt + 1e-9)) + 1
    t = t_nodes[0] + dt * np.arange(N)
    sp = joint_spline(t_nodes, q_nodes, traj.sewing)
    q_cmd, qd_cmd = sp(t), sp(t, 1)
    th = traj.theta
    th_cmd = np.column_stack([np.interp(t, t_nodes, th[:, j]) for j in range(th.shape[1])])
    thd_cmd = np.gradient(th_cmd, t, axis=0) if N > 1 else np.zeros_like(th_cmd)
    node_sample = np.minimum(np.searchsorted(t, t_nodes - 1e-9), N - 1)
    c = scene.client
    arm, pos = scene.arm_id, scene.positioner_id
    aj, pj = scene._arm_q_index, scene.positioner_joint_indices
    Q = np.empty_like(q_cmd)
    QD = np.empty_like(q_cmd)
    TH = np.empty_like(th_cmd)
    if mode == "kinematic":
        Q[:] = q_cmd
        QD[:] = qd_cmd
        TH[:] = th_cmd
        if realtime:
            start = time.perf_counter()
            for i in range(0, N, 10):
                scene.set_arm(q_cmd[i])
                scene.set_positioner(th_cmd[i])
                _pace(start, t[i] - t[0])
        if progress is not None:
            progress(N)
        return Recording(mode, t, Q, q_cmd, QD, TH, th_cmd, node_sample)

    p.setTimeStep(dt, physicsClientId=c)
    for j, v, w in zip(aj, q_cmd[0], qd_cmd[0]):
        p.resetJointState(arm, j, float(v), float(w), physicsClientId=c)
    for j, v, w in zip(pj, th_cmd[0], thd_cmd[0]):
        p.resetJointState(pos, j, float(v), float(w), physicsClientId=c)
    eff = scene.chain.effort if efforts is None else np.asarray(efforts, dtype=float)
    effort = np.where(np.isfinite(eff), eff, 1e4).tolist()
    pos_force = [500.0] * len(pj)
    ka, kv = [position_gain] * len(aj), [velocity_gain] * len(aj)
    kpa, kpv = [position_gain] * len(pj), [velocity_gain] * len(pj)
    # pybullet's joint motor asks for the speed kp (q* - q)/dt + kd (v* - v) + v; with
    # kp = kd = 1 and v* = 0 that is exactly the speed that lands on q* at the end of the
    # step (a deadbeat servo), bounded by the effort limit. A feed-forward v* would overshoot
    # by v* dt.
    zero_a, zero_p = [0.0] * len(aj), [0.0] * len(pj)
    chunk = max(1, N // 100)
    start = time.perf_counter()
    for i in range(N):
        if realtime and i % 10 == 0:
            _pace(start, t[i] - t[0])
        if i > 0:
            p.setJointMotorControlArray(arm, aj, p.POSITION_CONTROL,
                                        targetPositions=q_cmd[i].tolist(),
                                        targetVelocities=zero_a, forces=effort,
                                        positionGains=ka, velocityGains=kv, physicsClientId=c)
            p.setJointMotorControlArray(pos, pj, p.POSITION_CONTROL,
                                        targetPositions=th_cmd[i].tolist(),
                                        targetVelocities=zero_p, forces=pos_force,
                                        positionGains=kpa, velocityGains=kpv,
                                        physicsClientId=c)
            p.stepSimulation(physicsClientId=c)
        sa = p.getJointStates(arm, aj, physicsClientId=c)
        sp_ = p.getJointStates(pos, pj, physicsClientId=c)
        Q[i] = [s[0] for s in sa]
        QD[i] = [s[1] for s in sa]
        TH[i] = [s[0] for s in sp_]
        if progress is not None and (i + 1) % chunk == 0:
            progress(chunk)
    if progress is not None and N % chunk:
        progress(N % chunk)
    return Recording(mode, t, Q, q_cmd, QD, TH, th_cmd, node_sample)
