"""Quaternion maths for one pose ``(J, 4)`` at a time, written for speed on a small CPU.

The general functions in :mod:`appliance.motion.quaternions` broadcast over any axes; per displayed
frame the engine only ever handles one pose, where their axis juggling costs more than the maths.
These take ``(J, 4)`` / ``(J, 3)`` arrays (w, x, y, z) and give the same results.
"""

from __future__ import annotations

import numpy as np


def _product_table() -> np.ndarray:
    """``(4, 16)`` table T with ``a * b = ((a @ T).reshape(4, 4)) @ b`` (Hamilton product)."""
    table = np.zeros((4, 4, 4))
    basis = np.eye(4)
    for j in range(4):
        for k in range(4):
            w1, x1, y1, z1 = basis[j]
            w2, x2, y2, z2 = basis[k]
            table[j, :, k] = (w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                              w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2)
    return table.reshape(4, 16)


_PRODUCT = _product_table()


def _pair_table() -> np.ndarray:
    """``(16, 4)`` table P with ``a * b = (a outer b).ravel() @ P`` (the same Hamilton product)."""
    table = _PRODUCT.reshape(4, 4, 4)   # [j, i, k]: coefficient of a_j b_k in component i
    return np.ascontiguousarray(table.transpose(0, 2, 1)).reshape(16, 4)


_PAIR = _pair_table()


def qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton products ``a * b`` of ``(J, 4)`` arrays (either may be a single ``(4,)``).

    For two ``(J, 4)`` arrays: one outer product per joint and one plain matrix product with a
    constant table (numpy's stacked product of J small matrices costs several times as much);
    the per-call overhead of numpy is what costs at these sizes.
    """
    if a.ndim == 1:
        return (a @ _PRODUCT).reshape(4, 4) @ b.T if b.ndim == 1 else ((a @ _PRODUCT).reshape(4, 4) @ b.T).T
    return (a[:, :, None] * b[:, None, :]).reshape(len(a), 16) @ _PAIR


_PAIR_CONJ = _PAIR * np.repeat(np.array([1.0, -1.0, -1.0, -1.0]), 4)[:, None]


def qmul_conj(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``conj(a) * b`` of two ``(J, 4)`` arrays: :func:`qmul` with the conjugate folded into its table."""
    return (a[:, :, None] * b[:, None, :]).reshape(len(a), 16) @ _PAIR_CONJ


def qconj(q: np.ndarray) -> np.ndarray:
    return q * _CONJ


_CONJ = np.array([1.0, -1.0, -1.0, -1.0])


def qexp(v: np.ndarray) -> np.ndarray:
    """Rotation vectors ``(J, 3)`` to unit quaternions ``(J, 4)``."""
    angle = np.sqrt(np.einsum("ij,ij->i", v, v))
    out = np.empty((len(v), 4))
    half = 0.5 * angle
    out[:, 0] = np.cos(half)
    # sin(half) / angle tends to 1/2; at exactly 0 the vector part is 0 whatever the scale.
    out[:, 1:] = v * (np.sin(half) / np.maximum(angle, 1e-300))[:, None]
    return out


def qlog(q: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(J, 4)`` to rotation vectors ``(J, 3)`` (shorter arc)."""
    v = q[:, 1:] * np.copysign(1.0, q[:, 0])[:, None]
    vnorm = np.sqrt(np.einsum("ij,ij->i", v, v))
    # 2 atan2(|v|, |w|) / |v|: finite for |v| -> 0 (and v = 0 gives 0 whatever the scale).
    return v * (2.0 * np.arctan2(vnorm, np.abs(q[:, 0])) / np.maximum(vnorm, 1e-300))[:, None]


def nlerp(a: np.ndarray, b: np.ndarray, t: float) -> np.ndarray:
    """Normalized lerp ``(J, 4)`` along the shorter arc: slerp within 1e-4 rad between neighbouring frames."""
    return nlerp_pair(np.array([a, b], dtype=np.float64), t)


def nlerp_pair(pair: np.ndarray, t: float) -> np.ndarray:
    """:func:`nlerp` of ``pair[0]`` to ``pair[1]`` (``(2, J, 4)``, any float type): one conversion,
    and the shorter arc's sign folded into the weight of the second pose."""
    a, b = pair.astype(np.float64, copy=False)
    t = float(t)
    dots = np.einsum("ij,ij->i", a, b)
    if dots.min() >= 0.0:   # the usual case between neighbouring frames: no joint takes the long arc
        q = (1.0 - t) * a + t * b
    else:
        q = (1.0 - t) * a + np.where(dots < 0.0, -t, t)[:, None] * b
    return q / np.sqrt(np.einsum("ij,ij->i", q, q))[:, None]


def _matrix_table() -> tuple[np.ndarray, np.ndarray]:
    """``(16, 9)`` table M and ``(9,)`` identity with ``R = I + (q q^T).ravel() @ M`` (row-major 3x3)."""
    w, x, y, z = range(4)
    terms = {  # entry -> {(i, k): coefficient of q_i q_k}
        (0, 0): {(y, y): -2, (z, z): -2}, (0, 1): {(x, y): 2, (w, z): -2}, (0, 2): {(x, z): 2, (w, y): 2},
        (1, 0): {(x, y): 2, (w, z): 2}, (1, 1): {(x, x): -2, (z, z): -2}, (1, 2): {(y, z): 2, (w, x): -2},
        (2, 0): {(x, z): 2, (w, y): -2}, (2, 1): {(y, z): 2, (w, x): 2}, (2, 2): {(x, x): -2, (y, y): -2},
    }
    table = np.zeros((16, 9))
    for (r, c), products in terms.items():
        for (i, k), coefficient in products.items():
            table[4 * i + k, 3 * r + c] = coefficient
    return table, np.eye(3).ravel()


_MATRIX, _EYE = _matrix_table()


def to_matrix_into(q: np.ndarray, out: np.ndarray) -> None:
    """Write rotation matrices of ``q (J, 4)`` into ``out[:, :3, :3]`` (``out`` is ``(J, 4, 4)``).

    The entries are quadratic in q: one outer product and one small matrix product give all nine
    (``1 - 2 (y^2 + z^2)``, ``2 (xy - wz)``, ...), where one numpy call per entry cost three times as much.
    """
    outer = (q[:, :, None] * q[:, None, :]).reshape(len(q), 16)
    out[:, :3, :3] = (outer @ _MATRIX + _EYE).reshape(len(q), 3, 3)
