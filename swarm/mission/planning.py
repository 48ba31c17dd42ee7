"""Motion planning in the abstract space (paper Sec. V; docs/math.md section 9).

The ensemble is planned as one body with state x = (mu1, mu2, theta, s1, s2)
(docs/math.md sections 0-1: s are variances in m^2, the 1-sigma semi-axes are sqrt(s_i),
theta is defined mod pi and every angle difference is wrapped).  The cost of a motion
is the paper's energy E = T + V (eq. (18)): the kinetic energy T of eq. (16) and a
potential V of the shape (eq. (17)).  A lattice over the abstract space is searched
with A* (Dijkstra with an admissible, consistent heuristic) through admissible states
only: the ensemble's ellipse, k_sigma standard deviations grown by the robot radius
rho, must not meet an obstacle (docs/math.md section 9).  The waypoints are the goals
the supervisor feeds to the controller.

Edge cost (docs/math.md section 9, midpoint rule), from node a to node b:

    A = 1/2 [ N |dmu|^2 + (N-1)(sbar1 + sbar2) dth^2 + alpha |ds|^2 ],  dth wrapped
    cost = A/dt + P(sbar) dt          (fixed traversal time dt), or
    cost = 2 sqrt(A P(sbar))          (each edge picks its best dt = sqrt(A/P))

where P >= 0 is the cost per unit time of holding a shape.  Which P:

* ``"shifted"``: P = V+ = beta (s1 s2)^(-(gamma-1)/2), the fix (docs/math.md section 9)
  for the negative V of (17).  It is positive, so graph search is valid, but it no longer depends on
  the zero-energy radius r0: the constant that was added is beta r0^(-2(gamma-1)).
  Every plan then behaves as if r0 were infinite: bigger shapes are always cheaper.
* ``"reference"`` (the default of :func:`plan`):
  P = beta ( |(s1 s2)^(-(gamma-1)/2) - r0^(-2(gamma-1))| + r0^(-2(gamma-1)) )
    = |V(s)| + beta r0^(-2(gamma-1)).
  For shapes up to the reference size (s1 s2 <= r0^4, where (17) is >= 0) this is
  exactly V+; for larger shapes it is V+ mirrored about the reference, so that
  growing past the reference costs too.  It is continuous, never below
  beta r0^(-2(gamma-1)) > 0, smallest on the reference curve s1 s2 = r0^4, and it
  depends on r0, so r0 changes the optimal plan as in the paper's Fig. 2: a small
  r0 makes mid-size shapes cheapest (a squeeze through a gap is affordable), a large
  r0 makes big shapes cheapest (a detour in open space wins).
  Why not |V| alone, zero at the reference?  With the time-free cost, P = 0 makes
  every motion at the reference shape free (the Jacobi metric degenerates where the
  potential vanishes), and plans at that shape become arbitrary; with a fixed dt it
  would only charge the kinetic term.  The floor is the same constant docs/math.md adds to
  obtain V+, so the two kinds agree for every shape smaller than the reference.

The unshifted (17) is available as :func:`potential` for reporting (for example the
split test V(s) > V_max of paper Sec. VI); it is never used as an edge cost.

Lattice: mu1 x mu2 values, n_theta angles -pi/2 + j pi/n_theta (periodic mod pi),
s1 and s2 value lists; only nodes with s1 >= s2 exist.  Neighbours differ by one step
in one index (theta wraps) or, optionally, diagonally in (mu1, mu2).  Only nodes are
checked for admissibility, not the states between them: make the lattice fine enough
for the obstacles.  At isotropic nodes (s1 = s2) theta is physically undefined
(docs/math.md section 1) but the paper's metric still charges rotation there.

Performance: admissibility and edge costs are computed for the whole lattice in
vectorised numpy passes; the A* loop itself is plain Python with heapq.
"""

from __future__ import annotations

import heapq
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from swarm.core.abstraction import normalize_goal, wrap_angle

__all__ = [
    "Lattice",
    "PlanResult",
    "PotentialKind",
    "admissible_states",
    "edge_cost",
    "ellipse_clear",
    "kinetic_energy",
    "plan",
    "plot_plan",
    "potential",
    "potential_rate",
    "potential_reference",
    "potential_shifted",
    "reference_radius",
]

PotentialKind = Literal["shifted", "reference"]
Bounds = tuple[float, float, float, float]

_CHUNK = 32768  # states per vectorised admissibility block (bounds memory to a few MB)


# --------------------------------------------------------------------------- energy


def reference_radius(n: int, eps: float) -> float:
    """Zero-energy radius r0(N) = N eps / 2 (paper Sec. V, docs/math.md section 9)."""
    return n * eps / 2.0


def _resolve_r0(n: int, eps: float, r0: float | None) -> float:
    r = reference_radius(n, eps) if r0 is None else float(r0)
    if not math.isfinite(r) or r <= 0.0:
        raise ValueError(f"r0 must be > 0, got {r}")
    return r


def _area_power(s1: np.ndarray | float, s2: np.ndarray | float, gamma: float):
    """(s1 s2)^(-(gamma-1)/2), the shape factor of (17)."""
    return (np.asarray(s1) * np.asarray(s2)) ** (-(gamma - 1.0) / 2.0)


