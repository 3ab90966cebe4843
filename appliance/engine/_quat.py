"""Quaternion maths for one pose ``(J, 4)`` at a time, written for speed on a small CPU.

The general functions in :mod:`appliance.motion.quaternions` broadcast over any axes; per displayed
frame the engine only ever handles one pose, where their axis juggling costs more than the maths.
These take ``(J, 4)`` / ``(J, 3)`` arrays (w, x, y, z) and give the same results.
"""

from __future__ import annotations

import numpy as np


def qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton products ``a * b`` of ``(J, 4)`` arrays (either may be a single ``(4,)``)."""
    aw, ax, ay, az = a.T
    bw, bx, by, bz = b.T
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = aw * bw - ax * bx - ay * by - az * bz
    out[..., 1] = aw * bx + ax * bw + ay * bz - az * by
    out[..., 2] = aw * by - ax * bz + ay * bw + az * bx
    out[..., 3] = aw * bz + ax * by - ay * bx + az * bw
    return out


def qconj(q: np.ndarray) -> np.ndarray:
    out = -q
    out[..., 0] = q[..., 0]
    return out


def qexp(v: np.ndarray) -> np.ndarray:
    """Rotation vectors ``(J, 3)`` to unit quaternions ``(J, 4)``."""
    angle = np.sqrt(np.einsum("ij,ij->i", v, v))
    half = 0.5 * angle
    small = angle < 1e-8
    scale = np.where(small, 0.5, np.sin(half) / np.where(small, 1.0, angle))
    out = np.empty((len(v), 4))
    out[:, 0] = np.cos(half)
    out[:, 1:] = v * scale[:, None]
    return out


def qlog(q: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(J, 4)`` to rotation vectors ``(J, 3)`` (shorter arc)."""
    w = q[:, 0]
    sign = np.where(w < 0.0, -1.0, 1.0)
    v = q[:, 1:] * sign[:, None]
    vnorm = np.sqrt(np.einsum("ij,ij->i", v, v))
    angle = 2.0 * np.arctan2(vnorm, w * sign)
    small = vnorm < 1e-8
    scale = np.where(small, 2.0, angle / np.where(small, 1.0, vnorm))
    return v * scale[:, None]


def nlerp(a: np.ndarray, b: np.ndarray, t: float) -> np.ndarray:
    """Normalized lerp ``(J, 4)`` along the shorter arc: slerp within 1e-4 rad between neighbouring frames."""
    a = a.astype(np.float64)
    b = b.astype(np.float64)
    flip = np.einsum("ij,ij->i", a, b) < 0.0
    b[flip] *= -1.0
    q = a + t * (b - a)
    return q / np.sqrt(np.einsum("ij,ij->i", q, q))[:, None]


def to_matrix_into(q: np.ndarray, out: np.ndarray) -> None:
    """Write rotation matrices of ``q (J, 4)`` into ``out[:, :3, :3]`` (``out`` is ``(J, 4, 4)``)."""
    w, x, y, z = q.T
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    out[:, 0, 0] = 1 - 2 * (yy + zz)
    out[:, 0, 1] = 2 * (xy - wz)
    out[:, 0, 2] = 2 * (xz + wy)
    out[:, 1, 0] = 2 * (xy + wz)
    out[:, 1, 1] = 1 - 2 * (xx + zz)
    out[:, 1, 2] = 2 * (yz - wx)
    out[:, 2, 0] = 2 * (xz - wy)
    out[:, 2, 1] = 2 * (yz + wx)
    out[:, 2, 2] = 1 - 2 * (xx + yy)
