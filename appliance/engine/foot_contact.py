"""Feet that stay planted: contact detection and two-joint leg IK, one displayed frame at a time.

Time warping, displacement mapping (eq. 6) and blending all change the leg rotations of captured
motion, and a foot that stood still in the capture then slides on the floor. This stage runs on the
pose the engine is about to show (after blending and displacement, before positions are computed)
and puts planted feet back where they landed:

* **Contact** per foot from the pose itself, causally: a foot is planted when its lowest joint (the
  toe when the skeleton has one, else the foot) comes within ``ON_HEIGHT`` figure heights of the
  library's floor while moving vertically slower than ``ON_VERTICAL`` heights per second, and stays
  planted until it rises above ``OFF_HEIGHT`` (hysteresis: no flicker at the threshold). Horizontal
  speed is deliberately not part of the test: the slide the engine adds (a blend carrying the whole
  body, a rescaled stance leg) is exactly what must be caught.
* **Pin** the planted foot's floor position (x, z) where it landed; its height and its orientation
  stay the animation's. A foot the captured dancer really slides (a swivel, a glide) drags the pin
  along once it is ``LEASH`` heights away, so a real slide survives with a short lag and the leg is
  never stretched far.
* **Shift the body** on the floor with its planted feet first (the weighted mean of what would put
  each foot on its pin, followed with a 40 ms lag, at most 1 height/s, relaxing back onto the
  engine's path over seconds and never further than half a height from it): a drift both feet
  share (a blend turning the stance, displacement rescaling the root's path) costs no leg bending.
* **Reach** what is left with analytic two-joint IK (thigh-shin-foot, law of cosines), a world-space rotation at
  the hip and one at the knee written back as local rotations; the foot keeps its world rotation, so
  the whole foot moves rigidly onto the pin. A straight leg bends the way the foot points.
* **Ease**: the pin starts where the foot is (no step at contact start); at lift-off the remaining
  correction fades with a smoothstep over ``EASE_S`` while the foot is in the air (no pop at the end).

Everything is relative to the figure's height, and joints are found by role
(:func:`~appliance.motion.skeleton.find_joint`), so any skeleton works (Daz ``lThigh lShin lFoot``,
Character Creator ``CC_Base_L_Thigh/Calf/Foot/ToeBase``, Mixamo, CMU). A leg whose joints are not
found is left alone. Per frame the cost is forward kinematics of the two leg chains in plain floats
(about ten joints) and, for a foot being corrected, a handful of quaternion products.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..motion import quaternions as quat
from ..motion.motion import Motion
from ..motion.skeleton import figure_height, find_joint

ON_HEIGHT = 0.035    # figure heights above the floor: a foot this low may be planted
OFF_HEIGHT = 0.055   # ... and is lifted again above this
ON_VERTICAL = 0.5    # heights per second: a foot moving up or down faster is not landing
LEASH = 0.1          # heights: farthest a pinned foot lags the animated one before the pin is dragged
ROOT_SPEED = 1.0     # heights per second: fastest the body is moved to follow its planted feet
# The lock's own motion is budgeted against the library's: per frame, the body's shift moves at
# most ROOT_SHARE and a leg's correction (knee, ankle) at most LEG_SHARE of the library's 99.9th
# percentile leg-joint step, so whatever the lock does it never makes a jump the capture does not.
ROOT_SHARE = 0.12
LEG_SHARE = 0.18
# The body's shift only while the legs move: at GATE_SHARE of that step speed and more the whole
# budget, down to GATE_FLOOR of it while they stand still (the stops are the dance's beats).
GATE_SHARE = 0.25
GATE_FLOOR = 0.1
STEP_PERCENTILE = 99.9
DEFAULT_STEP_SPEED = 2.0  # heights per second: the library step's stand-in when there is no library
ROOT_TAU_S = 0.04    # seconds: the body's shift follows its feet with this lag
ROOT_RELAX_S = 4.0   # seconds: the body's shift relaxes back onto the engine's path this slowly
MAX_ROOT_SHIFT = 0.5  # heights: farthest the body is taken from the engine's path
EASE_S = 0.15        # seconds over which the correction fades out after lift-off
GAP_S = 0.25         # a frame further than this from the last one starts afresh (seek, restart)
FLOOR_PERCENTILE = 2.0
_KNEE_BIAS = 0.05    # share of the thigh length the knee is assumed forward, to orient a straight leg
_REACH = 0.9995      # the IK never stretches a leg beyond this share of its length (no snapping)


@dataclass
class Leg:
    """Joint indices of one leg (into the skeleton) and its foot's forward offset."""

    side: str
    thigh: int
    shin: int
    foot: int
    contact: int                 # the joint that touches the floor: toe if any, else the foot
    toe_offset: tuple            # (3,) a point ahead of the ankle in the foot's frame, or zeros

    @property
    def joints(self) -> list[int]:
        """Thigh, shin and foot: the joints the IK writes."""
        return [self.thigh, self.shin, self.foot]