def _rate(s1, s2, beta: float, gamma: float, a0: float, kind: str):
    """Cost per unit time P(s) >= 0 of holding shape s (module docstring).

    a0 = r0^(-2(gamma-1)) is the reference level; elementwise on arrays.
    """
    a = _area_power(s1, s2, gamma)
    if kind == "shifted":
        return beta * a
    if kind == "reference":
        return beta * (np.abs(a - a0) + a0)
    raise ValueError(f"potential_kind must be 'shifted' or 'reference', got {kind!r}")


def _check_shape(s: np.ndarray) -> np.ndarray:
    s = np.asarray(s, dtype=float)
    if s.shape != (2,) or not np.all(np.isfinite(s)) or np.any(s <= 0.0):
        raise ValueError(f"s must be a (2,) array of positive variances, got {s!r}")
    return s


def _check_gamma(gamma: float) -> float:
    gamma = float(gamma)
    if not math.isfinite(gamma) or gamma < 1.0:
        raise ValueError(f"gamma must be >= 1, got {gamma}")
    return gamma


def kinetic_energy(s: np.ndarray, zeta: np.ndarray, n: int, alpha: float) -> float:
    """Kinetic energy of a body-frame abstract velocity, docs/math.md section 9 eq. (16).

        T = 1/2 [ N (xi1^2 + xi2^2) + (N-1)(s1 + s2) xi3^2 + alpha (sigma1^2 + sigma2^2) ]

    m = N (unit masses) and I11 + I22 = (N-1)(s1 + s2).  The first two terms are the
    kinetic energy of N unit masses in a rigid translation and rotation of a point
    set with these second moments; the paper's W_g charges rotation as rigid.

    Args:
        s: (2,) shape (s1, s2), m^2.
        zeta: (5,) velocity (xi1, xi2, xi3, sigma1, sigma2) in the frame B.
        n: number of robots N.
        alpha: shape-change weight of W_s = alpha I2.

    Returns:
        T >= 0.
    """
    s = _check_shape(s)
    z = np.asarray(zeta, dtype=float)
    if z.shape != (5,):
        raise ValueError(f"zeta must have shape (5,), got {z.shape}")
    return 0.5 * float(
        n * (z[0] ** 2 + z[1] ** 2)
        + (n - 1) * (s[0] + s[1]) * z[2] ** 2
        + alpha * (z[3] ** 2 + z[4] ** 2)
    )


def potential(
    s: np.ndarray, n: int, eps: float, beta: float, gamma: float, r0: float | None = None
) -> float:
    """Potential energy of a shape, docs/math.md section 9 eq. (17) (may be negative).

        V(s) = beta [ (s1 s2)^(-(gamma-1)/2) - r0^(-2(gamma-1)) ]

    Zero when s1 s2 = r0^4, negative for larger shapes.  Not an edge cost.

    Args:
        s: (2,) shape (s1, s2), m^2.
        n, eps: robots and safety distance; r0 defaults to N eps / 2.
        beta, gamma: constants of (17); gamma >= 1.
        r0: zero-energy radius (m).
    """
    s = _check_shape(s)
    gamma = _check_gamma(gamma)
    r = _resolve_r0(n, eps, r0)
    return float(beta * (_area_power(s[0], s[1], gamma) - r ** (-2.0 * (gamma - 1.0))))


def potential_shifted(
    s: np.ndarray, n: int, eps: float, beta: float, gamma: float, r0: float | None = None
) -> float:
    """Shifted potential V+ = V + beta r0^(-2(gamma-1)) = beta (s1 s2)^(-(gamma-1)/2) >= 0.

    docs/math.md section 9.  The result depends on neither n, eps nor r0 (they cancel); the
    parameters are kept so that all potentials share one signature.
    """
    s = _check_shape(s)
    gamma = _check_gamma(gamma)
    _resolve_r0(n, eps, r0)
    return float(beta * _area_power(s[0], s[1], gamma))


def potential_reference(
    s: np.ndarray, n: int, eps: float, beta: float, gamma: float, r0: float | None = None
) -> float:
    """Reference potential |V(s)| + beta r0^(-2(gamma-1)) > 0 (module docstring).

    Equal to V+ for s1 s2 <= r0^4, V+ mirrored about the reference level beyond;
    smallest (beta r0^(-2(gamma-1))) on the reference curve s1 s2 = r0^4.
    docs/math.md section 9, eq. (17).
    """
    s = _check_shape(s)
    gamma = _check_gamma(gamma)
    r = _resolve_r0(n, eps, r0)
    a0 = r ** (-2.0 * (gamma - 1.0))
    return float(_rate(s[0], s[1], float(beta), gamma, a0, "reference"))


def potential_rate(
    s: np.ndarray,
    n: int,
    eps: float,
    beta: float,
    gamma: float,
    r0: float | None = None,
    kind: PotentialKind = "reference",
) -> float:
    """The planner's cost per unit time of a shape: V+ or the reference potential."""
    if kind == "shifted":
        return potential_shifted(s, n, eps, beta, gamma, r0)
    if kind == "reference":
        return potential_reference(s, n, eps, beta, gamma, r0)
    raise ValueError(f"potential_kind must be 'shifted' or 'reference', got {kind!r}")


def _action(dmu_sq, dth, ds_sq, sbar_sum, n: int, alpha: float):
    """A of docs/math.md section 9 from precomputed differences, elementwise."""
    return 0.5 * (n * dmu_sq + (n - 1) * sbar_sum * dth * dth + alpha * ds_sq)


