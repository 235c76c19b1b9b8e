"""Seam path math in the template frame: NURBS curves, fitting, constant-feed sampling.

numpy and scipy only (design.md's dependency rule).
"""

from sewtwin.path.feed import FeedSamples, feed_errors, sample_feed
from sewtwin.path.fit import FitResult, fit_curve
from sewtwin.path.nurbs import NurbsCurve

__all__ = [
    "NurbsCurve",
    "FitResult",
    "fit_curve",
    "FeedSamples",
    "sample_feed",
    "feed_errors",
]

# Orientation along the seam (key poses: slerp or C2 rotation spline).
from sewtwin.path.orientation import (  # noqa: E402
    KeyPoseInterpolator,
    frame_from_tangent_normal,
    make_continuous,
    omega_at_keys,
    omega_jump_at_keys,
)

__all__ += [
    "KeyPoseInterpolator",
    "frame_from_tangent_normal",
    "make_continuous",
    "omega_at_keys",
    "omega_jump_at_keys",
]
