"""``make demo``: the whole product on shared data, in one command.

1. builds the song database for a shared song against the shared motion library (with the report
   plots),
2. simulates a Wii Remote take that goes calm, energetic, calm (the accelerometer a person's hand
   would have read, made from the library's calmest and liveliest passages),
3. runs the box's engine on that take exactly as the daemon does, on a virtual clock, writing the
   dance as BVH and an MP4 with the song's audio,
4. scores the dance with ``dancebox-build eval`` and plots user intensity against motion intensity
   over the song (the paper's Figure 7).

Every step is the command a user would type; the demo prints each one before running it.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np

from appliance.errors import DanceboxError

DEFAULT_SONG = "music/librosa_data/Kevin_MacLeod_-_Vibe_Ace.hq.ogg"
TAKE_JOINT = "right_hand"


def run(command: list[str], *, capture: bool = True) -> str:
    """Run one step, printing it first; stop the demo with the step's own message if it fails."""
    print("$ " + " ".join(shlex.quote(c) for c in command), flush=True)
    result = subprocess.run(command, stdout=subprocess.PIPE if capture else None, text=True)
    if result.returncode != 0:
        raise SystemExit(f"demo: this step failed (exit {result.returncode}); its message is above")
    return result.stdout or ""


def tool(name: str) -> str:
    """The console script beside this interpreter (the project's venv)."""
    candidate = Path(sys.executable).with_name(name)
    return str(candidate) if candidate.exists() else name


def calm_and_energetic(library: Path, seconds: float) -> tuple[str, str]:
    """``FILE:START-END`` of the library's calmest and liveliest passages of ``seconds`` each.

    Judged where the remote is held: by the mean squared acceleration of the dancer's right hand
    over the window, across every clip of every skeleton family (the take is only accelerometer
    data, so it need not come from the database's skeleton).
    """
    from appliance.motion import figure_height, find_joint, load_bvh

    from .library import find_bvh_files

    best: dict[str, tuple[float, str]] = {}
    for path in find_bvh_files([library]):
        try:
            motion = load_bvh(path)
            hand = find_joint(motion, TAKE_JOINT)
        except (DanceboxError, KeyError):
            continue
        fps = motion.fps
        window = int(round(seconds * fps))
        # Skip the first seconds: captures often start with a T-pose and a walk into place.
        lead = int(2.0 * fps)
        if motion.num_frames <= lead + window + 2:
            continue
        position = motion.world_positions()[:, hand] / figure_height(motion)
        smooth = np.stack([np.convolve(position[:, k], np.ones(9) / 9, mode="same") for k in range(3)], axis=1)
        accel = np.sum(np.diff(smooth, 2, axis=0) ** 2, axis=1) * fps**4
        sums = np.convolve(accel[lead:], np.ones(window), mode="valid") / window
        for kind, index in (("calm", int(np.argmin(sums))), ("energetic", int(np.argmax(sums)))):
            value = float(sums[index]) * (1 if kind == "calm" else -1)
            start = (lead + index) / fps
            if kind not in best or value < best[kind][0]:
                best[kind] = (value, f"{path}:{start:.2f}-{start + seconds:.2f}")
    if len(best) < 2:
        raise DanceboxError(f"no clip in {library} is longer than {seconds + 2:.0f} s: the demo's take "
                            "needs a calm and an energetic passage that long")
    return best["calm"][1], best["energetic"][1]


