"""The dance engine: one pose per displayed frame, on the clock it is given.

The same object serves the live daemon (audio clock) and ``dancebox render`` (a virtual clock), so
what is measured offline is what the box does. It loads nothing: it is handed a
:class:`~appliance.database.SongDatabase` and a stream of accelerometer samples.

Timeline. The song's music segments each get one candidate motion segment, time-warped onto the
beats. A *decision* is taken ``margin_s`` before each segment ends (eq. 4 among the allowed
transitions; the switch itself happens at the boundary) and, with ``switch_at = "bar" | "beat"``,
also at every bar or beat inside a segment (carry on or switch to a better-fitting candidate of the
same segment; taken ``_INSIDE_LEAD_S`` ahead, so that a switch is prepared on the frames before its
bar and plays on it, as a segment end's does). Each decision also sets the target of the
displacement factor d (eq. 6), which is ramped in continuously. A switch aligns the incoming root
on the shown one and blends the rest.
The opening, chosen before anything was heard, is corrected once the visitor has been heard for
``_OPENING_S``; and the visitor is looked at on every beat and half-beat between decisions: one
who moved ``react_change`` or more from the level the last decision acted on gets a decision
there (:meth:`DanceEngine._react`; ``react_change = 0`` turns it off).

State is a handful of small arrays; the decision log is a bounded deque: memory stays flat over
weeks. Everything depends only on the database, the samples, the settings and the seed.

A decision record (``engine.decisions``, ``on_decision``, ``dancebox render --log``) holds: ``t``
(song seconds), ``kind`` (start, segment, bar or beat), ``how`` (start, transition, fallback,
switch, keep), ``music_segment``, ``candidate``, ``clip``, ``clip_index``, ``start_frame`` (first
pool frame), ``frames``, ``scale``, ``I_usr`` and ``dI_usr`` (eq. 2 on [0, 1] and its change),
``I_motion`` (the forecast intensity of the motion over the window until the next decision, on
the motion's linear scale, see :mod:`.selection`), ``target`` (what eq. 4 aimed at), ``d`` (the
displacement factor d ramps to: eq. 6's, capped and trimmed) and ``cost``.

Eq. 4 scores what will be seen: each candidate's motion intensity over the next window, read
from the database's per-frame measure through the frames the warp will play, displaced by its d
(all but the root joint's share, which eq. 6 leaves alone) and, for a switch, with the blend's
posture offset. The measure is eq. 1's Weight Effort by default (its joint weights read back
from the database by least squares when it is built), the plain mean joint angular speed at
``plain_share = 1``, or a blend (:func:`blended_effort`). So the motion's change per decision is
what ``eval`` measures one window later.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from ..database import SongDatabase
from ..errors import DatabaseError
from ..motion import quaternions as quat
from . import _quat
from .blending import Blend, RootAlignment
from .displacement import SegmentLine, displace_pose, target_d
from .facing import JOIN_TURN_SPEED, FacingSteer
from .foot_contact import FootLock
from .precompute import stored_arrays
from .selection import Choice, Selector, Window
from .settings import EngineSettings
from .timewarp import BeatClock, Warp, build_warp
from .user_intensity import UserIntensity

DECISION_LOG_LENGTH = 4096
_END, _INSIDE = 0, 1
_REWIND_S = 0.5   # a clock going back further than this is a restart of the song
_HOLD_S = 0.035   # a switch this soon after the last frame blends from that frame
# The settings the rhythm misfit of every candidate depends on (the time warp's walk over the beats):
# a change of any of them computes it again; the database stores it for the defaults.
RHYTHM_SETTINGS = ("warp_keys", "beat_snap_fraction", "max_warp")
_NO_ALIGNMENT = RootAlignment.identity()   # immutable: one for every freshly prepared segment
_GOVERNOR_SHARE = 0.97   # of the library's p99.9 joint speed: the most a displayed joint moves
_GOVERN_GAP_S = 0.1      # frames further apart than this (a stall, a seek) are not held back
_GOVERN_STEPS = 6        # most poses tried for how far towards the wanted pose a held frame goes
_GOVERN_CLOSE = 0.96     # a held frame whose largest step is this share of the cap is close enough
_GOVERN_AIM = 0.99       # share of the cap a step of the share aims at (the step is not quite linear)
# Selection (violent frames, d's caps, a blend's pop test) prices speed against this many times the
# library's p99.9 joint step; what is displayed is held under the p99.9 itself by the governor. It
# was the p99.9 of the pool's steps with the seams between its clips counted: 1.7-2.1 times the
# limit on salsa, 7-11.6 times on modern, set by how many seams the pool has (16 in modern's 4102
# frames), and the limit itself for a pool of a few long takes: there the energetic candidates
# became last resorts and d could not carry a visitor (the intensity-change correlation 0.06 on
# bench_dance's tuning set, 0.58 with the seams of the shared libraries). Chosen on the tuning set
# among fixed multiples (2, 3, 6, 10, none: r 0.50, 0.53, 0.55, 0.55, 0.56, the last three within
# the set's noise); 10 keeps the pop test and the violent frames for a glitch far beyond the
# library's own speed (a limb flipped in one frame).
_SELECT_HEADROOM = 10.0
_OPENING_S = 0.5         # the blind opening is corrected once the visitor has been heard this long
_REACT_WINDOW_S = 0.5    # what the visitor did over this long is what a reaction reads
# A bar's decision is taken this long before its bar, so that a switch it makes is prepared on the
# frames in between (its warp on one, its line on the next), as a segment end's is, and plays on the
# bar itself: three frames at 60 fps, a fortieth of a bar at 120 BPM of the visitor unread.
_INSIDE_LEAD_S = 0.05
_CATCH_UP = 8192         # candidates per frame the memory of recent choices is brought up to date for


@dataclass
class PoseFrame:
    """One displayed frame.

    Attributes
    ----------
    t : float
        Song seconds.
    rotations : np.ndarray [shape=(J, 4)]
        Local joint rotations (w, x, y, z) on the database's skeleton.
    root : np.ndarray [shape=(3,)]
        Root world position (Y up).
    positions : np.ndarray [shape=(J, 3)]
        World joint positions.
    user_intensity, motion_intensity : float
        In [0, 1], for the display's meters.
    segment, candidate : int
        Music segment and candidate being played.
    clip : str
        Name of the library clip the candidate comes from.
    d : float
        Displacement factor in use.
    """

    t: float
    rotations: np.ndarray
    root: np.ndarray
    positions: np.ndarray
    user_intensity: float
    motion_intensity: float
    segment: int
    candidate: int
    clip: str
    d: float


@dataclass
class _Playing:
    """A candidate scheduled on the song's timeline, with everything a frame needs prepared."""

    candidate: int
    segment: int
    offset: float              # song seconds added to the database's times (song loops)
    start: int                 # first pool frame
    frames: int
    warp: Warp                 # song seconds -> candidate frame
    line: SegmentLine
    intensity: float
    align: RootAlignment
    blend: Blend | None = None
    joining: tuple[np.ndarray, np.ndarray] | None = None   # the pose it replaces, until first shown


@dataclass
class _Scheduled:
    """A candidate a segment's end decision chose, prepared over the frames before it plays."""

    candidate: int
    segment: int
    offset: float
    intensity: float
    warp: Warp | None = None


