"""The booted-box test's own parts that run without a VM: the song locator (cross-correlation)
and the sound-against-clock comparison, the uhid event layout and report descriptor of the
guest's Wii Remote and its reading of a take, the image keys and recipes."""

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


def _song_with_gap(rng, rate, start_s, gap_at_s, gap_s, seconds):
    """A capture of a looping noise 'song' from start_s, with gap_s of silence inserted at
    gap_at_s (an underrun: the sound stops, then goes on from where it was)."""
    song = rng.normal(size=rate * 20)
    looped = np.concatenate([song, song])
    begin = int(start_s * rate)
    before = looped[begin:begin + int(gap_at_s * rate)]
    after = looped[begin + len(before):begin + len(before) + int((seconds - gap_at_s - gap_s) * rate)]
    return song, np.concatenate([before, np.zeros(int(gap_s * rate)), after])


def test_sync_lags_hold_the_sound_against_the_clock_at_the_same_moment():
    from vmtest.run import sync_lags
    rng = np.random.default_rng(5)
    rate, t1 = 4000, 1000.0
    song, capture = _song_with_gap(rng, rate, start_s=3.0, gap_at_s=2.0, gap_s=0.5, seconds=8)

    def clock(t):  # the daemon's song clock: it pauses with the sound during the underrun
        return 3.0 + min(t, 2.0) + max(t - 2.5, 0.0)
    statuses = [{"published_at": t1 + t, "position": clock(t)} for t in np.arange(0.3, 8.0, 0.45)]
    lags = sync_lags(capture, song, rate, t1, statuses)
    assert len(lags) >= 8
    assert max(abs(x) for x in lags) < 0.01
    # Extrapolating the clock from before the capture reads the same sound as 0.5 s late.
    k = 5
    score, offset = locate(capture[k * rate:(k + 1) * rate], song)
    assert score > 0.8 and abs((offset / rate - k - clock(0.0)) + 0.5) < 0.01


def test_sync_lags_see_a_clock_ahead_of_the_sound_and_skip_the_silence():
    from vmtest.run import sync_lags
    rng = np.random.default_rng(6)
    rate, t1 = 4000, 50.0
    song, capture = _song_with_gap(rng, rate, start_s=18.0, gap_at_s=3.0, gap_s=1.5, seconds=8)
    ahead = 0.4
    statuses = [{"published_at": t1 + t, "position": (18.0 + t + ahead) % 20.0} for t in (1.0, 2.0)]
    statuses.append({"published_at": t1 + 3.75, "position": 21.0})  # inside the gap: no sound to compare
    lags = sync_lags(capture, song, rate, t1, statuses)
    assert len(lags) == 2  # across the loop point, and not the status made in the silence
    assert all(abs(x + ahead) < 0.01 for x in lags)


def test_image_keys_move_only_with_their_own_recipe(tmp_path, monkeypatch):
    import shutil
    import vmtest.run as run
    recipes = tmp_path / "vmtest"
    shutil.copytree(REPO / "vmtest", recipes, ignore=shutil.ignore_patterns("__pycache__"))
    monkeypatch.setattr(run, "HERE", recipes)
    amd64, arm64 = run.recipe_hash("amd64"), run.recipe_hash("arm64")
    with open(recipes / "guest" / "second_stage.sh", "a") as handle:
        handle.write("# changed\n")
    assert run.recipe_hash("amd64") == amd64  # the cached amd64 image stays valid
    assert run.recipe_hash("arm64") != arm64
    with open(recipes / "build_image.sh", "a") as handle:
        handle.write("# changed\n")  # the package lists both images are made from
    assert run.recipe_hash("amd64") != amd64 and run.recipe_hash("arm64") != arm64


def test_the_arm64_recipe_reads_the_package_lists_of_the_amd64_one():
    import subprocess
    script = REPO / "vmtest" / "build_image_arm64.sh"
    # The same extraction the script makes, run alone: both lists, the kernel named for arm64.
    extract = subprocess.run(["bash", "-c", 'KERNEL=linux-image-arm64; eval "$(sed -n \'/^PACKAGES=(/,/^)/p;'
                              ' /^BOX_PACKAGES=(/,/^)/p\' "$1")"; echo "${PACKAGES[*]}"; echo "${BOX_PACKAGES[*]}"',
                              "_", str(REPO / "vmtest" / "build_image.sh")], capture_output=True, text=True, check=True)
    packages, box_packages = extract.stdout.splitlines()
    assert "linux-image-arm64" in packages.split() and "openssh-server" in packages.split()
    assert "python3-systemd" in box_packages.split()
    assert "sed -n '/^PACKAGES=(/,/^)/p; /^BOX_PACKAGES=(/,/^)/p'" in script.read_text()


def test_vm_scripts_pass_shellcheck():
    import shutil
    import subprocess
    import pytest
    if shutil.which("shellcheck") is None:
        pytest.skip("shellcheck not installed")
    scripts = [REPO / "vmtest" / "build_image.sh", REPO / "vmtest" / "build_image_arm64.sh",
               REPO / "vmtest" / "guest" / "second_stage.sh"]
    proc = subprocess.run(["shellcheck", "-S", "warning", *map(str, scripts)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout
