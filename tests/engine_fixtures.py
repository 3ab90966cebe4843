"""Small song databases for the engine's tests, written with the real writer.

``build_test_database`` is a miniature builder (no audio analysis): the caller gives motions, beat
times and music segments; candidates are windows of the clips at a fixed stride, transitions are the
nearest junctions by posture and velocity. ``synthetic_database`` makes one from known sinusoidal
motion, ``real_database`` from the shared mocap at a steady tempo.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from appliance.database import write_database
from appliance.motion import Motion, load_bvh, to_y_up
from appliance.motion import quaternions as quat


def weight_effort(motion: Motion) -> np.ndarray:
    """Eq. 1 with equal weights: summed joint angular speed per frame ``(F,)``."""
    return motion.angular_speed().sum(axis=1)


def local_minima(values: np.ndarray, min_gap: int = 6) -> np.ndarray:
    smooth = np.convolve(values, np.ones(5) / 5, mode="same")
    inner = np.flatnonzero((smooth[1:-1] < smooth[:-2]) & (smooth[1:-1] <= smooth[2:])) + 1
    kept: list[int] = []
    for i in inner:
        if not kept or i - kept[-1] >= min_gap:
            kept.append(int(i))
    return np.array(kept, dtype=np.int64)


def build_test_database(path: str | Path, motions: list[Motion], beats: np.ndarray, segments: np.ndarray,
                        *, beat_in_bar: np.ndarray | None = None, stride: int = 15, keep_transitions: int = 12,
                        with_transitions: bool = True, song: str = "test-song") -> Path:
    """Write a ``.dbx`` for ``segments (S, 2)`` with candidates cut from ``motions`` (same skeleton)."""
    first = motions[0]
    fps = first.fps
    rotations = np.concatenate([m.rotations for m in motions]).astype(np.float32)
    roots = np.concatenate([m.root_translation for m in motions]).astype(np.float32)
    effort = np.concatenate([weight_effort(m) for m in motions]).astype(np.float32)
    clip_start = np.cumsum([0] + [m.num_frames for m in motions])
    keyframes = np.concatenate([local_minima(weight_effort(m)) + clip_start[i] for i, m in enumerate(motions)])
    cand = {k: [] for k in ("clip", "start", "frames", "scale", "score", "intensity")}
    offsets = [0]
    for m0, m1 in segments:
        frames = int(round((m1 - m0) * fps)) + 1
        for ci, motion in enumerate(motions):
            for start in range(0, motion.num_frames - frames, stride):
                g = clip_start[ci] + start
                cand["clip"].append(ci)
                cand["start"].append(g)
                cand["frames"].append(frames)
                cand["scale"].append(1.0)
                cand["score"].append(0.5)
                cand["intensity"].append(float(effort[g:g + frames].mean()))
        offsets.append(len(cand["clip"]))
    starts = np.array(cand["start"])
    lengths = np.array(cand["frames"])
    trans_offsets, targets, costs, flags = [0], [], [], []
    for s in range(len(segments)):
        here = np.arange(offsets[s], offsets[s + 1])
        nxt = np.arange(offsets[s + 1], offsets[s + 2]) if s + 1 < len(segments) else np.arange(0)
        for c in here:
            if with_transitions and len(nxt):
                end = starts[c] + lengths[c] - 1
                posture = 1.0 - np.abs(np.einsum("jk,njk->n", rotations[end], rotations[starts[nxt]])) / len(first.parents)
                velocity_a = rotations[end] - rotations[end - 1]
                velocity_b = rotations[starts[nxt] + 1] - rotations[starts[nxt]]
                cost = posture + np.abs(velocity_b - velocity_a).sum(axis=(1, 2)) / len(first.parents)
                best = np.argsort(cost, kind="stable")[:keep_transitions]
                targets.extend(nxt[best].tolist())
                costs.extend(cost[best].tolist())
                flags.extend([0] * len(best))
            trans_offsets.append(len(targets))
    if beat_in_bar is None:
        beat_in_bar = (np.arange(len(beats)) % 4) + 1
    header = {
        "song": {"name": song, "sha256": "0" * 64, "duration": float(segments[-1, 1]),
                 "tempo": float(60.0 / np.median(np.diff(beats))), "meter": 4},
        "skeleton": {"family": "test", "joint_names": list(first.joint_names),
                     "rotation_orders": list(first.rotation_orders), "figure_height": 1.0},
        "fps": fps,
        "clips": [{"name": m.name or f"clip{i}", "sha256": "0" * 64, "fps": fps} for i, m in enumerate(motions)],
        "builder": {"test": True},
    }
    arrays = {
        "parents": first.parents, "offsets": first.offsets,
        "end_site_parents": first.end_site_parents, "end_site_offsets": first.end_site_offsets.reshape(-1, 3),
        "pool_rotations": rotations, "pool_root": roots, "pool_weight_effort": effort,
        "pool_keyframes": keyframes, "beats": np.asarray(beats, dtype=np.float64),
        "beat_in_bar": np.asarray(beat_in_bar), "segments": np.asarray(segments, dtype=np.float64),
        "segment_energy": np.full(len(segments), 0.5), "segment_cand_offsets": np.array(offsets),
        "cand_clip": np.array(cand["clip"]), "cand_start": starts, "cand_frames": lengths,
        "cand_scale": np.array(cand["scale"]), "cand_score": np.array(cand["score"]),
        "cand_intensity": np.array(cand["intensity"]),
        "trans_offsets": np.array(trans_offsets), "trans_target": np.array(targets, dtype=np.int64),
        "trans_cost": np.array(costs), "trans_fallback": np.array(flags, dtype=np.uint8),
    }
    write_database(path, header, arrays)
    return Path(path)


def chain_motion(frames: int, amplitude: float, period_s: float, *, joints: int = 5, fps: float = 60.0,
                 name: str = "synthetic", travel: float = 0.0) -> Motion:
    """A chain of joints swinging about X with ``amplitude`` radians, plus a root walking along X."""
    t = np.arange(frames) / fps
    angle = amplitude * np.sin(2 * np.pi * t / period_s)[:, None] * np.linspace(1.0, 0.5, joints)[None, :]
    axis = np.array([1.0, 0.0, 0.0])
    rotations = quat.from_axis_angle(np.broadcast_to(axis, angle.shape + (3,)), angle)
    root = np.stack([travel * t, np.full(frames, 1.0), np.zeros(frames)], axis=1)
    offsets = np.zeros((joints, 3))
    offsets[1:, 1] = 0.2
    return Motion(joint_names=[f"j{i}" for i in range(joints)], parents=np.arange(joints) - 1,
                  offsets=offsets, rotations=rotations, root_translation=root, frame_time=1.0 / fps,
                  end_site_parents=np.array([joints - 1]), end_site_offsets=np.array([[0.0, 0.1, 0.0]]),
                  name=name)


def synthetic_database(path: str | Path, *, segments: int = 4, segment_s: float = 2.0, beat_s: float = 0.5,
                       with_transitions: bool = True, amplitudes=(0.2, 0.5, 0.9, 1.3)) -> Path:
    """Clips of growing amplitude (so growing intensity), steady beats, equal segments."""
    motions = [chain_motion(360, a, 2 * beat_s * (1.0 + 0.13 * i), name=f"amp{a}", travel=0.3 * i)
               for i, a in enumerate(amplitudes)]
    bounds = np.arange(segments + 1) * segment_s
    beats = np.arange(beat_s / 2, bounds[-1], beat_s)
    return build_test_database(path, motions, beats, np.stack([bounds[:-1], bounds[1:]], axis=1),
                               stride=20, with_transitions=with_transitions, song="synthetic")


BODY = [("hips", -1, (0, 0, 0)), ("left_thigh", 0, (0.1, 0, 0)), ("left_shin", 1, (0, -0.45, 0)),
         ("left_foot", 2, (0, -0.45, 0)), ("right_thigh", 0, (-0.1, 0, 0)), ("right_shin", 4, (0, -0.45, 0)),
         ("right_foot", 5, (0, -0.45, 0)), ("spine", 0, (0, 0.3, 0)), ("left_arm", 7, (0.18, 0.2, 0)),
         ("left_forearm", 8, (0.28, 0, 0)), ("right_arm", 7, (-0.18, 0.2, 0)), ("right_forearm", 10, (-0.28, 0, 0))]


def drifting_clip(start_deg: float, drift_deg_s: float, seconds: float = 6.0, fps: float = 60.0) -> Motion:
    """A figure with thighs, shins and arms (so it has a facing) stepping on the spot (one foot lifted, then the other) whose heading drifts at a steady rate."""
    t = np.arange(int(seconds * fps)) / fps
    joints = len(BODY)
    yaw = np.radians(start_deg + drift_deg_s * t)
    rotations = np.tile(np.array([1.0, 0, 0, 0]), (len(t), joints, 1))
    rotations[:, 0] = quat.from_axis_angle(np.broadcast_to([0.0, 1.0, 0.0], (len(t), 3)), yaw)
    x_axis = np.broadcast_to([1.0, 0.0, 0.0], (len(t), 3))
    for thigh, phase in ((1, 0.0), (4, np.pi)):   # one knee up, then the other, once a second
        lift = np.maximum(np.sin(2 * np.pi * t + phase), 0.0)
        rotations[:, thigh] = quat.from_axis_angle(x_axis, -0.6 * lift)
        rotations[:, thigh + 1] = quat.from_axis_angle(x_axis, 1.1 * lift)
    root = np.stack([np.zeros_like(t), np.full_like(t, 0.95), np.zeros_like(t)], axis=1)
    return Motion(joint_names=[n for n, _, _ in BODY], parents=np.array([p for _, p, _ in BODY]),
                  offsets=np.array([o for _, _, o in BODY], dtype=float), rotations=rotations,
                  root_translation=root, frame_time=1.0 / fps, end_site_parents=np.array([3, 6, 9, 11]),
                  end_site_offsets=np.array([[0, -0.05, 0.1], [0, -0.05, 0.1], [0.2, 0, 0], [-0.2, 0, 0]]),
                  name=f"drift{drift_deg_s:+g}")


def drifting_database(path: str | Path, *, segments: int = 6, segment_s: float = 2.0) -> Path:
    """Clips of `drifting_clip` whose headings drift at 15-30 degrees a second: the dancer turns, and
    the display camera turns after it."""
    motions = [drifting_clip(start, rate) for start, rate in ((0, 25), (60, 20), (120, 30), (-90, 15))]
    bounds = np.arange(segments + 1) * segment_s
    beats = np.arange(0.25, bounds[-1], 0.5)
    return build_test_database(path, motions, beats, np.stack([bounds[:-1], bounds[1:]], axis=1),
                               stride=20, song="drifting")


def real_database(path: str | Path, bvh_files: list[Path], *, seconds: float = 24.0, tempo: float = 120.0,
                  segment_bars: int = 4, max_frames: int = 1800, stride: int = 12) -> Path:
    """A database from real BVH clips at a steady tempo (segments of ``segment_bars`` 4/4 bars)."""
    motions = []
    for f in bvh_files:
        m = to_y_up(load_bvh(f))
        m = m.slice(0, min(m.num_frames, max_frames))
        m.name = Path(f).name
        motions.append(m)
    beat = 60.0 / tempo
    beats = np.arange(0.0, seconds, beat) + 0.1
    bar = 4 * beat
    bounds = np.arange(0.0, seconds + 1e-9, bar * segment_bars)
    return build_test_database(path, motions, beats, np.stack([bounds[:-1], bounds[1:]], axis=1),
                               stride=stride, song=f"steady-{tempo:g}bpm")
