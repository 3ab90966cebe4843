"""The paper's Table 1 on shared data: songs of about 31, 57 and 91 s against a 69-minute library.

Paper (METHOD.md): 31 / 57 / 91 s songs took 1.2 / 3.2 / 7.3 s of music analysis and 51.5 / 97.5 /
143.2 s to build the transition database, 1319 candidates per segment for the 57 s song.
Target here: the 91 s song in under 10 s in total on a 2-core machine (stretch 5 s), < 4 GB.

Songs are cuts of shared full songs (written to a temporary folder with soundfile). The library is
the shared salsa family (one skeleton, about 12.6 minutes) repeated in memory until it lasts 69
minutes; each repeat is its own clip, so candidates of copies are kept like those of other takes.
The library's motion analysis is cached per file (``~/.cache/dancebox`` or ``$DANCEBOX_CACHE``) and
is timed on its own line: a build for a new song does not redo it.

Run: ``.venv/bin/python bench/bench_table1.py [--data DIR] [--jobs N]``
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

PAPER = {31: (1.217, 51.479, 52.696), 57: (3.208, 97.501, 100.709), 91: (7.269, 143.208, 150.477)}
SONGS = {  # target length -> shared song to cut it from
    31: "music/librosa_data/Kevin_MacLeod_-_Vibe_Ace.hq.ogg",
    57: "music/librosa_data/Kevin_MacLeod_-_P_I_Tchaikovsky_Dance_of_the_Sugar_Plum_Fairy.hq.ogg",
    91: "music/librosa_data/Karissa_Hobbs_-_Lets_Go_Fishin.hq.ogg",
}
LIBRARY_MINUTES = 69.0


def data_dir(explicit: str | None) -> Path:
    return Path(explicit or os.environ.get("DANCEBOX_DATA") or REPO.parent / "shared" / "data").resolve()


def cut_song(source: Path, seconds: float, folder: Path) -> Path:
    import soundfile

    info = soundfile.info(str(source))
    frames, rate = soundfile.read(str(source), frames=int(seconds * info.samplerate), dtype="float32")
    out = folder / f"{source.stem}_{seconds:.0f}s.wav"
    soundfile.write(str(out), frames, rate)
    return out


def repeated_library(clips: list, minutes: float) -> list:
    """Copies of the clips, each its own clip (its own name), until ``minutes`` are reached."""
    out, seconds, round_ = [], 0.0, 0
    while seconds < minutes * 60:
        for clip in clips:
            if seconds >= minutes * 60:
                break
            out.append(replace(clip, path=f"{clip.path}#{round_}") if round_ else clip)
            seconds += clip.motion.duration
        round_ += 1
    return out


def peak_memory_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", help="shared data folder (default $DANCEBOX_DATA or ../shared/data)")
    parser.add_argument("--jobs", type=int, default=2, help="worker processes for the library analysis")
    args = parser.parse_args()
    data = data_dir(args.data)

    from offline_tools.build import BuildSettings, build_from_analyses
    from offline_tools.library import load_library, select_family
    from offline_tools.music_analysis import analyse_music

    settings = BuildSettings()
    clock = time.perf_counter()
    library = load_library([data / "mocap"], settings.motion, jobs=args.jobs)
    library_seconds = time.perf_counter() - clock
    cached = sum(c.from_cache for c in library.clips)
    family, clips = select_family(library, "daz")
    clips = repeated_library(clips, LIBRARY_MINUTES)
    minutes = sum(c.motion.duration for c in clips) / 60
    print(f"library: {len(library.clips)} files analysed in {library_seconds:.2f} s ({cached} from the cache); "
          f"family {family} repeated to {len(clips)} clips, {minutes:.1f} min at {settings.motion.fps:g} fps")

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        warm = cut_song(data / SONGS[31], 10.0, tmp)
        analyse_music(warm)  # imports librosa and compiles numba once, outside the timings

        rows = []
        for length, song in SONGS.items():
            path = cut_song(data / song, float(length), tmp)
            clock = time.perf_counter()
            music = analyse_music(path)
            music_s = time.perf_counter() - clock
            clock = time.perf_counter()
            result = build_from_analyses(music, clips, family, tmp / f"{length}.dbx", settings)
            db_s = time.perf_counter() - clock
            s = result.summary
            rows.append((length, music.duration, music_s, db_s, s, peak_memory_mb(), (tmp / f"{length}.dbx").stat().st_size))

    print()
    print(f"| song | length | music analysis | transition DB | total | paper total | segments | cand./segment "
          f"(paper 1319) | transitions | DB size | peak memory |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for length, duration, music_s, db_s, s, memory, size in rows:
        print(f"| {Path(SONGS[length]).stem[:28]} | {duration:.1f} s | {music_s:.2f} s | {db_s:.2f} s | "
              f"{music_s + db_s:.2f} s | {PAPER[length][2]:.1f} s | {s['music_segments']} | "
              f"{s['candidates_per_segment_mean']:.0f} | {s['transitions']} | {size / 1e6:.0f} MB | {memory:.0f} MB |")
    print()
    for length, *_, s, _memory, _size in rows:
        print(f"{length} s song, transition DB stages: " + ", ".join(f"{k} {v:.2f} s" for k, v in s["timings"].items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