def plot_intensity(decisions: Path, out: Path, song_seconds: float) -> None:
    """The paper's Figure 7: user intensity and motion intensity per decision over the song."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [json.loads(line) for line in decisions.read_text().splitlines() if line.strip()]
    t = np.array([r["t"] for r in rows] + [song_seconds])
    user = np.array([r["I_usr"] for r in rows])
    motion = np.array([r["I_motion"] for r in rows])
    d = np.array([r["d"] for r in rows])
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(12, 5.5), sharex=True,
                                      gridspec_kw={"height_ratios": [3, 1]})
    top.stairs(user, t, label="user intensity $I_{usr}$ (accelerometer, eq. 2)", color="tab:orange", linewidth=2)
    top.stairs(motion, t, label="motion intensity $I_m$ of the chosen segment", color="tab:blue", linewidth=2)
    top.set_ylabel("intensity (normalised)")
    top.legend(loc="upper right")
    third = song_seconds / 3
    for x, label in ((third / 2, "calm"), (1.5 * third, "energetic"), (2.5 * third, "calm")):
        top.text(x, 0.03, f"user {label}", ha="center", va="bottom", color="grey",
                 transform=top.get_xaxis_transform())
    for x in (third, 2 * third):
        top.axvline(x, color="grey", linestyle=":")
    bottom.stairs(d, t, color="tab:green", linewidth=2)
    bottom.axhline(1.0, color="grey", linewidth=0.8)
    bottom.set_ylabel("d (eq. 6)")
    bottom.set_xlabel("song time (s)")
    top.set_title("User intensity against motion intensity (cf. the paper's Figure 7)")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", default=os.environ.get("DANCEBOX_DATA", "../shared/data"),
                        help="shared data folder holding mocap/ and music/")
    parser.add_argument("--song", help=f"song to dance to (default: DATA/{DEFAULT_SONG})")
    parser.add_argument("--skeleton", default="daz", help="skeleton family of the library to use")
    parser.add_argument("--out", default="out", help="folder for everything the demo makes")
    parser.add_argument("--no-video", action="store_true", help="skip the MP4")
    args = parser.parse_args(argv)

    data = Path(args.data).resolve()
    song = Path(args.song) if args.song else data / DEFAULT_SONG
    library = data / "mocap"
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    if not song.is_file() or not library.is_dir():
        print(f"demo: the shared data is not at {data} (song {song}); set DANCEBOX_DATA", file=sys.stderr)
        return 2
    database, take, dance = out / "song.dbx", out / "take.jsonl", out / "dance.bvh"
    decisions, video, report = out / "decisions.jsonl", out / "dance.mp4", out / "report"

    print("\n== 1. the song's motion transition database (workstation)")
    summary = json.loads(run([tool("dancebox-build"), "db", "--music", str(song), "--library", str(library),
                              "--skeleton", args.skeleton, "--out", str(database), "--report", str(report),
                              "--jobs", "2", "--json"]))
    print(f"   {summary['music_seconds']:.0f} s song, {summary['music_segments']} music segments, "
          f"{summary['candidates_per_segment_mean']:.0f} candidates per segment, "
          f"{summary['transitions']} transitions, built in {summary['timings']['total']:.1f} s")

    print("\n== 2. a simulated Wii Remote take: calm, energetic, calm")
    third = summary["music_seconds"] / 3 + 0.5
    calm, energetic = calm_and_energetic(library, third)
    print(f"   calm passage {calm}\n   energetic passage {energetic}")
    run([tool("dancebox-build"), "sensor-take", "--bvh", calm, "--bvh", energetic, "--bvh", calm,
         "--joint", TAKE_JOINT, "--as", "wiimote", "--out", str(take), "--json"])

    print("\n== 3. the box's engine on that take (virtual clock), BVH and video")
    render = [tool("dancebox"), "render", "--db", str(database), "--sensor", f"replay://{take}",
              "--out", str(dance), "--log", str(decisions), "--json"]
    if not args.no_video:
        render += ["--video", str(video), "--audio", str(song)]
    run(render)
    figure7 = out / "intensity.png"
    plot_intensity(decisions, figure7, summary["music_seconds"])

    print("\n== 4. scores")
    scores = json.loads(run([tool("dancebox-build"), "eval", "--db", str(database), "--dance", str(dance),
                             "--sensor", f"replay://{take}", "--log", str(decisions), "--baseline", "random",
                             "--json"]))
    (out / "eval.json").write_text(json.dumps(scores, indent=2) + "\n")
    response = scores.get("response", {})
    print(f"   beat alignment {scores['beat_alignment']:.3f} (random real dance: "
          f"{scores['baseline_random']['beat_alignment']:.3f}, ratio {scores['alignment_vs_baseline']:.2f}, "
          f"sigma {scores['sigma_s']} s)")
    print(f"   largest joint jump {scores['joint_jump_ratio']:.2f} x the library's 99.9th percentile step")
    print(f"   foot skating {scores['foot_skating_ratio']:.2f} x the library's own")
    if response:
        # Measured on the rendered dance, one window after the visitor's change; the engine's own
        # forecast of it (pearson_engine) reads higher and is not a measurement.
        print(f"   user-to-motion intensity change correlation {_figure(response.get('pearson_lag1'))} over "
              f"{response['windows']} decision windows (by Weight Effort; by the plain mean joint speed "
              f"{_figure(response.get('pearson_lag1_mean_speed'))}, bar by bar "
              f"{_figure(response.get('pearson_lag1_bars_mean_speed'))})")

    print("\n== files")
    for label, path in (("database", database), ("take", take), ("dance (BVH)", dance),
                        ("dance (MP4 with the song)", video), ("decisions", decisions),
                        ("Figure 7: user vs motion intensity", figure7), ("scores", out / "eval.json")):
        if path.exists():
            print(f"   {label:36s} {path}")
    for png in sorted(report.glob("*.png")):
        print(f"   {'report: ' + png.stem:36s} {png}")
    return 0


def _figure(value: float | None) -> str:
    """A correlation as the demo prints it ("n/a" when too few windows changed)."""
    return "n/a" if value is None else f"{value:.2f}"


if __name__ == "__main__":
    sys.exit(main())
