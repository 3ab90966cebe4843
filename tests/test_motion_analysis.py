"""Motion analysis: Weight Effort, keyframes at known frames, no Euler-wrap spike, weights, cache."""

from __future__ import annotations

import numpy as np
import pytest

from appliance.motion import Motion, load_bvh
from appliance.motion import quaternions as quat
from offline_tools.motion_analysis import (
    MotionSettings, analyse_file, analyse_motion, find_keyframes, joint_weights, weight_effort)


def swinging_arm(fps: float, seconds: float, period: float, amplitude: float = 1.0) -> Motion:
    """Hips, a left arm swinging about Z as amplitude * sin(2 pi t / period), and a hand."""
    t = np.arange(int(round(seconds * fps))) / fps
    angle = amplitude * np.sin(2 * np.pi * t / period)
    rotations = quat.identity((len(t), 3))
    rotations[:, 1] = quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), angle)
    return Motion(joint_names=["Hips", "LeftArm", "LeftHand"], parents=np.array([-1, 0, 1]),
                  offsets=np.array([[0.0, 100.0, 0.0], [20.0, 40.0, 0.0], [30.0, 0.0, 0.0]]),
                  rotations=rotations, root_translation=np.tile([0.0, 100.0, 0.0], (len(t), 1)),
                  frame_time=1.0 / fps, end_site_parents=np.array([2]), end_site_offsets=np.array([[10.0, 0, 0]]),
                  name="swing")


def test_keyframes_at_the_stops_of_a_swing_whatever_the_capture_rate():
    # Speed |A w cos(w t)| is zero at t = period/4 + k period/2: with period 1 s at 40 fps analysis,
    # frames 10, 30, 50, ...; captured at 120 fps, analysed after resampling.
    settings = MotionSettings(fps=40.0)
    analysis = analyse_motion(swinging_arm(120.0, 6.0, 1.0), settings)
    expected = np.arange(10, 240, 20)
    assert len(analysis.keyframes) == len(expected)
    assert np.abs(analysis.keyframes - expected).max() <= 1
    # Intensity of each half swing is the same (mean |speed| * weight), and W peaks mid-swing.
    assert np.allclose(analysis.intensity, analysis.intensity.mean(), rtol=0.05)
    assert analysis.weight_effort[20] > 5 * analysis.weight_effort[10]


def test_rhythm_feature_peaks_on_the_keyframes():
    analysis = analyse_motion(swinging_arm(60.0, 4.0, 1.0), MotionSettings(fps=30.0))
    feature = analysis.rhythm_feature(0.0, 4.0, 100.0)
    assert feature.shape == (400,)
    peaks = [k for k in range(1, 399) if feature[k] > feature[k - 1] and feature[k] >= feature[k + 1] and feature[k] > 0.5]
    assert np.allclose(np.array(peaks) / 100.0, analysis.keyframe_times, atol=0.011)


def test_minimum_spacing_keeps_the_deeper_minimum():
    values = np.ones(100)
    values[40], values[44], values[80] = 0.2, 0.1, 0.3
    keys = find_keyframes(values, 30.0, MotionSettings(min_keyframe_spacing=0.2, min_prominence=0.1))
    assert keys.tolist() == [44, 80]


BVH_ONE_JOINT = """HIERARCHY
ROOT Hips
{{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Spine
  {{
    OFFSET 0 10 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {{
      OFFSET 0 10 0
    }}
  }}
}}
MOTION
Frames: {frames}
Frame Time: 0.0333333
{rows}
"""


def test_no_spike_at_an_euler_wrap(tmp_path):
    # The spine turns at a steady 3 deg per frame through +-180 deg: the Euler channel jumps from
    # 179 to -178, the true speed never changes.
    yaw = (150 + 3 * np.arange(30) + 180) % 360 - 180
    rows = "\n".join(f"0 90 0 0 0 0 10 20 {y:.3f}" for y in yaw)
    path = tmp_path / "wrap.bvh"
    path.write_text(BVH_ONE_JOINT.format(frames=len(yaw), rows=rows))
    motion = load_bvh(path)
    effort = weight_effort(motion)
    assert np.abs(np.diff(yaw)).max() > 300  # the wrap is really in the file
    assert np.allclose(effort, effort[1], rtol=1e-3)


def test_weights_leave_out_fingers_and_helpers_and_compare_across_skeletons(mocap_files):
    cc = load_bvh(next(p for p in mocap_files if "005_" in p.name))
    daz = load_bvh(next(p for p in mocap_files if "_scaled" in p.name))
    for motion in (cc, daz):
        w = joint_weights(motion)
        assert w.sum() == pytest.approx(1.0)
        names = dict(zip(motion.joint_names, w))
        assert all(v == 0 for n, v in names.items() if any(k in n.lower() for k in ("index", "pinky", "eye", "forearmtwist")))
        hand = next(v for n, v in names.items() if n.lower().endswith("l_hand") or n == "lHand")
        assert 0 < hand < w[0]
    # The root carries a similar share on a 100-joint and a 43-joint rig.
    assert joint_weights(cc)[0] == pytest.approx(joint_weights(daz)[0], rel=0.3)


def test_cache_round_trip_and_switch(tmp_path, monkeypatch, modern_bvh):
    monkeypatch.setenv("DANCEBOX_CACHE", str(tmp_path / "cache"))
    fresh = analyse_file(modern_bvh)
    again = analyse_file(modern_bvh)
    assert not fresh.from_cache and again.from_cache
    assert len(list((tmp_path / "cache").glob("motion-*.entry"))) == 1
    np.testing.assert_array_equal(fresh.analysis.keyframes, again.analysis.keyframes)
    np.testing.assert_allclose(fresh.analysis.weight_effort, again.analysis.weight_effort)
    np.testing.assert_allclose(fresh.motion.rotations, again.motion.rotations)
    assert again.family == fresh.family and again.motion.joint_names == fresh.motion.joint_names
    # Other settings are another entry; the switch turns the cache off entirely.
    analyse_file(modern_bvh, MotionSettings(fps=25.0))
    assert len(list((tmp_path / "cache").glob("motion-*.entry"))) == 2
    monkeypatch.setenv("DANCEBOX_CACHE", "off")
    assert not analyse_file(modern_bvh).from_cache
