"""Quaternion maths, vectorized over any leading axes.

Quaternions are ``(..., 4)`` arrays ordered ``(w, x, y, z)``; rotations act on column vectors and
compose like matrices: ``qmul(a, b)`` rotates by ``b`` first, then by ``a``. Rotations are kept as
quaternions (never Euler angles) wherever they are compared, blended or differentiated, because
Euler angles wrap at +-180 degrees and flip near gimbal lock.
"""

from __future__ import annotations

import numpy as np

_AXIS_INDEX = {"X": 0, "Y": 1, "Z": 2}


def identity(shape: tuple[int, ...] = ()) -> np.ndarray:
    """Identity quaternions of shape ``shape + (4,)``."""
    q = np.zeros(shape + (4,))
    q[..., 0] = 1.0
    return q


def qnormalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(..., 4)``; a zero quaternion becomes the identity."""
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    out = np.where(norm > 1e-12, q / np.maximum(norm, 1e-12), identity(q.shape[:-1]))
    return out


def qconj(q: np.ndarray) -> np.ndarray:
    """Conjugate ``(..., 4)``: the inverse of a unit quaternion."""
    return q * np.array([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


qinv = qconj


def qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` of ``(..., 4)`` arrays (broadcasting)."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def qrot(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors ``v (..., 3)`` by unit quaternions ``q (..., 4)`` (broadcasting)."""
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def from_axis_angle(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Quaternions from unit axes ``(..., 3)`` and angles ``(...)`` in radians."""
    half = 0.5 * np.asarray(angle)[..., None]
    return np.concatenate([np.cos(half), np.sin(half) * axis], axis=-1)


def qexp(v: np.ndarray) -> np.ndarray:
    """Exponential map: rotation vectors ``(..., 3)`` (axis * angle) to unit quaternions."""
    angle = np.linalg.norm(v, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(half)/angle tends to 1/2 at zero: use the series there to stay exact.
    scale = np.where(angle > 1e-8, np.sin(half) / np.maximum(angle, 1e-12), 0.5 - angle**2 / 48.0)
    return np.concatenate([np.cos(half), scale * v], axis=-1)


def qlog(q: np.ndarray) -> np.ndarray:
    """Logarithm map: unit quaternions ``(..., 4)`` to rotation vectors ``(..., 3)``.

    The shorter of ``q`` and ``-q`` is taken, so the angle is in ``[0, pi]``.
    """
    q = np.where(q[..., :1] < 0.0, -q, q)
    vnorm = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(vnorm, q[..., :1])
    scale = np.where(vnorm > 1e-8, angle / np.maximum(vnorm, 1e-12), 2.0)
    return scale * q[..., 1:]


def qangle(q: np.ndarray) -> np.ndarray:
    """Rotation angle in radians ``(...)`` of unit quaternions ``(..., 4)``, in ``[0, pi]``."""
    vnorm = np.linalg.norm(q[..., 1:], axis=-1)
    return 2.0 * np.arctan2(vnorm, np.abs(q[..., 0]))


def slerp(a: np.ndarray, b: np.ndarray, t: np.ndarray | float) -> np.ndarray:
    """Spherical interpolation from ``a`` to ``b`` (``(..., 4)``) by ``t`` (broadcasting), shortest arc."""
    t = np.asarray(t, dtype=np.float64)
    dot = np.sum(a * b, axis=-1, keepdims=True)
    b = np.where(dot < 0.0, -b, b)
    dot = np.abs(dot)
    if t.ndim < a.ndim:
        t = t.reshape(t.shape + (1,) * (a.ndim - t.ndim))
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_theta = np.sin(theta)
    near = sin_theta < 1e-6
    safe = np.where(near, 1.0, sin_theta)
    wa = np.where(near, 1.0 - t, np.sin((1.0 - t) * theta) / safe)
    wb = np.where(near, t, np.sin(t * theta) / safe)
    return qnormalize(wa * a + wb * b)


def make_continuous(q: np.ndarray, axis: int = 0) -> np.ndarray:
    """Flip signs along ``axis`` so neighbouring quaternions lie in the same hemisphere."""
    q = np.moveaxis(q.copy(), axis, 0)
    if q.shape[0] > 1:
        dots = np.sum(q[1:] * q[:-1], axis=-1)
        flips = np.cumsum(dots < 0.0, axis=0) % 2
        q[1:] = np.where(flips[..., None] == 1, -q[1:], q[1:])
    return np.moveaxis(q, 0, axis)


def from_euler(angles: np.ndarray, order: str) -> np.ndarray:
    """Quaternions from intrinsic Euler angles as BVH channels give them.

    Parameters
    ----------
    angles : np.ndarray [shape=(..., 3)]
        Angles in radians, in the order of ``order`` (the channel order of the file).
    order : str
        Axis letters, e.g. ``"ZXY"``: the rotation is ``R_Z(a0) @ R_X(a1) @ R_Y(a2)``.

    Returns
    -------
    np.ndarray [shape=(..., 4)]
    """
    q = identity(angles.shape[:-1])
    for k, letter in enumerate(order):
        axis = np.zeros(3)
        axis[_AXIS_INDEX[letter]] = 1.0
        q = qmul(q, from_axis_angle(axis, angles[..., k]))
    return q


def to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` from unit quaternions ``(..., 4)``."""
    w, x, y, z = np.moveaxis(q, -1, 0)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    m = np.stack(
        [
            1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy),
            2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx),
            2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy),
        ],
        axis=-1,
    )
    return m.reshape(q.shape[:-1] + (3, 3))


