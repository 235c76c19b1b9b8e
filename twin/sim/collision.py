"""Collision and clearance checks of the arm and sewing head against the cell.

Pairs checked (pybullet ``getClosestPoints`` with a search radius, so the true clearance up
to that radius is known, not just contact / no contact):

- every arm link and the head against every positioner link and the template;
- every arm link except the first two (which stand on it) and the head against the floor;
- the head against the arm links more than three movable joints before the flange.

The needle itself may touch the fabric: the pair (needle link, template) is left out. The
needle is still checked against the positioner's mechanism and the floor.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["ClearanceResult", "collision_pairs", "check_path", "SEARCH_RADIUS",
           "MIN_CLEARANCE"]

SEARCH_RADIUS = 0.25   # m: clearances above this are reported as "at least this"
MIN_CLEARANCE = 0.002  # m: the check fails below this


@dataclass(frozen=True)
class Pair:
    """One checked pair: (body A, link A) against (body B, link B), with readable names."""

    body_a: int
    link_a: int
    body_b: int
    link_b: int
    name: str


@dataclass(frozen=True)
class ClearanceResult:
    """Clearance along a path.

    Attributes
    ----------
    clearance : (n,) ndarray, m
        Smallest distance over all pairs at each node (negative: penetration depth).
    pair_at_min : list of str
        The closest pair at each node.
    min_clearance : float, m
    min_node : int
    min_pair : str
    by_pair : dict
        Pair name -> smallest distance over the path (m).
    """

    clearance: np.ndarray
    pair_at_min: list
    min_clearance: float
    min_node: int
    min_pair: str
    by_pair: dict = field(default_factory=dict)


def collision_pairs(scene) -> list[Pair]:
    """The pairs :func:`check_path` measures, built from the scene's bodies and links."""
    import pybullet as p

    c = scene.client
    arm = scene.arm_id
    n_arm = p.getNumJoints(arm, physicsClientId=c)

    def has_shape(body, link):
        return len(p.getCollisionShapeData(body, link, physicsClientId=c)) > 0

    def name(body, link):
        if link == -1:
            return p.getBodyInfo(body, physicsClientId=c)[0].decode()
        return p.getJointInfo(body, link, physicsClientId=c)[12].decode()

    arm_links = [lk for lk in range(-1, n_arm) if has_shape(arm, lk)]
    head = set(scene.head_link_indices)
    pos = scene.positioner_id
    pos_links = [lk for lk in range(-1, p.getNumJoints(pos, physicsClientId=c))
                 if has_shape(pos, lk)]
    pairs: list[Pair] = []
    for a in arm_links:
        for b in pos_links:
            if a == scene.needle_link_index and b == scene.pbase_link_index:
                continue  # the needle's contact with the fabric is the process itself
            pairs.append(Pair(arm, a, pos, b, f"arm:{name(arm, a)} / positioner:{name(pos, b)}"))
    # links that stand on the floor, and their neighbours
    first = scene._arm_q_index[0]
    floor_skip = {-1, first}
    for a in arm_links:
        if a not in floor_skip:
            pairs.append(Pair(arm, a, scene.floor_id, -1, f"arm:{name(arm, a)} / floor"))
    # the head against the arm links well before the wrist
    q_idx = scene._arm_q_index
    far = set(range(-1, q_idx[-3])) if len(q_idx) >= 3 else set()
    for h in head:
        if not has_shape(arm, h):
            continue
        for a in arm_links:
            if a in far and a not in head:
                pairs.append(Pair(arm, h, arm, a, f"head:{name(arm, h)} / arm:{name(arm, a)}"))
    return pairs


def _distance(scene, pr: Pair, radius: float) -> float:
    import pybullet as p

    pts = p.getClosestPoints(pr.body_a, pr.body_b, radius, pr.link_a, pr.link_b,
                             physicsClientId=scene.client)
    if not pts:
        return radius
    return float(min(pt[8] for pt in pts))


def check_path(scene, q, theta, *, radius: float = SEARCH_RADIUS,
               pairs: list[Pair] | None = None) -> ClearanceResult:
    """Clearance of the arm and head at every node of a joint path.

    Parameters
    ----------
    scene : sewtwin.sim.scene.Scene
    q : (n, k) array_like, rad
        Arm joints per node.
    theta : (n, m) array_like, rad
        Positioner joints per node.
    radius : float, m
        Search radius of ``getClosestPoints`` (larger clearances read as ``radius``).
    pairs : list of Pair, optional
        Defaults to :func:`collision_pairs`.

    Returns
    -------
    ClearanceResult
    """
    q = np.asarray(q, dtype=float)
    theta = np.asarray(theta, dtype=float)
    if q.ndim != 2 or theta.ndim != 2 or len(q) != len(theta):
        raise ValueError(f"Expected q (n, k) and theta (n, m), got {q.shape} and {theta.shape}")
    prs = collision_pairs(scene) if pairs is None else pairs
    n = len(q)
    clr = np.full(n, radius)
    at = [""] * n
    by_pair = {pr.name: radius for pr in prs}
    for i in range(n):
        scene.set_arm(q[i])
        scene.set_positioner(theta[i])
        for pr in prs:
            d = _distance(scene, pr, radius)
            if d < by_pair[pr.name]:
                by_pair[pr.name] = d
            if d < clr[i]:
                clr[i], at[i] = d, pr.name
    k = int(np.argmin(clr))
    return ClearanceResult(clearance=clr, pair_at_min=at, min_clearance=float(clr[k]),
                           min_node=k, min_pair=at[k] or "(none within radius)",
                           by_pair=by_pair)
