"""The abstraction map of Michael & Kumar (RSS 2008) and its Jacobians.

The ensemble of N robots at reference points ``q`` (N, 2) is summarised by the
abstract state ``x = (mu1, mu2, theta, s1, s2)``: the centroid, the orientation
of the principal axes and the two sample variances along them (docs/math.md section
1).  Conventions, fixed here once for the whole project (docs/math.md section 1,
"Recommended convention"):

* principal axes, ``s1 >= s2``, ``theta`` in (-pi/2, pi/2];
* every angle difference is wrapped mod pi (:func:`wrap_angle`);
* goals are normalised (:func:`normalize_goal`);
* near ``s1 = s2`` theta is unobservable: :func:`abstract_error` zeroes the
  angle error inside a guard band.

Everything here is a pure function on numpy arrays.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "wrap_angle",
    "rot",
    "abstract_state",
    "normalize_goal",
    "abstract_error",
    "in_guard_band",
    "body_coordinates",
    "jacobian",
    "frame_map",
    "jjt_diagonal",
    "error_within",
]

#: Relative guard band near s1 = s2 (docs/math.md section 1, item 3).
GUARD_ETA = 5e-3


def wrap_angle(a: float | np.ndarray) -> float | np.ndarray:
    """Wrap an angle difference mod pi into [-pi/2, pi/2) (docs/math.md section 0).

    The ellipse is symmetric under theta -> theta + pi, so angle errors are only
    defined mod pi.  Works elementwise on arrays.
    """
    if isinstance(a, np.ndarray):
        return np.mod(a + math.pi / 2, math.pi) - math.pi / 2
    return (a + math.pi / 2) % math.pi - math.pi / 2


def rot(a: float) -> np.ndarray:
    """Rotation matrix R(a), shape (2, 2) (docs/math.md section 0)."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s], [s, c]])


def _theta_to_principal(theta: float) -> float:
    """Map theta into (-pi/2, pi/2]."""
    t = wrap_angle(theta)
    return math.pi / 2 if t <= -math.pi / 2 + 1e-15 else t


def abstract_state(q: np.ndarray) -> np.ndarray:
    """Abstract state phi(q) (docs/math.md section 1).

    Args:
        q: (N, 2) positions of the reference points, N >= 3.

    Returns:
        (5,) array ``(mu1, mu2, theta, s1, s2)`` with s1 >= s2 >= 0 (m^2, sample
        variances along the principal axes, kappa = 1/(N-1)) and theta in
        (-pi/2, pi/2].
    """
    q = np.asarray(q, dtype=float)
    if q.ndim != 2 or q.shape[1] != 2:
        raise ValueError(f"q must have shape (N, 2), got {q.shape}")
    n = q.shape[0]
    if n < 2:
        raise ValueError("the abstract state needs at least 2 robots")
    mu = q.mean(axis=0)
    d = q - mu
    sxx = float(d[:, 0] @ d[:, 0])
    syy = float(d[:, 1] @ d[:, 1])
    sxy = float(d[:, 0] @ d[:, 1])
    kappa = 1.0 / (n - 1)
    theta = 0.5 * math.atan2(2.0 * sxy, sxx - syy)
    c = 0.5 * (sxx + syy)
    r = math.hypot(0.5 * (sxx - syy), sxy)
    return np.array(
        [mu[0], mu[1], _theta_to_principal(theta), kappa * (c + r), max(kappa * (c - r), 0.0)]
    )


def normalize_goal(x: np.ndarray) -> np.ndarray:
    """Normalise a desired abstract state to the principal convention.

    If s1 < s2, swap them and turn theta by pi/2; theta is then reduced into
    (-pi/2, pi/2] (docs/math.md section 1, item 1).

    Args:
        x: (5,) abstract state.

    Returns:
        (5,) normalised copy.
    """
    x = np.array(x, dtype=float)
    if x.shape != (5,):
        raise ValueError(f"an abstract state has 5 components, got shape {x.shape}")
    if x[3] < x[4]:
        x[3], x[4] = x[4], x[3]
        x[2] += math.pi / 2
    x[2] = _theta_to_principal(float(x[2]))
    return x


def in_guard_band(s1: float, s2: float, eta: float = GUARD_ETA) -> bool:
    """True when the shape is so close to isotropic that theta is unobservable.

    docs/math.md section 1, item 3: (s1 - s2) < eta (s1 + s2).
    """
    return (s1 - s2) < eta * (s1 + s2)