def from_matrix(m: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(..., 4)`` from rotation matrices ``(..., 3, 3)`` (Shepperd's method)."""
    m = np.asarray(m, dtype=np.float64)
    trace = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    candidates = np.stack(
        [
            np.stack([1 + trace, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1),
            np.stack([m[..., 2, 1] - m[..., 1, 2], 1 + 2 * m[..., 0, 0] - trace, m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0]], -1),
            np.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0], 1 + 2 * m[..., 1, 1] - trace, m[..., 1, 2] + m[..., 2, 1]], -1),
            np.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1], 1 + 2 * m[..., 2, 2] - trace], -1),
        ],
        axis=-2,
    )
    # Pick the numerically largest pivot for each matrix.
    pivots = np.stack([trace, m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]], -1)
    best = np.argmax(pivots, axis=-1)
    q = np.take_along_axis(candidates, best[..., None, None], axis=-2)[..., 0, :]
    q = qnormalize(q)
    return np.where(q[..., :1] < 0, -q, q)


def to_euler(q: np.ndarray, order: str) -> np.ndarray:
    """Intrinsic Euler angles ``(..., 3)`` in radians, inverse of :func:`from_euler`.

    Works for the six Tait-Bryan orders (all three axes distinct), which is what BVH uses.
    """
    i, j, k = (_AXIS_INDEX[c] for c in order)
    if len({i, j, k}) != 3:
        raise ValueError(f"Euler order {order!r} must name three distinct axes")
    m = to_matrix(q)
    # Even permutations of XYZ keep the signs of the XYZ formulas; odd ones flip them.
    sign = 1.0 if (i, j, k) in ((0, 1, 2), (1, 2, 0), (2, 0, 1)) else -1.0
    middle = np.arcsin(np.clip(sign * m[..., i, k], -1.0, 1.0))
    first = np.arctan2(-sign * m[..., j, k], m[..., k, k])
    last = np.arctan2(-sign * m[..., i, j], m[..., i, i])
    # At gimbal lock first and last share one degree of freedom: put it all in first.
    locked = np.abs(sign * m[..., i, k]) > 1.0 - 1e-9
    if np.any(locked):
        alt_first = np.arctan2(sign * m[..., k, j], m[..., j, j])
        first = np.where(locked, alt_first, first)
        last = np.where(locked, 0.0, last)
    return np.stack([first, middle, last], axis=-1)


def yaw_of(q: np.ndarray, up: int = 1) -> np.ndarray:
    """Heading angle ``(...)`` about the up axis of rotations ``q (..., 4)``.

    The heading is that of the rotated forward axis projected on the floor: for Y up, forward is +Z
    and the yaw is ``atan2(f_x, f_z)``.
    """
    fwd, side = (up + 1) % 3, (up + 2) % 3
    forward = np.zeros(3)
    forward[fwd] = 1.0
    f = qrot(q, np.broadcast_to(forward, q.shape[:-1] + (3,)))
    return np.arctan2(f[..., side], f[..., fwd])


def yaw_quaternion(angle: np.ndarray, up: int = 1) -> np.ndarray:
    """Rotations ``(..., 4)`` about the up axis by ``angle`` radians."""
    axis = np.zeros(3)
    axis[up] = 1.0
    return from_axis_angle(axis, np.asarray(angle, dtype=np.float64))