class DanceEngine:
    """Synthesizes the dance for one song database.

    Parameters
    ----------
    db : SongDatabase
    settings : EngineSettings, optional
    seed : int
        Seeds the tie-breaking; the same db, samples, settings and seed give the same frames.
    """

    def __init__(self, db: SongDatabase, settings: EngineSettings | None = None, seed: int = 0):
        _check_database(db)
        self.db = db
        self.settings = settings or EngineSettings()
        self.seed = seed
        self.selector = Selector(db, self.settings, seed)
        self.user = UserIntensity(self.settings)
        self.kinematics = ForwardKinematics(db.parents, db.offsets)
        self.foot_lock = FootLock.for_database(db)  # planted feet stay planted (foot_contact.py)
        self.facing = FacingSteer.for_engine(db, self.foot_lock)  # faces the viewer at joins (facing.py)
        self.decisions: deque[dict[str, Any]] = deque(maxlen=DECISION_LOG_LENGTH)
        self.on_decision: Callable[[dict[str, Any]], None] | None = None
        self.last_decision_seconds = 0.0
        self._rotations = db.pool_rotations
        self._fps = float(db.fps)
        self._roots = db.pool_root
        self._segments = np.asarray(db.segments, dtype=np.float64)
        # The same bounds as Python floats, for every scalar read of one (numpy scalars cost
        # several times as much per operation and comparison, the same doubles).
        self._bounds = [tuple(bounds) for bounds in self._segments.tolist()]
        self._period = float(self._segments[-1, 1])
        self._beats = np.asarray(db.beats, dtype=np.float64)
        self._beat_period = float(np.median(np.diff(self._beats))) if len(self._beats) > 1 else 0.5
        self._looks = _look_times(self._beats, self._beat_period)
        # The dance's own clock, which eases into every beat: the warp, blends, d's ramp and the
        # facing turn all run on it, so the body's speed dips on the beats (timewarp.BeatClock).
        self._clock = BeatClock(self._beats, self.settings.beat_ease, self._period)
        # The pool's analysis is stored with the database (precompute.py): read, not recomputed.
        pool = stored_arrays(db)
        self._kinematic = np.asarray(pool["pool_motion_beats"], dtype=np.float64)
        self._fastest = np.asarray(pool["pool_fastest_step"], dtype=np.float64)
        self._limit = float(pool["pool_step_limits"][0])
        self._select_limit = _SELECT_HEADROOM * self._limit   # not the seams' (see _SELECT_HEADROOM)
        self._peak = np.asarray(pool["cand_peak_step"], dtype=np.float64)
        self._stored_misfit = stored_misfit(db, pool)   # (rhythm settings, misfit) or None
        self._use_motion_beats()
        self._use_speed_limits()
        rest = self.kinematics.positions(np.tile([1.0, 0.0, 0.0, 0.0], (len(db.parents), 1)), np.zeros(3))
        self.selector.set_swing(db.parents, rest, self._select_limit * db.fps)
        self._effort_arrays = {name: np.asarray(pool[name], dtype=np.float64) for name in
                               ("pool_fixed_effort", "joint_weights")}
        self._use_effort_measure()
        # Each candidate's last frame as an offset from its first.
        self._spans = self.selector._frames - 1
        self._clip_names = [c.get("name", str(i)) for i, c in enumerate(db.header.get("clips", []))]
        self._clip_memo: dict[int, str] = {}
        self._record_memo: dict[int, dict[str, Any]] = {}
        self._schedule = self._build_schedule()
        self._playing: _Playing | None = None
        self._pending: tuple[float, _Playing | _Scheduled] | None = None
        self._pending_d: float | None = None   # the d a pending switch inside a segment plays with
        self._loop, self._next = 0, 0
        self._last_t: float | None = None
        self._shown: tuple[np.ndarray, np.ndarray] | None = None
        self._displayed: tuple[float, np.ndarray, np.ndarray, np.ndarray] | None = None
        self.governed_frames = 0   # frames held back by the speed governor (_govern)
        self._d = self._d_target = 1.0
        self._user_level = self.settings.neutral_intensity
        self._aim = self.settings.neutral_intensity
        self._last_decision_t = 0.0
        self._react_at = math.inf   # song time of the next look at the visitor (_react)
        self._opening = False       # the opening was chosen before the visitor was heard

    # ================================================================ public API
    def push_samples(self, samples: np.ndarray) -> None:
        """Accelerometer samples ``(N, 4)``: t (song seconds), ax, ay, az in g."""
        self.user.push(samples)

    def set_sensor_present(self, present: bool) -> None:
        """False: the user intensity goes neutral (the remote is gone)."""
        self.user.present = bool(present)

    def recalibrate(self) -> None:
        """Learn the user afresh: the adaptive range and the gravity estimate start over."""
        self.user = UserIntensity(self.settings)
        self._user_level = self.settings.neutral_intensity

    def update_settings(self, **changes: Any) -> None:
        """Change settings live; validated like the config (raises ConfigError).

        Everything a fresh engine derives from the settings is derived again, so the engine is then
        as one started with them (tests/test_engine_behaviour.py compares the two frame by frame).
        """
        new = self.settings.updated(**changes)
        old = self.settings
        if self._pending is not None:
            self._advance_pending(finish=True)   # prepared with the settings it was chosen under
        # The schedule's gaps depend on blend_s and window_min_s too (see _build_schedule).
        reschedule = ((new.switch_at, new.margin_s, new.blend_s, new.window_min_s)
                      != (old.switch_at, old.margin_s, old.blend_s, old.window_min_s))
        self.settings = new
        self.selector.update_settings(new)
        self.user.update_settings(new)
        self._clock.ease = new.beat_ease   # shared by every prepared warp
        if new.max_warp != old.max_warp:
            self._use_speed_limits()   # the warp may play a piece faster: violent frames and d caps move
        if any(getattr(new, name) != getattr(old, name) for name in RHYTHM_SETTINGS):
            self._use_motion_beats()
        if new.plain_share != old.plain_share:
            self._use_effort_measure()
        if reschedule:
            self._schedule = self._build_schedule()
            if self._last_t is not None:
                self._seek_schedule(self._last_t)
        if new.react_change > 0.0 and not old.react_change > 0.0 and self._last_t is not None:
            self._react_at = min(self._react_at, self._look_after(self._last_t))   # looks resume

    def _use_effort_measure(self) -> None:
        """Measure motion intensity as ``plain_share`` blends it (see :func:`blended_effort`)."""
        arrays = self._effort_arrays
        if self.settings.plain_share > 0.0:
            if "pool_mean_speed" not in arrays:   # not stored: one pass over the pool, once
                arrays["pool_mean_speed"], arrays["pool_root_speed"] = plain_speeds(self.db)
            self.selector.set_effort(*blended_effort(self.db, arrays, self.settings.plain_share))
        else:   # eq. 1's W as the database stores it, per frame and per candidate
            self.selector.set_unscaled_effort(arrays["pool_fixed_effort"], arrays["joint_weights"])
        self._effort_sum = self.selector.effort_sum
        self._fixed_sum = self.selector.fixed_sum

    def restart(self, t: float = 0.0) -> None:
        """The song starts again (or jumps) at ``t``: pick up there, from the pose shown now."""
        self.user.restart()
        self._start(t)

    def _start(self, t: float) -> None:
        self._pending = None
        self._pending_d = None
        self._seek_schedule(t)
        self._last_decision_t = t
        self._user_level = self.user.meter(t)
        self._d_target = 1.0
        self._react_at = t + _OPENING_S
        self._opening = True
        self._begin(t)
        self._last_t = t

    def frame(self, t: float) -> PoseFrame:
        """The pose at song time ``t`` (seconds, non-decreasing between restarts)."""
        t = float(t)
        if self._playing is None:
            self._start(t)  # samples pushed before the first frame belong to this timeline
        elif t < self._last_t - _REWIND_S:
            self.restart(t)
        t = max(t, self._last_t)
        if self._pending is not None:
            self._advance_pending()
        if self.selector.behind:
            self.selector.catch_up(_CATCH_UP)   # the last decision's memory, off the next decision
        self._run_events(t)
        if t >= self._react_at:
            self._react(t)
        # d's ramp and the facing turn advance on the beat clock too: they pause on the beats.
        dtau = -self._clock(self._last_t) + self._clock(t)   # t last: the frame's poses reuse it
        self._ramp_d(dtau)
        shown = None if self._displayed is None else self._displayed[3]
        self.facing.drift(self._playing, t, dtau, shown)   # towards the viewer (facing.py)
        rotations, root = self._pose(self._playing, t)
        self._shown = (rotations, root)
        self._last_t = t
        if self.settings.foot_lock:
            # Only what is displayed gets its planted feet pinned (foot_contact.py): blends and
            # alignments go on from the engine's own pose, so the lock never feeds back into them.
            rotations, root = self.foot_lock.apply(t, rotations, root)
        rotations, root, positions = self._govern(t, rotations, root)
        playing = self._playing
        if playing.blend is not None and playing.blend.done(self._clock(t)):
            playing.blend = None
        return PoseFrame(
            t=t, rotations=rotations, root=root, positions=positions,
            user_intensity=self.user.meter(t), motion_intensity=min(max(playing.intensity, 0.0), 1.0),
            segment=playing.segment, candidate=playing.candidate,
            clip=self._clip_of(playing.candidate), d=self._d)

    def _govern(self, t: float, rotations: np.ndarray, root: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The displayed pose, held back so that no joint outruns the library's own p99.9 joint step.

        Selection, blends and d are all chosen to stay under the library's speed, but they price
        estimates (a blend's swing from rest lengths, d as a speed factor, a warp between anchors),
        and the library's own frames exceed its 99.9th percentile in 0.1 % of them. What is shown
        is the last word: when some joint would move further since the frame shown last than
        ``_GOVERNOR_SHARE`` of the library's p99.9 speed allows in that time, the frame shows the
        pose part of the way there (nlerp of every joint, the share found by :meth:`_held_back`),
        and the next frames catch up. Like the foot lock, it never feeds back into the engine's own pose.
        """
        positions = self.kinematics.positions(rotations, root)
        last = self._displayed
        self._displayed = None
        if last is not None and 0.0 < t - last[0] <= _GOVERN_GAP_S and math.isfinite(self._limit):
            _, last_rot, last_root, last_pos = last
            cap = _GOVERNOR_SHARE * self._limit * self._fps * (t - last[0])
            step = positions - last_pos
            far = float(np.einsum("jk,jk->j", step, step).max())
            if far > cap * cap:
                self.governed_frames += 1
                rotations, root, positions = self._held_back(last_rot, last_root, last_pos, rotations, root, cap,
                                                             math.sqrt(far))
        self._displayed = (t, rotations, root, positions)
        return rotations, root, positions

    def _held_back(self, last_rot, last_root, last_pos, rotations, root, cap, far):
        """The pose a share w of the way from the last shown to the wanted one whose largest joint
        step stays within ``cap`` (the wanted pose's is ``far``), with w as large as found.

        Over one frame the largest step grows nearly linearly with w, so w is aimed at the cap by
        secant steps (each checked by forward kinematics; the first almost always lands within
        ``_GOVERN_CLOSE`` of the cap), bisecting when a step would leave the bracket: one or two
        poses a held frame instead of six.
        """
        low, high, best = 0.0, 1.0, (last_rot, last_root, last_pos)
        w, moved_w, moved = 0.0, 0.0, 0.0   # the last pose tried under the cap, and its step
        guess = _GOVERN_AIM * cap / far
        for _ in range(_GOVERN_STEPS):
            if not low < guess < high:
                guess = 0.5 * (low + high)
            w = guess
            rot = _quat.nlerp(last_rot, rotations, w)
            at = last_root + w * (root - last_root)
            pos = self.kinematics.positions(rot, at)
            moved_now = pos - last_pos
            step = math.sqrt(float(np.einsum("jk,jk->j", moved_now, moved_now).max()))
            if step <= cap:
                low, best, moved_w, moved = w, (rot, at, pos), w, step
                if step >= _GOVERN_CLOSE * cap:
                    break
            else:
                high = w
            # The secant through the last two poses tried (or through no move at w = 0).
            guess = w + (_GOVERN_AIM * cap - step) * (w - moved_w) / max(step - moved, 1e-12) \
                if w != moved_w else w * _GOVERN_AIM * cap / max(step, 1e-12)
        return best

    def _use_speed_limits(self) -> None:
        """Violent frames and per-candidate d caps for the current ``max_warp``."""
        warp = self.settings.max_warp
        self.selector.set_violent_frames(violent_frames(self.db, self._fastest, self._select_limit, warp))
        self._d_cap = _speed_caps(self._peak, self._select_limit, warp)
        self.selector.set_speed_caps(self._d_cap)

    def _use_motion_beats(self) -> None:
        self._keyframes = warp_keyframes(self.db, self._kinematic, self.settings)
        stored = self._stored_misfit
        if stored is not None and stored[0] == {name: getattr(self.settings, name) for name in RHYTHM_SETTINGS}:
            self.selector.set_rhythm_misfit(stored[1])   # as the database was built for these settings
        else:
            self.selector.set_motion_beats(self._keyframes)

    # ================================================================ timeline
    def _build_schedule(self) -> np.ndarray:
        """Decision times of one pass of the song: ``(D, 3)`` rows of (time, kind, segment)."""
        s = self.settings
        rows = []
        beats, in_bar = self._beats, np.asarray(self.db.beat_in_bar)
        if s.switch_at == "bar":
            points = beats[in_bar == 1] if (in_bar == 1).any() else beats[::4]
        elif s.switch_at == "beat":
            points = beats
        else:
            points = np.zeros(0)
        gap = max(s.blend_s, s.window_min_s * 0.5, 0.25)
        if len(points) and len(beats):
            # The song's first bar gets a decision too, on its first beat once the sensor has been
            # heard for a moment: a visitor energetic from the first second is seen in that bar.
            first, later = beats[beats >= gap], points[points >= gap]
            if len(first) and (len(later) == 0 or first[0] < later[0]):
                points = np.concatenate([first[:1], points])
        for index, (m0, m1) in enumerate(self._segments):
            end_decision = max(m1 - s.margin_s, m0 + 1e-6)
            inside = points[(points > m0 + gap) & (points < end_decision - gap)]
            rows.extend((float(p), _INSIDE, index) for p in inside)
            rows.append((end_decision, _END, index))
        schedule = np.array(rows, dtype=np.float64)
        return schedule[np.argsort(schedule[:, 0], kind="stable")]

    def _seek_schedule(self, t: float) -> None:
        self._loop = max(int(math.floor(t / self._period)), 0) if self._period > 0 else 0
        local = t - self._loop * self._period
        self._next = int(np.searchsorted(self._schedule[:, 0], local, side="right"))
        self._wrap_schedule()

    def _wrap_schedule(self) -> None:
        if self._next >= len(self._schedule):
            self._loop += 1
            self._next = 0

    def _next_decision_time(self) -> float:
        return float(self._schedule[self._next, 0]) + self._loop * self._period

    def _run_events(self, t: float) -> None:
        while True:
            decision_t = self._next_decision_time()
            row = self._schedule[self._next]
            kind = int(row[1])
            due = decision_t - _INSIDE_LEAD_S if kind == _INSIDE else decision_t
            switch_t = self._pending[0] if self._pending is not None else math.inf
            if min(due, switch_t) > t:
                return
            if switch_t <= due:
                self._advance_pending(finish=True)
                when, incoming = self._pending
                self._pending = None
                self._switch(incoming, when)
                if self._pending_d is not None:
                    self._d_target, self._pending_d = self._pending_d, None
            else:
                offset = self._loop * self._period
                self._next += 1
                self._wrap_schedule()
                started = time.perf_counter()
                self._decide(due, kind, int(row[2]), offset, at=decision_t)
                self.last_decision_seconds = time.perf_counter() - started

    # ================================================================ decisions
    def _react(self, t: float) -> None:
        """On a beat or half-beat between decisions, answer a visitor who changed since the last one.

        Decisions come on bars; a visitor who livens up or calms down just after one would wait a
        bar to be seen, and the dance a blend more to follow. So on each beat and half-way between
        two, the visitor's last ``_REACT_WINDOW_S`` is looked at (without learning) and, when it
        is ``react_change`` or more from the level the last decision acted on, a decision is
        taken there. The half-beats are for the step down: the half-second look reads a visitor
        who stopped a half second or more late (the hand's last motion and gravity's re-reading
        are in it), where one who livened up shows in a quarter, so a look on the beat alone
        often came a beat after the look could tell.

        The decision reads eq. 2 over its own window (since the last decision, as every decision
        does), not the short look: the dance then follows the visitor's change window by window
        in proportion, which is what the intensity-change correlation measures (a decision acting
        on the last half second alone moved the dance by changes the windows did not show).

        Not within a blend of another decision, nor of the next one (which reads the visitor
        anyway: a window shorter than a blend shows the blend, not the dance), nor while a
        segment's switch is pending, nor with ``switch_at = "segment"`` (the paper's schedule).
        The first look, ``_OPENING_S`` after the start, is on no beat: the opening was chosen
        before the visitor was heard.
        """
        opening = self._opening
        s = self.settings
        # Off (react_change 0), only the opening is looked at again: no per-beat look after it.
        self._react_at = self._look_after(t) if opening or s.react_change > 0.0 else math.inf
        gap = max(s.blend_s, 0.25)
        if s.switch_at == "segment" or self._pending is not None or not self.user.sensing(t):
            return
        if not opening and t - self._last_decision_t < gap:
            return
        if self._next_decision_time() - t < gap:
            return
        if not opening and abs(self.user.level(t, _REACT_WINDOW_S, _REACT_WINDOW_S) - self._user_level) < s.react_change:
            return
        started = time.perf_counter()
        self._decide(t, _INSIDE, self._playing.segment, self._playing.offset, reaction=True)
        self.last_decision_seconds = time.perf_counter() - started

    def _look_after(self, t: float) -> float:
        """The first beat or half-beat after ``t`` (the song loops); infinity without beats."""
        looks = self._looks
        if len(looks) == 0 or self._period <= 0.0:
            return math.inf
        loop = max(math.floor(t / self._period), 0)
        index = int(np.searchsorted(looks, t - loop * self._period, side="right"))
        if index < len(looks):
            return loop * self._period + float(looks[index])
        return (loop + 1) * self._period + float(looks[0])

    def _decide(self, t: float, kind: int, segment: int, offset: float, reaction: bool = False,
                at: float | None = None) -> None:
        """Eq. 4 at ``t`` on the visitor's window since the last decision; a decision inside a
        segment chooses what plays from ``at`` (default ``t``) on, and a switch it makes waits
        there, prepared on the frames until then (:meth:`_advance_pending`)."""
        playing = self._playing
        level = self.user.window_intensity(t, t - self._last_decision_t)
        change = level - self._user_level
        # Eq. 4's I_m(N) is the intensity aimed at last time: when the allowed transitions could not
        # reach it, the user's earlier change is not forgotten at the next decision.
        target = self.selector.target(self._aim, change, level)
        self._aim = target
        # The motion chosen now is seen until the next decision: eq. 4 scores each candidate on
        # that window, as played (warped and displaced), which is what the viewer (and eval) sees.
        until = max(self._next_decision_time(), t + 1e-3)
        d6 = target_d(change, self.settings)
        if kind == _END:
            choice, incoming = self._choose_next(playing, segment, offset, target, t, until, d6)
            # It plays from the segment's end, margin_s on: prepared on the frames until then
            # (_advance_pending), not inside the decision.
            self._pending = (self._bounds[segment][1] + offset, incoming)
            # The outgoing segment plays the last margin with this d too: keep it under its cap.
            self._d_target = min(choice.d, float(self._d_cap[playing.candidate]))
        else:
            at = t if at is None or self._pending is not None else at
            choice = self._choose_inside(playing, at, until, target, d6)
            if choice.candidate == playing.candidate or at <= t:
                if choice.candidate != playing.candidate:
                    self._switch(self._prepare(choice.candidate, playing.segment, playing.offset), t)
                self._playing.intensity = choice.intensity
                self._d_target = choice.d
            else:
                self._pending = (at, _Scheduled(choice.candidate, playing.segment, playing.offset,
                                                choice.intensity))
                # Until it plays, the outgoing segment goes on with this d, under its own cap.
                self._d_target = min(choice.d, float(self._d_cap[playing.candidate]))
                self._pending_d = choice.d
        if choice.candidate != playing.candidate:
            self.selector.remember(choice.candidate)
        self._user_level = level
        self._last_decision_t = t
        self._opening = False
        self._log(t, kind, choice, level, change, target, reaction=reaction)

    def _played_effort(self, playing: _Playing, t0: float, t1: float) -> tuple[float, float]:
        """Summed W and its unscaled part (rad/s x frames) of the frames ``playing`` shows in [t0, t1]."""
        f0, f1 = playing.warp(t0), playing.warp(t1)
        i0, i1 = playing.start + int(f0), playing.start + int(f1)
        return (float(self._effort_sum[i1] - self._effort_sum[i0]),
                float(self._fixed_sum[i1] - self._fixed_sum[i0]))

    def _choose_next(self, playing: _Playing, segment: int, offset: float, target: float,
                     t: float, until: float, d6: float):
        next_segment, next_offset = segment + 1, offset
        if next_segment >= len(self._segments):
            next_segment, next_offset = 0, offset + self._period
        end = self._bounds[segment][1] + offset
        starts, spans, effort, fixed = self.selector._starts, self._spans, self._effort_sum, self._fixed_sum
        # Over the next window: the outgoing segment's last frames, then the incoming one's first.
        outgoing = self._played_effort(playing, t, min(end, until))
        m0, m1 = self._bounds[next_segment]
        share = max(until - end, 0.0) / max(m1 - m0, 1e-6)
        seconds = (until - t) * self.db.fps

        def effort_of(cands: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            first = starts[cands]
            last = first + (share * spans[cands]).astype(np.int64)
            return ((outgoing[0] + effort[last] - effort[first]) / seconds,
                    (outgoing[1] + fixed[last] - fixed[first]) / seconds)

        choice = self.selector.at_boundary(playing.candidate, next_segment, target,
                                           # eq. 6 keeps a segment's ends: the junction pose is its last frame
                                           lambda: np.asarray(self._rotations[playing.start + playing.frames - 1],
                                                              dtype=np.float64),
                                           lambda cands: starts[cands], Window(effort_of, d6, until - t, self._d))
        return choice, _Scheduled(choice.candidate, next_segment, next_offset, choice.intensity)

    def _choose_inside(self, playing: _Playing, t: float, until: float, target: float, d6: float) -> Choice:
        m0, m1 = (bound + playing.offset for bound in self._bounds[playing.segment])
        fraction = (t - m0) / max(m1 - m0, 1e-6)
        later = (min(until, m1) - m0) / max(m1 - m0, 1e-6)
        starts, spans, effort, fixed = self.selector._starts, self._spans, self._effort_sum, self._fixed_sum
        kept = self._played_effort(playing, t, min(until, m1))
        seconds = (min(until, m1) - t) * self.db.fps

        def frame_of(cands: np.ndarray, at: float = fraction) -> np.ndarray:
            return starts[cands] + (at * spans[cands]).astype(np.int64)

        def effort_of(cands: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            # Gathers from the two 1-d running sums: rows of an (n, 2) table cost numpy's
            # general index path several times as much.
            base, span = starts[cands], spans[cands]
            first, last = base + (fraction * span).astype(np.int64), base + (later * span).astype(np.int64)
            window, steady = effort[last] - effort[first], fixed[last] - fixed[first]
            carrying_on = cands == playing.candidate   # carrying on plays the warped frames
            window[carrying_on], steady[carrying_on] = kept
            window /= seconds
            steady /= seconds
            return window, steady

        shown = self._shown[0] if self._shown is not None else self._raw_pose(playing, t)[0]
        return self.selector.within_segment(playing.candidate, playing.segment, target, shown, frame_of,
                                            Window(effort_of, d6, min(until, m1) - t, self._d))

    def _log(self, t: float, kind: int, choice: Choice, level: float, change: float, target: float,
             reaction: bool = False) -> None:
        c = choice.candidate
        label = "start" if choice.how == "start" else (
            "segment" if kind == _END else "beat" if reaction else self.settings.switch_at)
        record = {
            "t": _round6(t), "kind": label,
            "how": choice.how, "music_segment": int(self._segment_of(c, kind)), "candidate": c,
            **self._candidate_record(c),
            "I_usr": _round6(level), "dI_usr": _round6(change),
            "I_motion": _round6(float(self.selector.intensity[c] if choice.intensity is None else choice.intensity)),
            "target": _round6(target),
            "d": _round6(self._d_target), "cost": _round6(choice.cost),
        }
        self.decisions.append(record)
        if self.on_decision is not None:
            self.on_decision(record)

    def _candidate_record(self, c: int) -> dict[str, Any]:
        """The decision record's fields that depend on the candidate alone (read once per candidate)."""
        fields = self._record_memo.get(c)
        if fields is None:
            if len(self._record_memo) > 4096:
                self._record_memo.clear()
            fields = self._record_memo[c] = {
                "clip": self._clip_name(c), "clip_index": int(self.db.cand_clip[c]),
                "start_frame": int(self.db.cand_start[c]), "frames": int(self.db.cand_frames[c]),
                "scale": round(float(self.db.cand_scale[c]), 6)}
        return fields

    def _segment_of(self, candidate: int, kind: int) -> int:
        if kind == _END and self._pending is not None:
            return self._pending[1].segment
        return self._playing.segment

    # ================================================================ segments
    def _begin(self, t: float) -> None:
        """Start (or restart) at ``t`` with the candidate nearest the current user level."""
        loop = max(int(math.floor(t / self._period)), 0) if self._period > 0 else 0
        segment = self._segment_at(t - loop * self._period)
        choice = self.selector.first(segment, self.user.meter(t))
        incoming = self._prepare(choice.candidate, segment, loop * self._period)
        self.selector.remember(choice.candidate)
        self._aim = float(self.selector.intensity[choice.candidate])
        if self._shown is None:
            rotations, root = self._raw_pose(incoming, t)
            incoming.align = self.facing.at_join(RootAlignment.centred(root), incoming.start, incoming.frames,
                                                 rotations, root)
            self._playing = incoming
        else:
            self._switch(incoming, t, shown=self._shown)
        self._log(t, _INSIDE, Choice(choice.candidate, choice.cost, "start"), self.user.meter(t), 0.0,
                  float(self.selector.intensity[choice.candidate]))

    def _prepare(self, candidate: int, segment: int, offset: float, warp: Warp | None = None) -> _Playing:
        """Warp, line and intensity of ``candidate`` played over ``segment`` (shifted by ``offset``)."""
        start, frames = int(self.db.cand_start[candidate]), int(self.db.cand_frames[candidate])
        if warp is None:
            warp = self._warp(candidate, segment, offset)
        return _Playing(candidate, segment, offset, start, frames, warp, self._line(start, frames),
                        float(self.selector.intensity[candidate]), _NO_ALIGNMENT)

    def _warp(self, candidate: int, segment: int, offset: float) -> Warp:
        """The time warp of ``candidate`` onto ``segment``'s beats (shifted by ``offset``)."""
        start, frames = int(self.db.cand_start[candidate]), int(self.db.cand_frames[candidate])
        m0, m1 = self._bounds[segment]
        lo, hi = np.searchsorted(self._keyframes, [start, start + frames])
        warp_t, warp_f = build_warp(m0, m1, frames, self._keyframes[lo:hi] - start, self._beats,
                                    self.settings, self._beat_period)
        return Warp(warp_t + offset, warp_f, self._clock)

    def _advance_pending(self, finish: bool = False) -> None:
        """Prepare the segment a segment's end decision scheduled: its warp on one frame, its line
        on the next (each about what the rest of a frame costs), or all of it when it is due."""
        when, incoming = self._pending
        if type(incoming) is _Playing:
            return
        if incoming.warp is None and not finish:
            incoming.warp = self._warp(incoming.candidate, incoming.segment, incoming.offset)
            return
        playing = self._prepare(incoming.candidate, incoming.segment, incoming.offset, incoming.warp)
        playing.intensity = incoming.intensity
        self._pending = (when, playing)

    def _line(self, start: int, frames: int) -> SegmentLine:
        """The segment line of the candidate at pool frames ``start .. start + frames - 1``.

        One pose's logarithm ``log(q_s^-1 q_e)`` (tens of microseconds) when a segment is prepared,
        rather than every candidate's at start (a (C, J, 3) table: 0.2 s and 17 MB for a 90 s
        song); each end pose read from the pool once."""
        ends = [start, start + max(frames, 1) - 1]
        first, last = self._rotations[ends].astype(np.float64)
        root_first, root_last = self._roots[ends].astype(np.float64)
        return SegmentLine.between(first, last, root_first, root_last)

    def _switch(self, incoming: _Playing, t: float, shown: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """Make ``incoming`` the playing segment at ``t``, to be joined on the pose now shown.

        ``shown`` defaults to the pose on screen (the outgoing segment's pose at ``t`` when the
        last frame is older than a frame); a restart passes the last pose displayed, since the
        clock jumped. The root alignment and the blend are fixed by the first frame that shows
        ``incoming`` (:meth:`_join`), from the very pose that frame computes: a switch poses
        nothing twice.
        """
        if shown is None and self._shown is not None and 0.0 <= t - self._last_t <= _HOLD_S:
            shown = self._shown  # what is on screen, a frame ago at most: no need to pose it again
        incoming.joining = shown if shown is not None else self._pose(self._playing, t)
        self._playing = incoming

    def _join(self, playing: _Playing, t: float, raw_rot: np.ndarray, raw_root: np.ndarray) -> None:
        """Align ``playing``'s root on the pose it replaces and start the blend from that pose at ``t``."""
        shown_rot, shown_root = playing.joining
        playing.joining = None
        playing.align = RootAlignment.matching(shown_rot[0], shown_root, raw_rot[0], raw_root)
        ahead = min(int(playing.warp(t)), playing.frames - 1)   # a switch inside a segment plays its rest
        playing.align = self.facing.at_join(playing.align, playing.start + ahead, playing.frames - ahead,
                                            shown_rot, shown_root)
        aligned_rot, aligned_root = playing.align.apply(raw_rot, raw_root)
        # The fade runs on the beat clock: it pauses on the beats, where the body's stop must show.
        playing.blend = Blend.between(self._clock(t), self.settings.blend_s, shown_rot, shown_root,
                                      aligned_rot, aligned_root, turn_speed=JOIN_TURN_SPEED)

    def _segment_at(self, local: float) -> int:
        index = int(np.searchsorted(self._segments[:, 0], local, side="right")) - 1
        return min(max(index, 0), len(self._segments) - 1)

    # ================================================================ poses
    def _raw_pose(self, playing: _Playing, t: float) -> tuple[np.ndarray, np.ndarray]:
        """The candidate's displaced pose at ``t``, before root alignment and blending."""
        f = playing.warp(t)
        i0 = min(int(f), max(playing.frames - 2, 0))
        a = f - i0
        base = playing.start + i0
        if playing.frames < 2:
            rotations = np.asarray(self._rotations[base], dtype=np.float64)
            root = np.asarray(self._roots[base], dtype=np.float64)
        else:
            rotations = _quat.nlerp_pair(self._rotations[base:base + 2], a)
            root = (1.0 - a) * self._roots[base].astype(np.float64) + a * self._roots[base + 1]
        if self._d == 1.0:
            return rotations, root
        return displace_pose(rotations, root, f / max(playing.frames - 1, 1), playing.line, self._d)

    def _pose(self, playing: _Playing, t: float) -> tuple[np.ndarray, np.ndarray]:
        rotations, root = self._raw_pose(playing, t)
        if playing.joining is not None:
            self._join(playing, t, rotations, root)
        rotations, root = playing.align.apply(rotations, root)
        if playing.blend is not None:
            rotations, root = playing.blend.apply(self._clock(t), rotations, root)
        return rotations, root

    def _ramp_d(self, dt: float) -> None:
        if self.settings.d_ramp_s <= 0.0:
            self._d = self._d_target
        elif dt > 0.0:
            self._d += (self._d_target - self._d) * (1.0 - math.exp(-dt / self.settings.d_ramp_s))
            if abs(self._d - self._d_target) < 1e-3:
                self._d = self._d_target  # arrived: d = 1 then skips the mapping altogether

    def _clip_of(self, candidate: int) -> str:
        """:meth:`_clip_name`, remembered per candidate (every frame names its clip)."""
        name = self._clip_memo.get(candidate)
        if name is None:
            if len(self._clip_memo) > 4096:
                self._clip_memo.clear()
            name = self._clip_memo[candidate] = self._clip_name(candidate)
        return name

    def _clip_name(self, candidate: int) -> str:
        index = int(self.db.cand_clip[candidate])
        return self._clip_names[index] if 0 <= index < len(self._clip_names) else str(index)


class ForwardKinematics:
    """World joint positions from local rotations, one matrix product per depth of the hierarchy.

    Joints are reordered by depth so that each level is one contiguous block; per level, the 4x4
    transforms of the block are multiplied by those of their parents in one call.

    Parameters
    ----------
    parents : np.ndarray [shape=(J,)]
    offsets : np.ndarray [shape=(J, 3)]
    """

    def __init__(self, parents: np.ndarray, offsets: np.ndarray):
        parents = np.asarray(parents, dtype=np.int64)
        depth = np.zeros(len(parents), dtype=np.int64)
        for j, p in enumerate(parents):
            depth[j] = 0 if p < 0 else depth[p] + 1
        self.order = np.argsort(depth, kind="stable")          # new position -> joint
        position = np.empty_like(self.order)
        position[self.order] = np.arange(len(parents))         # joint -> new position
        sorted_depth = depth[self.order]
        self.roots = int(np.sum(sorted_depth == 0))
        self.blocks = []
        for k in range(1, int(depth.max()) + 1 if len(depth) else 1):
            lo, hi = np.searchsorted(sorted_depth, [k, k + 1])
            self.blocks.append((int(lo), int(hi), position[parents[self.order[lo:hi]]]))
        self._has_children = np.zeros(len(parents), dtype=bool)   # depth order
        for _, _, parent in self.blocks:
            self._has_children[parent] = True
        self._local = np.zeros((len(parents), 4, 4))
        self._local[:, 3, 3] = 1.0
        self._local[:, :3, 3] = np.asarray(offsets, dtype=np.float64)[self.order]
        self._single_pose_plan(parents, depth, np.asarray(offsets, dtype=np.float64))

    def _single_pose_plan(self, parents: np.ndarray, depth: np.ndarray, offsets: np.ndarray) -> None:
        """What :meth:`positions` walks: the joints with children by depth, the leaves apart.

        A leaf needs no world transform, only its position, so the leaves are placed after the
        walk in one product; a level whose parents are consecutive reads them as a slice.
        """
        has_children = np.zeros(len(parents), dtype=bool)
        has_children[parents[parents >= 0]] = True
        inner = [int(j) for j in np.argsort(depth, kind="stable") if has_children[j] or parents[j] < 0]
        slot = {j: k for k, j in enumerate(inner)}
        self._inner = np.array(inner, dtype=np.int64)
        self._leaves = np.array([j for j in range(len(parents)) if not has_children[j] and parents[j] >= 0],
                                dtype=np.int64)
        inner_depth = depth[self._inner]
        self._inner_roots = int(np.sum(inner_depth == 0))
        self._levels = []
        for k in range(1, int(inner_depth.max()) + 1 if len(inner_depth) else 1):
            lo, hi = (int(v) for v in np.searchsorted(inner_depth, [k, k + 1]))
            if hi <= lo:
                continue
            above = np.array([slot[int(parents[j])] for j in inner[lo:hi]], dtype=np.int64)
            if np.all(above == above[0]) or np.all(np.diff(above) == 1):
                self._levels.append((lo, hi, slice(int(above[0]), int(above[-1]) + 1)))
            else:
                self._levels.append((lo, hi, above))
        self._inner_local = np.zeros((len(inner), 4, 4))
        self._inner_local[:, 3, 3] = 1.0
        self._inner_local[:, :3, 3] = offsets[self._inner]
        self._inner_world = np.empty((len(inner), 4, 4))
        self._leaf_parent = np.array([slot[int(parents[j])] for j in self._leaves], dtype=np.int64)
        self._leaf_offset = np.ones((len(self._leaves), 4, 1))
        self._leaf_offset[:, :3, 0] = offsets[self._leaves]

    def positions_batch(self, rotations: np.ndarray, root: np.ndarray) -> np.ndarray:
        """World positions ``(F, J, 3)`` of many frames ``(F, J, 4)``, roots ``(F, 3)``.

        Rotations and translations are carried apart (3x3 products and one matrix-vector product
        per level, not 4x4 products), and a joint with no children gets no world rotation at all:
        half the work of the 4x4 form on the 100-joint skeleton, whose fingers are mostly leaves.
        This runs over every pool frame when a database is written."""
        frames, joints = rotations.shape[:2]
        local = quat.to_matrix(rotations[:, self.order])       # (F, J, 3, 3), depth order
        offsets = self._local[:, :3, 3]                         # (J, 3), depth order
        world = np.empty_like(local)
        world[:, : self.roots] = local[:, : self.roots]
        position = np.empty((frames, joints, 3))
        position[:, : self.roots] = root[:, None, :]
        for lo, hi, parent in self.blocks:
            above = world[:, parent]
            position[:, lo:hi] = position[:, parent] + np.einsum("fjab,jb->fja", above, offsets[lo:hi])
            inner = np.flatnonzero(self._has_children[lo:hi])
            if len(inner) == hi - lo:
                world[:, lo:hi] = above @ local[:, lo:hi]
            elif len(inner):
                world[:, lo + inner] = above[:, inner] @ local[:, lo + inner]
        out = np.empty((frames, joints, 3))
        out[:, self.order] = position
        return out

    def positions(self, rotations: np.ndarray, root: np.ndarray) -> np.ndarray:
        """World positions ``(J, 3)`` of local rotations ``(J, 4)`` with the root at ``root (3,)``.

        Per displayed frame (and again for a frame the governor holds back): two numpy calls per
        level of the joints that have children, and one product for all the leaves (41 of the
        100-joint skeleton's joints), into buffers kept from frame to frame.
        """
        local, world = self._inner_local, self._inner_world
        _quat.to_matrix_into(rotations.take(self._inner, axis=0), local)
        roots = self._inner_roots
        world[:roots] = local[:roots]
        world[:roots, :3, 3] = root
        for lo, hi, above in self._levels:
            np.matmul(world[above] if type(above) is slice else world.take(above, axis=0), local[lo:hi],
                      out=world[lo:hi])
        out = np.empty((len(rotations), 3))
        out[self._inner] = world[:, :3, 3]
        out[self._leaves] = (world.take(self._leaf_parent, axis=0) @ self._leaf_offset)[:, :3, 0]
        return out


def analyse_pool(db: SongDatabase, chunk: int = 4096, steps: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Motion beats, fastest joint step per frame and its 99.9th percentile.

    Returns ``(K,)`` pool positions (fractional frames), ``(P,)`` steps (the library's units per pool
    frame), the percentile and the same counting the seams between clips. Motion beats are the pool
    frames where the body is stillest: local minima of the mean joint speed. (The violent frames
    candidates are avoided for depend on ``max_warp``: :func:`violent_frames`, at engine start.)

    The database's keyframes are minima of the Weight Effort (joint *angular* speeds, eq. 1); what
    a viewer (and the Bailando beat measure) sees as the motion's beat is where the joints'
    *positions* stop, which can be a tenth of a second away. Computed once per database, in chunks
    so memory stays small: forward kinematics of every pool frame, the speed smoothed by a
    Gaussian of 1/12 s, minima kept at least 0.15 s apart. ``steps`` ``(P - 1, J)``, when given,
    are every joint's displacement from each pool frame to the next as that kinematics gives them
    (the builder has them from its per-clip cache, :mod:`.precompute`); they replace it.
    """
    fk = ForwardKinematics(db.parents, db.offsets)
    rotations, roots = db.pool_rotations, db.pool_root
    speed = np.empty(len(rotations))
    fastest = np.zeros(len(rotations))
    samples: list[np.ndarray] = []   # joint steps for the percentile, at most ~2M of them
    samples_all: list[np.ndarray] = []  # the same with the seams between clips (the selection's limit)
    stride = max(1, int(len(rotations) * len(db.parents) // 2_000_000) + 1)
    # Steps across the seam of two clips stored side by side are no motion: they would raise the
    # percentile (by 70 % on the salsa library) and let real pops pass under it.
    covered = _covered(db, len(rotations))
    previous = None
    for lo in range(0, len(rotations), chunk):
        hi = min(lo + chunk, len(rotations))
        if steps is not None:   # the steps into frames lo..hi-1 (from lo - 1 but for the first)
            step = steps[max(lo - 1, 0):hi - 1]
        else:
            positions = fk.positions_batch(np.asarray(rotations[lo:hi], dtype=np.float64),
                                           np.asarray(roots[lo:hi], dtype=np.float64))
            if previous is not None:
                positions = np.concatenate([previous, positions])
            step = np.linalg.norm(np.diff(positions, axis=0), axis=2)
            previous = positions[-1:]
        motion = covered[hi - len(step):hi]
        samples.append(step[motion][::stride].ravel().astype(np.float32))
        samples_all.append(step[::stride].ravel().astype(np.float32))
        speed[hi - len(step): hi] = step.mean(axis=1)
        fastest[hi - len(step): hi] = step.max(axis=1)
    speed[0] = speed[1] if len(speed) > 1 else 0.0
    sigma = db.fps / 12.0
    radius = max(int(3 * sigma), 1)
    kernel = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma) ** 2)
    smooth = np.convolve(np.pad(speed, radius, mode="edge"), kernel / kernel.sum(), mode="valid")
    minima = np.flatnonzero((smooth[1:-1] < smooth[:-2]) & (smooth[1:-1] <= smooth[2:])) + 1
    gap = max(int(0.15 * db.fps), 1)
    kept = [int(m) for m in minima[:1]]
    for m in minima[1:]:
        if m - kept[-1] >= gap:
            kept.append(int(m))
        elif smooth[m] < smooth[kept[-1]]:
            kept[-1] = int(m)
    beats = _stop_times(smooth, _clear_stops(smooth, np.array(kept, dtype=np.int64)))
    # The limit is the library's 99.9th percentile of per-frame joint displacement (any joint).
    limit = float(np.percentile(np.concatenate(samples), 99.9)) if samples else np.inf
    # The same counting the seams between clips, stored with the database (pool_step_limits[1]).
    # The engine no longer selects against it: it measures how many seams the pool has more than
    # how fast the library dances (see _SELECT_HEADROOM).
    select = float(np.percentile(np.concatenate(samples_all), 99.9)) if samples_all else np.inf
    return beats, fastest, float(limit), max(float(limit), select)


def violent_frames(db: SongDatabase, fastest: np.ndarray, limit: float, max_warp: float) -> np.ndarray:
    """Pool frames ``(P,)`` bool whose fastest joint step ``fastest (P,)``, played up to ``max_warp``
    faster by the warp, exceeds ``limit``."""
    return _covered(db, len(fastest)) & (fastest * (1.0 + max_warp) > limit)


def _covered(db: SongDatabase, frames: int) -> np.ndarray:
    """Pool frames ``(P,)`` bool whose step from the frame before lies inside a candidate (a clip's
    motion, not the seam of two clips stored side by side)."""
    starts = np.asarray(db.cand_start, dtype=np.int64)
    inside = np.zeros(frames + 1, dtype=np.int64)
    np.add.at(inside, starts + 1, 1)
    np.add.at(inside, starts + np.asarray(db.cand_frames, dtype=np.int64), -1)
    return np.cumsum(inside)[:-1] > 0


_STOP_DEPTH = 0.08   # a stop dips at least this share below the lower of its neighbouring peaks


def _clear_stops(smooth: np.ndarray, minima: np.ndarray, depth: float = _STOP_DEPTH) -> np.ndarray:
    """The minima ``(K,)`` where the body clearly stops: the speed dips at least ``depth`` of the
    lower of the two peaks around it.

    A shallow dip (a hand slowing while the body goes on) is no beat to a viewer, and once the
    motion is re-timed and smoothed again it may not be a minimum at all; anchoring the warp on
    it spends the rate bound on nothing and pulls the clear stops nearby off their beats.
    """
    if len(minima) < 3:
        return minima
    bounds = np.concatenate([[0], minima, [len(smooth) - 1]])
    peaks = np.maximum.reduceat(smooth, bounds[:-1])[: len(bounds) - 1]   # max from each bound to the next
    left, right = peaks[:-1], peaks[1:]
    lower = np.minimum(left, right)
    return minima[(lower - smooth[minima]) >= depth * np.maximum(lower, 1e-12)]


def _stop_times(smooth: np.ndarray, minima: np.ndarray) -> np.ndarray:
    """Sub-frame pool positions ``(K,)`` of the speed minima at integer ``minima``.

    At a library's 30 fps a frame is a third of the beat alignment's sigma, so the minimum is
    placed by a parabola through its two neighbours; and ``smooth[f]`` is the speed of the step
    from frame f - 1 to f, so the stop itself is half a frame earlier.
    """
    if len(minima) == 0:
        return np.zeros(0)
    inner = np.clip(minima, 1, len(smooth) - 2)
    before, at, after = smooth[inner - 1], smooth[inner], smooth[inner + 1]
    curve = before - 2.0 * at + after
    shift = np.where(curve > 1e-12, 0.5 * (before - after) / np.maximum(curve, 1e-12), 0.0)
    return np.maximum(minima + np.clip(shift, -0.5, 0.5) - 0.5, 0.0)


def unscaled_effort(db: SongDatabase, chunk: int = 4096, max_joint_speed: float = 25.0,
                    speeds: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The part of each pool frame's Weight Effort that displacement mapping leaves alone ``(P,)``,
    and eq. 1's joint weights alpha ``(J,)``.

    Eq. 6 scales every joint's deviation from its line except the root joint's (the body's
    orientation), so a displaced frame's W is about ``root + d * (W - root)`` with ``root`` the root
    joint's term ``alpha_0 |theta_dot_0|`` of eq. 1. The database stores W but not the builder's
    joint weights alpha; they are read back from it by least squares over the pool (W is linear in
    the joints' angular speeds, capped at the builder's 25 rad/s), with the normal equations
    summed chunk by chunk so memory stays small. Frames across the seam of two clips stored side
    by side are left out of the fit. ``speeds`` ``(P - 1, J)``, when given, are
    :func:`joint_speeds` of each pool frame to the next (the builder's per-clip cache).
    """
    rotations = db.pool_rotations
    effort = np.asarray(db.pool_weight_effort, dtype=np.float64)
    joints = rotations.shape[1] if rotations.ndim == 3 else 0
    if len(rotations) < 3 or joints == 0:
        return np.zeros(len(rotations)), np.full(joints, 1.0 / max(joints, 1))
    starts = np.asarray(db.cand_start, dtype=np.int64)
    seam = np.zeros(len(rotations), dtype=bool)
    seam[np.clip(starts, 0, len(rotations) - 1)] = True
    root_speed = np.empty(len(rotations))
    normal, rhs = np.zeros((joints, joints)), np.zeros(joints)
    for lo in range(0, len(rotations) - 1, chunk):
        hi = min(lo + chunk, len(rotations) - 1)
        speed = speeds[lo:hi] if speeds is not None else joint_speeds(
            rotations[lo:hi], rotations[lo + 1:hi + 1], db.fps, max_joint_speed)
        root_speed[lo + 1:hi + 1] = speed[:, 0]
        keep = ~seam[lo + 1:hi + 1]
        normal += speed[keep].T @ speed[keep]
        rhs += speed[keep].T @ effort[lo + 1:hi + 1][keep]
    root_speed[0] = root_speed[1]
    alpha = np.linalg.lstsq(normal + 1e-9 * np.eye(joints), rhs, rcond=None)[0]
    alpha = np.maximum(alpha, 0.0)
    return float(alpha[0]) * root_speed, alpha


def plain_speeds(db: SongDatabase, chunk: int = 4096,
                 speeds: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Each pool frame's plain mean joint angular speed, and its root joint's speed ``(P,)``, rad/s.

    Every joint counts alike (fingers too), each capped at the builder's 25 rad/s as in W. A
    frame's speed is that of the step into it, or out of it where the step into it crosses a seam
    between two ranges of the pool (no candidate holds both frames): that step is no motion
    anyone captured. ``speeds`` ``(P - 1, J)``, when given, are :func:`joint_speeds` of each pool
    frame to the next (the builder's per-clip cache).
    """
    rotations = db.pool_rotations
    frames = len(rotations)
    mean_step, root_step = np.zeros(max(frames - 1, 0)), np.zeros(max(frames - 1, 0))
    for lo in range(0, frames - 1, chunk):
        hi = min(lo + chunk, frames - 1)
        speed = speeds[lo:hi] if speeds is not None else joint_speeds(rotations[lo:hi], rotations[lo + 1:hi + 1], db.fps)
        mean_step[lo:hi], root_step[lo:hi] = speed.mean(axis=1), speed[:, 0]
    into = _covered(db, frames)   # the step into the frame lies inside a candidate
    frame = np.arange(frames)
    step = np.where(into, frame - 1, np.where(np.append(into[1:], False), frame, -1))
    known = step >= 0
    mean, root = np.zeros(frames), np.zeros(frames)
    mean[known], root[known] = mean_step[step[known]], root_step[step[known]]
    return mean, root


def blended_effort(db: SongDatabase, pool: dict[str, np.ndarray],
                   share: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The motion intensity the engine aims at, ``(1 - share) W + share U`` per pool frame ``(P,)``.

    W is eq. 1's Weight Effort, U the plain mean joint angular speed (:func:`plain_speeds`).
    Returns the blend, its part displacement mapping leaves alone (the root joint's term) ``(P,)``,
    and the blend's joint weights ``(J,)``, from ``pool``: the stored ``pool_fixed_effort`` and
    ``joint_weights`` and :func:`plain_speeds`' ``pool_mean_speed`` and ``pool_root_speed``.
    """
    joints = max(len(db.parents), 1)
    keep = 1.0 - share
    effort = keep * np.asarray(db.pool_weight_effort, dtype=np.float64) + share * pool["pool_mean_speed"]
    fixed = keep * pool["pool_fixed_effort"] + (share / joints) * pool["pool_root_speed"]
    return effort, fixed, keep * pool["joint_weights"] + share / joints


def joint_speeds(a: np.ndarray, b: np.ndarray, fps: float, max_joint_speed: float = 25.0) -> np.ndarray:
    """Every joint's rotational speed ``(F, J)`` from local rotations ``a`` to ``b`` ``(F, J, 4)``
    one frame apart, rad/s, capped at ``max_joint_speed`` (eq. 1's, as the builder caps it)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.array(b, dtype=np.float64)
    # The angle of a^-1 b for unit quaternions, 4 atan2(|a - b|, |a + b|) on the shorter arc:
    # exact, and without the quaternion products.
    b *= np.where(np.einsum("fjk,fjk->fj", a, b) < 0.0, -1.0, 1.0)[..., None]
    angle = 4.0 * np.arctan2(np.linalg.norm(a - b, axis=2), np.linalg.norm(a + b, axis=2))
    return np.minimum(angle * fps, max_joint_speed)


def candidate_peaks(db: SongDatabase, fastest: np.ndarray) -> np.ndarray:
    """Fastest joint step ``(C,)`` inside each candidate, from the pool's per-frame ``fastest (P,)``."""
    values = np.append(np.asarray(fastest, dtype=np.float64), 0.0)
    starts = np.minimum(np.asarray(db.cand_start, dtype=np.int64) + 1, len(fastest))
    stops = np.maximum(starts + np.asarray(db.cand_frames, dtype=np.int64) - 1, starts + 1)
    stops = np.maximum(np.minimum(stops, len(fastest)), starts + 1)   # an empty range: the value at its start
    # The maximum over [start, stop) as that of two overlapping power-of-two spans, from a table of
    # maxima over 1, 2, 4... frames (a maximum is exact, so the same values as a pass over each
    # candidate's frames, which took 0.1-0.2 s for the 17k candidates of a 91 s song).
    level = np.floor(np.log2(stops - starts)).astype(np.int64) if len(starts) else np.zeros(0, np.int64)
    out = np.empty(len(starts))
    table = values
    for k in range(int(level.max()) + 1 if len(level) else 0):
        if k:
            span = 1 << (k - 1)
            table = np.maximum(table[:-span], table[span:])   # table[i] = max of values[i:i + 2^k]
        here = np.flatnonzero(level == k)
        out[here] = np.maximum(table[starts[here]], table[stops[here] - (1 << k)])
    return out


def _speed_caps(peak: np.ndarray, limit: float, max_warp: float) -> np.ndarray:
    """Largest d per candidate ``(C,)`` that keeps its fastest joint step ``peak (C,)`` under
    ``limit`` (at least 1)."""
    peak = peak * (1.0 + max_warp)   # the warp may play a piece faster
    return np.maximum(1.0, limit / np.maximum(peak, 1e-12))


def warp_keyframes(db: SongDatabase, kinematic: np.ndarray, settings: EngineSettings) -> np.ndarray:
    """The pool positions ``(K,)`` the time warp anchors on beats: the motion beats of
    :func:`analyse_pool` (``warp_keys = "kinematic"``) or the database's Weight Effort keyframes."""
    if settings.warp_keys == "kinematic":
        return kinematic
    return np.sort(np.asarray(db.pool_keyframes, dtype=np.float64))


def stored_misfit(db: SongDatabase, pool: dict[str, np.ndarray]) -> tuple[dict, np.ndarray] | None:
    """The rhythm settings the database's ``cand_rhythm_misfit`` was computed for, and the misfit."""
    used = db.header.get("engine_arrays", {}).get("rhythm_settings") if isinstance(
        db.header.get("engine_arrays"), dict) else None
    if not isinstance(used, dict) or "cand_rhythm_misfit" not in pool:
        return None
    return used, np.asarray(pool["cand_rhythm_misfit"], dtype=np.float64)


def _look_times(beats: np.ndarray, beat_period: float) -> np.ndarray:
    """``(L,)`` sorted times of the looks at the visitor: every beat and the point half-way to the
    next one (not across a gap of more than two beat periods, where the song has no pulse)."""
    if len(beats) < 2:
        return np.asarray(beats, dtype=np.float64)
    gaps = np.diff(beats)
    halves = (beats[:-1] + 0.5 * gaps)[gaps <= 2.0 * beat_period]
    return np.sort(np.concatenate([beats, halves]))


def _round6(value: float) -> float:
    """``round(value, 6)`` within its last digit, for the decision log: Python rounds a float to
    digits through its decimal string, and the log's seven roundings were 3 % of a decision's
    instructions."""
    return round(value * 1e6) / 1e6 if math.isfinite(value) else value


def _check_database(db: SongDatabase) -> None:
    problems = []
    if db.num_segments == 0:
        problems.append("it has no music segments")
    if db.num_candidates == 0:
        problems.append("it has no candidate motion segments")
    if len(db.pool_rotations) == 0:
        problems.append("its frame pool is empty")
    if problems:
        raise DatabaseError(f"{db.path}: cannot dance with this database: {'; '.join(problems)} "
                            "(rebuild it with dancebox-build db and a larger motion library)")
