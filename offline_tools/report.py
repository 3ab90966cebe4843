"""``--report DIR``: PNG plots of a build that a person reads at a glance (matplotlib, Agg).

- ``song.png``: the song's CQT with beats (thin lines, downbeats brighter) and segment boundaries;
- ``weight_effort.png``: how much one clip moves over time (its Weight Effort, the paper's
  Figure 1), with its keyframes (the motion's stops) and the intensity between them; the clip the
  song uses most, or the one ``--report-clip`` names;
- ``candidates.png``: how many library excerpts fit each music segment.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

MAX_TICK_LABELS = 16   # more segment labels than this overlap on a 10-inch axis
WEIGHT_EFFORT_SECONDS = 60.0


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_song(path: str | os.PathLike, music: Any, segments: np.ndarray) -> str:
    """The song's CQT (dB) with beats and segment boundaries."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(12, 4.5), dpi=100)
    seconds = music.cqt_db.shape[1] / music.onset_rate
    ax.imshow(music.cqt_db, origin="lower", aspect="auto", cmap="magma", extent=(0, seconds, 0, music.cqt_db.shape[0]))
    bins = music.cqt_db.shape[0]
    downbeat = np.asarray(music.beat_in_bar) == 1
    ax.vlines(music.beats[~downbeat], 0, bins * 0.08, color="white", linewidth=0.8, label="beats")
    ax.vlines(music.beats[downbeat], 0, bins * 0.15, color="cyan", linewidth=1.2, label="downbeats")
    for k, (a, b) in enumerate(segments):
        ax.axvline(a, color="lime", linewidth=2)
        ax.text(a + 0.2, bins * 0.93, f"{k}", color="lime", fontsize=11, fontweight="bold")
    ax.axvline(segments[-1][1], color="lime", linewidth=2, label="segment boundaries")
    octaves = np.arange(0, bins, 12)
    ax.set_yticks(octaves, [f"C{1 + i}" for i in range(len(octaves))])
    ax.set_xlabel("time (s)")
    ax.set_ylabel("constant-Q bin (note)")
    ax.set_title(f"{Path(music.path).name}: {music.tempo:.1f} BPM, {len(music.beats)} beats, "
                 f"{len(segments)} music segments")
    # Below the plot: inside it, the legend covered the segment numbers and the highest notes.
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=3, fontsize=8, facecolor="0.2",
              labelcolor="white", framealpha=1.0)   # dark, so the white beat line shows
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return str(path)


def plot_weight_effort(path: str | os.PathLike, clip: Any, seconds: float = WEIGHT_EFFORT_SECONDS) -> str:
    """How much ``clip`` moves over its first ``seconds``: Weight Effort, keyframes, intensity (Figure 1)."""
    plt = _pyplot()
    a = clip.analysis
    count = min(a.num_frames, int(seconds * a.fps))
    t = np.arange(count) / a.fps
    fig, ax = plt.subplots(figsize=(12, 4), dpi=100)
    ax.plot(t, a.weight_effort[:count], color="0.6", linewidth=0.8, label="how fast the body moves (frame by frame)")
    ax.plot(t, a.smoothed[:count], color="tab:blue", linewidth=1.5, label="smoothed")
    keys = a.keyframes[a.keyframes < count]
    ax.plot(keys / a.fps, a.smoothed[keys], "v", color="tab:red", markersize=8,
            label="keyframes: where the motion stops (matched to the beats)")
    for k in range(len(a.keyframes) - 1):
        lo, hi = a.keyframes[k], a.keyframes[k + 1]
        if lo >= count:
            break
        ax.hlines(a.intensity[k], lo / a.fps, min(hi, count) / a.fps, color="tab:orange", linewidth=2.5,
                  label="intensity between two stops (what the visitor steers)" if k == 0 else None)
    ax.set_xlabel("time in the clip (s)")
    ax.set_ylabel("Weight Effort: weighted joint speed (rad/s)")
    shown = "" if count >= a.num_frames else f", first {count / a.fps:.0f} s shown"
    ax.set_title(f"{clip.name}: how much it moves; {len(a.keyframes)} keyframes in {a.duration:.1f} s{shown} "
                 f"(another clip: --report-clip NAME)")
    ax.legend(loc="upper right", fontsize=8, framealpha=0.7)
    ax.set_xlim(0, count / a.fps)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return str(path)


def plot_candidates(path: str | os.PathLike, result: Any) -> str:
    """Candidates kept per music segment: more means more choice for the visitor to steer."""
    plt = _pyplot()
    per = result.candidates.per_segment
    fig, ax = plt.subplots(figsize=(10, 4), dpi=100)
    # Every segment gets a bar; only every step-th a label, so a long song's labels do not overlap.
    step = max(1, int(np.ceil(len(per) / MAX_TICK_LABELS)))
    ticks = np.arange(0, len(per), step)
    labels = [f"{k}\n{result.segments[k][0]:.0f} s" for k in ticks]
    ax.bar(np.arange(len(per)), per, color="tab:green", label="candidates kept")
    ax.axhline(per.mean() if len(per) else 0, color="tab:blue", linestyle=":", label=f"mean: {per.mean():.0f}")
    ax.set_xticks(ticks, labels, fontsize=8)
    ax.set_xlabel("music segment (and where it starts in the song)")
    ax.set_ylabel("candidates")
    ax.set_title(f"candidates per music segment ({result.summary['clips']} clips, "
                 f"{result.summary['library_seconds'] / 60:.1f} min of motion)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return str(path)


def write_report(folder: str | os.PathLike, music: Any, result: Any, clip_name: str | None = None) -> list[str]:
    """All plots into ``folder`` (created); returns the paths written.

    ``clip_name`` picks the clip of ``weight_effort.png`` (its file name, with or without the
    folder or extension); by default the clip the song's candidates use most.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    if clip_name:
        clip = pick_clip(result.clips, clip_name)
    else:
        used = np.bincount(result.candidates.clip, minlength=len(result.clips))
        clip = result.clips[int(np.argmax(used))]  # the clip the song leans on most
    return [plot_song(folder / "song.png", music, result.segments),
            plot_weight_effort(folder / "weight_effort.png", clip),
            plot_candidates(folder / "candidates.png", result)]


def pick_clip(clips: list, name: str) -> Any:
    """The clip called ``name`` (file name, stem or path); AnalysisError listing the names if none."""
    from appliance.errors import AnalysisError

    wanted = Path(name)
    for clip in clips:
        path = Path(clip.path)
        if name in (str(path), path.name, path.stem) or path.resolve() == wanted.resolve():
            return clip
    names = ", ".join(Path(c.path).name for c in clips[:30])
    raise AnalysisError(f"--report-clip {name}: no such clip in the library; clips: {names}"
                        + (f" (and {len(clips) - 30} more)" if len(clips) > 30 else ""))
