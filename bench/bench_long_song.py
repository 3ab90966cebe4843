"""Music analysis time and peak memory against song length: 3, 6 and 12 minutes.

A synthetic drum-and-bass track at 128 BPM (tests/variants.py's ``click_track``), written as
stereo 44.1 kHz FLAC as a user's file would be, is analysed by ``analyse_music`` in a fresh process
per length, so each peak resident set size is that length's alone. The kernels are compiled
before the clock starts (``warm_up``). Prints one row per length: seconds, peak RSS, and both per
minute of song (a linear growth is what a longer song should cost).

Run: .venv/bin/python bench/bench_long_song.py  (about 2 minutes)
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
MINUTES = (3, 6, 12)

CHILD = r"""
import json, resource, sys, time
sys.path.insert(0, sys.argv[3])
import numpy as np, soundfile
import variants as V
from offline_tools.music_analysis import analyse_music, warm_up
minutes, path = float(sys.argv[1]), sys.argv[2]
bar = V.click_track(128, 60.0, sr=44100, seed=1)
y = np.tile(bar, int(minutes))
soundfile.write(path, np.stack([y, y], axis=1), 44100)
del y, bar
warm_up()
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
started = time.perf_counter()
music = analyse_music(path)
seconds = time.perf_counter() - started
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({"seconds": seconds, "peak_mb": peak / 1024, "before_mb": before / 1024,
                  "beats": len(music.beats), "segments": len(music.segments), "tempo": music.tempo}))
"""


def main() -> int:
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        for minutes in MINUTES:
            path = os.path.join(folder, f"song_{minutes}.flac")
            out = subprocess.run([sys.executable, "-c", CHILD, str(minutes), path, str(REPO / "tests")],
                                 capture_output=True, text=True, check=True, cwd=REPO)
            row = json.loads(out.stdout.strip().splitlines()[-1])
            rows.append((minutes, row))
            print(f"{minutes:3d} min: {row['seconds']:6.1f} s, peak RSS {row['peak_mb']:6.0f} MB "
                  f"({row['seconds'] / minutes:4.1f} s and {row['peak_mb'] / minutes:4.0f} MB per minute), "
                  f"{row['beats']} beats at {row['tempo']:.1f} BPM, {row['segments']} phrases", flush=True)
    (first, a), (last, b) = rows[0], rows[-1]
    print(f"{last} min against {first} min: time x{b['seconds'] / a['seconds']:.2f}, "
          f"peak memory x{b['peak_mb'] / a['peak_mb']:.2f} (length x{last / first:.0f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
