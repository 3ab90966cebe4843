"""Simulated sensor takes: what an accelerometer held at a joint would have read while the captured
dancer moved, written as a recorded stream that replays through the box's real drivers.

    dancebox-build sensor-take --bvh calm.bvh:0-10 --bvh wild.bvh --joint right_hand \
        --as wiimote|witmotion|csv --out take.jsonl [--gap 12-14] [--press A@1.5]

The physics: an accelerometer measures specific force, the acceleration of its case minus
gravity, in its own frame: f = R^T (a_world - g_world), g_world = (0, -9.81, 0) m/s^2 (Y up), R
the joint's local-to-world rotation. A still sensor therefore reads 1 g pointing up. The joint's
acceleration is the second derivative of its world position, smoothed first (differencing
capture noise twice would turn 1 mm of jitter into several g). BVH units are scaled to metres
by the figure's height (taken as 1.7 m), so cm and m libraries give the same readings.

Then the device: Wii Remote (10-bit counts around a calibration block, Y/Z with 9 significant
bits, 100 Hz 0x31 reports, the host's writes and the remote's answers so the replayed driver
sees a whole session), WitMotion (int16 +-16 g 0x51 packets with gyro packets between them), or
csv (text lines in g). Clips given with several --bvh are concatenated into one take.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
from dataclasses import dataclass

import numpy as np

from appliance.errors import AnalysisError
from appliance.motion import figure_height, find_joint, load_bvh, to_y_up
from appliance.sensors import recording, wiimote, witmotion
from appliance.sensors.recording import Record

GRAVITY = 9.80665
ASSUMED_HEIGHT_M = 1.7
DEVICES = ("wiimote", "witmotion", "csv")
DEFAULT_RATES = {"wiimote": 100.0, "witmotion": 100.0, "csv": 100.0}
# A plausible remote: zero points near 512, ~104 counts per g, axes not quite alike.
SIM_CALIBRATION = wiimote.Calibration(zero=(517, 510, 522), one_g=(621, 614, 626))


@dataclass(frozen=True)
class ClipSpec:
    path: str
    start: float | None = None  # seconds into the clip
    end: float | None = None


_SECONDS = r"(\d*\.?\d*)\s*s?"


def parse_clip_spec(text: str) -> ClipSpec:
    """`FILE` or `FILE:START-END` (seconds, an ``s`` after a number allowed; either side may be empty)."""
    if os.path.exists(text):
        return ClipSpec(text)
    path, colon, span = text.rpartition(":")
    if not colon:
        return ClipSpec(text)
    m = re.fullmatch(_SECONDS + r"-" + _SECONDS, span.strip())
    if not m:
        if os.path.exists(path) or re.search(r"\d", span):
            raise AnalysisError(f"--bvh {text}: cannot read the range {span!r}: expected FILE:START-END in "
                                f"seconds, e.g. {path or 'clip.bvh'}:10-20 (or 10s-20s, :10- from 10 s on)")
        return ClipSpec(text)
    start = float(m.group(1)) if m.group(1) else None
    end = float(m.group(2)) if m.group(2) else None
    if start is not None and end is not None and end <= start:
        raise AnalysisError(f"--bvh {text}: the end ({end} s) must come after the start ({start} s)")
    return ClipSpec(path, start, end)


def _resolve_joint(motion, joint: str) -> int:
    if joint in motion.joint_names:
        return motion.joint_names.index(joint)
    try:
        return find_joint(motion, joint)
    except KeyError:
        from appliance.motion.skeleton import ROLES

        raise AnalysisError(f"joint {joint!r} is neither a joint of {motion.name or 'the clip'} nor "
                            f"a role; roles: {', '.join(ROLES)}; joints: "
                            f"{', '.join(motion.joint_names[:40])}"
                            + (f" (and {len(motion.joint_names) - 40} more)" if len(motion.joint_names) > 40 else "")
                            ) from None


def _smooth(x: np.ndarray, sigma_frames: float) -> np.ndarray:
    """A 5-frame median first (single-frame marker glitches would become 30 g spikes), then a
    Gaussian of `sigma_frames`."""
    from scipy.ndimage import gaussian_filter1d, median_filter

    if sigma_frames <= 0:
        return x
    if len(x) >= 5:
        x = median_filter(x, size=(5, 1), mode="nearest")
    return gaussian_filter1d(x, sigma_frames, axis=0, mode="nearest")


def specific_force(motion, joint: int, *, smooth_s: float = 0.04) -> np.ndarray:
    """Specific force at `joint` in the joint's frame, in g.

    Parameters
    ----------
    motion : Motion
        Y-up motion (use `to_y_up` first).
    joint : int
        Joint index.
    smooth_s : float
        Gaussian smoothing (sigma, seconds) of the positions before differencing.

    Returns
    -------
    np.ndarray [shape=(F, 3)]
    """
    dt = motion.frame_time
    metres_per_unit = ASSUMED_HEIGHT_M / figure_height(motion)
    world_rot, world_pos = motion.world_transforms()
    p = _smooth(world_pos[:, joint] * metres_per_unit, smooth_s / dt)
    if len(p) >= 3:
        a = np.gradient(np.gradient(p, dt, axis=0), dt, axis=0)
    else:
        a = np.zeros_like(p)
    f_world = a - np.array([0.0, -GRAVITY, 0.0])
    r = world_rot[:, joint]
    # R is local-to-world; its transpose takes the world vector into the sensor's frame.
    return np.einsum("fba,fb->fa", r, f_world) / GRAVITY


def clip_force(spec: ClipSpec, joint: str, *, smooth_s: float = 0.04,
               notes: list[str] | None = None) -> tuple[np.ndarray, float]:
    """(F,3) specific force in g of one clip (sliced to its START-END), and its frame time.

    ``notes`` (when given) receives what a user should know: the joint a role resolved to, and a
    range that runs past the clip's end (it is cut there).
    """
    motion = to_y_up(load_bvh(spec.path))
    fps = 1.0 / motion.frame_time
    duration = motion.num_frames / fps
    a = 0 if spec.start is None else int(round(spec.start * fps))
    b = motion.num_frames if spec.end is None else int(round(spec.end * fps))
    a, b = max(0, a), min(motion.num_frames, b)
    if b - a < 2:
        raise AnalysisError(f"--bvh {spec.path}: {spec.start}-{spec.end} s leaves {b - a} frames "
                            f"of a {duration:.1f} s clip")
    if notes is not None and spec.end is not None and spec.end > duration + 0.5 / fps:
        notes.append(f"warning: --bvh {spec.path}: the range ends at {spec.end:g} s but the clip is "
                     f"{duration:.1f} s long; cut at {duration:.1f} s")
    j = _resolve_joint(motion, joint)
    if notes is not None and motion.joint_names[j] != joint:
        notes.append(f"{os.path.basename(spec.path)}: --joint {joint} is the joint {motion.joint_names[j]}")
    # Differentiate over the whole clip, then cut: the slice edges get true accelerations.
    force = specific_force(motion, j, smooth_s=smooth_s)[a:b]
    return force, motion.frame_time


def resample(force: np.ndarray, frame_time: float, rate: float) -> np.ndarray:
    """Linear resampling of (F,3) at 1/frame_time to `rate` Hz; (N,3)."""
    t_src = np.arange(len(force)) * frame_time
    n = int(np.floor(t_src[-1] * rate)) + 1
    t = np.arange(n) / rate
    return np.stack([np.interp(t, t_src, force[:, k]) for k in range(3)], axis=1)


def simulate_force(clips: list[ClipSpec], joint: str, rate: float, *,
                   smooth_s: float = 0.04, notes: list[str] | None = None) -> np.ndarray:
    """Concatenated specific force of all clips at `rate` Hz: (N,3) g (``notes``: see :func:`clip_force`)."""
    parts = []
    for spec in clips:
        force, frame_time = clip_force(spec, joint, smooth_s=smooth_s, notes=notes)
        parts.append(resample(force, frame_time, rate))
    return np.concatenate(parts, axis=0)


# ---------------------------------------------------------------------------------------------
# Devices


def wiimote_counts(g: np.ndarray, cal: wiimote.Calibration) -> np.ndarray:
    """(N,3) g -> 10-bit counts as the remote reports them (Y, Z keep 9 significant bits)."""
    zero = np.array(cal.zero, dtype=float)
    span = np.array(cal.one_g, dtype=float) - zero
    exact = zero + g * span
    counts = np.round(exact)
    counts[:, 1:] = 2 * np.round(exact[:, 1:] / 2)  # Y and Z have no bit 0
    return np.clip(counts, 0, 1022).astype(int)


def accel_report(counts, buttons: int = 0) -> bytes:
    """A 0x31 report for (x, y, z) counts and a button bit field (first << 8 | second)."""
    x, y, z = (int(c) for c in counts)
    b0 = ((buttons >> 8) & 0x1F) | ((x & 3) << 5)
    b1 = (buttons & 0x9F) | ((y & 2) << 4) | ((z & 2) << 5)
    return bytes([0x31, b0, b1, x >> 2, y >> 2, z >> 2])


def _button_bit(name: str) -> int:
    for byte, mask, button in wiimote.BUTTON_BITS:
        if button == name:
            return mask << (8 if byte == 0 else 0)
    raise AnalysisError(f"--press {name}: unknown button; buttons are "
                        f"{', '.join(wiimote.BUTTON_NAMES)}")


def _status_report(buttons: int, battery: int = 0xC0, leds: int = 0x1) -> bytes:
    return bytes([0x20, (buttons >> 8) & 0xFF, buttons & 0xFF, (leds & 0xF) << 4, 0, 0, battery])


def _read_reply(address: int, data: bytes, error: int = 0) -> bytes:
    se = ((len(data) - 1) << 4) | error
    return bytes([0x21, 0, 0, se, (address >> 8) & 0xFF, address & 0xFF]) + data.ljust(16, b"\0")


def wiimote_session(t0: float, cal_block: bytes, backup_block: bytes) -> list[Record]:
    """The exchange of one connection, as `WiimoteDriver.start` makes it and a remote answers."""
    bad = wiimote.parse_calibration(cal_block) is None
    steps = [
        (0.000, "out", wiimote.leds_report(0x01)),
        (0.001, "out", wiimote.status_request()),
        (0.002, "out", wiimote.read_memory_request(wiimote.CALIBRATION_ADDRESS, 10)),
        (0.012, "in", _status_report(0)),
        (0.013, "out", wiimote.mode_report()),  # the driver re-sets the mode after any status
        (0.022, "in", _read_reply(wiimote.CALIBRATION_ADDRESS, cal_block)),
    ]
    if bad:
        steps += [
            (0.023, "out", wiimote.read_memory_request(wiimote.CALIBRATION_BACKUP_ADDRESS, 10)),
            (0.033, "in", _read_reply(wiimote.CALIBRATION_BACKUP_ADDRESS, backup_block)),
        ]
    steps.append((steps[-1][0] + 0.001, "out", wiimote.mode_report()))
    return [Record(t0 + dt, d, data) for dt, d, data in steps]


def wiimote_records(g: np.ndarray, rate: float, *, gaps=(), presses=(), status_at=(),
                    bad_calibration: bool = False,
                    cal: wiimote.Calibration = SIM_CALIBRATION) -> list[Record]:
    """A whole Wii Remote take: sessions, 0x31 reports at `rate`, button presses, gaps.

    gaps: [(start, end)] seconds the remote is away; presses: [(t, button, duration)];
    status_at: times of unsolicited status reports (the driver must re-set the mode).
    """
    block = wiimote.encode_calibration(cal)
    primary = block[:9] + bytes([block[9] ^ 0xFF]) if bad_calibration else block
    counts = wiimote_counts(g, cal)
    session = wiimote_session(0.0, primary, block)
    start = session[-1].t + 0.005
    records = list(session)
    gaps = sorted(gaps)
    statuses = sorted(status_at)
    gap_i = status_i = 0
    for i in range(len(counts)):
        t = start + i / rate
        buttons = 0
        for pt, name, duration in presses:
            if pt <= t < pt + duration:
                buttons |= _button_bit(name)
        if gap_i < len(gaps) and t >= gaps[gap_i][0]:
            g0, g1 = gaps[gap_i]
            if t < g1:
                if not records[-1].event:
                    records.append(Record(g0, None, b"", "gone"))
                continue
            records.append(Record(g1, None, b"", "back"))
            records.extend(wiimote_session(g1 + 0.001, primary, block))
            gap_i += 1
        t = max(t, records[-1].t + 0.0005)  # the session exchange may overrun a report slot
        if status_i < len(statuses) and t >= statuses[status_i]:
            records.append(Record(t, "in", _status_report(buttons)))
            records.append(Record(t + 0.001, "out", wiimote.mode_report()))
            status_i += 1
            t += 0.002
        records.append(Record(t, "in", accel_report(counts[i], buttons)))
    return records


def witmotion_records(g: np.ndarray, rate: float, *, gaps=()) -> list[Record]:
    """0x51 packets (with a zero gyro 0x52 packet after each, as the sensor interleaves them)."""
    gyro = bytes([0x55, 0x52]) + bytes(8)
    gyro += bytes([sum(gyro) & 0xFF])
    return _stream_records([witmotion.accel_packet(*row) + gyro for row in g], rate, gaps)


def csv_records(g: np.ndarray, rate: float, *, gaps=()) -> list[Record]:
    return _stream_records([f"{x:.4f},{y:.4f},{z:.4f}\n".encode() for x, y, z in g], rate, gaps)


def _stream_records(chunks: list[bytes], rate: float, gaps) -> list[Record]:
    records: list[Record] = []
    gaps = sorted(gaps)
    gap_i = 0
    for i, chunk in enumerate(chunks):
        t = i / rate
        if gap_i < len(gaps) and t >= gaps[gap_i][0]:
            g0, g1 = gaps[gap_i]
            if t < g1:
                if not records or not records[-1].event:
                    records.append(Record(g0, None, b"", "gone"))
                continue
            records.append(Record(g1, None, b"", "back"))
            gap_i += 1
        records.append(Record(t, "in", chunk))
    return records


def make_take(g: np.ndarray, device: str, rate: float, *, gaps=(), presses=(), status_at=(),
              bad_calibration: bool = False, note: str = "") -> tuple[dict, list[Record]]:
    """Header and records of a simulated take of (N,3) g at `rate` Hz on `device`."""
    if device == "wiimote":
        header = recording.make_header(
            "hid", device="Nintendo RVL-CNT-01 (simulated)", vendor_id="057e", product_id="0306",
            rate_hz=rate, simulated=True, note=note or None)
        return header, wiimote_records(g, rate, gaps=gaps, presses=presses, status_at=status_at,
                                       bad_calibration=bad_calibration)
    if presses or status_at or bad_calibration:
        raise AnalysisError("--press, --status-at and --bad-calibration are Wii Remote features")
    if device == "witmotion":
        header = recording.make_header("serial", device="WitMotion WT901 (simulated)",
                                       baud=115200, protocol="witmotion", rate_hz=rate,
                                       simulated=True, note=note or None)
        return header, witmotion_records(g, rate, gaps=gaps)
    if device == "csv":
        header = recording.make_header("serial", device="text IMU (simulated)", baud=115200,
                                       protocol="line", units="g", rate_hz=rate, simulated=True,
                                       note=note or None)
        return header, csv_records(g, rate, gaps=gaps)
    raise AnalysisError(f"--as {device!r}: expected one of {DEVICES}")


# ---------------------------------------------------------------------------------------------
# Command line


def _span(text: str, what: str) -> tuple[float, float]:
    m = re.fullmatch(r"(\d*\.?\d+)-(\d*\.?\d+)", text)
    if not m or float(m.group(2)) <= float(m.group(1)):
        raise AnalysisError(f"{what} {text!r}: expected START-END seconds with END > START")
    return float(m.group(1)), float(m.group(2))


def _press(text: str) -> tuple[float, str, float]:
    m = re.fullmatch(r"([^@]+)@(\d*\.?\d+)(?:\+(\d*\.?\d+))?", text)
    if not m:
        raise AnalysisError(f"--press {text!r}: expected BUTTON@SECONDS[+DURATION], e.g. A@1.5")
    _button_bit(m.group(1))
    return float(m.group(2)), m.group(1), float(m.group(3) or 0.2)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "sensor-take", help="simulate an accelerometer take from motion capture",
        description="What an accelerometer at JOINT would have read during the clips, written "
                    "as a recorded take (docs/recording-format.md).")
    p.add_argument("--bvh", action="append", required=True, metavar="FILE[:START-END]",
                   help="clip, with an optional range in seconds (clip.bvh:10-20, clip.bvh:10s-20s); "
                        "repeat to concatenate clips")
    p.add_argument("--joint", required=True,
                   help="joint name, or a role such as right_hand, left_foot, hips, head")
    p.add_argument("--as", dest="device", choices=DEVICES, required=True)
    p.add_argument("--out", required=True, help="take file to write (.jsonl)")
    p.add_argument("--rate", type=float, help="samples per second (default 100)")
    p.add_argument("--smooth", type=float, default=0.04,
                   help="position smoothing sigma in seconds before differencing (0.04)")
    p.add_argument("--gap", action="append", default=[], metavar="START-END",
                   help="seconds the device is away (out of range / unplugged)")
    p.add_argument("--press", action="append", default=[], metavar="BUTTON@T[+DUR]",
                   help="Wii Remote button press, e.g. A@2.0")
    p.add_argument("--status-at", action="append", default=[], type=float, metavar="T",
                   help="Wii Remote sends an unsolicited status report at T seconds")
    p.add_argument("--bad-calibration", action="store_true",
                   help="Wii Remote's first calibration block fails its checksum")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    p.set_defaults(handler=_command)


def _command(args: argparse.Namespace) -> int:
    rate = args.rate or DEFAULT_RATES[args.device]
    if not 1 <= rate <= 1000:
        raise AnalysisError(f"--rate {rate}: expected 1-1000 Hz")
    clips = [parse_clip_spec(text) for text in args.bvh]
    notes: list[str] = []
    g = simulate_force(clips, args.joint, rate, smooth_s=args.smooth, notes=notes)
    for note in notes:
        print(note, file=sys.stderr)
    header, records = make_take(
        g, args.device, rate, gaps=[_span(s, "--gap") for s in args.gap],
        presses=[_press(s) for s in args.press], status_at=args.status_at,
        bad_calibration=args.bad_calibration,
        note=f"joint {args.joint} of " + ", ".join(args.bvh))
    recording.write_take(args.out, header, records)
    norm = np.linalg.norm(g, axis=1)
    summary = {"ok": True, "out": args.out, "samples": int(len(g)),
               "seconds": round(len(g) / rate, 3), "records": len(records),
               "g_min": round(float(norm.min()), 3), "g_median": round(float(np.median(norm)), 3),
               "g_max": round(float(norm.max()), 3)}
    summary["notes"] = notes
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"{args.out}: {summary['samples']} samples ({summary['seconds']} s), |a| "
              f"{summary['g_min']}-{summary['g_max']} g (median {summary['g_median']})")
    return 0
