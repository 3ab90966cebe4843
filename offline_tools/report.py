"""``--report DIR``: PNG plots of a build that a person reads at a glance (matplotlib, Agg).

- ``song.png``: the song's CQT with beats (thin lines, downbeats brighter) and segment boundaries;
- ``weight_effort.png``: one clip's Weight Effort W(f) with its keyframes and the intensity of each
  keyframe interval (the paper's Figure 1);
- ``candidates.png``: candidates kept per music segment, with the paper's 1319 for scale.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

PAPER_CANDIDATES_PER_SEGMENT = 1319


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
    ax.legend(loc="upper right", fontsize=8, framealpha=0.6)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return str(path)


def plot_weight_effort(path: str | os.PathLike, clip: Any, seconds: float = 20.0) -> str:
    """W(f) of a clip (first ``seconds``), its keyframes and per-interval intensity (Figure 1)."""
    plt = _pyplot()
    a = clip.analysis
    count = min(a.num_frames, int(seconds * a.fps))
    t = np.arange(count) / a.fps
    fig, ax = plt.subplots(figsize=(12, 4), dpi=100)
    ax.plot(t, a.weight_effort[:count], color="0.6", linewidth=0.8, label="W(f), eq. 1")
    ax.plot(t, a.smoothed[:count], color="tab:blue", linewidth=1.5, label="W smoothed")
    keys = a.keyframes[a.keyframes < count]
    ax.plot(keys / a.fps, a.smoothed[keys], "v", color="tab:red", markersize=8, label="keyframes (local minima)")
    for k in range(len(a.keyframes) - 1):
        lo, hi = a.keyframes[k], a.keyframes[k + 1]
        if lo >= count:
            break
        ax.hlines(a.intensity[k], lo / a.fps, min(hi, count) / a.fps, color="tab:orange", linewidth=2.5,
                  label="intensity (mean W per interval)" if k == 0 else None)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("Weight Effort (rad/s)")
    ax.set_title(f"{clip.name}: Weight Effort, {len(a.keyframes)} keyframes in {a.duration:.1f} s")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_xlim(0, count / a.fps)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return str(path)


def plot_candidates(path: str | os.PathLike, result: Any) -> str:
    """Candidates kept per music segment, beside the paper's mean."""
    plt = _pyplot()
    per = result.candidates.per_segment
    fig, ax = plt.subplots(figsize=(10, 4), dpi=100)
    labels = [f"{k}\n{a:.0f}-{b:.0f} s" for k, (a, b) in enumerate(result.segments)]
    ax.bar(np.arange(len(per)), per, color="tab:green", label="candidates kept")
    ax.axhline(PAPER_CANDIDATES_PER_SEGMENT, color="tab:red", linestyle="--", label="paper: 1319 per segment")
    ax.axhline(per.mean() if len(per) else 0, color="tab:blue", linestyle=":", label=f"mean here: {per.mean():.0f}")
    ax.set_xticks(np.arange(len(per)), labels, fontsize=8)
    ax.set_xlabel("music segment")
    ax.set_ylabel("candidates")
    ax.set_title(f"candidates per music segment ({result.summary['clips']} clips, "
                 f"{result.summary['library_seconds'] / 60:.1f} min of motion)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return str(path)


def write_report(folder: str | os.PathLike, music: Any, result: Any) -> list[str]:
    """All plots into ``folder`` (created); returns the paths written."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    used = np.bincount(result.candidates.clip, minlength=len(result.clips))
    clip = result.clips[int(np.argmax(used))]  # the clip the song leans on most
    return [plot_song(folder / "song.png", music, result.segments),
            plot_weight_effort(folder / "weight_effort.png", clip),
            plot_candidates(folder / "candidates.png", result)]