@dataclass
class _Contact:
    """Per-foot state: planted or not, the pin, and the correction being faded out."""

    planted: bool = False
    pin: tuple = (0.0, 0.0)
    shift: tuple = (0.0, 0.0)    # leg correction (x, z) shown last frame
    release_t: float = -math.inf
    release: tuple = (0.0, 0.0)  # correction at lift-off
    ease_s: float = EASE_S       # how long it fades: longer for a large one, within the step budget
    last_y: float | None = None
    weight: float = 0.0          # share in the body's shift: ramps in after landing, out after lift-off
    wanted_root: tuple = (0.0, 0.0)  # body shift (x, z) at which this foot would sit on its pin


def find_legs(skeleton: Motion) -> list[Leg]:
    """The legs of ``skeleton`` that have a thigh, a shin and a foot (zero, one or two).

    The shin is the ``*_shin`` role when it is an ancestor of the foot, else the foot's parent; the
    thigh is the shin's parent. The toe (``*_toe`` role, a child of the foot) is the contact point
    when present.
    """
    parents = np.asarray(skeleton.parents)
    legs = []
    for side in ("left", "right"):
        try:
            foot = find_joint(skeleton, f"{side}_foot")
        except KeyError:
            continue
        ancestors = _ancestors(parents, foot)
        try:
            shin = find_joint(skeleton, f"{side}_shin")
        except KeyError:
            shin = -1
        if shin not in ancestors[1:]:
            shin = int(parents[foot])
        thigh = int(parents[shin]) if shin >= 0 else -1
        if shin < 0 or thigh < 0:
            continue
        contact, toe_offset = foot, _toe_offset(skeleton, foot)
        try:
            toe = find_joint(skeleton, f"{side}_toe")
            if foot in _ancestors(parents, toe)[1:]:
                contact = toe
        except KeyError:
            pass
        legs.append(Leg(side, thigh, shin, foot, contact, toe_offset))
    return legs


def _ancestors(parents: np.ndarray, joint: int) -> list[int]:
    chain = []
    while joint >= 0:
        chain.append(int(joint))
        joint = int(parents[joint])
    return chain


class JointChain:
    """Forward kinematics of only the joints from the root to ``wanted`` (legs, hips, shoulders).

    The joints are ordered by depth, so one pass over them computes every one from its parent.

    Parameters
    ----------
    parents : np.ndarray [shape=(J,)]
    offsets : np.ndarray [shape=(J, 3)]
    wanted : list of int
        Joints whose positions are needed; their ancestors are included.
    """

    def __init__(self, parents: np.ndarray, offsets: np.ndarray, wanted: list[int]):
        parents = np.asarray(parents)
        needed = sorted({j for joint in wanted for j in _ancestors(parents, joint)},
                        key=lambda j: (len(_ancestors(parents, j)), j))
        self.joints = np.array(needed, dtype=np.int64)
        self.slot = {j: k for k, j in enumerate(needed)}
        self.parent_slot = [self.slot.get(int(parents[j]), -1) for j in needed]
        self.offsets = np.asarray(offsets, dtype=np.float64)[self.joints].reshape(len(needed), 3)
        self._offset_list: list | None = None

    def positions(self, rotations: np.ndarray, roots: np.ndarray) -> np.ndarray:
        """World positions ``(F, K, 3)`` of the chain for frames ``(F, J, 4)``, roots ``(F, 3)``."""
        sub = np.asarray(rotations[:, self.joints], dtype=np.float64)
        world_q = np.empty_like(sub)
        world_p = np.empty(sub.shape[:2] + (3,))
        for k, p in enumerate(self.parent_slot):
            if p < 0:
                world_q[:, k], world_p[:, k] = sub[:, k], roots
            else:
                world_q[:, k] = quat.qmul(world_q[:, p], sub[:, k])
                world_p[:, k] = world_p[:, p] + quat.qrot(world_q[:, p], self.offsets[k])
        return world_p

    def pose_positions(self, rotations: np.ndarray, root: np.ndarray) -> np.ndarray:
        """World positions ``(K, 3)`` of the chain for one pose ``(J, 4)``, root ``(3,)``.

        The products of :meth:`positions` in the same order, on Python floats: for one pose the
        per-joint numpy calls of the batch form cost milliseconds (a facing turn at every join).
        """
        local = np.asarray(rotations, dtype=np.float64)[self.joints].tolist()
        if self._offset_list is None:
            self._offset_list = self.offsets.tolist()
        root = [float(v) for v in root]
        world_q, world_p = [], []
        for q, p, offset in zip(local, self.parent_slot, self._offset_list):
            if p < 0:
                world_q.append(q)
                world_p.append(root)
            else:
                world_q.append(_qmul(world_q[p], q))
                world_p.append(_add(world_p[p], _qrot_as_numpy(world_q[p], offset)))
        return np.array(world_p)


