"""Blending between motion segments and carrying the root on across them.

Two parts, both fixed at the moment of a switch and cheap per frame:

* :class:`RootAlignment` turns and moves the incoming segment about the vertical (Y) axis so that
  its root heading and floor position at the switch equal the outgoing pose's: the dancer goes on
  from where it stands, facing where it faced, instead of jumping to the clip's own place.
* :class:`Blend` removes the remaining difference over ``blend_s`` seconds. At the switch it holds
  the per-joint offset ``o = out(t0) * in(t0)^-1`` between the pose shown last and the incoming
  pose; each frame shows ``slerp(o, 1, s) * in(t)`` with a smoothstep ``s`` from 0 to 1, i.e. a
  slerp from the outgoing pose carried along with the incoming motion to the incoming motion.
  The shown pose is continuous at the switch whatever the outgoing segment was doing (also when a
  switch comes in the middle of another blend), so there is no pop.

  The root's turn about the vertical is the one part that may fade more slowly: the alignment
  matches the heading, so what is left of it is the facing steer's turn towards the viewer
  (``facing.py``, up to 150 degrees), and over ``blend_s`` that is a whip-round of up to 375
  degrees a second whatever the dance is doing: a calm visitor saw the dancer spin at every
  switch. It fades at ``turn_speed`` on average instead when that takes longer than the blend.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..motion import quaternions as quat
from . import _quat

_UP = 1


@dataclass(frozen=True)
class RootAlignment:
    """Rotation about Y and floor translation applied to a segment's root.

    ``root' = turn * (root - pivot) + target`` and ``rotation' = turn * rotation`` on the root joint,
    with ``pivot`` and ``target`` on the floor (y = 0).
    """

    turn: np.ndarray          # (4,)
    pivot: np.ndarray         # (3,)
    target: np.ndarray        # (3,)

    def __post_init__(self) -> None:
        w, x, y, z = (float(v) for v in self.turn)
        rows = ((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
                (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
                (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)))
        object.__setattr__(self, "matrix", np.array(rows))
        # For apply(), which runs every frame on one quaternion and one point: plain floats.
        object.__setattr__(self, "_floats", ((w, x, y, z), rows, tuple(float(v) for v in self.pivot),
                                             tuple(float(v) for v in self.target)))

    @classmethod
    def identity(cls) -> "RootAlignment":
        return cls(quat.identity(), np.zeros(3), np.zeros(3))

    @classmethod
    def matching(cls, shown_root_rotation: np.ndarray, shown_root: np.ndarray,
                 incoming_root_rotation: np.ndarray, incoming_root: np.ndarray) -> "RootAlignment":
        """The alignment that puts the incoming heading and floor position on the shown ones."""
        yaw = heading(shown_root_rotation) - heading(incoming_root_rotation)
        return cls(_yaw_quaternion(yaw), _floor(incoming_root), _floor(shown_root))

    @classmethod
    def centred(cls, root: np.ndarray) -> "RootAlignment":
        """Keep the heading, put the root's floor position at the origin."""
        return cls(quat.identity(), _floor(root), np.zeros(3))

    def apply(self, rotations: np.ndarray, root: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Aligned local rotations ``(J, 4)`` (root joint 0 turned) and root ``(3,)``."""
        (aw, ax, ay, az), (m0, m1, m2), (px, py, pz), (tx, ty, tz) = self._floats
        bw, bx, by, bz = rotations[0].tolist()
        out = rotations.copy()
        out[0] = (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                  aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)
        rx, ry, rz = root.tolist()
        rx, ry, rz = rx - px, ry - py, rz - pz
        return out, np.array([m0[0] * rx + m0[1] * ry + m0[2] * rz + tx, m1[0] * rx + m1[1] * ry + m1[2] * rz + ty,
                              m2[0] * rx + m2[1] * ry + m2[2] * rz + tz])


@dataclass(frozen=True)
class Blend:
    """Offset from the shown pose to the incoming one at ``t0``, faded out over ``duration``."""

    t0: float
    duration: float
    offset: np.ndarray        # (J, 3) rotation vectors of o = shown * incoming^-1 (root: without yaw's share)
    root_offset: np.ndarray   # (3,)
    yaw: float = 0.0          # the root's turn about Y when it fades on its own (radians), else 0
    turn_duration: float = 0.0   # over which that turn fades

    def __post_init__(self) -> None:
        # Per frame exp(w * offset) is (cos(w a / 2), sin(w a / 2) axis): keep a / 2 and the axis
        # (zero where the offset is), so a frame's fade costs two elementwise calls, no norm.
        offset = np.asarray(self.offset, dtype=np.float64)
        angle = np.sqrt(np.einsum("ij,ij->i", offset, offset))
        object.__setattr__(self, "_half", 0.5 * angle)
        object.__setattr__(self, "_axis", offset * (1.0 / np.maximum(angle, 1e-300))[:, None])

    @classmethod
    def between(cls, t0: float, duration: float, shown: np.ndarray, shown_root: np.ndarray,
                incoming: np.ndarray, incoming_root: np.ndarray, turn_speed: float = math.inf) -> "Blend":
        """The blend from ``shown (J, 4)`` to ``incoming (J, 4)`` (local rotations, root first) and
        their roots ``(3,)``, starting at ``t0``; the root's yaw fades at ``turn_speed`` (rad/s,
        mean) when that takes longer than ``duration``."""
        offset = _quat.qmul(shown, _quat.qconj(incoming))
        yaw, turn_duration = _yaw_part(offset[0]), 0.0
        if turn_speed > 0.0 and abs(yaw) > turn_speed * duration:
            turn_duration = abs(yaw) / turn_speed
            # o = Y(yaw) * rest: the rest fades with the other joints, the yaw over turn_duration.
            offset[0] = _quat.qmul(_yaw_quaternion(-yaw)[None], offset[:1])[0]
        else:
            yaw = 0.0
        return cls(t0, duration, _quat.qlog(offset), np.asarray(shown_root) - np.asarray(incoming_root),
                   yaw, turn_duration)

    def weight(self, t: float, duration: float | None = None) -> float:
        """Share of the offset still applied at ``t``: 1 at ``t0``, 0 after ``duration`` (default
        the blend's)."""
        duration = self.duration if duration is None else duration
        if duration <= 0.0:
            return 0.0 if t > self.t0 else 1.0
        x = min(max((t - self.t0) / duration, 0.0), 1.0)
        return 1.0 - x * x * (3.0 - 2.0 * x)

    def done(self, t: float) -> bool:
        return t >= self.t0 + max(self.duration, self.turn_duration)

    def apply(self, t: float, rotations: np.ndarray, root: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The blended local rotations ``(J, 4)`` and root ``(3,)`` at ``t`` of the incoming pose."""
        w = self.weight(t)
        turning = self.weight(t, self.turn_duration) if self.turn_duration > 0.0 else 0.0
        if w <= 0.0 and turning <= 0.0:
            return rotations, root
        if w > 0.0:
            half = w * self._half
            fade = np.empty((len(half), 4))
            fade[:, 0] = np.cos(half)
            fade[:, 1:] = np.sin(half)[:, None] * self._axis
            out = _quat.qmul(fade, rotations)
        else:
            out = rotations.copy()
        if turning > 0.0:
            out[0] = _quat.qmul(_yaw_quaternion(turning * self.yaw)[None], out[:1])[0]
        # The root's place goes with the slower of the two: a turn about a planted foot moved it.
        return out, root + max(w, turning) * self.root_offset


def _yaw_part(q: np.ndarray) -> float:
    """The angle about Y (radians, -pi .. pi) of ``q``'s twist about the vertical: ``q = Y * rest``."""
    angle = 2.0 * math.atan2(float(q[2]), float(q[0]))
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def _yaw_quaternion(angle: float) -> np.ndarray:
    """The rotation ``(4,)`` about Y by ``angle`` radians, from one float (``quaternions.yaw_quaternion``
    for arrays costs several numpy calls, and the blend's turn needs one every frame)."""
    return np.array([math.cos(0.5 * angle), 0.0, math.sin(0.5 * angle), 0.0])


def heading(q: np.ndarray) -> float:
    """Heading about Y of one rotation ``(4,)``: the angle of its forward (+Z) axis on the floor.

    Same as ``quaternions.yaw_of`` for Y up, on four floats (the facing steer reads it too).
    """
    w, x, y, z = (float(v) for v in q)
    return math.atan2(2.0 * (x * z + w * y), 1.0 - 2.0 * (x * x + y * y))


def _floor(position: np.ndarray) -> np.ndarray:
    out = np.array(position, dtype=np.float64)
    out[_UP] = 0.0
    return out
