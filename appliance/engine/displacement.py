"""Displacement mapping (METHOD.md eqs. 5-6, Bruderlin and Williams 1995) on rotations.

For each joint the "straight line" between the segment's end rotations is the geodesic from the
first rotation ``q_s`` to the last ``q_e``: ``line(u) = q_s exp(u log(q_s^-1 q_e))``, ``u`` in [0, 1]
(eq. 5 with slerp in place of a per-channel lerp). The deviation of the motion from that line is a
rotation vector ``log(line(u)^-1 m(u))``; eq. 6 scales it by ``d`` and maps it back with ``exp``.
Working on quaternions (never Euler channels) keeps +-180 degree wraps from turning into wild
swings. The root position is handled the same way with a linear line (its travel over the floor is
never enlarged: d above 1 scales the bounce only). Both ends of a segment are
left where they are for any ``d``, so transitions chosen for their junction stay valid. The root
joint's rotation (the whole body's orientation) is not scaled: exaggerating a spin would whirl
every limb through space far faster than anything in the library.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..motion import quaternions as quat
from . import _quat
from .settings import EngineSettings


@dataclass(frozen=True)
class SegmentLine:
    """The straight line of one motion segment: start rotations, geodesic step, root ends.

    Attributes
    ----------
    start : np.ndarray [shape=(J, 4)]
    step : np.ndarray [shape=(J, 3)]
        ``log(q_s^-1 q_e)``: the line is ``start * exp(u * step)``.
    root_start, root_end : np.ndarray [shape=(3,)]
    """

    start: np.ndarray
    step: np.ndarray
    root_start: np.ndarray
    root_end: np.ndarray

    def __post_init__(self) -> None:
        step = np.asarray(self.step, dtype=np.float64)
        half = 0.5 * np.sqrt(np.einsum("ij,ij->i", step, step))
        self._derive(half, step * (0.5 / np.maximum(half, 1e-300))[:, None])

    def _derive(self, half: np.ndarray, unit: np.ndarray) -> None:
        """Keep what a frame needs of the line, from each joint's half angle ``(J,)`` and unit axis ``(J, 3)``.

        Per frame the line is start * (cos(u h), sin(u h) axis) = cos(u h) start + sin(u h) side
        with side = start * (0, axis): keep h, start and side, so a frame spends a few elementwise
        numpy calls on it and no quaternion product.
        """
        axis = np.zeros((len(half), 4))
        axis[:, 1:] = unit
        start = np.asarray(self.start, dtype=np.float64)
        root_start = np.asarray(self.root_start, dtype=np.float64)
        for name, value in (("_half", half), ("_start", start), ("_side", _quat.qmul(start, axis)),
                            ("_norm2", np.einsum("ij,ij->i", start, start)),   # |line(u)|^2, any u
                            ("_root_start", root_start.tolist()),
                            ("_root_step", (np.asarray(self.root_end, dtype=np.float64) - root_start).tolist())):
            object.__setattr__(self, name, value)

    def along(self, u: float) -> np.ndarray:
        """Rotations ``(J, 4)`` of the line at fraction ``u`` (one pose; see :meth:`at`)."""
        h = u * self._half
        return np.cos(h)[:, None] * self._start + np.sin(h)[:, None] * self._side

    @classmethod
    def between(cls, first: np.ndarray, last: np.ndarray, root_first: np.ndarray,
                root_last: np.ndarray) -> "SegmentLine":
        """The line from pose ``first (J, 4)`` to pose ``last (J, 4)`` and roots ``(3,)``.

        As a decision prepares a segment: each joint's half angle and axis are read straight off
        ``q_s^-1 q_e`` rather than back from its logarithm (the same to rounding, in half the numpy
        calls), and the step is built from them.
        """
        first = np.asarray(first, dtype=np.float64)
        r = _quat.qmul_conj(first, np.asarray(last, dtype=np.float64))
        w = r[:, 0]
        v = r[:, 1:] * np.copysign(1.0, w)[:, None]       # the shorter arc
        vnorm = np.sqrt(np.einsum("ij,ij->i", v, v))
        half = np.arctan2(vnorm, np.abs(w))
        unit = v * (1.0 / np.maximum(vnorm, 1e-300))[:, None]
        line = object.__new__(cls)
        for name, value in (("start", first), ("step", unit * (2.0 * half)[:, None]),
                            ("root_start", np.asarray(root_first, dtype=np.float64)),
                            ("root_end", np.asarray(root_last, dtype=np.float64))):
            object.__setattr__(line, name, value)
        line._derive(half, unit)
        return line

    def at(self, u: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Rotations ``(..., J, 4)`` and root ``(..., 3)`` of the line at fractions ``u (...)``."""
        u = np.asarray(u, dtype=np.float64)
        rotations = quat.qmul(self.start, quat.qexp(u[..., None, None] * self.step))
        root = self.root_start + u[..., None] * (self.root_end - self.root_start)
        return rotations, root


