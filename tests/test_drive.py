"""Differential drive through the off-axle point P (docs/math.md section 8)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarm.core.drive import (
    body_state_after,
    drive_to_velocity,
    integrate_unicycle,
    reference_point,
    reference_point_of,
    saturate,
    speed_set,
    unicycle_step,
    velocity_to_drive,
)

L_OFF, V_MAX, W_MAX = 0.1, 0.3, 1.0

_angle = st.floats(-10, 10)
_speed = st.floats(-2, 2)
_offset = st.floats(0.01, 1.0)


@settings(max_examples=300, deadline=None)
@given(_speed, _speed, _angle, _offset)
def test_drive_maps_are_inverses(v, w, psi, off):
    u = drive_to_velocity(v, w, psi, off)
    v2, w2 = velocity_to_drive(u, psi, off)
    assert v2 == pytest.approx(v, abs=1e-12)
    assert w2 == pytest.approx(w, abs=1e-10)
    u2 = drive_to_velocity(*velocity_to_drive(u, psi, off), psi, off)
    assert np.allclose(u2, u, atol=1e-12)


def test_drive_to_velocity_is_the_derivative_of_p():
    # Pdot of P = c + l (cos psi, sin psi) under cdot = v (cos psi, sin psi), psidot = omega
    rng = np.random.default_rng(3)
    for _ in range(20):
        pose = rng.uniform(-3, 3, 3)
        v, w = rng.uniform(-0.3, 0.3), rng.uniform(-1, 1)
        h = 1e-6
        fwd = integrate_unicycle(pose[None], np.array([v]), np.array([w]), h)[0]
        back = integrate_unicycle(pose[None], np.array([v]), np.array([w]), -h)[0]
        pdot = (reference_point(fwd, L_OFF) - reference_point(back, L_OFF)) / (2 * h)
        assert np.allclose(pdot, drive_to_velocity(v, w, pose[2], L_OFF), atol=1e-8)


def test_reference_point():
    assert np.allclose(reference_point(np.array([1.0, 2.0, math.pi / 2]), 0.1), [1.0, 2.1])
    poses = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, math.pi], [0.0, 0.0, -math.pi / 4]])
    ref = reference_point(poses, 0.5)
    assert ref.shape == (3, 2)
    assert np.allclose(ref, [[0.5, 0.0], [0.5, 1.0], [0.5 / math.sqrt(2), -0.5 / math.sqrt(2)]])
    assert np.allclose(np.hypot(*(ref - poses[:, :2]).T), 0.5)


def _euler(pose, v, w, dt, steps):
    p = pose.copy()
    h = dt / steps
    for _ in range(steps):
        p = p + h * np.column_stack((v * np.cos(p[:, 2]), v * np.sin(p[:, 2]), w))
    return p


def test_integrate_unicycle_matches_a_fine_euler_integration():
    rng = np.random.default_rng(0)
    n = 50
    pose = np.column_stack((rng.uniform(-5, 5, (n, 2)), rng.uniform(-np.pi, np.pi, n)))
    v = rng.uniform(-0.3, 0.3, n)
    w = rng.uniform(-1, 1, n)
    w[:5] = 0.0
    w[5:10] = rng.uniform(-1e-11, 1e-11, 5)  # the "straight" branch
    for dt in (0.05, 0.7, 3.0):
        exact = integrate_unicycle(pose, v, w, dt)
        ref = _euler(pose, v, w, dt, 20000)
        # Euler's global error is O(h): about v w dt^2 / (2 steps) here
        assert np.abs(exact - ref).max() <= 1e-4 * max(1.0, dt * dt)


@settings(max_examples=300, deadline=None)
@given(_angle, _speed, st.one_of(st.just(0.0), st.floats(-1e-11, 1e-11), _speed),
       st.floats(0.0, 2.0))
def test_unicycle_step_is_integrate_unicycle_for_one_robot(psi, v, w, dt):
    pose = np.array([[0.3, -1.2, psi]])
    ref = integrate_unicycle(pose, np.array([v]), np.array([w]), dt)[0]
    assert np.allclose(unicycle_step(0.3, -1.2, psi, v, w, dt), ref, atol=1e-12, rtol=1e-12)


def test_reference_point_of_one_pose_matches_the_vectorised_form():
    poses = np.random.default_rng(3).uniform(-3, 3, (20, 3))
    for pose, ref in zip(poses, reference_point(poses, 0.15), strict=True):
        assert np.allclose(reference_point_of(tuple(pose), 0.15), ref, atol=1e-14)


@settings(max_examples=200, deadline=None)
@given(_angle, _speed, st.one_of(st.just(0.0), _speed), _offset, st.floats(0.0, 0.5))
def test_body_state_after_is_the_pose_its_point_and_its_velocity_dt_later(psi, v, w, off, dt):
    pose = (0.3, -1.2, psi)
    ref = integrate_unicycle(np.array([pose]), np.array([v]), np.array([w]), dt)[0]
    got_pose, got_p, got_u = body_state_after(pose, v, w, off, dt)
    assert np.allclose(got_pose, ref, atol=1e-12, rtol=1e-12)
    assert np.allclose(got_p, reference_point(ref, off), atol=1e-12)
    # the velocity of P at the new heading, not at the old one
    assert np.allclose(got_u, drive_to_velocity(v, w, ref[2], off), atol=1e-12)
    if dt == 0.0:
        assert np.allclose(got_p, reference_point(np.array(pose), off), atol=1e-15)


def test_integrate_unicycle_straight_and_composable():
    pose = np.array([[1.0, -1.0, 0.3], [0.0, 0.0, -2.0]])
    v = np.array([0.25, -0.1])
    out = integrate_unicycle(pose, v, np.zeros(2), 2.0)
    assert np.allclose(out[:, 0], pose[:, 0] + 2.0 * v * np.cos(pose[:, 2]), atol=1e-15)
    assert np.allclose(out[:, 1], pose[:, 1] + 2.0 * v * np.sin(pose[:, 2]), atol=1e-15)
    assert np.array_equal(out[:, 2], pose[:, 2])
    # exact: two half steps give one full step (constant v, omega), on the circular branch too
    w = np.array([0.8, -0.4])
    full = integrate_unicycle(pose, v, w, 1.5)
    half = integrate_unicycle(integrate_unicycle(pose, v, w, 0.75), v, w, 0.75)
    assert np.allclose(full, half, atol=1e-13)
    # pure rotation: the axle stays put
    spin = integrate_unicycle(pose, np.zeros(2), w, 1.0)
    assert np.allclose(spin[:, :2], pose[:, :2]) and np.allclose(spin[:, 2], pose[:, 2] + w)


@settings(max_examples=200, deadline=None)
@given(_angle, st.floats(-1, 1), st.floats(-1, 1))
def test_speed_set_rectangle_is_the_drive_box(psi, fa, fb):
    rows, half = speed_set(psi, V_MAX, W_MAX, L_OFF)
    assert np.allclose(rows @ rows.T, np.eye(2))
    assert np.allclose(half, [V_MAX, L_OFF * W_MAX])
    # a point of the rectangle |e . u| <= v_max, |n . u| <= l w_max ...
    u = rows.T @ (np.array([fa, fb]) * half)
    v, w = velocity_to_drive(u, psi, L_OFF)
    # ... is a command inside the box, and conversely
    assert abs(v) <= V_MAX + 1e-12 and abs(w) <= W_MAX + 1e-12
    assert v == pytest.approx(fa * V_MAX, abs=1e-12)
    assert w == pytest.approx(fb * W_MAX, abs=1e-10)


@pytest.mark.parametrize("psi", [-2.5, 0.0, 0.4, math.pi / 2])
def test_speed_set_corners_map_to_box_corners(psi):
    rows, half = speed_set(psi, V_MAX, W_MAX, L_OFF)
    for sv in (-1, 1):
        for sw in (-1, 1):
            u = sv * half[0] * rows[0] + sw * half[1] * rows[1]
            v, w = velocity_to_drive(u, psi, L_OFF)
            assert v == pytest.approx(sv * V_MAX, abs=1e-12)
            assert w == pytest.approx(sw * W_MAX, abs=1e-12)
            assert np.allclose(drive_to_velocity(sv * V_MAX, sw * W_MAX, psi, L_OFF), u)


@settings(max_examples=300, deadline=None)
@given(st.floats(-5, 5), st.floats(-20, 20))
def test_saturate_keeps_the_ratio_and_the_box(v, w):
    v2, w2 = saturate(v, w, V_MAX, W_MAX)
    assert abs(v2) <= V_MAX * (1 + 1e-12) and abs(w2) <= W_MAX * (1 + 1e-12)
    assert v2 * w == pytest.approx(v * w2, abs=1e-12)  # same direction of (v, omega)
    assert v2 * v >= 0 and w2 * w >= 0
    if abs(v) <= V_MAX and abs(w) <= W_MAX:
        assert (v2, w2) == (v, w)
    else:  # the largest scale: one limit is reached
        assert abs(v2) == pytest.approx(V_MAX) or abs(w2) == pytest.approx(W_MAX)
