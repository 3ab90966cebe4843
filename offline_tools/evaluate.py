"""``dancebox-build eval``: score a rendered dance against its song database.

    dancebox-build eval --db SONG.dbx --dance dance.bvh [--sensor replay://take.jsonl]
                        [--log decisions.jsonl] [--baseline random] [--json]

Measures, each next to the same measure on the library itself so that numbers mean something:

* **Beat alignment score** (Bailando, Li et al. 2022, eq. 9; the code of lisiyao21/Bailando)::

      BAS = 1/|B_m| * sum_{t_m in B_m} exp(-min_{t_d in B_d} (t_d - t_m)^2 / (2 sigma^2))

  ``B_m`` the music beats (from the database) inside the dance, ``B_d`` the kinematic beats: local
  minima of the mean (over joints) per-frame joint speed, smoothed by a Gaussian of 5 frames at
  60 fps (scaled to the dance's frame rate). Bailando sets sigma = 3 frames at 60 fps; here sigma is
  in seconds, 0.05 s by default (the same), and stated in the output.
* The same score for the baseline **random real dance**: the library's own clips (their frames
  in the database) laid on the song at uniformly random offsets, 20 draws per clip, the clip whole
  or a song-long excerpt of it, at their own rate; so the alignment the engine adds is visible.
* **Largest joint jump**: the largest per-frame displacement of any joint, against the library's
  own 99.9th percentile of per-frame joint displacement (at the dance's frame rate).
* **Foot skating**: mean horizontal foot speed while the foot is on the floor (low and slow),
  against the library's own.
* With ``--sensor``: the **Pearson correlation** between the change of the user's intensity (the
  engine's own measure, eq. 2 with its adaptive range) and the change of the dance's intensity
  (eq. 1's Weight Effort with the builder's joint weights), per decision window. The decision windows are those of ``--log``
  when given, else the song's bars; the motion change is taken one window after the user change
  (the engine decides at a window's end and the motion follows in the next), lag 0 is shown too.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from appliance.errors import AnalysisError

SIGMA_S = 0.05
SMOOTH_FRAMES_AT_60 = 5.0
BASELINE_TRIALS = 20


def register(subparsers: Any) -> None:
    p = subparsers.add_parser("eval", help="score a rendered dance: beat alignment, joint jumps, foot skating, response")
    p.add_argument("--db", required=True, help="the song database the dance was rendered from")
    p.add_argument("--dance", required=True, help="the rendered BVH")
    p.add_argument("--sensor", help="the take the render was driven by (replay://take.jsonl)")
    p.add_argument("--sensor-offset", type=float, default=0.0, help="as given to dancebox render")
    p.add_argument("--log", help="the render's decision log (decision windows for the correlation)")
    p.add_argument("--start", type=float, default=0.0, help="song second of the dance's first frame")
    p.add_argument("--baseline", choices=("random", "none"), default="random")
    p.add_argument("--sigma", type=float, default=SIGMA_S, help="beat alignment sigma, seconds (default 0.05)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(handler=_command)


def _command(args: argparse.Namespace) -> int:
    from appliance.database import SongDatabase
    from appliance.motion import load_bvh

    db = SongDatabase.load(args.db)
    dance = load_bvh(args.dance)
    if len(dance.parents) != len(db.parents):
        raise AnalysisError(f"{args.dance}: {len(dance.parents)} joints, but {args.db} has "
                            f"{len(db.parents)}: was it rendered from another database?")
    log = read_log(args.log) if args.log else None
    check_identity(db, args.db, args.dance, log)
    samples = None
    if args.sensor and args.sensor != "none":
        from appliance.engine.render import load_sensor

        samples = load_sensor(args.sensor, args.sensor_offset)
    report = evaluate(db, dance, start=args.start, sigma=args.sigma, baseline=args.baseline,
                      samples=samples, log=log, seed=args.seed)
    report["dance"], report["db"] = args.dance, args.db
    if args.json:
        print(json.dumps(report))
    else:
        print(format_report(report))
    return 0


# ============================================================================= the measures
def evaluate(db, dance, *, start: float = 0.0, sigma: float = SIGMA_S, baseline: str = "random",
             samples: np.ndarray | None = None, log: list[dict] | None = None, seed: int = 0) -> dict:
    """All measures of one dance (a :class:`Motion` on the database's skeleton) as a dict."""
    fps = dance.fps
    positions = dance.world_positions()
    times = start + np.arange(dance.num_frames) / fps
    beats = np.asarray(db.beats, dtype=np.float64)
    inside = beats[(beats >= times[0]) & (beats <= times[-1])]
    report: dict[str, Any] = {"ok": True, "frames": dance.num_frames, "fps": fps, "seconds": dance.duration,
                              "sigma_s": sigma, "music_beats": int(len(inside))}
    kinematic = kinematic_beats(positions, fps) + start
    report["kinematic_beats"] = int(len(kinematic))
    report["beat_alignment"] = beat_alignment(inside, kinematic, sigma)
    if baseline == "random":
        report["baseline_random"] = random_baseline(db, sigma, seed=seed, span=(float(times[0]), float(times[-1])))
        base = report["baseline_random"]["beat_alignment"]
        report["alignment_vs_baseline"] = report["beat_alignment"] / base if base > 0 else None
    library = library_motion_stats(db, fps)
    jumps = np.linalg.norm(np.diff(positions, axis=0), axis=2)
    report["joint_jump_max"] = float(jumps.max()) if jumps.size else 0.0
    report["joint_jump_p999"] = float(np.percentile(jumps, 99.9)) if jumps.size else 0.0
    report["library_joint_step_p999"] = library["step_p999"]
    report["library_joint_step_max"] = library["step_max"]
    report["frames_over_library_p999"] = int(np.sum(jumps.max(axis=1) > library["step_p999"])) if jumps.size else 0
    report["joint_jump_ratio"] = report["joint_jump_max"] / library["step_p999"] if library["step_p999"] else None
    feet = foot_joints(dance)
    if feet:
        skate = foot_skating(positions, fps, feet, library["height"])
        report["foot_skating"] = skate
        report["library_foot_skating"] = library["skating"]
        report["foot_skating_ratio"] = skate / library["skating"] if library["skating"] else None
    if samples is not None:
        report["response"] = intensity_response(db, dance, start, samples, log)
    return report


def kinematic_beats(positions: np.ndarray, fps: float) -> np.ndarray:
    """Kinematic beat times (seconds from the first frame) of world positions ``(F, J, 3)``.

    Bailando's definition: the mean over joints of the per-frame joint speed, Gaussian-smoothed
    (5 frames at 60 fps), local minima.
    """
    from scipy.ndimage import gaussian_filter1d
    from scipy.signal import argrelextrema

    if len(positions) < 3:
        return np.zeros(0)
    speed = np.linalg.norm(np.diff(positions, axis=0), axis=2).mean(axis=1)
    smooth = gaussian_filter1d(speed, SMOOTH_FRAMES_AT_60 * fps / 60.0)
    return argrelextrema(smooth, np.less)[0] / fps


def beat_alignment(music_beats: np.ndarray, motion_beats: np.ndarray, sigma: float) -> float:
    """Bailando's BAS of music beats and kinematic beats (seconds), sigma in seconds."""
    if len(music_beats) == 0:
        return 0.0
    if len(motion_beats) == 0:
        return 0.0
    nearest = np.min(np.abs(music_beats[:, None] - motion_beats[None, :]), axis=1)
    return float(np.mean(np.exp(-nearest ** 2 / (2.0 * sigma ** 2))))


def random_baseline(db, sigma: float, *, seed: int = 0, trials: int = BASELINE_TRIALS,
                    span: tuple[float, float] | None = None) -> dict:
    """BAS of **random real dance**: the library's own clips laid on the song at random offsets.

    Each clip of the database (its frames in the pool, at their own rate) is laid ``trials`` times on
    the song at a uniformly random offset: a clip shorter than the song whole, at an offset in
    ``[0, song - clip]``; a longer one as a song-long excerpt from a uniformly random frame of it.
    Each draw is scored against the music beats it covers; the baseline is the mean over all draws
    weighted by those beats (so every beat of every draw counts once). The song is ``span``
    (seconds; default the database's segments), the dance's own span in ``eval``.

    Kinematic beats are computed once per clip, and each draw only shifts them: the same measure
    as :func:`kinematic_beats`, up to the smoothing at an excerpt's two ends.
    """
    rng = np.random.default_rng(seed)
    skeleton = db.skeleton()
    beats = np.asarray(db.beats, dtype=np.float64)
    segments = np.asarray(db.segments, dtype=np.float64)
    t0, t1 = span if span is not None else (float(segments[0, 0]), float(segments[-1, 1]))
    song = max(t1 - t0, 0.0)
    beats = beats[(beats >= t0) & (beats <= t1)]
    total, weight, draws = 0.0, 0, 0
    for lo, hi in _contiguous_spans(db):
        if hi - lo < 8:
            continue
        clip_s = (hi - lo) / db.fps
        kin = kinematic_beats(_pool_motion(db, skeleton, lo, hi).world_positions(), db.fps)
        for _ in range(trials):
            if clip_s <= song:
                at = t0 + rng.uniform(0.0, song - clip_s)     # the whole clip, somewhere on the song
                window, shift = (at, at + clip_s), at
            else:
                skip = rng.uniform(0.0, clip_s - song)        # a song-long excerpt of the clip
                window, shift = (t0, t1), t0 - skip
            covered = beats[(beats >= window[0]) & (beats <= window[1])]
            if len(covered) == 0:
                continue
            motion = kin + shift
            motion = motion[(motion >= window[0] - 0.5) & (motion <= window[1] + 0.5)]
            total += beat_alignment(covered, motion, sigma) * len(covered)
            weight += len(covered)
            draws += 1
    if weight == 0:
        return {"beat_alignment": 0.0, "excerpts": 0}
    return {"beat_alignment": total / weight, "excerpts": draws,
            "how": f"random real dance: each library clip laid on the song {trials} times at a uniformly "
                   "random offset (whole, or a song-long excerpt), own rate"}


def _pool_motion(db, skeleton, lo: int, hi: int):
    from dataclasses import replace

    return replace(skeleton, rotations=np.asarray(db.pool_rotations[lo:hi], dtype=np.float64),
                   root_translation=np.asarray(db.pool_root[lo:hi], dtype=np.float64))


def library_motion_stats(db, fps: float, max_frames: int = 60000) -> dict:
    """Per-frame joint steps (at ``fps``) and foot skating of the database's own frames."""
    skeleton = db.skeleton()
    spans = _contiguous_spans(db)
    steps, skating, weights = [], [], []
    height = _height(db)
    feet = foot_joints(skeleton)
    used = 0
    for lo, hi in spans:
        if used >= max_frames:
            break
        hi = min(hi, lo + max_frames - used)
        if hi - lo < 3:
            continue
        used += hi - lo
        positions = _pool_motion(db, skeleton, lo, hi).world_positions()
        steps.append(np.linalg.norm(np.diff(positions, axis=0), axis=2).ravel() * db.fps / fps)
        if feet:
            skating.append(foot_skating(positions, db.fps, feet, height))
            weights.append(hi - lo)
    all_steps = np.concatenate(steps) if steps else np.zeros(1)
    return {"step_p999": float(np.percentile(all_steps, 99.9)), "step_max": float(all_steps.max()),
            "skating": float(np.average(skating, weights=weights)) if skating else 0.0, "height": height}


def _contiguous_spans(db, by_clip: bool = True) -> list[tuple[int, int]]:
    """Runs of pool frames that follow each other in a clip (union of each clip's candidate ranges).

    Two clips stored side by side touch in the pool; they are separate runs (the seam is no motion)
    unless ``by_clip`` is false.
    """
    starts = np.asarray(db.cand_start, dtype=np.int64)
    stops = starts + np.asarray(db.cand_frames, dtype=np.int64)
    clips = np.asarray(db.cand_clip, dtype=np.int64)
    order = np.lexsort((starts, clips))
    spans: list[list[int]] = []
    last_clip = None
    for lo, hi, clip in zip(starts[order], stops[order], clips[order]):
        if spans and (clip == last_clip or not by_clip) and lo <= spans[-1][1]:
            spans[-1][1] = max(spans[-1][1], int(hi))
        else:
            spans.append([int(lo), int(hi)])
        last_clip = clip
    return [(lo, hi) for lo, hi in spans]


def _height(db) -> float:
    height = float(db.header.get("skeleton", {}).get("figure_height") or 0.0)
    if height > 0:
        return height
    from appliance.motion import figure_height

    return figure_height(db.skeleton())


def foot_joints(motion) -> list[int]:
    from appliance.motion import find_joint

    feet = []
    for role in ("left_toe", "right_toe", "left_foot", "right_foot"):
        try:
            j = find_joint(motion, role)
        except KeyError:
            continue
        side = role.split("_")[0]
        if not any(s == side for s, _ in feet):
            feet.append((side, j))
    return [j for _, j in feet]


def foot_skating(positions: np.ndarray, fps: float, feet: list[int], height: float) -> float:
    """Mean horizontal speed (figure heights per second) of feet while they touch the floor.

    A foot is on the floor when it is within 3 % of the figure's height of the lowest foot height
    of the take (its 2nd percentile) and moves slower than 0.5 heights per second vertically.
    """
    foot = positions[:, feet]
    floor = np.percentile(foot[..., 1], 2.0)
    vertical = np.abs(np.diff(foot[..., 1], axis=0)) * fps / height
    low = foot[1:, :, 1] < floor + 0.03 * height
    contact = low & (vertical < 0.5)
    horizontal = np.linalg.norm(np.diff(foot[..., [0, 2]], axis=0), axis=2) * fps / height
    return float(horizontal[contact].mean()) if contact.any() else 0.0


def intensity_response(db, dance, start: float, samples: np.ndarray, log: list[dict] | None) -> dict:
    """Pearson correlation of the user's and the dance's intensity changes per window.

    The dance's intensity is measured two ways: eq. 1's Weight Effort, as the database measures its
    candidates (``pearson_lag1``, the engine's own view), and the plain mean joint angular speed over
    every joint, fingers included (``pearson_lag1_mean_speed``), which is what an outside scorer
    measures. Both over the decision windows (or bars without a log); the plain one over bars too
    (``pearson_lag1_bars_mean_speed``): a window that does not depend on when the engine decided.
    """
    from appliance.engine import EngineSettings

    from .motion_analysis import joint_weights

    settings = EngineSettings.from_mapping((log[0].get("settings") if log and "settings" in log[0] else {}) or {})
    end = start + dance.duration
    beats, in_bar = np.asarray(db.beats), np.asarray(db.beat_in_bar)
    bar_lines = beats[in_bar == 1] if (in_bar == 1).any() else beats[::4]
    bars = _windows(bar_lines, start, end)
    if log:
        edges = _windows(np.array(sorted({float(r["t"]) for r in log})), start, end)
        source = "log"
    else:
        edges, source = bars, "bars"
    if len(edges) < 5:
        raise AnalysisError("eval --sensor: fewer than 4 decision windows in the dance; render longer")
    speeds = dance.angular_speed()                 # (F, J) rad/s
    effort = speeds @ joint_weights(dance)         # eq. 1's Weight Effort
    plain = speeds.mean(axis=1)                    # mean joint angular speed
    frame_t = start + np.arange(dance.num_frames) / dance.fps
    level = _user_levels(settings, samples, edges)
    motion = _window_means(effort, frame_t, edges)
    du, dm = np.diff(level), np.diff(motion)
    dp = np.diff(_window_means(plain, frame_t, edges))
    result = {"windows": int(len(level)), "windows_from": source,
              "pearson_lag1": _pearson(du[:-1], dm[1:]), "pearson_lag0": _pearson(du, dm),
              "pearson_lag1_mean_speed": _pearson(du[:-1], dp[1:]),
              "user_intensity": np.round(level, 4).tolist(), "motion_intensity": np.round(motion, 4).tolist()}
    if source == "bars":   # the windows are the bars already
        result["pearson_lag1_bars_mean_speed"] = result["pearson_lag1_mean_speed"]
    elif len(bars) >= 5:
        bar_du = np.diff(_user_levels(settings, samples, bars))
        bar_dp = np.diff(_window_means(plain, frame_t, bars))
        result["pearson_lag1_bars_mean_speed"] = _pearson(bar_du[:-1], bar_dp[1:])
    if log:
        claimed = [(r["dI_usr"], r["I_motion"]) for r in log if "dI_usr" in r]
        if len(claimed) > 3:
            d_user = np.array([c[0] for c in claimed[1:]])
            d_motion = np.diff([c[1] for c in claimed])
            result["pearson_engine"] = _pearson(d_user, d_motion)
    return result


def _windows(lines: np.ndarray, start: float, end: float) -> np.ndarray:
    """Window edges ``(W + 1,)``: the dance's start, the ``lines`` inside it, its end."""
    lines = np.asarray(lines, dtype=np.float64)
    return np.concatenate([[start], lines[(lines > start) & (lines < end)], [end]])


def _user_levels(settings, samples: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """The visitor's intensity (eq. 2) per window ``(W,)``, as the engine reads it at each edge."""
    from appliance.engine import UserIntensity

    user = UserIntensity(settings)
    # Fed as the engine is, window by window: its history holds a couple of minutes, so a whole
    # long take pushed at once would leave the early windows without samples (read as neutral).
    level, fed = [], 0
    for a, b in zip(edges[:-1], edges[1:]):
        upto = int(np.searchsorted(samples[:, 0], b, side="left"))
        user.push(samples[fed:upto])
        fed = max(fed, upto)
        level.append(user.window_intensity(b, b - a))
    return np.array(level)


def _window_means(values: np.ndarray, frame_t: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Mean of per-frame ``values`` ``(F,)`` over each window ``(W,)``; NaN for a window without frames."""
    out = np.full(len(edges) - 1, np.nan)
    for k, (a, b) in enumerate(zip(edges[:-1], edges[1:])):
        inside = (frame_t >= a) & (frame_t < b)
        if inside.any():
            out[k] = values[inside].mean()
    return out


def rendered_from(dance: str, log: list[dict] | None) -> tuple[dict | None, str]:
    """The identity a render recorded (beside the BVH, or in its decision log) and where it was read."""
    from appliance.engine.render import identity_path

    beside = identity_path(dance)
    if beside.is_file():
        try:
            return json.loads(beside.read_text(encoding="utf-8")), str(beside)
        except (OSError, ValueError):
            pass  # unreadable: fall back on the log, else score without the check
    if log and isinstance(log[0].get("rendered"), dict):
        return log[0]["rendered"], "the decision log"
    return None, ""


def check_identity(db, db_path: str, dance: str, log: list[dict] | None) -> None:
    """Refuse to score a dance against a database of another song (or another build of it).

    ``dancebox render`` records the database's and the song's checksums beside the BVH
    (``dance.render.json``) and in the log; a dance without them (an older render, a BVH from
    elsewhere) is scored unchecked.
    """
    identity, where = rendered_from(dance, log)
    if identity is None:
        return
    song = db.header.get("song", {})
    if identity.get("song_sha256") and song.get("sha256") and identity["song_sha256"] != song["sha256"]:
        raise AnalysisError(f"{dance} was rendered to the song {identity.get('song')!r} ({identity.get('db')}), "
                            f"but {db_path} is for {song.get('name')!r}: scoring it here would measure the wrong "
                            f"beats; pass --db {identity.get('db')} (as recorded in {where})")
    if identity.get("db_sha256") and identity["db_sha256"] != db.sha256:
        raise AnalysisError(f"{dance} was rendered from another build of {song.get('name')!r} "
                            f"({identity.get('db')}, sha256 {str(identity['db_sha256'])[:12]}...), not from {db_path} "
                            f"({db.sha256[:12]}...): pass --db {identity.get('db')}, or render again from {db_path}")


def _pearson(a: np.ndarray, b: np.ndarray) -> float | None:
    keep = np.isfinite(a) & np.isfinite(b)
    a, b = a[keep], b[keep]
    if len(a) < 3 or a.std() == 0 or b.std() == 0:
        return None
    return float(np.corrcoef(a, b)[0, 1])


def read_log(path: str) -> list[dict]:
    records = []
    with open(path, encoding="utf-8") as handle:
        for number, line in enumerate(handle, 1):
            if not line.strip():
                continue
            try:
                records.append(json.loads(line))
            except ValueError as exc:
                raise AnalysisError(f"{path}:{number}: not a JSON decision record ({exc})") from None
    return records


def _verdict(ok: bool | None) -> str:
    return "" if ok is None else ("  good" if ok else "  check")


def format_report(report: dict) -> str:
    """The report for a person: each figure with what it is compared with and what is good."""
    lines = [f"{report.get('dance', 'dance')}: {report['frames']} frames at {round(report['fps'], 2):g} fps "
             f"({report['seconds']:.1f} s)"]
    base = report.get("baseline_random", {}).get("beat_alignment")
    ratio = report.get("alignment_vs_baseline")
    lines.append(f"  on the beat:     {report['beat_alignment']:.2f} of 1 (beat alignment score, Bailando, "
                 f"sigma {report['sigma_s']:g} s: how close the body's stops come to the music's beats)")
    if base:
        lines.append(f"                   random real dance (the library's clips at random offsets) scores {base:.2f}; the dance is {ratio:.1f}x that "
                     f"(higher is better; 2.5x or more: clearly on the beat){_verdict(ratio >= 2.5)}")
    jump_ratio = report.get("joint_jump_ratio")
    lines.append(f"  jumps:           largest joint step {report['joint_jump_max']:.3g} per frame, "
                 f"{jump_ratio:.2f}x the library's own 99.9th percentile ({report['library_joint_step_p999']:.3g}); "
                 f"{report['frames_over_library_p999']} frames above it (1.0x or less and few frames: no pops)"
                 + _verdict(jump_ratio <= 1.0 if jump_ratio is not None else None))
    if "foot_skating" in report:
        skate_ratio = report.get("foot_skating_ratio")
        lines.append(f"  foot skating:    planted feet slide {report['foot_skating']:.3f} heights/s; the library "
                     f"{report['library_foot_skating']:.3f} (lower is better; near the library's is natural)"
                     + _verdict(skate_ratio <= 1.5 if skate_ratio is not None else None))
    if "response" in report:
        r = report["response"]
        lag1, lag0 = r.get("pearson_lag1"), r.get("pearson_lag0")

        def fig(v):
            return "n/a" if v is None else f"{v:+.2f}"

        lines.append(f"  follows you:     correlation {fig(lag1)} between the change of your intensity and the "
                     f"dance's one window later ({fig(lag0)} in the same window), over {r['windows']} "
                     f"{r['windows_from']} windows (-1..1; 0.7 or more: the dance clearly follows)"
                     + _verdict(lag1 >= 0.7 if lag1 is not None else None))
        plain, bars = r.get("pearson_lag1_mean_speed"), r.get("pearson_lag1_bars_mean_speed")
        lines.append(f"                   measured as the plain mean joint angular speed (every joint counted alike): "
                     f"{fig(plain)} over the same windows, {fig(bars)} bar by bar")
    return "\n".join(lines)


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit("use: dancebox-build eval ...")
