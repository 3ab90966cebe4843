#!/usr/bin/env python3
"""Record the loopback card's capture side and say when its first sample was taken (runs on the box).

    sudo /opt/dancebox/bin/python capture.py OUT.wav --device hw:0,1 --rate 16000 --seconds 8

Prints one JSON line: the wall-clock time (time.time) of the first sample, from PortAudio's ADC
time of the first buffer mapped through the stream's clock, the frames recorded, the daemon's
status read over its control socket just before the capture (`ctl status` from the shell would
be a Python start, seconds, away) and the statuses read every --poll seconds during it (each
says when it was made and where the song was then, to be held against the sound at that moment). arecord cannot say when it started: the shell's stamps around
it were 0.3-1.5 s off on an emulated box. Runs with the box's own venv (sounddevice, numpy, the
installed dancebox): nothing is installed for the test.
"""

from __future__ import annotations

import argparse
import json
import threading
import time
import wave

import numpy as np
import sounddevice as sd

from appliance.control import DEFAULT_SOCKET, send_command


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("out")
    parser.add_argument("--device", default="hw:0,1")
    parser.add_argument("--rate", type=int, required=True)
    parser.add_argument("--channels", type=int, default=1)
    parser.add_argument("--seconds", type=float, default=8.0)
    parser.add_argument("--poll", type=float, default=0.5, help="seconds between status reads")
    args = parser.parse_args()
    want = int(args.rate * args.seconds)
    chunks: list[np.ndarray] = []
    first: list[float] = []
    got = [0]
    done = threading.Event()

    def callback(indata, frames, time_info, status) -> None:
        if not first:
            # The stream's clock now and when this buffer's first frame reached the ADC.
            first.append(time.time() - (stream.time - time_info.inputBufferAdcTime))
        chunks.append(indata.copy())
        got[0] += frames
        if got[0] >= want:
            done.set()

    stream = sd.InputStream(samplerate=args.rate, channels=args.channels, dtype="int16",
                            device=args.device, callback=callback)
    before = send_command(DEFAULT_SOCKET, {"cmd": "status"}, timeout=120)
    during: list[dict] = []
    limit = time.monotonic() + args.seconds * 4 + 30
    with stream:
        while not done.wait(args.poll):
            if time.monotonic() > limit:
                raise SystemExit(f"capture.py: only {got[0]} of {want} frames in {args.seconds * 4 + 30:.0f} s")
            st = send_command(DEFAULT_SOCKET, {"cmd": "status"}, timeout=60)
            if not during or st.get("published_at") != during[-1].get("published_at"):
                during.append({k: st.get(k) for k in ("published_at", "position", "playing", "fps")})
    data = np.concatenate(chunks)[:want]
    with wave.open(args.out, "wb") as handle:
        handle.setnchannels(args.channels)
        handle.setsampwidth(2)
        handle.setframerate(args.rate)
        handle.writeframes(data.tobytes())
    print(json.dumps({"first_sample_at": first[0], "frames": len(data), "status": before, "during": during}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
