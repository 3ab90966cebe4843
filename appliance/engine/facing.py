"""The dancer faces the room: its heading is steered towards the viewer at transitions.

Captured dance turns: a library clip may end facing sideways, and the root alignment of every
switch (:mod:`.blending`) carries that heading on, so over a song the heading drifts and most
frames show a profile or the back. Here, each time a segment joins on the one shown, its root is
turned by a small extra yaw so that, *averaged over the frames it will play*, the body faces the
viewer (world +Z, where the display's camera starts, see ``renderer.Renderer``). The turn is
folded into the segment's :class:`~.blending.RootAlignment`; the engine's blend then fades it in
over ``blend_s`` or, for a turn larger than ``JOIN_TURN_SPEED`` covers in that time, at that pace,
so the dancer turns on the spot rather than snapping or spinning round.

What the foot lock (:mod:`.foot_contact`) allows: the turn pivots about the planted foot, so that
foot stays where it is; with both feet planted it pivots between them and is limited so that
neither foot moves further than half the lock's leash; with no foot planted (a jump, a step) it
pivots about the root. The turn is the one that minimises the segment's mean absolute angle from
the viewer (a spinning segment has no meaningful mean heading); a segment already within
``DEAD_BAND`` of the viewer on average is left alone (a dance sways), and no transition turns more
than ``MAX_TURN``.

The facing of a pose is measured from the body itself, not from the root's axes (whose rest
orientation differs per skeleton): the horizontal normal of the line from the right to the left
thigh plus the line from the right to the left upper arm. :func:`facing_yaw` is what the bench
(``bench/bench_facing.py``) measures with, and what ``dancebox render`` hands the display, whose
camera follows it gently (:class:`appliance.display.camera.CameraFollow`).

Between joins the alignment also turns slowly (:meth:`FacingSteer.drift`, at most ``DRIFT_SPEED``)
while the segment ahead is off the viewer, pivoting about the one planted foot, and not at all
while both feet are planted.
"""

from __future__ import annotations

import math

import numpy as np

from ..motion.skeleton import find_joint
from .blending import RootAlignment, heading
from .foot_contact import LEASH, JointChain

DEAD_BAND = math.radians(15.0)   # heading error left alone
# Largest extra turn at one transition. Chosen on the salsa x blues/classical GTZAN pairs (90 -> 150
# deg: mean angle 28.8 -> 27.5 deg, worst 39.2 -> 35.4, no joint jumps; 120 and 180 did no better),
# reported on the other 76 pairs by bench/bench_facing.py (mean 24.0 -> 23.7 deg, worst 45.4 -> 41.8, the
# two pairs at 45 deg or more now 37.0 and 41.2, no joint jumps): a segment that starts turned away (a
# spin's end) is brought round in one join instead of two.
MAX_TURN = math.radians(150.0)
# Radians per second, the slow turn between joins. Chosen on the salsa x blues/classical GTZAN pairs
# (45 -> 90 deg/s: mean angle 40 -> 28 deg, worst 46 -> 36, no joint jumps), reported on the other
# 76 pairs by bench/bench_facing.py (all under 45 deg but jazz.00069 x salsa, 45.8); salsa's spins
# and half turns outpace a slower one.
DRIFT_SPEED = math.radians(90.0)
# Radians per second (mean; a smoothstep peaks at 1.5 times it): the pace of a join's turn, which
# the engine's blend fades in (blending.Blend) no faster than this, the slow drift's own speed. Over
# the blend alone (0.4 s) a large turn was a whip-round at every switch, calm dance or not, and the
# dance read as intense as the spin rather than as the motion chosen for the visitor. Chosen on
# the tuning ten of bench_dance's clips (both libraries, both visitor takes) with bench_facing.py's
# 45 degrees as the bound: 180 / 90 / 60 / 45 deg/s gave r 0.581 / 0.581 / 0.588 / 0.589 and
# 4.61 / 4.64 / 4.64 / 4.65x random real dance (0.581 and 4.60x turning over the blend), but at
# 90 / 60 / 45 the worst pair's mean facing angle (all 82 pairs) was 40.7 / 43.8 / 46.1 degrees
# (40.3 over the blend, mean 23.6 / 24.4 / 25.6 against 23.7): 90 costs the facing nothing. On
# the other 62 pairs: r 0.544 -> 0.555, 4.78 -> 4.81x, the response within a bar unchanged (60 up,
# 51 down).
JOIN_TURN_SPEED = DRIFT_SPEED
DRIFT_LOOK_S = 1.5               # seconds of the segment ahead the slow turn looks at
PIVOT_S = 0.2                    # seconds a planted foot's position is reused as the pivot
LEASH_SHARE = 0.5                # share of the foot lock's leash a join's turn may move a planted foot
_STRIDE = 4                      # every 4th pool frame is enough to judge a segment's headings