def _cost(action, rate, dt: float | None):
    if dt is None:
        return 2.0 * np.sqrt(action * rate)
    return action / dt + rate * dt


def edge_cost(
    xa: np.ndarray,
    xb: np.ndarray,
    n: int,
    alpha: float,
    beta: float,
    gamma: float,
    dt: float | None = None,
    *,
    potential_kind: PotentialKind = "shifted",
    r0: float | None = None,
) -> float:
    """Energy cost of moving from abstract state xa to xb, docs/math.md section 9.

        A = 1/2 [ N |dmu|^2 + (N-1)(sbar1 + sbar2) dth^2 + alpha |ds|^2 ]
        cost = A/dt + P(sbar) dt,  or  2 sqrt(A P(sbar)) when dt is None

    with dth = wrap(theta_b - theta_a), sbar = (s_a + s_b)/2 (midpoint rule) and P
    the shifted potential V+ (default) or the reference potential (then r0 is
    required).  Symmetric in (xa, xb) and never negative.

    Args:
        xa, xb: (5,) abstract states (mu1, mu2, theta, s1, s2), s > 0.
        n: number of robots N.
        alpha, beta, gamma: metric and potential constants, alpha, beta >= 0,
            gamma >= 1.
        dt: traversal time (s), > 0, or None for the time-free form.
        potential_kind: "shifted" (V+) or "reference".
        r0: zero-energy radius (m), needed for "reference".
    """
    a = np.asarray(xa, dtype=float)
    b = np.asarray(xb, dtype=float)
    if a.shape != (5,) or b.shape != (5,):
        raise ValueError(f"xa and xb must have shape (5,), got {a.shape} and {b.shape}")
    _check_shape(a[3:])
    _check_shape(b[3:])
    gamma = _check_gamma(gamma)
    if dt is not None and not dt > 0.0:
        raise ValueError(f"dt must be > 0 or None, got {dt}")
    if potential_kind == "reference":
        if r0 is None:
            raise ValueError("potential_kind='reference' needs r0")
        a0 = _resolve_r0(n, 1.0, r0) ** (-2.0 * (gamma - 1.0))
    else:
        a0 = 0.0
    dmu = b[:2] - a[:2]
    ds = b[3:] - a[3:]
    sbar = 0.5 * (a[3:] + b[3:])
    dth = float(wrap_angle(float(b[2] - a[2])))
    action = _action(float(dmu @ dmu), dth, float(ds @ ds), float(sbar.sum()), n, alpha)
    rate = _rate(sbar[0], sbar[1], float(beta), gamma, a0, potential_kind)
    return float(_cost(action, rate, dt))


# --------------------------------------------------------------------------- admissibility


def _as_polygons(obstacles: Sequence[np.ndarray] | np.ndarray | None) -> list[np.ndarray]:
    """Obstacles as a list of (M, 2) float vertex arrays, M >= 3."""
    if obstacles is None:
        return []
    polys = []
    for k, poly in enumerate(obstacles):
        p = np.asarray(poly, dtype=float)
        if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 3 or not np.all(np.isfinite(p)):
            raise ValueError(
                f"obstacle {k} must be a finite (M, 2) vertex array with M >= 3, got {p.shape}"
            )
        polys.append(p)
    return polys


def _check_bounds(bounds: Bounds | None) -> Bounds | None:
    if bounds is None:
        return None
    xmin, xmax, ymin, ymax = (float(v) for v in bounds)
    if not (xmin < xmax and ymin < ymax):
        raise ValueError(f"bounds must be (xmin, xmax, ymin, ymax) with min < max, got {bounds}")
    return xmin, xmax, ymin, ymax


def _polygon_clear(mu, cos_t, sin_t, inv_a, inv_b, poly) -> np.ndarray:
    """Per state, True when the ellipse misses the polygon.

    The polygon is mapped into the ellipse frame scaled to the unit circle (an affine
    map, which keeps segments and insideness): it meets the ellipse iff an edge comes
    within distance 1 of the origin or the origin lies inside it (even-odd rule).
    mu (M, 2), cos_t, sin_t, inv_a, inv_b (M,), poly (V, 2).
    """
    dx = poly[None, :, 0] - mu[:, 0:1]
    dy = poly[None, :, 1] - mu[:, 1:2]
    u = (cos_t[:, None] * dx + sin_t[:, None] * dy) * inv_a[:, None]
    v = (cos_t[:, None] * dy - sin_t[:, None] * dx) * inv_b[:, None]
    un = np.roll(u, -1, axis=1)
    vn = np.roll(v, -1, axis=1)
    eu = un - u
    ev = vn - v
    length_sq = eu * eu + ev * ev
    t = -(u * eu + v * ev) / np.where(length_sq > 0.0, length_sq, 1.0)
    np.clip(t, 0.0, 1.0, out=t)
    cu = u + t * eu
    cv = v + t * ev
    near = np.any(cu * cu + cv * cv <= 1.0, axis=1)
    crosses = (v > 0.0) != (vn > 0.0)
    u_cross = u - v * eu / np.where(crosses, ev, 1.0)
    inside = (np.count_nonzero(crosses & (u_cross > 0.0), axis=1) % 2) == 1
    return ~(near | inside)


