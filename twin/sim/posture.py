"""Posture figures of an arm's joint path: distance to singularities and joint travel.

The coordinated-motion figures (README "Coordinated motion", docs/positioner.md) compare
positioner schedules by these numbers; ``sewtwin simulate`` writes them to
``metrics.json`` (``posture``).
"""

from __future__ import annotations

import numpy as np

__all__ = ["posture_metrics"]


def posture_metrics(chain, T_tip_tool, q, sewing) -> dict:
    """Smallest singular values and joint travel of a joint path.

    Parameters
    ----------
    chain : sewtwin.sim.chain.Chain
    T_tip_tool : (4, 4) array_like
        The needle on the chain's tip (m).
    q : (n, k) array_like, rad
        Arm joints at the nodes.
    sewing : (n,) array_like of bool

    Returns
    -------
    dict
        ``sigma_min_sewing``, ``sigma_min_all`` (smallest singular value of the needle's
        geometric Jacobian, linear rows m/rad and angular rows rad/rad, i.e. a
        characteristic length of 1 m; invariant to the frame it is expressed in),
        ``sigma_min_node`` (where the sewing minimum is), ``sigma_per_node`` (every node's),
        ``joint_travel_rad`` (sum of |dq| per joint), ``joint_travel_total_rad``.
    """
    q = np.asarray(q, float)
    sew = np.asarray(sewing, bool)
    sigma = np.array([np.linalg.svd(chain.jacobian(qi, T_tip_tool)[0], compute_uv=False)[-1]
                      for qi in q])
    travel = np.abs(np.diff(q, axis=0)).sum(axis=0) if len(q) > 1 else np.zeros(q.shape[1])
    s_sew = np.where(sew, sigma, np.inf)
    return {
        "sigma_min_sewing": float(s_sew.min()) if sew.any() else float("nan"),
        "sigma_min_node": int(np.argmin(s_sew)) if sew.any() else -1,
        "sigma_min_all": float(sigma.min()),
        "sigma_per_node": sigma.tolist(),
        "joint_travel_rad": travel.tolist(),
        "joint_travel_total_rad": float(travel.sum()),
    }