def side_joints(skeleton) -> tuple[list[int], list[int]] | None:
    """Left and right joints that span the body: thighs and upper arms (``None`` if none found).

    The thigh is the parent of the shin (or of the foot's parent), the upper arm the parent of the
    forearm (or of the hand's parent).
    """
    parents = np.asarray(skeleton.parents)
    left, right = [], []
    for side, out in (("left", left), ("right", right)):
        for lower, end in (("shin", "foot"), ("forearm", "hand")):
            try:
                joint = find_joint(skeleton, f"{side}_{lower}")
            except KeyError:
                try:
                    joint = int(parents[find_joint(skeleton, f"{side}_{end}")])
                except KeyError:
                    continue
            if joint >= 0 and parents[joint] >= 0:
                out.append(int(parents[joint]))
    if not left or len(left) != len(right):
        return None
    return left, right


def facing_yaw(positions: np.ndarray, left: list[int], right: list[int], up: int = 1) -> np.ndarray:
    """Heading of the body, radians about the up axis, 0 facing +Z, from positions ``(..., J, 3)``.

    Returns ``(...)``: ``atan2(f_x, f_z)`` of ``f = (left - right) x up`` summed over the pairs.
    """
    across = (positions[..., left, :] - positions[..., right, :]).sum(axis=-2)
    # (left - right) x Y for Y up: (-a_z, 0, a_x), i.e. f_x = -a_z, f_z = a_x.
    if up != 1:
        raise ValueError("facing_yaw: only Y up is supported")
    return np.arctan2(-across[..., 2], across[..., 0])


def wrap(angle: float | np.ndarray) -> float | np.ndarray:
    """Angle(s) wrapped to [-pi, pi)."""
    return (np.asarray(angle) + math.pi) % (2.0 * math.pi) - math.pi