def admissible_states(
    states: np.ndarray,
    obstacles: Sequence[np.ndarray] | None,
    k_sigma: float,
    rho: float,
    bounds: Bounds | None = None,
) -> np.ndarray:
    """Vectorised :func:`ellipse_clear` for many abstract states (docs/math.md section 9).

    Args:
        states: (M, 5) abstract states (mu1, mu2, theta, s1, s2).
        obstacles: polygons, each an (V, 2) vertex array (convex or simple).
        k_sigma: standard deviations covered by the ellipse, >= 0.
        rho: robot radius added to both semi-axes (m), >= 0.
        bounds: optional workspace (xmin, xmax, ymin, ymax) the ellipse must stay in.

    Returns:
        (M,) bool, True where the grown ellipse meets no obstacle (and stays inside
        the bounds).  States with a non-positive or non-finite s are not admissible.
    """
    x = np.asarray(states, dtype=float)
    if x.ndim != 2 or x.shape[1] != 5:
        raise ValueError(f"states must have shape (M, 5), got {x.shape}")
    if not (k_sigma >= 0.0 and rho >= 0.0):
        raise ValueError(f"k_sigma and rho must be >= 0, got {k_sigma}, {rho}")
    polys = _as_polygons(obstacles)
    bounds = _check_bounds(bounds)
    ok = np.all(np.isfinite(x), axis=1) & (x[:, 3] > 0.0) & (x[:, 4] > 0.0)
    s1 = np.where(ok, x[:, 3], 1.0)
    s2 = np.where(ok, x[:, 4], 1.0)
    a = k_sigma * np.sqrt(s1) + rho
    b = k_sigma * np.sqrt(s2) + rho
    ok &= (a > 0.0) & (b > 0.0)
    cos_t = np.cos(x[:, 2])
    sin_t = np.sin(x[:, 2])
    # Half extents of the ellipse's axis-aligned bounding box.
    hx = np.sqrt((a * cos_t) ** 2 + (b * sin_t) ** 2)
    hy = np.sqrt((a * sin_t) ** 2 + (b * cos_t) ** 2)
    mu = x[:, :2]
    if bounds is not None:
        xmin, xmax, ymin, ymax = bounds
        ok &= (mu[:, 0] - hx >= xmin) & (mu[:, 0] + hx <= xmax)
        ok &= (mu[:, 1] - hy >= ymin) & (mu[:, 1] + hy <= ymax)
    with np.errstate(divide="ignore"):
        inv_a = 1.0 / a
        inv_b = 1.0 / b
    for poly in polys:
        lo = poly.min(axis=0)
        hi = poly.max(axis=0)
        candidates = np.flatnonzero(
            ok
            & (mu[:, 0] + hx >= lo[0])
            & (mu[:, 0] - hx <= hi[0])
            & (mu[:, 1] + hy >= lo[1])
            & (mu[:, 1] - hy <= hi[1])
        )
        for start in range(0, candidates.size, _CHUNK):
            c = candidates[start : start + _CHUNK]
            ok[c] = _polygon_clear(mu[c], cos_t[c], sin_t[c], inv_a[c], inv_b[c], poly)
    return ok


def ellipse_clear(
    x: np.ndarray,
    obstacles: Sequence[np.ndarray] | None,
    k_sigma: float,
    rho: float,
    bounds: Bounds | None = None,
) -> bool:
    """Is abstract state x admissible?  docs/math.md section 9.

    The ellipse centred at mu with axes along theta and semi-axes
    k_sigma sqrt(s1) + rho and k_sigma sqrt(s2) + rho (docs/math.md section 1: sqrt(s_i)
    are the 1-sigma semi-axes) must meet no obstacle polygon (touching counts as
    meeting), and stay inside ``bounds`` = (xmin, xmax, ymin, ymax) if given.

    Args:
        x: (5,) abstract state.
        obstacles: polygons, each an (V, 2) vertex array.
        k_sigma, rho: ellipse size, >= 0.
        bounds: optional workspace rectangle.
    """
    x = np.asarray(x, dtype=float)
    if x.shape != (5,):
        raise ValueError(f"x must have shape (5,), got {x.shape}")
    return bool(admissible_states(x[None, :], obstacles, k_sigma, rho, bounds)[0])


# --------------------------------------------------------------------------- lattice


def _increasing(name: str, values, positive: bool = False) -> np.ndarray:
    v = np.array(values, dtype=float).reshape(-1)
    if v.size == 0 or not np.all(np.isfinite(v)) or np.any(np.diff(v) <= 0.0):
        raise ValueError(f"{name} must be a non-empty, strictly increasing list of numbers")
    if positive and v[0] <= 0.0:
        raise ValueError(f"{name} must be > 0, got {v.tolist()}")
    v.setflags(write=False)
    return v