def _toe_offset(skeleton: Motion, foot: int) -> tuple:
    """Offset of the foot's longest child (toe joint or End Site), in the foot's frame."""
    offsets = [np.asarray(skeleton.offsets[j]) for j in np.flatnonzero(np.asarray(skeleton.parents) == foot)]
    offsets += [np.asarray(o) for p, o in zip(skeleton.end_site_parents, skeleton.end_site_offsets) if p == foot]
    if not offsets:
        return (0.0, 0.0, 0.0)
    longest = max(offsets, key=lambda o: float(np.linalg.norm(o)))
    return tuple(float(v) for v in longest)


class FootLock:
    """Pins planted feet of the poses it is given, frame by frame.

    Parameters
    ----------
    skeleton : Motion
        The skeleton (joint names, parents, offsets, End Sites; its frames are not used).
    height : float
        Figure height, the unit of every threshold.
    floor : float
        Height (Y) of the floor under the contact joints, in the skeleton's units.
    step_speed : float, optional
        The library's 99.9th percentile leg-joint speed (skeleton units per second), the budget
        the lock's own per-frame changes are shares of; ``DEFAULT_STEP_SPEED`` heights/s if not given.
    """

    def __init__(self, skeleton: Motion, height: float, floor: float, step_speed: float | None = None):
        self.height = float(height)
        self.floor = float(floor)
        self.step_speed = float(step_speed) if step_speed else DEFAULT_STEP_SPEED * self.height
        self.legs = find_legs(skeleton)
        self._chain = JointChain(skeleton.parents, skeleton.offsets, [leg.contact for leg in self.legs])
        self._joints, self._slot, self._parent_slot = self._chain.joints, self._chain.slot, self._chain.parent_slot
        # Plain tuples for the per-frame solve, which runs on Python floats (no array overhead).
        self._offsets = [tuple(float(v) for v in o) for o in self._chain.offsets]
        # Per leg: the chain slots of thigh, shin and foot, then of their parents.
        self._leg_slots = {}
        for leg in self.legs:
            slots = [self._slot[j] for j in (leg.thigh, leg.shin, leg.foot)]
            self._leg_slots[leg.side] = tuple(slots + [self._parent_slot[k] for k in slots])
        self._state = [_Contact() for _ in self.legs]
        self._last_t: float | None = None
        self._root_shift = (0.0, 0.0)   # x, z added to the root: the body follows its planted feet
        self._last_chain: list | None = None   # the legs' joints last frame, before the shift
        self._gate = 1.0

    @classmethod
    def for_database(cls, db, sample_frames: int = 20000, stored: bool = True,
                     frames: tuple[np.ndarray, np.ndarray] | None = None) -> "FootLock":
        """A foot lock for ``db``'s skeleton, the floor taken from its own frames.

        The floor is the ``FLOOR_PERCENTILE``-th percentile of the contact joints' heights over
        (a sample of) the pool, the figure height the database's own, and the step budget the
        ``STEP_PERCENTILE``-th percentile speed of the leg joints from one pool frame to the next
        (the few pairs that straddle two clips do not move a percentile this high). With
        ``stored``, both are read from the database's ``foot_lock_levels`` when it has them
        (written with it, see :mod:`.precompute`): no kinematics of the pool at start. ``frames``,
        when given, are the contact heights ``(P, L)`` of every pool frame and the leg chains' joint
        steps ``(P - 1, K)`` from each to the next, as :meth:`contact_heights` and
        :meth:`chain_positions` give them (the builder's per-clip cache): they replace that kinematics.
        """
        skeleton = db.skeleton()
        height = float(db.header.get("skeleton", {}).get("figure_height") or 0.0) or figure_height(skeleton)
        levels = getattr(db, "arrays", {}).get("foot_lock_levels") if stored else None
        if levels is not None and len(levels) == 2:
            return cls(skeleton, height, float(levels[0]), float(levels[1]))
        lock = cls(skeleton, height, 0.0)
        if lock.legs:
            count = len(db.pool_rotations)
            step = max(1, count // sample_frames)
            heights = frames[0][::step] if frames is not None else lock.contact_heights(
                np.asarray(db.pool_rotations[::step], dtype=np.float64),
                np.asarray(db.pool_root[::step], dtype=np.float64))
            lock.floor = float(np.percentile(heights, FLOOR_PERCENTILE))
            first = np.arange(0, count - 1, step)
            if len(first) and frames is not None:
                steps = frames[1][first]
            elif len(first):
                pairs = np.stack([first, first + 1], axis=1).ravel()
                now = lock.chain_positions(np.asarray(db.pool_rotations[pairs], dtype=np.float64),
                                           np.asarray(db.pool_root[pairs], dtype=np.float64))
                steps = np.linalg.norm(now[1::2] - now[0::2], axis=2)
            if len(first):
                speed = float(np.percentile(steps, STEP_PERCENTILE)) * float(db.fps)
                if speed > 0.0:
                    lock.step_speed = speed
        return lock

    def contact_heights(self, rotations: np.ndarray, roots: np.ndarray) -> np.ndarray:
        """Heights (Y) ``(F, L)`` of the legs' contact joints in frames ``(F, J, 4)``, roots ``(F, 3)``."""
        world_p = self.chain_positions(rotations, roots)
        return world_p[:, [self._slot[leg.contact] for leg in self.legs], 1]

    def chain_positions(self, rotations: np.ndarray, roots: np.ndarray) -> np.ndarray:
        """World positions ``(F, K, 3)`` of the leg chains' joints (root to contact joints)."""
        return self._chain.positions(rotations, roots)

    def reset(self) -> None:
        """Forget every contact (the clock jumped): the next frame is taken as it comes."""
        self._state = [_Contact() for _ in self.legs]
        self._last_t = None
        self._root_shift = (0.0, 0.0)
        self._last_chain = None
        self._gate = 1.0

    @property
    def planted(self) -> list[bool]:
        """Whether each leg's foot is planted now (order of :attr:`legs`)."""
        return [s.planted for s in self._state]

    def apply(self, t: float, rotations: np.ndarray, root: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The pose ``rotations (J, 4)``, ``root (3,)`` at song time ``t`` with planted feet pinned.

        Returns the rotations unchanged when no leg needs correcting, else a corrected copy, and
        the root moved on the floor with the planted feet. Frames must come in time order; a gap
        over ``GAP_S`` or a step back starts afresh.
        """
        if not self.legs:
            return rotations, root
        dt = None if self._last_t is None else t - self._last_t
        if dt is None or dt < 0.0 or dt > GAP_S:
            self.reset()
            dt = None
        self._last_t = t
        local = rotations.take(self._joints, axis=0).tolist()
        # Python floats from here on: numpy scalars would make every step of the solve slower.
        rx, ry, rz = (float(v) for v in root)
        before = self._root_shift
        world_q, world_p = self._forward(local, [rx + before[0], ry, rz + before[1]])
        contacts = [world_p[self._slot[leg.contact]] for leg in self.legs]
        self._gate = self._stillness_gate(world_p, before, dt)
        wanted = [self._update(state, t, dt, p) for state, p in zip(self._state, contacts)]
        for state, w in zip(self._state, wanted):
            if state.planted:
                state.wanted_root = (before[0] + w[0], before[1] + w[1])
        self._shift_root(dt)
        moved = (self._root_shift[0] - before[0], self._root_shift[1] - before[1])
        out = None
        for leg, state, p, w in zip(self.legs, self._state, contacts, wanted):
            if state.planted:  # what the body's shift did not bring to the pin, the leg reaches
                w = self._leash(state, p, (w[0] - moved[0], w[1] - moved[1]), moved)
            w = self._slew(state.shift, w, dt)
            state.shift = w
            if abs(w[0]) + abs(w[1]) < 1e-9 * self.height:
                continue
            if out is None:
                out = np.array(rotations, dtype=np.float64)
            self._reach(leg, world_q, world_p, w, out)
        shifted = np.array([rx + self._root_shift[0], ry, rz + self._root_shift[1]])
        return (rotations if out is None else out), shifted

    def _stillness_gate(self, world_p: list, shift: tuple, dt: float | None) -> float:
        """Share of the body shift's step budget usable this frame: the legs' own speed over
        ``GATE_SHARE`` of the library's step speed, within [``GATE_FLOOR``, 1].

        The moments the body stops are the dance's beats (the time warp put them on the music's):
        a shift that goes on carrying the whole body while the animation stands still fills them
        in, and the viewer (and the beat alignment measure) sees no stop. So the body shift moves
        with the motion: fully while the legs move, hardly at all while they stand. The legs' own
        correction is not gated (it moves one leg, and a slow slide must still be caught).
        """
        sx, sz = shift
        raw = [(x - sx, y, z - sz) for x, y, z in world_p]
        last, self._last_chain = self._last_chain, raw
        if dt is None or dt <= 0.0 or last is None:
            return 1.0
        moved = sum(map(math.dist, raw, last)) / max(len(raw), 1)
        return min(max(moved / (GATE_SHARE * self.step_speed * dt), GATE_FLOOR), 1.0)

    def _shift_root(self, dt: float | None) -> None:
        """Move the whole body on the floor with its planted feet.

        The target is the weighted mean of the shifts that would put each foot on its pin (a foot's
        weight ramps in over ``EASE_S`` after landing and out after lift-off, so a foot leaving the
        floor hands the body over smoothly). The shift follows it with time constant ``ROOT_TAU_S``,
        never faster than ``ROOT_SPEED``, relaxes towards zero with ``ROOT_RELAX_S`` and stays
        within ``MAX_ROOT_SHIFT`` (the dancer does not wander off the engine's path).
        """
        if dt is None:
            return
        total, tx, tz = 0.0, 0.0, 0.0
        for state in self._state:
            state.weight = min(max(state.weight + (dt if state.planted else -dt) / EASE_S, 0.0), 1.0)
            w = state.weight * state.weight * (3.0 - 2.0 * state.weight)
            total += w
            tx, tz = tx + w * state.wanted_root[0], tz + w * state.wanted_root[1]
        total = max(total, 1.0)   # in the air the target goes back to the engine's path
        keep = math.exp(-dt / ROOT_RELAX_S)
        rx, rz = self._root_shift
        follow = 1.0 - math.exp(-dt / ROOT_TAU_S)
        dx = (tx / total * keep - rx) * follow
        dz = (tz / total * keep - rz) * follow
        step = math.hypot(dx, dz)
        limit = min(ROOT_SPEED * self.height, ROOT_SHARE * self.step_speed) * dt * self._gate
        if step > limit:
            dx, dz = dx * limit / step, dz * limit / step
        rx, rz = rx + dx, rz + dz
        far, most = math.hypot(rx, rz), MAX_ROOT_SHIFT * self.height
        self._root_shift = (rx * most / far, rz * most / far) if far > most else (rx, rz)

    def _slew(self, last: tuple, wanted: tuple, dt: float | None) -> tuple:
        """``wanted`` leg correction moved from ``last`` by at most ``LEG_SHARE`` of the step budget.

        Landing, leash, lift-off and fade all go through here, so none of them can jump; a foot
        that cannot follow its pin this frame catches up on the next ones.
        """
        if dt is None:
            return wanted
        dx, dz = wanted[0] - last[0], wanted[1] - last[1]
        step, limit = math.hypot(dx, dz), LEG_SHARE * self.step_speed * dt
        if step <= limit:
            return wanted
        return (last[0] + dx * limit / step, last[1] + dz * limit / step)

    def _leash(self, state: "_Contact", p: list, shift: tuple, moved: tuple) -> tuple:
        """Cap a planted foot's IK correction at ``LEASH``: beyond, the pin is dragged along."""
        far = math.hypot(shift[0], shift[1])
        if far <= LEASH * self.height:
            return shift
        k = LEASH * self.height / far
        shift = (shift[0] * k, shift[1] * k)
        state.pin = (p[0] + moved[0] + shift[0], p[2] + moved[1] + shift[1])
        return shift

    # ------------------------------------------------------------------ contacts
    def _update(self, state: _Contact, t: float, dt: float | None, p: list) -> tuple:
        """Advance one foot's contact state: the (x, z) from the shown foot ``p`` to its pin, or
        the correction still fading out after lift-off."""
        h = self.height
        y = p[1] - self.floor
        vertical = abs(p[1] - state.last_y) / dt / h if dt and state.last_y is not None else 0.0
        state.last_y = p[1]
        if state.planted and y > OFF_HEIGHT * h:
            state.planted = False
            state.release_t, state.release = t, state.shift
            # A smoothstep's steepest slope is 1.5 times its mean: sized so the fade never outruns
            # the leg's share of the step budget.
            size = math.hypot(state.shift[0], state.shift[1])
            state.ease_s = max(EASE_S, 1.5 * size / (LEG_SHARE * self.step_speed))
        elif not state.planted and y < ON_HEIGHT * h and vertical < ON_VERTICAL:
            # Landing, maybe while an earlier correction still fades: pin where the foot is shown.
            fading = self._fading(state, t)
            state.planted = True
            state.pin = (p[0] + fading[0], p[2] + fading[1])
        if state.planted:
            return (state.pin[0] - p[0], state.pin[1] - p[2])
        return self._fading(state, t)

    @staticmethod
    def _fading(state: _Contact, t: float) -> tuple:
        x = (t - state.release_t) / state.ease_s
        if x >= 1.0:
            return (0.0, 0.0)
        w = 1.0 - x * x * (3.0 - 2.0 * x)
        return (state.release[0] * w, state.release[1] * w)

    # ------------------------------------------------------------------ kinematics
    def _forward(self, local: list, root: list) -> tuple[list, list]:
        """World rotations and positions of the leg chains' joints (in slot order), plain floats."""
        world_q, world_p = [], []
        # _qmul, _qrot and _add written out (the same sums in the same order): this runs every
        # frame, and the calls cost more than the arithmetic.
        for q, p, (ox, oy, oz) in zip(local, self._parent_slot, self._offsets):
            if p < 0:
                world_q.append(q)
                world_p.append(root)
                continue
            aw, ax, ay, az = world_q[p]
            bw, bx, by, bz = q
            world_q.append((aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw))
            tx, ty, tz = 2.0 * (ay * oz - az * oy), 2.0 * (az * ox - ax * oz), 2.0 * (ax * oy - ay * ox)
            px, py, pz = world_p[p]
            world_p.append((px + (ox + aw * tx + ay * tz - az * ty), py + (oy + aw * ty + az * tx - ax * tz),
                            pz + (oz + aw * tz + ax * ty - ay * tx)))
        return world_q, world_p

    def _reach(self, leg: Leg, world_q: list, world_p: list, shift: tuple, out: np.ndarray) -> None:
        """Two-joint IK: move the ankle by ``shift`` (x, z), the foot's world rotation kept.

        The vector helpers below are written out (the same sums in the same order): a planted
        foot is solved every frame, and the calls cost more than the arithmetic."""
        thigh, shin, foot, thigh_up, shin_up, foot_up = self._leg_slots[leg.side]
        ax, ay, az = world_p[thigh]
        bx, by, bz = world_p[shin]
        cx, cy, cz = world_p[foot]
        tx, ty, tz = cx + shift[0], cy, cz + shift[1]
        abx, aby, abz = ax - bx, ay - by, az - bz
        cbx, cby, cbz = cx - bx, cy - by, cz - bz
        tax, tay, taz = tx - ax, ty - ay, tz - az
        lab = math.sqrt(abx * abx + aby * aby + abz * abz)
        lcb = math.sqrt(cbx * cbx + cby * cby + cbz * cbz)
        lat = math.sqrt(tax * tax + tay * tay + taz * taz)
        if lab < 1e-9 or lcb < 1e-9 or lat < 1e-9:
            return
        lat = min(max(lat, abs(lab - lcb) * 1.0005), (lab + lcb) * _REACH)
        # The knee bends in the plane of thigh and shin; a straight leg has no such plane, so the
        # knee is taken a little forward, where the foot points.
        ahead = _qrot(world_q[foot], leg.toe_offset)
        flat = math.hypot(ahead[0], ahead[2])
        if flat > 1e-9:
            kx, ky, kz = bx + ahead[0] / flat * _KNEE_BIAS * lab, by + 0.0, bz + ahead[2] / flat * _KNEE_BIAS * lab
        else:
            kx, ky, kz = bx + 0.0, by + 0.0, bz + 0.0
        ux, uy, uz = ax - kx, ay - ky, az - kz
        vx, vy, vz = cx - kx, cy - ky, cz - kz
        nx, ny, nz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
        normal = math.sqrt(nx * nx + ny * ny + nz * nz)
        bend = (1.0, 0.0, 0.0, 0.0)  # no plane to bend in: the hip alone aims the leg
        if normal > 1e-12 * lab * lcb:
            now = math.acos(_clamp((abx * cbx + aby * cby + abz * cbz) / (lab * lcb)))
            wanted = math.acos(_clamp((lab * lab + lcb * lcb - lat * lat) / (2.0 * lab * lcb)))
            half = 0.5 * (wanted - now)
            sn = math.sin(half) / normal
            bend = (math.cos(half), nx * sn, ny * sn, nz * sn)
        rx, ry, rz = _qrot(bend, (cbx, cby, cbz))
        aim = _between((bx + rx - ax, by + ry - ay, bz + rz - az), (tax, tay, taz))
        out[leg.joints] = (_qmul(_qconj(world_q[thigh_up]), _qmul(aim, world_q[thigh])),
                           _qmul(_qconj(world_q[shin_up]), _qmul(bend, world_q[shin])),
                           _qmul(_qconj(world_q[foot_up]), _qmul(_qconj(_qmul(aim, bend)), world_q[foot])))


# ---------------------------------------------------------------------- float maths (w, x, y, z)
def _qmul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


def _qconj(q):
    return (q[0], -q[1], -q[2], -q[3])


def _qrot(q, v):
    w, x, y, z = q
    vx, vy, vz = v
    tx, ty, tz = 2.0 * (y * vz - z * vy), 2.0 * (z * vx - x * vz), 2.0 * (x * vy - y * vx)
    return (vx + w * tx + y * tz - z * ty, vy + w * ty + z * tx - x * tz, vz + w * tz + x * ty - y * tx)


def _qrot_as_numpy(q, v):
    """:func:`_qrot` summed in the order of ``quaternions.qrot`` (``v + w t + u x t``), so that
    :meth:`JointChain.pose_positions` gives the batch form's very numbers."""
    w, x, y, z = q
    vx, vy, vz = v
    tx, ty, tz = 2.0 * (y * vz - z * vy), 2.0 * (z * vx - x * vz), 2.0 * (x * vy - y * vx)
    return (vx + w * tx + (y * tz - z * ty), vy + w * ty + (z * tx - x * tz), vz + w * tz + (x * ty - y * tx))


def _axis_angle(axis, angle):
    n = _norm(axis)
    s = math.sin(0.5 * angle) / n
    return (math.cos(0.5 * angle), axis[0] * s, axis[1] * s, axis[2] * s)


def _between(u, v):
    """Shortest rotation taking the direction of ``u`` to that of ``v``."""
    nu, nv = _norm(u), _norm(v)
    cx, cy, cz = _cross(u, v)
    w = nu * nv + _dot(u, v)
    n = math.sqrt(w * w + cx * cx + cy * cy + cz * cz)
    if n < 1e-12 * max(nu * nv, 1e-300):  # opposite directions: never for a foot-sized correction
        return (1.0, 0.0, 0.0, 0.0)
    return (w / n, cx / n, cy / n, cz / n)


def _add(a, b):
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


def _sub(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _norm(a):
    return math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])


def _clamp(x):
    return min(max(x, -1.0), 1.0)
