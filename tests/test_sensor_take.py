"""Simulated takes from real motion capture: physics known answers, then real dancing."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from appliance.errors import AnalysisError
from appliance.motion import load_bvh
from appliance.sensors import take_samples
from offline_tools import sensor_take as st
from offline_tools.cli import main as build_main


def _frozen(motion, frame: int, frames: int = 240):
    """The same pose held for `frames` frames."""
    return replace(motion, rotations=np.repeat(motion.rotations[frame:frame + 1], frames, axis=0),
                   root_translation=np.repeat(motion.root_translation[frame:frame + 1], frames, 0),
                   translations=None if motion.translations is None else
                   np.repeat(motion.translations[frame:frame + 1], frames, axis=0))


@pytest.mark.parametrize("role", ["right_hand", "hips", "head"])
def test_a_held_still_joint_reads_one_g_up_in_its_own_frame(salsa_bvh, role):
    from appliance.motion import find_joint, to_y_up
    from appliance.motion.motion import Motion  # noqa: F401  (type of `motion`)

    motion = to_y_up(load_bvh(salsa_bvh))
    still = _frozen(motion, 300)
    j = find_joint(still, role)
    f = st.specific_force(still, j)
    assert np.allclose(np.linalg.norm(f, axis=1), 1.0, atol=1e-9)
    # rotated back into the world, the reading points straight up
    r = still.world_transforms()[0][:, j]
    world = np.einsum("fab,fb->fa", r, f)
    assert np.allclose(world, [0.0, 1.0, 0.0], atol=1e-9)


def test_held_still_through_the_wii_remote_reads_one_g(tmp_path, modern_bvh):
    from appliance.motion import find_joint, to_y_up

    motion = to_y_up(load_bvh(modern_bvh))
    f = st.specific_force(_frozen(motion, 100, 120), find_joint(motion, "left_hand"))
    header, records = st.make_take(st.resample(f, motion.frame_time, 100.0), "wiimote", 100.0)
    path = tmp_path / "still.jsonl"
    from appliance.sensors import write_take

    write_take(path, header, records)
    got = take_samples(path)
    assert len(got) >= 190
    assert np.allclose(np.linalg.norm(got[:, 1:], axis=1), 1.0, atol=0.02)


def test_a_dancing_wrist_reads_a_plausible_range(tmp_path, salsa_bvh, modern_bvh):
    out = tmp_path / "dance.jsonl"
    assert build_main(["sensor-take", "--bvh", f"{salsa_bvh}:0-4", "--bvh", f"{modern_bvh}",
                       "--joint", "right_hand", "--as", "witmotion", "--out", str(out)]) == 0
    got = take_samples(out)
    norm = np.linalg.norm(got[:, 1:], axis=1)
    assert abs(len(got) / 100.0 - (4.0 + 3.6)) < 0.1  # both clips, concatenated at 100 Hz
    assert 0.85 < np.median(norm) < 1.6  # mostly gravity plus a bit
    assert 1.8 < norm.max() < 12.0  # arms do swing, but no 30 g glitches
    assert norm.min() < 0.8  # and sometimes fall freely-ish
    assert got[:, 1:].std(axis=0).min() > 0.1  # the orientation changes: every axis moves


def test_cli_writes_a_documented_take(tmp_path, salsa_bvh, capsys):
    out = tmp_path / "w.jsonl"
    assert build_main(["sensor-take", "--bvh", f"{salsa_bvh}:1-3", "--joint", "hips", "--as",
                       "wiimote", "--gap", "0.5-0.9", "--press", "A@1.2", "--out", str(out),
                       "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["ok"] and 199 <= summary["samples"] <= 201
    lines = [json.loads(x) for x in out.read_text().splitlines()]
    assert lines[0]["transport"] == "hid" and lines[0]["vendor_id"] == "057e"
    assert {"t": 0.0, "dir": "out", "hex": "1110"} == lines[1]
    assert [x["event"] for x in lines if "event" in x] == ["gone", "back"]
    got = take_samples(out)
    assert 150 <= len(got) <= 165  # 0.4 s away


def test_bad_arguments_are_clear(salsa_bvh):
    with pytest.raises(AnalysisError, match="end"):
        st.parse_clip_spec(f"{salsa_bvh}:3-1")
    with pytest.raises(AnalysisError, match="neither a joint"):
        st.simulate_force([st.ClipSpec(str(salsa_bvh))], "tail", 100.0)
    with pytest.raises(AnalysisError, match="unknown button"):
        st._press("Z@1")