def abstract_error(x_des: np.ndarray, x: np.ndarray, eta: float = GUARD_ETA) -> np.ndarray:
    """Error x~ = x_des - x with the angle wrapped mod pi (docs/math.md section 5).

    Inside the guard band near s1 = s2 the angle error is set to 0, which removes
    the ill-conditioned theta term from the convergence row (docs/math.md section 1).

    Args:
        x_des: (5,) desired abstract state (normalised).
        x: (5,) current abstract state.

    Returns:
        (5,) error.
    """
    e = np.asarray(x_des, dtype=float) - np.asarray(x, dtype=float)
    e[2] = wrap_angle(float(e[2]))
    if in_guard_band(float(x[3]), float(x[4]), eta):
        e[2] = 0.0
    return e


def body_coordinates(q: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Body coordinates p_i = R(theta)^T (q_i - mu) (docs/math.md section 0).

    Args:
        q: (N, 2) inertial positions.
        x: (5,) abstract state.

    Returns:
        (N, 2) positions in the group frame B.
    """
    c, s = math.cos(x[2]), math.sin(x[2])
    d = np.asarray(q, dtype=float) - x[:2]
    # R^T d = (c dx + s dy, -s dx + c dy)
    return np.column_stack((c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]))


def jacobian(q: np.ndarray, frame: str = "inertial") -> np.ndarray:
    """Jacobian of the abstraction map (docs/math.md section 2).

    Args:
        q: (N, 2) positions, N >= 3, not collinear, s1 != s2.
        frame: ``"inertial"`` for d x / d q (eq. (3)), or ``"body"`` for the
            moving-frame map zeta = J_body nu with nu_i = R(theta)^T u_i.

    Returns:
        (5, 2N) matrix, columns ordered [q1x, q1y, q2x, q2y, ...].
    """
    q = np.asarray(q, dtype=float)
    n = q.shape[0]
    x = abstract_state(q)
    kappa = 1.0 / (n - 1)
    gap = x[3] - x[4]
    if frame == "body":
        p = body_coordinates(q, x)
        jac = np.zeros((5, 2 * n))
        jac[0, 0::2] = 1.0 / n
        jac[1, 1::2] = 1.0 / n
        jac[2, 0::2] = kappa * p[:, 1] / gap
        jac[2, 1::2] = kappa * p[:, 0] / gap
        jac[3, 0::2] = 2.0 * kappa * p[:, 0]
        jac[4, 1::2] = 2.0 * kappa * p[:, 1]
        return jac
    if frame != "inertial":
        raise ValueError(f"frame must be 'inertial' or 'body', got {frame!r}")
    th = x[2]
    e = np.array([math.cos(th), math.sin(th)])
    nn = np.array([-math.sin(th), math.cos(th)])
    h1 = 2.0 * np.outer(e, e)
    h2 = 2.0 * np.outer(nn, nn)
    h3 = np.outer(e, nn) + np.outer(nn, e)
    d = q - x[:2]
    jac = np.zeros((5, 2 * n))
    jac[0, 0::2] = 1.0 / n
    jac[1, 1::2] = 1.0 / n
    jac[2] = (kappa / gap * (d @ h3)).ravel()
    jac[3] = (kappa * (d @ h1)).ravel()
    jac[4] = (kappa * (d @ h2)).ravel()
    return jac


def frame_map(theta: float) -> np.ndarray:
    """Gamma = blockdiag(R(theta), 1, 1, 1), shape (5, 5) (docs/math.md section 4).

    xdot = Gamma zeta.  Gamma is orthogonal, so zeta = Gamma^T xdot.
    """
    g = np.eye(5)
    g[:2, :2] = rot(theta)
    return g


def jjt_diagonal(s1: float, s2: float, n: int) -> np.ndarray:
    """Diagonal of D = J J^T, shape (5,) (docs/math.md section 2).

    D = diag(1/N, 1/N, kappa (s1+s2)/(s1-s2)^2, 4 kappa s1, 4 kappa s2).
    """
    kappa = 1.0 / (n - 1)
    return np.array(
        [1.0 / n, 1.0 / n, kappa * (s1 + s2) / (s1 - s2) ** 2, 4 * kappa * s1, 4 * kappa * s2]
    )


def error_within(err: np.ndarray, tol: tuple[float, float, float]) -> bool:
    """True when every component of an error x_des - x (5,) is within the tolerances
    (position m, angle rad, shape m^2)."""
    return (abs(err[0]) <= tol[0] and abs(err[1]) <= tol[0] and abs(err[2]) <= tol[1]
            and abs(err[3]) <= tol[2] and abs(err[4]) <= tol[2])