class FacingSteer:
    """Extra yaw at each transition that keeps the dancer facing the viewer on average.

    Parameters
    ----------
    db : SongDatabase
        Its pool gives each frame's facing (computed once, in chunks).
    height : float
        Figure height: the unit of the foot lock's leash.
    contacts : list of int
        The foot lock's contact joints (one per leg, in its order).
    viewer_yaw : float
        Direction (radians about Y, 0 = +Z) the dancer should face.
    """

    def __init__(self, db, height: float, contacts: list[int] = (), viewer_yaw: float = 0.0, chunk: int = 8192,
                 stored: bool = True):
        self.viewer_yaw = float(viewer_yaw)
        self.height = float(height)
        sides = side_joints(db.skeleton())
        self.enabled = sides is not None
        self.turns: list[float] = []   # extra yaw of each transition, radians (for tests and benches)
        self.foot_lock = None
        self._pivot: tuple[int, float, np.ndarray] | None = None   # (foot, time, position) of the last pivot
        if not self.enabled:
            return
        self.left, self.right = sides
        self.contacts = list(contacts)
        self._chain = JointChain(db.parents, db.offsets, self.left + self.right + self.contacts)
        slots = self._chain.slot
        self._left_slots = [slots[j] for j in self.left]
        self._right_slots = [slots[j] for j in self.right]
        self._contact_slots = [slots[j] for j in self.contacts]
        self._look = max(int(DRIFT_LOOK_S * db.fps), 1)
        rotations, roots = db.pool_rotations, db.pool_root
        # Stored with the database (see precompute.py): no kinematics of the whole pool at start.
        facing = getattr(db, "arrays", {}).get("pool_facing") if stored else None
        if facing is not None and len(facing) == len(rotations):
            self.pool_facing = facing
            return
        self.pool_facing = np.empty(len(rotations), dtype=np.float32)
        for lo in range(0, len(rotations), chunk):
            hi = min(lo + chunk, len(rotations))
            chain = self._chain.positions(rotations[lo:hi], np.asarray(roots[lo:hi], dtype=np.float64))
            self.pool_facing[lo:hi] = facing_yaw(chain, self._left_slots, self._right_slots)

    @classmethod
    def for_engine(cls, db, foot_lock) -> "FacingSteer":
        """The steer for ``db``, with the legs and figure height of the engine's foot lock."""
        steer = cls(db, foot_lock.height, [leg.contact for leg in foot_lock.legs])
        steer.foot_lock = foot_lock
        return steer

    def at_join(self, align: RootAlignment, start: int, frames: int, shown_rot: np.ndarray,
                shown_root: np.ndarray) -> RootAlignment:
        """:meth:`steer` for a segment joining on the pose ``shown_rot (J, 4)``, ``shown_root (3,)``.

        Which feet are planted is read from the engine's foot lock (none when it is off or absent).
        """
        if not self.enabled:
            return align
        chain = self._chain.pose_positions(shown_rot, shown_root)
        planted = list(self.foot_lock.planted) if self.foot_lock is not None else []
        return self.steer(align, start, frames, chain[self._contact_slots], planted)

    def drift(self, playing, t: float, dt: float, shown: np.ndarray | None) -> None:
        """Between joins: turn ``playing``'s alignment slowly towards the viewer, in place.

        At most ``DRIFT_SPEED``, only while the next ``DRIFT_LOOK_S`` of the segment are further
        than ``DEAD_BAND`` from the viewer on average, pivoting about the one planted foot (about
        the root when none is); never while both feet are planted, which would drag them.
        ``playing`` is the engine's playing segment (``start``, ``frames``, ``warp``, ``align``);
        ``shown`` the joint positions ``(J, 3)`` displayed last (the engine computes them anyway:
        a forward kinematics pass here per pivot cost 3 ms), whose planted foot is the pivot.
        """
        if not self.enabled or not 0.0 < dt < 0.25 or playing.joining is not None:
            return
        planted = list(self.foot_lock.planted) if self.foot_lock is not None else []
        if sum(planted) >= 2:
            return
        first = playing.start + min(int(playing.warp(t)), playing.frames - 1)
        last = min(first + self._look, playing.start + playing.frames)
        # As wrap() and mean() of the headings, on Python floats: a dozen headings (every
        # _STRIDE-th frame of DRIFT_LOOK_S), where a dozen numpy calls cost 30 us every frame.
        turn, viewer, full = heading(playing.align.turn), self.viewer_yaw, 2.0 * math.pi
        headings = [(h + turn - viewer + math.pi) % full - math.pi
                    for h in self.pool_facing[first:last:_STRIDE].tolist()]
        count = len(headings)
        if not count or sum(map(abs, headings)) / count <= DEAD_BAND:
            return
        # The slope of the mean |heading + turn| at no turn: turn against it.
        slope = float(sum((h > 0.0) - (h < 0.0) for h in headings)) / count
        if abs(slope) < 0.2:
            return
        pivot = playing.align.target
        if any(planted) and shown is not None:
            foot = planted.index(True)
            # A planted foot stays put: its position is worked out again every PIVOT_S only.
            if self._pivot is None or self._pivot[0] != foot or not 0.0 <= t - self._pivot[1] < PIVOT_S:
                self._pivot = (foot, t, np.array(shown[self.contacts[foot]], dtype=np.float64))
            pivot = self._pivot[2]
        playing.align = turned(playing.align, -math.copysign(DRIFT_SPEED * dt, slope), pivot)

    def mean_facing(self, start: int, frames: int) -> float:
        """Circular mean heading of pool frames ``[start, start + frames)``."""
        angles = self.pool_facing[start:start + max(frames, 1)].astype(np.float64)
        return math.atan2(float(np.sin(angles).sum()), float(np.cos(angles).sum()))

    def steer(self, align: RootAlignment, start: int, frames: int, feet: np.ndarray,
              planted: list[bool]) -> RootAlignment:
        """``align`` with the extra turn that faces segment ``[start, start + frames)`` to the viewer.

        Parameters
        ----------
        align : RootAlignment
            The alignment that joins the segment on the pose shown (heading and floor position).
        feet : np.ndarray [shape=(L, 3)]
            World positions of the feet's contact joints in the pose shown (engine space).
        planted : list of bool
            Which of those feet the foot lock holds planted now.
        """
        if not self.enabled or frames < 1:
            return align
        played = self.pool_facing[start:start + frames:_STRIDE].astype(np.float64) + heading(align.turn) - self.viewer_yaw
        if float(np.abs(wrap(played)).mean()) <= DEAD_BAND:
            return align
        held = [np.asarray(f, dtype=np.float64) for f, p in zip(feet, planted) if p]
        limit = MAX_TURN
        if len(held) >= 2:
            half = 0.5 * math.hypot(held[0][0] - held[1][0], held[0][2] - held[1][2])
            if half > 1e-9:  # neither foot may move more than LEASH_SHARE of the leash
                limit = min(limit, LEASH_SHARE * LEASH * self.height / half)
            pivot = 0.5 * (held[0] + held[1])
        elif held:
            pivot = held[0]
        else:
            pivot = align.target
        turn = best_turn(played, limit)
        if turn == 0.0:
            return align
        self.turns.append(turn)
        return turned(align, turn, pivot)