@dataclass(frozen=True, eq=False)
class Lattice:
    """A grid over the abstract space (docs/math.md section 9, "Grid").

    Attributes:
        mu1: (n1,) strictly increasing centroid x values (m).
        mu2: (n2,) strictly increasing centroid y values (m).
        n_theta: number of angles, theta_j = -pi/2 + j pi / n_theta (periodic mod pi).
        s1: (m1,) strictly increasing positive values of s1 (m^2).
        s2: (m2,) strictly increasing positive values of s2 (m^2).
        diagonal: also connect diagonal neighbours in (mu1, mu2).

    Nodes are flat indices into the grid of shape (n1, n2, n_theta, m1, m2) (C order);
    only nodes with s1 >= s2 are valid.
    """

    mu1: np.ndarray
    mu2: np.ndarray
    n_theta: int
    s1: np.ndarray
    s2: np.ndarray
    diagonal: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "mu1", _increasing("mu1", self.mu1))
        object.__setattr__(self, "mu2", _increasing("mu2", self.mu2))
        object.__setattr__(self, "s1", _increasing("s1", self.s1, positive=True))
        object.__setattr__(self, "s2", _increasing("s2", self.s2, positive=True))
        if int(self.n_theta) < 1:
            raise ValueError(f"n_theta must be >= 1, got {self.n_theta}")
        object.__setattr__(self, "n_theta", int(self.n_theta))
        if not np.any(self.s1[:, None] >= self.s2[None, :]):
            raise ValueError("no node has s1 >= s2: check the s1 and s2 values")

    @classmethod
    def regular(
        cls,
        mu1_range: tuple[float, float],
        mu2_range: tuple[float, float],
        step: float,
        n_theta: int,
        s1_values: Sequence[float],
        s2_values: Sequence[float] | None = None,
        diagonal: bool = True,
        step2: float | None = None,
    ) -> Lattice:
        """Evenly spaced centroids from each range's low end, ``step`` apart (``step2``
        for mu2 if given), up to the high end; s2 values default to the s1 values."""

        def axis(lo: float, hi: float, h: float) -> np.ndarray:
            if not h > 0.0 or not hi >= lo:
                raise ValueError(f"need step > 0 and hi >= lo, got {lo}, {hi}, {h}")
            count = int(math.floor((hi - lo) / h + 1e-9)) + 1
            return lo + h * np.arange(count)

        return cls(
            mu1=axis(float(mu1_range[0]), float(mu1_range[1]), float(step)),
            mu2=axis(float(mu2_range[0]), float(mu2_range[1]), float(step2 or step)),
            n_theta=n_theta,
            s1=s1_values,
            s2=s1_values if s2_values is None else s2_values,
            diagonal=diagonal,
        )

    @property
    def theta(self) -> np.ndarray:
        """(n_theta,) angle values in [-pi/2, pi/2)."""
        return -math.pi / 2 + math.pi * np.arange(self.n_theta) / self.n_theta

    @property
    def shape(self) -> tuple[int, int, int, int, int]:
        """Grid shape (n1, n2, n_theta, m1, m2)."""
        return (self.mu1.size, self.mu2.size, self.n_theta, self.s1.size, self.s2.size)

    @property
    def size(self) -> int:
        """Number of grid points (valid or not)."""
        return int(np.prod(self.shape))

    def coordinates(self) -> np.ndarray:
        """(size, 5) abstract state of every grid point, in flat-index order."""
        grids = np.meshgrid(self.mu1, self.mu2, self.theta, self.s1, self.s2, indexing="ij")
        return np.stack([g.reshape(-1) for g in grids], axis=1)

    def valid(self) -> np.ndarray:
        """(size,) bool, True where s1 >= s2 (principal convention, docs/math.md section 1)."""
        ok = self.s1[:, None] >= self.s2[None, :]
        return np.broadcast_to(ok, self.shape).reshape(-1).copy()

    def state(self, index: int) -> np.ndarray:
        """(5,) abstract state of node ``index``."""
        i1, i2, it, j1, j2 = np.unravel_index(int(index), self.shape)
        return np.array(
            [self.mu1[i1], self.mu2[i2], self.theta[it], self.s1[j1], self.s2[j2]], dtype=float
        )

    def nearest(self, x: np.ndarray) -> int:
        """Flat index of the valid node nearest to x (per coordinate; theta mod pi,
        (s1, s2) the nearest valid pair in the s plane)."""
        x = np.asarray(x, dtype=float)
        i1 = int(np.argmin(np.abs(self.mu1 - x[0])))
        i2 = int(np.argmin(np.abs(self.mu2 - x[1])))
        it = int(np.argmin(np.abs(wrap_angle(self.theta - x[2]))))
        d = (self.s1[:, None] - x[3]) ** 2 + (self.s2[None, :] - x[4]) ** 2
        d = np.where(self.s1[:, None] >= self.s2[None, :], d, np.inf)
        j1, j2 = np.unravel_index(int(np.argmin(d)), d.shape)
        return int(np.ravel_multi_index((i1, i2, it, int(j1), int(j2)), self.shape))

    def moves(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """Every edge once, grouped by move type: a list of (src, dst) flat-index arrays.

        Move types: +1 in each of the 5 indices (theta wraps when n_theta >= 3) and,
        with ``diagonal``, (+1, +1) and (+1, -1) in (mu1, mu2).  Edges touching an
        invalid node (s1 < s2) are left out.
        """
        shape = self.shape
        idx = np.arange(self.size).reshape(shape)
        valid = self.valid()
        offsets = [
            (1, 0, 0, 0, 0),
            (0, 1, 0, 0, 0),
            (0, 0, 1, 0, 0),
            (0, 0, 0, 1, 0),
            (0, 0, 0, 0, 1),
        ]
        if self.diagonal:
            offsets += [(1, 1, 0, 0, 0), (1, -1, 0, 0, 0)]
        out = []
        for off in offsets:
            if off[2] and self.n_theta == 1:
                continue
            target = idx
            src_sl: list[slice] = []
            dst_sl: list[slice] = []
            for axis, o in enumerate(off):
                if o == 0:
                    src_sl.append(slice(None))
                    dst_sl.append(slice(None))
                elif axis == 2 and self.n_theta >= 3:
                    target = np.roll(idx, -1, axis=2)
                    src_sl.append(slice(None))
                    dst_sl.append(slice(None))
                elif o > 0:
                    src_sl.append(slice(0, -1))
                    dst_sl.append(slice(1, None))
                else:
                    src_sl.append(slice(1, None))
                    dst_sl.append(slice(0, -1))
            src = idx[tuple(src_sl)].reshape(-1)
            dst = target[tuple(dst_sl)].reshape(-1)
            keep = valid[src] & valid[dst]
            out.append((src[keep], dst[keep]))
        return out

    def neighbours(self, index: int) -> np.ndarray:
        """Sorted flat indices of the valid lattice neighbours of node ``index``."""
        index = int(index)
        found = []
        for src, dst in self.moves():
            found.append(dst[src == index])
            found.append(src[dst == index])
        return np.unique(np.concatenate(found))


# --------------------------------------------------------------------------- search


@dataclass(frozen=True, eq=False)
class PlanResult:
    """Outcome of :func:`plan`.

    Attributes:
        waypoints: (W, 5) abstract states: the start, the lattice nodes of the path,
            the goal (start and goal exactly as given, normalised); (0, 5) if not found.
        cost: total edge cost of the waypoint sequence (docs/math.md section 9), inf if
            not found.
        nodes_expanded: nodes popped and closed by A*.
        search_time_s: wall time of the A* loop.
        found: whether a path exists.
        reason: why no path was found ("" when found).
        setup_time_s: wall time of the vectorised admissibility and edge-cost passes.
        nodes_admissible: lattice nodes whose ellipse is clear.
        lattice_path: (L,) flat lattice indices of the path.
        start, goal: (5,) normalised start and goal.
        r0: the zero-energy radius the cost used (m; N eps / 2 unless given).
        potential_kind: "reference" or "shifted" (module docstring).
    """

    waypoints: np.ndarray
    cost: float
    nodes_expanded: int
    search_time_s: float
    found: bool
    reason: str = ""
    setup_time_s: float = 0.0
    nodes_admissible: int = 0
    lattice_path: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    start: np.ndarray = field(default_factory=lambda: np.full(5, np.nan))
    goal: np.ndarray = field(default_factory=lambda: np.full(5, np.nan))
    r0: float = math.nan
    potential_kind: str = "reference"


def _rate_floor(lattice: Lattice, beta: float, gamma: float, a0: float, kind: str) -> float:
    """Lower bound of P over the lattice's s box (edge midpoints stay inside it)."""
    a_lo = float(_area_power(lattice.s1[-1], lattice.s2[-1], gamma))
    a_hi = float(_area_power(lattice.s1[0], lattice.s2[0], gamma))
    if kind == "shifted":
        return beta * a_lo
    if a0 < a_lo:
        return beta * a_lo
    if a0 > a_hi:
        return beta * (2.0 * a0 - a_hi)
    return beta * a0


def _state_from_lattice_theta(x: np.ndarray) -> np.ndarray:
    """Lattice angles live in [-pi/2, pi/2); report them in (-pi/2, pi/2]."""
    y = x.copy()
    y[:, 2] = -wrap_angle(-y[:, 2]) + 0.0  # + 0.0 turns -0.0 into 0.0
    return y


def plan(
    start: np.ndarray,
    goal: np.ndarray,
    obstacles: Sequence[np.ndarray] | None,
    lattice: Lattice,
    n: int,
    eps: float,
    alpha: float,
    beta: float,
    gamma: float,
    r0: float | None = None,
    k_sigma: float = 1.0,
    rho: float = 0.25,
    bounds: Bounds | None = None,
    *,
    potential_kind: PotentialKind = "reference",
    dt: float | None = None,
    heuristic: bool = True,
) -> PlanResult:
    """Minimum-energy path of the ensemble through admissible abstract states.

    Paper Sec. V, docs/math.md section 9.  A* on ``lattice`` from the
    node nearest the start to the node nearest the goal, through nodes whose ellipse is
    clear (:func:`admissible_states`), with the edge cost of :func:`edge_cost`
    (module docstring for the potential).  The heuristic
    sqrt(2 P_min) sqrt(N |dmu|^2 + alpha |ds|^2), P_min the least potential rate over
    the lattice's s range, never exceeds the cost to go and is consistent, so the plan
    is optimal on the lattice (``heuristic=False`` gives plain Dijkstra).

    Args:
        start, goal: (5,) abstract states; normalised (s1 >= s2, docs/math.md section 1).
        obstacles: polygons, each an (V, 2) vertex array.
        lattice: the grid to search.
        n: number of robots N (>= 2).
        eps: safety distance epsilon (m); r0 defaults to N eps / 2.
        alpha, beta, gamma: metric and potential constants (alpha, beta > 0, gamma >= 1).
        r0: zero-energy radius (m).
        k_sigma, rho: ellipse size for admissibility.
        bounds: optional workspace (xmin, xmax, ymin, ymax).
        potential_kind: "reference" (r0 matters) or "shifted" (V+).
        dt: fixed traversal time per edge (s), or None for the time-free cost.
        heuristic: use the A* heuristic.

    Returns:
        :class:`PlanResult`; ``found`` False with a ``reason`` when the start, the goal
        or their nearest nodes are not admissible, or no admissible path joins them.
    """
    t_setup = time.perf_counter()
    x0 = normalize_goal(start)
    xg = normalize_goal(goal)
    n = int(n)
    gamma = _check_plan_args(n, eps, alpha, beta, gamma, potential_kind, dt)
    r = _resolve_r0(n, eps, r0)
    a0 = r ** (-2.0 * (gamma - 1.0)) if potential_kind == "reference" else 0.0
    polys = _as_polygons(obstacles)
    bounds = _check_bounds(bounds)

    def result(found: bool, reason: str = "", admissible: int = 0, setup: float = 0.0,
               **kw) -> PlanResult:
        out = dict(waypoints=np.zeros((0, 5)), cost=math.inf, nodes_expanded=0,
                   search_time_s=0.0)
        out.update(kw)
        return PlanResult(r0=r, potential_kind=potential_kind, found=found, reason=reason,
                          setup_time_s=setup, nodes_admissible=admissible, start=x0, goal=xg,
                          **out)

    ends = admissible_states(np.stack([x0, xg]), polys, k_sigma, rho, bounds)
    if not ends[0]:
        return result(False, "the start state is not admissible (its ellipse meets an "
                             "obstacle)")
    if not ends[1]:
        return result(False, "the goal state is not admissible (its ellipse meets an "
                             "obstacle)")
    coords = lattice.coordinates()
    ok = lattice.valid() & admissible_states(coords, polys, k_sigma, rho, bounds)
    n_ok = int(ok.sum())
    si, gi = lattice.nearest(x0), lattice.nearest(xg)
    if not ok[si]:
        return result(False, "the lattice node nearest the start is not admissible", n_ok)
    if not ok[gi]:
        return result(False, "the lattice node nearest the goal is not admissible", n_ok)
    rate = (beta, gamma, a0, potential_kind)
    nbr, cost_table = _edge_tables(lattice, coords, ok, n, alpha, rate, dt)
    h = _heuristic(lattice, coords, gi, n, alpha, rate) if heuristic else [0.0] * lattice.size
    setup_s = time.perf_counter() - t_setup

    t_search = time.perf_counter()
    dist, parent, expanded, reached = _astar(nbr, cost_table, h, si, gi)
    search_s = time.perf_counter() - t_search
    if not reached:
        return result(False, "no admissible path on the lattice joins the start and the goal",
                      n_ok, setup_s, nodes_expanded=expanded, search_time_s=search_s)
    path = [gi]
    while path[-1] != si:
        path.append(parent[path[-1]])
    path.reverse()
    nodes = _state_from_lattice_theta(coords[path])
    # Lattice nodes that coincide with the exact start or goal are not repeated.
    middle = nodes
    if middle.shape[0] and np.allclose(middle[0], x0, rtol=0.0, atol=1e-12):
        middle = middle[1:]
    if middle.shape[0] and np.allclose(middle[-1], xg, rtol=0.0, atol=1e-12):
        middle = middle[:-1]

    def exact_cost(xa: np.ndarray, xb: np.ndarray) -> float:
        return edge_cost(xa, xb, n, alpha, beta, gamma, dt, potential_kind=potential_kind, r0=r)

    total = float(dist[gi])
    total += exact_cost(x0, nodes[0]) + exact_cost(nodes[-1], xg)
    return result(True, "", n_ok, setup_s, waypoints=np.vstack([x0[None, :], middle,
                                                                 xg[None, :]]),
                  cost=total, nodes_expanded=expanded, search_time_s=search_s,
                  lattice_path=np.asarray(path, dtype=np.int64))


def _check_plan_args(n: int, eps: float, alpha: float, beta: float, gamma: float,
                     potential_kind: str, dt: float | None) -> float:
    """Refuse what :func:`plan` cannot take (ValueError, one line); returns gamma."""
    if n < 2:
        raise ValueError(f"n must be >= 2, got {n}")
    if not (alpha > 0.0 and beta > 0.0):
        raise ValueError(f"alpha and beta must be > 0, got {alpha}, {beta}")
    if potential_kind not in ("shifted", "reference"):
        raise ValueError(f"potential_kind must be 'shifted' or 'reference', got {potential_kind!r}")
    if dt is not None and not dt > 0.0:
        raise ValueError(f"dt must be > 0 or None, got {dt}")
    if not eps > 0.0:
        raise ValueError(f"eps must be > 0, got {eps}")
    return _check_gamma(gamma)


def _edge_tables(lattice: Lattice, coords: np.ndarray, ok: np.ndarray, n: int, alpha: float,
                 rate: tuple, dt: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Each node's neighbours and edge costs (size, 2 moves): column 2m is move m
    forward, 2m + 1 backward; -1 and inf where an end is not admissible."""
    beta, gamma, a0, potential_kind = rate
    moves = lattice.moves()
    size = lattice.size
    nbr = np.full((size, 2 * len(moves)), -1, dtype=np.int32)
    cost_table = np.full((size, 2 * len(moves)), np.inf)
    for m, (src, dst) in enumerate(moves):
        keep = ok[src] & ok[dst]
        src, dst = src[keep], dst[keep]
        xa, xb = coords[src], coords[dst]
        dmu = xb[:, :2] - xa[:, :2]
        ds = xb[:, 3:] - xa[:, 3:]
        sbar = 0.5 * (xa[:, 3:] + xb[:, 3:])
        dth = wrap_angle(xb[:, 2] - xa[:, 2])
        action = _action(np.einsum("ij,ij->i", dmu, dmu), dth, np.einsum("ij,ij->i", ds, ds),
                         sbar.sum(axis=1), n, alpha)
        c = _cost(action, _rate(sbar[:, 0], sbar[:, 1], beta, gamma, a0, potential_kind), dt)
        nbr[src, 2 * m] = dst
        cost_table[src, 2 * m] = c
        nbr[dst, 2 * m + 1] = src
        cost_table[dst, 2 * m + 1] = c
    return nbr, cost_table


def _heuristic(lattice: Lattice, coords: np.ndarray, gi: int, n: int, alpha: float,
               rate: tuple) -> list[float]:
    """A*'s heuristic of every node (see :func:`plan`): admissible and consistent."""
    beta, gamma, a0, potential_kind = rate
    weight = math.sqrt(2.0 * _rate_floor(lattice, beta, gamma, a0, potential_kind))
    dmu = coords[:, :2] - coords[gi, :2]
    ds = coords[:, 3:] - coords[gi, 3:]
    return (weight * np.sqrt(n * np.einsum("ij,ij->i", dmu, dmu)
                             + alpha * np.einsum("ij,ij->i", ds, ds))).tolist()


def _astar(nbr: np.ndarray, cost_table: np.ndarray, h: list[float], si: int, gi: int
           ) -> tuple[list[float], list[int], int, bool]:
    """A* from si to gi: (dist, parent, nodes expanded, reached)."""
    size = nbr.shape[0]
    inf = math.inf
    dist = [inf] * size
    parent = [-1] * size
    closed = bytearray(size)
    dist[si] = 0.0
    heap = [(h[si], 0.0, si)]
    push, pop = heapq.heappush, heapq.heappop
    expanded = 0
    while heap:
        _, g, i = pop(heap)
        if closed[i]:
            continue
        closed[i] = 1
        expanded += 1
        if i == gi:
            return dist, parent, expanded, True
        for j, c in zip(nbr[i].tolist(), cost_table[i].tolist(), strict=True):
            if j < 0 or closed[j]:
                continue
            nd = g + c
            if nd < dist[j]:
                dist[j] = nd
                parent[j] = i
                push(heap, (nd + h[j], nd, j))
    return dist, parent, expanded, False


# --------------------------------------------------------------------------- plotting


def plot_plan(
    result: PlanResult,
    obstacles: Sequence[np.ndarray] | None,
    path: str | Path,
    k_sigma: float = 1.0,
    rho: float = 0.25,
    bounds: Bounds | None = None,
    dpi: int = 150,
) -> None:
    """Draw a plan like the paper's Fig. 2 and save it (PNG, SVG or PDF by the file's
    suffix; PNG at ``dpi``).

    Obstacles filled (magenta), the admissibility ellipse (k_sigma sqrt(s_i) + rho
    semi-axes) at every waypoint, the centroid path, the start in red and the goal in
    blue, each in the legend; the title gives the cost and the zero-energy radius r0.
    Without a path, only the obstacles, the start and the goal are drawn.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Ellipse, Polygon, Rectangle

    def ellipse(x: np.ndarray, **kw) -> Ellipse:
        return Ellipse(
            (x[0], x[1]),
            width=2.0 * (k_sigma * math.sqrt(x[3]) + rho),
            height=2.0 * (k_sigma * math.sqrt(x[4]) + rho),
            angle=math.degrees(x[2]),
            **kw,
        )

    # a bare Figure on the Agg canvas: no pyplot, no global backend switch
    fig = Figure(figsize=(7, 6), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    for k, poly in enumerate(_as_polygons(obstacles)):
        ax.add_patch(Polygon(poly, closed=True, facecolor="magenta", edgecolor="purple",
                             label="obstacle" if k == 0 else None))
    if bounds is not None:
        xmin, xmax, ymin, ymax = _check_bounds(bounds)
        ax.add_patch(Rectangle((xmin, ymin), xmax - xmin, ymax - ymin, fill=False,
                               edgecolor="k", label="workspace"))
    w = result.waypoints
    if w.shape[0] > 0:
        for k, x in enumerate(w[1:-1]):
            ax.add_patch(ellipse(x, fill=False, edgecolor="0.4", linewidth=0.8,
                                 label="waypoint (admissibility ellipse)" if k == 0 else None))
        ax.plot(w[:, 0], w[:, 1], "-", color="k", linewidth=1.0, label="centroid path")
    size = rf"$k_\sigma\sqrt{{s_i}} + \rho$, $k_\sigma$ = {k_sigma:g}, $\rho$ = {rho:g} m"
    if np.all(np.isfinite(result.start)):
        ax.add_patch(ellipse(result.start, fill=False, edgecolor="red", linewidth=2.0,
                             label="start"))
    if np.all(np.isfinite(result.goal)):
        ax.add_patch(ellipse(result.goal, fill=False, edgecolor="blue", linewidth=2.0,
                             label="goal"))
    ax.set_aspect("equal")
    ax.autoscale_view()
    r0 = "" if not math.isfinite(result.r0) else (
        f", r0 = {result.r0:g} m" if result.potential_kind == "reference"
        else ", shifted potential")
    title = (f"plan: cost {result.cost:.3g}{r0}" if result.found
             else f"no path: {result.reason}{r0}")
    ax.set_title(f"{title}\nellipse semi-axes {size}", fontsize=9)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="best", fontsize="x-small")
    fig.savefig(Path(path), dpi=dpi)
