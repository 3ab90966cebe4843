"""Quaternion maths against known answers and round trips."""

from __future__ import annotations

import numpy as np
import pytest

from appliance.motion import quaternions as quat

ORDERS = ["XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"]


@pytest.mark.parametrize("order", ORDERS)
def test_euler_round_trip_including_near_gimbal(order):
    rng = np.random.default_rng(0)
    angles = rng.uniform(-np.pi, np.pi, (500, 3))
    angles[:, 1] = rng.uniform(-np.pi / 2, np.pi / 2, 500)
    angles[:50, 1] = np.pi / 2 - rng.uniform(0, 1e-7, 50)  # within 1e-7 rad of gimbal lock
    q = quat.from_euler(angles, order)
    back = quat.from_euler(quat.to_euler(q, order), order)
    np.testing.assert_allclose(np.abs(np.sum(q * back, axis=-1)), 1.0, atol=1e-9)


def test_from_euler_matches_matrix_product():
    a, b, c = 0.3, -0.7, 1.1
    rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
    ry = np.array([[np.cos(c), 0, np.sin(c)], [0, 1, 0], [-np.sin(c), 0, np.cos(c)]])
    q = quat.from_euler(np.array([a, b, c]), "ZXY")
    np.testing.assert_allclose(quat.to_matrix(q), rz @ rx @ ry, atol=1e-12)
    np.testing.assert_allclose(np.abs(quat.from_matrix(rz @ rx @ ry) @ q), 1.0, atol=1e-12)


def test_rotate_multiply_and_inverse_agree_with_matrices():
    rng = np.random.default_rng(1)
    a = quat.qnormalize(rng.normal(size=(100, 4)))
    b = quat.qnormalize(rng.normal(size=(100, 4)))
    v = rng.normal(size=(100, 3))
    np.testing.assert_allclose(quat.qrot(a, v), np.einsum("nij,nj->ni", quat.to_matrix(a), v), atol=1e-12)
    np.testing.assert_allclose(quat.to_matrix(quat.qmul(a, b)), quat.to_matrix(a) @ quat.to_matrix(b), atol=1e-12)
    np.testing.assert_allclose(quat.qrot(quat.qinv(a), quat.qrot(a, v)), v, atol=1e-12)


def test_log_exp_slerp():
    rng = np.random.default_rng(2)
    v = rng.normal(size=(200, 3))
    v *= (rng.uniform(0, np.pi - 1e-3, 200) / np.linalg.norm(v, axis=-1))[:, None]
    np.testing.assert_allclose(quat.qlog(quat.qexp(v)), v, atol=1e-9)
    np.testing.assert_allclose(quat.qlog(quat.identity((3,))), 0.0, atol=1e-15)
    a, b = quat.qexp(v[:100]), quat.qexp(v[100:])
    np.testing.assert_allclose(np.abs(np.sum(quat.slerp(a, b, 0.0) * a, -1)), 1.0, atol=1e-9)
    np.testing.assert_allclose(np.abs(np.sum(quat.slerp(a, b, 1.0) * b, -1)), 1.0, atol=1e-9)
    half = quat.slerp(a, b, 0.5)
    # Half way: equal angles to both ends.
    d1 = quat.qangle(quat.qmul(quat.qinv(a), half))
    d2 = quat.qangle(quat.qmul(quat.qinv(half), b))
    np.testing.assert_allclose(d1, d2, atol=1e-9)


def test_yaw_of_and_yaw_quaternion():
    angles = np.linspace(-3, 3, 13)
    np.testing.assert_allclose(quat.yaw_of(quat.yaw_quaternion(angles)), angles, atol=1e-12)


def test_make_continuous_removes_sign_flips():
    q = quat.qexp(np.linspace(0, 1, 10)[:, None] * np.array([0, 1.0, 0]))
    q[::2] *= -1
    fixed = quat.make_continuous(q)
    assert np.all(np.sum(fixed[1:] * fixed[:-1], axis=-1) > 0)