def displace(rotations: np.ndarray, root: np.ndarray, u: np.ndarray | float, line: SegmentLine,
             d: float) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 6: scale the deviation of a motion from its segment's line by ``d``.

    Parameters
    ----------
    rotations : np.ndarray [shape=(J, 4)] or [shape=(F, J, 4)]
        Local rotations of the motion at fractions ``u``.
    root : np.ndarray [shape=(3,)] or [shape=(F, 3)]
    u : float or np.ndarray [shape=(F,)]
        Position in the segment, 0 at its first frame, 1 at its last.
    line : SegmentLine
    d : float
        1 leaves the motion unchanged, 0 gives the line, above 1 exaggerates.

    Returns
    -------
    (np.ndarray, np.ndarray)
        Rotations and root of the same shapes.
    """
    if d == 1.0:
        return rotations, root
    if rotations.ndim == 2:
        return displace_pose(rotations, root, float(u), line, d)
    out, out_root = np.empty(rotations.shape), np.empty(np.shape(root))
    for f in range(len(rotations)):
        out[f], out_root[f] = displace_pose(rotations[f], root[f], float(u[f]), line, d)
    return out, out_root


_TAPER_FROM = 1.5   # radians: deviations beyond this ease towards d = 1 at pi


def displace_pose(rotations: np.ndarray, root: np.ndarray, u: float, line: SegmentLine,
                  d: float) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 6 for one pose ``(J, 4)`` and root ``(3,)``.

    A deviation of pi is the same rotation whichever way it points, and ``log`` flips its axis
    there from one frame to the next; scaling both by ``d`` would turn that harmless flip into a
    jump of up to ``|d - 1| * pi``. So the factor eases from ``d`` to 1 (smoothstep) as the
    deviation goes from 1.5 rad to pi: continuous everywhere, and for d >= 0.5 no joint turns more
    than twice as fast as captured (only there, where a joint is far off its line). The root joint's rotation (the whole body's orientation)
    keeps factor 1: scaling it would scale spins and whirl every limb through space.
    """
    along = line.along(u)
    q = _quat.qmul_conj(along, rotations)              # the deviation line(u)^-1 m
    q0 = q[:, 0]
    vnorm = np.sqrt(np.einsum("ij,ij->i", q[:, 1:], q[:, 1:]))
    half = np.arctan2(vnorm, np.abs(q0))               # half the deviation's angle
    x_least = (np.pi - 2.0 * float(half[1:].max(initial=0.0))) * (1.0 / (np.pi - _TAPER_FROM))
    if x_least >= 1.0:   # no joint near pi from its line: the taper's factor is d (at x = 1) for all
        half[1:] *= 1.0 + (d - 1.0)
    else:
        x = np.minimum(np.maximum((np.pi - 2.0 * half) * (1.0 / (np.pi - _TAPER_FROM)), 0.0), 1.0)
        factor = 1.0 + (d - 1.0) * x * x * (3.0 - 2.0 * x)
        factor[0] = 1.0
        half *= factor
    # exp(factor * log q) is (cos h, sigma q_vec) with sigma = sign(q0) sin h / |q_vec| (h the
    # scaled half angle, on the shorter arc), and since line * q = |line|^2 m, the displaced pose
    # line * (cos h, sigma q_vec) = (cos h - sigma q0) line + sigma |line|^2 m: no second product.
    sigma = np.copysign(np.sin(half) / np.maximum(vnorm, 1e-300), q0)
    out = (np.cos(half) - sigma * q0)[:, None] * along + (sigma * line._norm2)[:, None] * rotations
    rx, ry, rz = root.tolist()
    (sx, sy, sz), (ex, ey, ez) = line._root_start, line._root_step
    ax, ay, az = sx + u * ex, sy + u * ey, sz + u * ez    # the root's line at u
    # Travel over the floor is not enlarged: a dancer crossing the floor d times further slides
    # the feet (the foot lock can only pin them) and outruns the library's own travel, where
    # larger limbs and a deeper bounce read as more energy. A calmer d < 1 shrinks both.
    dh = min(d, 1.0)
    return out, np.array([ax + dh * (rx - ax), ay + d * (ry - ay), az + dh * (rz - az)])


def target_d(change: float, settings: EngineSettings) -> float:
    """Eq. 6's factor for a change of user intensity (read as ``|change| < threshold`` -> 1), clamped."""
    if abs(change) < settings.threshold:
        return 1.0
    return min(max(1.0 + settings.beta * change, settings.d_min), settings.d_max)