def best_turn(headings: np.ndarray, limit: float, steps: int = 24) -> float:
    """The turn within ``[-limit, limit]`` that minimises the mean |heading + turn| (wrapped).

    ``headings (N,)`` are radians from the viewer. A segment that spins has no meaningful mean
    heading; the mean absolute angle is what a viewer sees (and what the bench measures), so it is
    minimised directly, over a grid of ``2 * steps + 1`` turns.
    """
    if limit <= 0.0 or not len(headings):
        return 0.0
    turns = np.linspace(-limit, limit, 2 * steps + 1)
    cost = np.abs(wrap(headings[None, :] + turns[:, None])).mean(axis=1)
    best = int(np.argmin(cost))
    # Ties (and near ties) go to the smallest turn: no turn that buys nothing.
    near = np.flatnonzero(cost <= cost[best] + math.radians(1.0))
    return float(turns[near[np.argmin(np.abs(turns[near]))]])


def turned(align: RootAlignment, angle: float, pivot: np.ndarray) -> RootAlignment:
    """``align`` followed by a turn of ``angle`` radians about the vertical line through ``pivot``.

    ``root'' = R (root' - P) + P`` with ``root' = align(root)``: the turn composes with the
    alignment's, and its target moves to ``R (target - P) + P``.
    """
    # On floats: the slow drift turns every frame, and numpy's per-call cost is all it would add.
    ew, ey = math.cos(0.5 * angle), math.sin(0.5 * angle)   # the extra turn (ew, 0, ey, 0)
    w, x, y, z = (float(v) for v in align.turn)
    turn = np.array([ew * w - ey * y, ew * x + ey * z, ew * y + ey * w, ew * z - ey * x])
    px, pz = float(pivot[0]), float(pivot[2])
    c, s = math.cos(angle), math.sin(angle)
    dx, dy, dz = (float(v) for v in align.target)
    dx, dz = dx - px, dz - pz
    target = np.array([px + c * dx + s * dz, dy, pz - s * dx + c * dz])
    return RootAlignment(turn, align.pivot, target)
