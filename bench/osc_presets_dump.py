"""Each OSC preset as liblo's ``oscdump`` prints it: one real dance frame per preset, abridged.

    python bench/osc_presets_dump.py [--lines 6]

Needs liblo-tools (``oscdump``). The frame is frame 120 of the shared CMU modern dance 005_03.
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from appliance.engine.engine import ForwardKinematics, PoseFrame
from appliance.motion import load_bvh
from appliance.motion.skeleton import figure_height, to_y_up
from appliance.osc_formats import FORMATS
from appliance.outputs import OscSender


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lines", type=int, default=6)
    args = parser.parse_args()
    data = Path(os.environ.get("DANCEBOX_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
    motion = to_y_up(load_bvh(data / "mocap" / "cmu_005_modern_dance" / "005_03.bvh"))
    rotations, root = motion.rotations[120], motion.root_translation[120]
    frame = PoseFrame(t=4.0, rotations=rotations, root=root,
                      positions=ForwardKinematics(motion.parents, motion.offsets).positions(rotations, root),
                      user_intensity=0.25, motion_intensity=0.75, segment=2, candidate=0, clip="", d=1.0)
    for fmt in FORMATS:
        probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
        probe.close()
        dump = subprocess.Popen(["oscdump", "-L", str(port)], stdout=subprocess.PIPE, text=True)
        lines: list[str] = []
        threading.Thread(target=lambda: lines.extend(iter(dump.stdout.readline, "")), daemon=True).start()
        time.sleep(0.5)
        sender = OscSender("127.0.0.1", port, fmt=fmt, skeleton=motion, figure_height=figure_height(motion))
        sender.send(frame, now=100.0)
        time.sleep(0.5)
        sender.close()
        dump.terminate()
        dump.wait(5)
        print(f"== {fmt}: {len(lines)} lines from oscdump")
        for line in lines[:args.lines]:
            print("   " + (line.rstrip()[:150] + (" ..." if len(line.rstrip()) > 150 else "")))
    return 0


if __name__ == "__main__":
    sys.exit(main())
