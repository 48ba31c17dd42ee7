"""How tight a shape N robots can hold (docs/math.md section 11).

The reciprocal safety rows never let a pair within the activation radius come closer
(docs/math.md section 6), so the robots of a settled group stand about epsilon apart.
N points at least d apart cannot have a small second moment:

* **a bound** (always true): the disjoint discs of radius d/2 about the points have a
  second moment about their centroid at least that of one disc of their total area,
  ``pi (d/2)^2 sum r_i^2 + N pi (d/2)^4 / 2 >= (N pi (d/2)^2)^2 / (2 pi)``, hence
  ``s1 + s2 = sum r_i^2 / (N - 1) >= N d^2 / 8``;
* **an estimate** (what packed robots reach): a settled group fills its ellipse with
  hexagonal cells of area ``sqrt(3)/2 d^2``; a uniform ellipse of variances s1, s2 has
  semi-axes ``2 sqrt(s_i)``, so it holds them only if
  ``4 pi sqrt(s1 s2) >= N sqrt(3)/2 d^2``, that is ``sqrt(s1 s2) >= N sqrt(3) d^2 / (8 pi)``.

A goal below the bound cannot be reached; below the estimate it is likely to stall.
"""

from __future__ import annotations

import math

__all__ = ["least_spread", "least_area", "tightness"]


def least_spread(n: int, d: float) -> float:
    """The least s1 + s2 (m^2) of n points at least d apart (the bound)."""
    return n * d * d / 8.0


def least_area(n: int, d: float) -> float:
    """The least sqrt(s1 s2) (m^2) a group of n robots d apart fills (the estimate)."""
    return n * math.sqrt(3.0) * d * d / (8.0 * math.pi)


def tightness(s1: float, s2: float, n: int, d: float) -> str | None:
    """Why a shape (s1, s2) is too tight for n robots d apart, in words; None if it is not.

    Args:
        s1, s2: the shape's variances along its principal axes, m^2.
        n: robots in the group (>= 3).
        d: the distance pairs keep, m (the activation radius epsilon).
    """
    bound = least_spread(n, d)
    if s1 + s2 < bound:
        return (f"s1 + s2 = {s1 + s2:.3g} m^2 is below {bound:.3g}, the least {n} points "
                f"{d:g} m apart can have: it cannot be reached")
    est = least_area(n, d)
    area = math.sqrt(max(s1, 0.0) * max(s2, 0.0))
    if area < est:
        return (f"sqrt(s1 s2) = {area:.3g} m^2 is below {est:.3g}, what {n} robots {d:g} m "
                f"apart fill: expect a stall short of it")
    return None
