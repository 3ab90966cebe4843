"""The booted-box test's own parts that run without a VM: the song locator (cross-correlation),
the uhid event layout and report descriptor of the guest's Wii Remote, and its reading of a take."""

from __future__ import annotations

import json
import struct
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "vmtest" / "guest"))

import uhid_wiimote as uw  # noqa: E402
from vmtest.run import locate, recipe_hash  # noqa: E402

TAKE = REPO / "tests" / "data" / "wiimote_wrist_gap.jsonl"


def test_locate_finds_the_offset_of_a_capture_in_noise():
    rng = np.random.default_rng(3)
    song = rng.normal(size=16000 * 6)
    offset = 16000 * 4 + 123  # spans the loop point: 2 s before the end, 1 s after the start
    looped = np.concatenate([song, song])
    capture = 0.3 * looped[offset:offset + 48000] + 0.05 * rng.normal(size=48000)
    score, found = locate(capture, song)
    assert found == offset
    assert score > 0.9


def test_locate_scores_unrelated_audio_low():
    rng = np.random.default_rng(4)
    score, _ = locate(rng.normal(size=8000), rng.normal(size=32000))
    assert score < 0.2


def test_uhid_events_have_the_kernel_struct_size_and_fields():
    # struct uhid_event is packed: u32 type + the largest member, uhid_create2_req (4372 bytes).
    assert uw.EVENT_SIZE == 4376
    create = uw.create_event(0x0306, "Nintendo RVL-CNT-01")
    assert len(create) == uw.EVENT_SIZE
    assert struct.unpack_from("<I", create)[0] == uw.UHID_CREATE2
    rd_size, bus, vendor, product = struct.unpack_from("<HHII", create, 4 + 256)
    assert (bus, vendor, product) == (0x05, 0x057E, 0x0306)
    assert create[280:280 + rd_size] == uw.report_descriptor()
    report = bytes.fromhex("3100009fa286")
    event = uw.input_event(report)
    assert struct.unpack_from("<IH", event) == (uw.UHID_INPUT2, len(report))
    assert event[6:6 + len(report)] == report


def test_report_descriptor_declares_every_report_at_its_length():
    rd = uw.report_descriptor()
    declared = {}
    i = 0
    while i < len(rd):
        if rd[i] == 0x85:
            rid, count, kind = rd[i + 1], rd[i + 3], rd[i + 6]
            declared[rid] = (count, "out" if kind == 0x91 else "in")
            i += 8
        else:
            i += 1
    assert declared[0x12] == (2, "out") and declared[0x17] == (6, "out")
    assert declared[0x31] == (5, "in") and declared[0x21] == (21, "in")
    assert len(declared) == len(uw.OUTPUTS) + len(uw.INPUTS)


def test_take_gives_replies_and_a_timed_stream():
    take = uw.Take(str(TAKE))
    assert take.product == 0x0306
    assert take.status is not None and take.status[0] == 0x20
    assert 0x0016 in take.reads and take.reads[0x0016][0] == 0x21
    times = [t for t, _ in take.stream]
    assert times == sorted(times) and all(r[0] == 0x31 for _, r in take.stream)
    header = json.loads(TAKE.read_text().splitlines()[0])
    assert header["transport"] == "hid"


def test_buttons_only_mode_drops_the_accelerometer():
    report = bytes.fromhex("3160209eef97")
    assert uw.in_mode(report, 0x30) == bytes.fromhex("306020")
    assert uw.in_mode(report, 0x31) == report


def test_image_key_changes_with_the_architecture():
    assert recipe_hash("amd64") != recipe_hash("arm64")


def test_install_steps_are_timed_from_the_stamped_log_slowest_first():
    from vmtest.run import install_steps
    log = "\n".join(["100.0 + apt-get update -q", "101.5 Get:1 http://deb.debian.org bookworm InRelease",
                     "180.0 + python3 -m venv /opt/dancebox", "185.0 + pip install dancebox",
                     "not stamped", "200.5 done"])
    assert install_steps(log) == [(80.0, "apt-get update -q"), (15.5, "pip install dancebox"),
                                  (5.0, "python3 -m venv /opt/dancebox")]
