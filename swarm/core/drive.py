"""Differential-drive robots driven through an off-axle point (docs/math.md section 8).

A robot has its axle centre c = (x, y) and heading psi; the ensemble controller
steers the reference point P = c + l (cos psi, sin psi).  The map between the
inertial velocity u of P and the wheel commands (v, omega) is exact for l > 0,
and the (v, omega) box maps to a rectangle in u turned with the heading.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "reference_point",
    "drive_to_velocity",
    "velocity_to_drive",
    "speed_set",
    "saturate",
    "integrate_unicycle",
    "unicycle_step",
    "reference_point_of",
    "body_state_after",
]


def reference_point(pose: np.ndarray, offset: float) -> np.ndarray:
    """P = c + l (cos psi, sin psi) (docs/math.md section 8).

    Args:
        pose: (..., 3) axle poses (x, y, psi).
        offset: l > 0 in metres.

    Returns:
        (..., 2) positions of the reference points.
    """
    pose = np.asarray(pose, dtype=float)
    out = np.empty(pose.shape[:-1] + (2,))
    out[..., 0] = pose[..., 0] + offset * np.cos(pose[..., 2])
    out[..., 1] = pose[..., 1] + offset * np.sin(pose[..., 2])
    return out


def drive_to_velocity(v: float, omega: float, psi: float, offset: float) -> np.ndarray:
    """Pdot = [[cos psi, -l sin psi], [sin psi, l cos psi]] (v, omega), shape (2,)."""
    c, s = math.cos(psi), math.sin(psi)
    return np.array([c * v - offset * s * omega, s * v + offset * c * omega])


def velocity_to_drive(u: np.ndarray, psi: float, offset: float) -> tuple[float, float]:
    """(v, omega) = [[cos psi, sin psi], [-sin psi / l, cos psi / l]] u (docs/math.md section 8)."""
    c, s = math.cos(psi), math.sin(psi)
    return c * u[0] + s * u[1], (-s * u[0] + c * u[1]) / offset


def speed_set(psi: float, v_max: float, omega_max: float, offset: float):
    """The exact speed set U of P as two two-sided linear rows (docs/math.md section 8).

    |e . u| <= v_max and |n . u| <= l omega_max with e = (cos psi, sin psi),
    n = (-sin psi, cos psi).

    Returns:
        (rows (2, 2), half_widths (2,)).
    """
    c, s = math.cos(psi), math.sin(psi)
    return np.array([[c, s], [-s, c]]), np.array([v_max, offset * omega_max])


def saturate(v: float, omega: float, v_max: float, omega_max: float) -> tuple[float, float]:
    """Scale v and omega together into the box (docs/math.md section 8, last guard).

    lambda = min(1, v_max/|v|, omega_max/|omega|) keeps the direction of Pdot.
    The QP already returns a velocity inside U; this only removes round-off.
    """
    lam = 1.0
    if abs(v) > v_max:
        lam = v_max / abs(v)
    if abs(omega) > omega_max:
        lam = min(lam, omega_max / abs(omega))
    return v * lam, omega * lam


def integrate_unicycle(pose: np.ndarray, v: np.ndarray, omega: np.ndarray, dt: float) -> np.ndarray:
    """Exact unicycle motion over dt with constant (v, omega).

    Args:
        pose: (N, 3) axle poses (x, y, psi).
        v: (N,) forward speeds (m/s).
        omega: (N,) turn rates (rad/s).
        dt: duration (s).

    Returns:
        (N, 3) new poses (psi not wrapped).
    """
    pose = np.asarray(pose, dtype=float)
    psi = pose[:, 2]
    dpsi = omega * dt
    psi1 = psi + dpsi
    straight = np.abs(dpsi) < 1e-9
    # sin(psi1) - sin(psi) = 2 cos(psi + dpsi/2) sin(dpsi/2): exact and well conditioned.
    half = 0.5 * dpsi
    mid = psi + half
    safe_w = np.where(straight, 1.0, omega)
    chord = np.where(straight, v * dt, 2.0 * v / safe_w * np.sin(half))
    out = np.empty_like(pose)
    out[:, 0] = pose[:, 0] + chord * np.cos(mid)
    out[:, 1] = pose[:, 1] + chord * np.sin(mid)
    out[:, 2] = psi1
    return out


def unicycle_step(x: float, y: float, psi: float, v: float, omega: float, dt: float
                  ) -> tuple[float, float, float]:
    """:func:`integrate_unicycle` for one robot on floats (an agent's body, every tick).

    The same exact arc, written for one pose: numpy's per-call overhead on a (1, 3)
    array costs an agent more than the arithmetic.

    Returns:
        (x, y, psi) after dt (psi not wrapped).
    """
    dpsi = omega * dt
    half = 0.5 * dpsi
    chord = v * dt if abs(dpsi) < 1e-9 else 2.0 * v / omega * math.sin(half)
    mid = psi + half
    return x + chord * math.cos(mid), y + chord * math.sin(mid), psi + dpsi


def reference_point_of(pose, offset: float) -> tuple[float, float]:
    """:func:`reference_point` of one pose (x, y, psi), on floats."""
    return pose[0] + offset * math.cos(pose[2]), pose[1] + offset * math.sin(pose[2])


def body_state_after(pose, v: float, omega: float, offset: float, dt: float
                     ) -> tuple[tuple[float, float, float], tuple[float, float],
                                tuple[float, float]]:
    """The body dt seconds after ``pose`` under a constant (v, omega) (docs/math.md section 8).

    An agent computes its command at the start of a tick and sends its state when the
    computation is done; this is its state at the moment of sending, so that the time
    stamp of the message is the time of the state it carries.  On floats.

    Args:
        pose: (x, y, psi) of the axle.
        v, omega: the wheel commands driven since ``pose``.
        offset: l > 0 in metres.
        dt: seconds (>= 0).

    Returns:
        ((x, y, psi), P (x, y), Pdot (x, y)): the pose, its reference point and the
        inertial velocity of the reference point, all at ``pose`` + dt.
    """
    x, y, psi = unicycle_step(pose[0], pose[1], pose[2], v, omega, dt)
    c, s = math.cos(psi), math.sin(psi)
    return ((x, y, psi), (x + offset * c, y + offset * s),
            (c * v - offset * s * omega, s * v + offset * c * omega))
