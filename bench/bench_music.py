"""Speed of the music analysis on a ~91 s song (the paper's song 3 took 7.269 s).

Cuts the first 91 s of a shared full song (Karissa Hobbs, "Let's Go Fishin'", 133 s) to a wav in a
temporary folder, then analyses it twice in this process: cold (librosa import and numba compilation
included, what a `dancebox-build` run pays once) and warm. Prints seconds per stage.

Run: .venv/bin/python bench/bench_music.py
"""

from __future__ import annotations

import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

SONG = "librosa_data/Karissa_Hobbs_-_Lets_Go_Fishin.hq.ogg"
CUT_SECONDS = 91.0
PAPER_SECONDS = 7.269


def data_dir() -> str:
    root = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
    return os.path.abspath(os.environ.get("DANCEBOX_DATA", os.path.join(root, "..", "shared", "data")))


def main() -> None:
    import soundfile

    source = os.path.join(data_dir(), "music", SONG)
    frames, rate = soundfile.read(source, dtype="float32", frames=int(CUT_SECONDS * soundfile.info(source).samplerate))
    with tempfile.TemporaryDirectory() as folder:
        cut = os.path.join(folder, "song91.wav")
        soundfile.write(cut, frames, rate)
        started = time.perf_counter()
        from offline_tools.music_analysis import analyse_music

        for label in ("cold", "warm"):
            t0 = time.perf_counter()
            analysis = analyse_music(cut)
            total = time.perf_counter() - (started if label == "cold" else t0)
            stages = "  ".join(f"{k} {v:.2f}" for k, v in analysis.timings.items())
            print(f"{label}: {total:.2f} s total (paper: {PAPER_SECONDS} s)  [{stages}]")
    print(f"{analysis.duration:.1f} s song: tempo {analysis.tempo:.1f} BPM, meter {analysis.meter}, "
          f"{len(analysis.beats)} beats, {len(analysis.bars)} bars, {len(analysis.segments)} segments")
    for (a, b), e in zip(analysis.segments, analysis.segment_energy):
        print(f"  segment {a:6.2f}-{b:6.2f} s  energy {e:.2f}")


if __name__ == "__main__":
    main()
