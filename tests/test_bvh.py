"""BVH reading and writing: the shared library, odd-but-valid files, and every malformed case."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from appliance.motion import BvhError, figure_height, find_joint, load_bvh, save_bvh
from appliance.motion import quaternions as quat
from appliance.motion.bvh import FRAME_TIME_RANGE, parse_bvh
from appliance.motion.skeleton import body_root, rooted_at_body, up_axis


SIMPLE = """HIERARCHY
ROOT Hips
{
  OFFSET 0.0 0.0 0.0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Spine
  {
    OFFSET 0.0 10.0 0.0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0.0 5.0 0.0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.0333333
0.0 90.0 0.0 0.0 0.0 0.0 0.0 0.0 0.0
1.0 90.0 0.0 0.0 0.0 0.0 90.0 0.0 0.0
"""


def write(tmp_path: Path, text: str, name: str = "clip.bvh") -> Path:
    path = tmp_path / name
    path.write_bytes(text.encode())
    return path


# ------------------------------------------------------------------------- the shared library
def test_every_shared_file_loads_with_rigid_bones_and_round_trips(mocap_files, tmp_path):
    assert len(mocap_files) >= 42
    for path in mocap_files:
        motion = load_bvh(path)
        assert motion.num_frames > 100 and motion.num_joints in (43, 100), path.name
        positions = motion.world_positions()
        assert positions.shape == (motion.num_frames, motion.num_joints, 3)
        scale = figure_height(motion)
        bones = np.linalg.norm(positions[:, 1:] - positions[:, motion.parents[1:]], axis=-1)
        assert np.ptp(bones, axis=0).max() < 1e-6 * scale, f"bone lengths change over frames in {path.name}"
        # The dancer stands: the hips are well above the floor in either skeleton family.
        assert positions[:, 0, 1].mean() > 0.3 * scale, f"{path.name}: hips at the floor"
        out = tmp_path / path.name
        save_bvh(motion, out)
        again = load_bvh(out)
        error = np.abs(again.world_positions() - positions).max()
        assert error < 1e-4 * scale, f"{path.name}: round trip moved joints by {error}"


def test_game_exporter_files_load_stand_and_round_trip(shared_data, tmp_path):
    """Bandai Namco's gestures: a dummy ROOT above the hips, 6 channels on every joint, the hips'
    OFFSET holding another rest place. Rigid bones, hips about 93 cm over the floor (Y up, cm),
    and a saved file reads back the same, dummy root and all."""
    files = sorted((shared_data / "gestures" / "bandai_namco").glob("*.bvh"))
    assert len(files) == 10
    for path in files:
        motion = load_bvh(path)
        assert motion.joint_names[:2] == ["joint_Root", "Hips"] and body_root(motion) == 1, path.name
        positions = motion.world_positions()
        bones = np.linalg.norm(positions[:, 1:] - positions[:, motion.parents[1:]], axis=-1)
        assert np.ptp(bones[:, 1:], axis=0).max() < 1e-6, f"bone lengths change over frames in {path.name}"
        body = rooted_at_body(motion)
        assert body.joint_names[0] == "Hips" and body.num_joints == 21 and body.translations is None
        np.testing.assert_allclose(body.world_positions(), positions[:, 1:], atol=1e-6)
        assert up_axis(body) == 1 and 120 < figure_height(motion) == pytest.approx(figure_height(body))
        hips, floor = positions[:, 1, 1], positions[:, 1:, 1].min(axis=1)  # the dummy stays at 0
        assert 84.0 < np.median(hips) < 96.0, f"{path.name}: hips at {np.median(hips):.1f} cm"
        # The toe joints touch down at about 4 cm (a dash leaves the ground between steps).
        assert 0.0 < floor.min() < 8.0 and np.median(floor) < 15.0, f"{path.name}: the toes off the floor"
        out = tmp_path / path.name
        save_bvh(motion, out)
        np.testing.assert_allclose(load_bvh(out).world_positions(), positions, atol=1e-4)
        save_bvh(body, out)
        np.testing.assert_allclose(load_bvh(out).world_positions(), positions[:, 1:], atol=1e-4)


def test_only_a_never_moving_single_child_root_is_folded(tmp_path):
    """A root that moves, or has two children, is the body root; a chain of dummies folds whole."""
    moving = load_bvh(write(tmp_path, SIMPLE))
    assert body_root(moving) == 0 and rooted_at_body(moving) is moving
    dummies = SIMPLE.replace("ROOT Hips\n{\n  OFFSET 0.0 0.0 0.0\n  CHANNELS 6 Xposition Yposition Zposition "
                             "Zrotation Xrotation Yrotation\n",
                             "ROOT Armature\n{\n OFFSET 0 0 0\n CHANNELS 3 Zrotation Xrotation Yrotation\n"
                             "JOINT Root\n{\n OFFSET 5 0 0\n CHANNELS 0\n JOINT Hips\n{\n  OFFSET 0.0 0.0 0.0\n"
                             "  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n")
    dummies = dummies.replace("MOTION", "}\n}\nMOTION")
    lines = dummies.splitlines()
    lines[-2], lines[-1] = "90 0 0 " + lines[-2], "90 0 0 " + lines[-1]
    motion = load_bvh(write(tmp_path, "\n".join(lines) + "\n"))
    assert motion.joint_names == ["Armature", "Root", "Hips", "Spine"] and body_root(motion) == 2
    body = rooted_at_body(motion)
    assert body.joint_names == ["Hips", "Spine"] and list(body.parents) == [-1, 0]
    np.testing.assert_allclose(body.world_positions(include_end_sites=True),
                               motion.world_positions(include_end_sites=True)[:, 2:], atol=1e-9)
    assert find_joint(body, "hips") == 0


def test_position_channels_added_to_offset_are_detected(modern_bvh):
    """CC_Base files keep the hip height in the root OFFSET and small channel values."""
    motion = load_bvh(modern_bvh)
    height = figure_height(motion)
    assert 0.45 * height < motion.root_translation[:, 1].mean() < 0.75 * height
    replaced = load_bvh(modern_bvh, position_mode="replace")
    assert replaced.root_translation[:, 1].mean() < 0.1 * height  # Blender's reading: hips at the floor


def test_position_channels_replacing_offset_are_detected(tmp_path):
    """Exporters that put position channels equal to the OFFSET on every joint (Mixamo style)."""
    text = SIMPLE.replace("CHANNELS 3 Zrotation", "CHANNELS 6 Xposition Yposition Zposition Zrotation")
    text = text.replace("OFFSET 0.0 0.0 0.0\n  CHANNELS 6", "OFFSET 0.0 90.0 0.0\n  CHANNELS 6")
    lines = text.splitlines()
    lines[-2] = "0.0 90.0 0.0 0.0 0.0 0.0 0.0 10.0 0.0 0.0 0.0 0.0"
    lines[-1] = "1.0 90.0 0.0 0.0 0.0 0.0 0.0 10.0 0.0 90.0 0.0 0.0"
    motion = load_bvh(write(tmp_path, "\n".join(lines) + "\n"))
    assert motion.root_translation[0, 1] == pytest.approx(90.0)
    np.testing.assert_allclose(motion.offsets[1], [0, 10, 0])
    assert motion.translations is None  # constant channels fold into the skeleton
    forced = load_bvh(write(tmp_path, "\n".join(lines) + "\n"), position_mode="add")
    assert forced.root_translation[0, 1] == pytest.approx(180.0)


def test_saved_file_reads_the_same_both_ways(modern_bvh, tmp_path):
    motion = load_bvh(modern_bvh)
    out = tmp_path / "out.bvh"
    save_bvh(motion, out)
    added = load_bvh(out, position_mode="add").world_positions()
    replaced = load_bvh(out, position_mode="replace").world_positions()
    np.testing.assert_allclose(added, replaced, atol=1e-9)


# ------------------------------------------------------------------------------- odd but valid
def test_crlf_tabs_blank_lines_scientific_and_lowercase_end_site(tmp_path):
    text = SIMPLE.replace("End Site", "end site").replace("  ", "\t").replace("0.0333333", "3.33333e-2")
    text = text.replace("MOTION\n", "\nMOTION\n\n").replace("\n", "\r\n")
    text = text.replace("1.0 90.0 0.0 0.0 0.0 0.0 90.0", "1E0 9.0e1 0 0 0 0 9e1")
    motion = load_bvh(write(tmp_path, text))
    assert motion.num_frames == 2
    assert motion.frame_time == pytest.approx(1 / 30, rel=1e-4)
    assert motion.end_site_offsets.shape == (1, 3)
    # Frame 1 turns the spine 90 degrees about Z: its end site swings from +Y to -X.
    ends = motion.world_positions(include_end_sites=True)
    np.testing.assert_allclose(ends[1, 2], [1.0 - 5.0, 100.0, 0.0], atol=1e-9)


@pytest.mark.parametrize("order", ["XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"])
def test_every_rotation_order_reads_and_writes(order, tmp_path):
    channels = " ".join(f"{a}rotation" for a in order)
    text = SIMPLE.replace("Zrotation Xrotation Yrotation", channels)
    lines = text.splitlines()
    lines[-1] = "1.0 90.0 0.0 10.0 20.0 30.0 -170.0 80.0 45.0"
    motion = load_bvh(write(tmp_path, "\n".join(lines) + "\n"))
    expected = quat.from_euler(np.radians([-170.0, 80.0, 45.0]), order)
    assert abs(np.sum(motion.rotations[1, 1] * expected)) == pytest.approx(1.0, abs=1e-12)
    out = tmp_path / "again.bvh"
    save_bvh(motion, out)
    np.testing.assert_allclose(load_bvh(out).world_positions(), motion.world_positions(), atol=1e-6)


def test_three_position_channels_only_and_joint_name_with_spaces(tmp_path):
    text = SIMPLE.replace("JOINT Spine", "JOINT Spine Upper").replace(
        "CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation",
        "CHANNELS 3 Xposition Yposition Zposition")
    lines = text.splitlines()
    lines[-2], lines[-1] = "0 90 0 0 0 0", "1 90 0 90 0 0"
    motion = load_bvh(write(tmp_path, "\n".join(lines) + "\n"))
    assert motion.joint_names == ["Hips", "Spine Upper"]
    np.testing.assert_allclose(motion.rotations[:, 0], [[1, 0, 0, 0]] * 2)


def test_angular_speed_ignores_euler_wrap(tmp_path):
    """179 -> -179 degrees is a 2 degree step, not 358."""
    lines = SIMPLE.splitlines()
    lines[-2] = "0 90 0 0 0 0 179.0 0 0"
    lines[-1] = "0 90 0 0 0 0 -179.0 0 0"
    motion = load_bvh(write(tmp_path, "\n".join(lines) + "\n"))
    speed = motion.angular_speed()
    assert speed[1, 1] == pytest.approx(np.radians(2.0) * 30, rel=1e-3)


# ------------------------------------------------------------------------------- malformed
@pytest.mark.parametrize(
    "mutate, message, line",
    [
        (lambda t: t.replace("0.0 0.0 0.0 0.0 0.0 0.0\n1.0", "0.0 0.0 0.0 0.0 0.0\n1.0"),
         "wrong number of values on a frame line: expected 9 (the hierarchy's channel count), found 8", 19),
        (lambda t: t.rsplit("1.0 90.0", 1)[0], "truncated motion block: 'Frames:' declares 2 frames but only 1", None),
        (lambda t: t.replace("Zrotation Xrotation Yrotation\n    End", "Zrotation Xrotation Wobble\n    End"),
         "unknown channel name 'Wobble' on joint 'Spine'", 9),
        (lambda t: t.replace("Frame Time: 0.0333333\n", ""), "expected 'Frame Time:' after MOTION, found '0.0 90.0", 18),
        (lambda t: t.split("Frame Time")[0], "missing 'Frame Time:' line after MOTION", None),
        (lambda t: t.replace("Frames: 2\n", ""), "expected 'Frames:' after MOTION, found '0.0 90.0", 18),
        (lambda t: t.replace("Frame Time: 0.0333333", "Frame Time: 0"), "expected a positive 'Frame Time:'", 18),
        (lambda t: t.replace("1.0 90.0 0.0", "1.0 abc 0.0"), "expected a number in column 2, found 'abc'", 20),
        (lambda t: t.replace("1.0 90.0 0.0", "1.0 nan 0.0"), "expected a finite number in column 2", 20),
        (lambda t: t.replace("OFFSET 0.0 10.0 0.0", "OFFSET 0.0 ten 0.0"),
         "expected OFFSET y of joint 'Spine' (a number), found 'ten'", 8),
        (lambda t: t.split("MOTION")[0], "expected a MOTION section after the hierarchy", None),
        (lambda t: t.replace("HIERARCHY", "HIERARCH"), "expected 'HIERARCHY', found 'HIERARCH'", 1),
        (lambda t: t.replace("    }\n  }\n}", "    }\n  }\n"), "expected 'OFFSET', 'CHANNELS', 'JOINT', 'End Site' or '}' but the hierarchy ends", None),
        (lambda t: "", "expected 'HIERARCHY' but the file is empty", 1),
        # Found by fuzzing: each raised something other than BvhError, or read nonsense.
        (lambda t: t.replace("CHANNELS 3", "CHANNELS ³"), "expected a channel count of 0 to 6 after CHANNELS, found '³'", 9),
        (lambda t: t.replace("CHANNELS 3", "CHANNELS 9"), "expected a channel count of 0 to 6", 9),
        (lambda t: t.replace("Frames: 2", "Frames: ٢"), "expected a whole number after 'Frames:', found '٢'", 17),
        (lambda t: t.replace("0.0333333", "1e-320"), "expected a positive 'Frame Time:' of 0.0001 to 10 seconds", 18),
        (lambda t: t.replace("0.0333333", "1e308"), "found '1e308'", 18),
        (lambda t: t.replace("1.0 90.0 0.0", "1.0 ٩0.0 0.0"), "expected a number in column 2, found '٩0.0'", 20),
        (lambda t: t.replace("1.0 90.0 0.0", "1.0 1e300 0.0"), "within +-1e+09 in column 2", 20),
        (lambda t: t.replace("OFFSET 0.0 10.0 0.0", "OFFSET 0.0 1e400 0.0"), "(a finite number within", 8),
        (lambda t: t.replace("    End Site", "    CHANNELS 0\n    End Site"), "a second CHANNELS line in joint 'Spine'", 10),
        (lambda t: t.replace("Zrotation Xrotation Yrotation\n    End", "Zrotation Xrotation Zposition\n    End"),
         "joint 'Spine' has rotation channels 'ZX'", 9),
    ],
)
def test_malformed_files_name_file_line_and_expectation(tmp_path, mutate, message, line):
    path = write(tmp_path, mutate(SIMPLE), "broken.bvh")
    with pytest.raises(BvhError) as info:
        load_bvh(path)
    text = str(info.value)
    assert message in text
    assert text.startswith(str(path))
    if line is not None:
        assert info.value.line == line, text


def test_missing_file_is_a_bvh_error(tmp_path):
    with pytest.raises(BvhError, match="cannot read the file"):
        load_bvh(tmp_path / "nope.bvh")


def test_binary_garbage_is_a_bvh_error(tmp_path):
    path = tmp_path / "garbage.bvh"
    path.write_bytes(np.random.default_rng(1).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    with pytest.raises(BvhError):
        load_bvh(path)


def test_batched_kinematics_agree_with_the_matrix_path(salsa_bvh, modern_bvh):
    for path in (salsa_bvh, modern_bvh):
        motion = load_bvh(path).slice(0, 200)
        np.testing.assert_allclose(motion.world_positions(), motion.world_transforms()[1],
                                   atol=1e-9 * figure_height(motion))


def test_a_byte_order_mark_is_accepted(tmp_path):
    plain = load_bvh(write(tmp_path, SIMPLE))
    path = tmp_path / "bom.bvh"
    path.write_bytes(b"\xef\xbb\xbf" + SIMPLE.encode())
    np.testing.assert_array_equal(load_bvh(path).world_positions(), plain.world_positions())


def test_a_chain_thousands_of_joints_deep_reads_and_writes(tmp_path):
    """No recursion: 5000 nested joints (the recursive reader died at about 1000) read, save and
    read back; cut off, the same file is a BvhError naming where the hierarchy ends."""
    depth = 5000
    joint = "JOINT j{}\n{{\nOFFSET 0 1 0\nCHANNELS 3 Zrotation Xrotation Yrotation\n"
    text = ("HIERARCHY\nROOT r\n{\nOFFSET 0 0 0\nCHANNELS 3 Zrotation Xrotation Yrotation\n"
            + "".join(joint.format(k) for k in range(depth)) + "}\n" * (depth + 1)
            + "MOTION\nFrames: 1\nFrame Time: 0.04\n" + " ".join(["5"] * 3 * (depth + 1)) + "\n")
    motion = load_bvh(write(tmp_path, text))
    assert motion.num_joints == depth + 1 and motion.parents[-1] == depth - 1
    save_bvh(motion, tmp_path / "again.bvh")
    np.testing.assert_allclose(load_bvh(tmp_path / "again.bvh").world_positions(), motion.world_positions(), atol=1e-6)
    with pytest.raises(BvhError, match="but the hierarchy ends") as info:
        load_bvh(write(tmp_path, text.split("}\n" * 20)[0] + "\nMOTION\n", "cut.bvh"))
    assert info.value.line is not None


@pytest.mark.parametrize("value", [FRAME_TIME_RANGE[0], FRAME_TIME_RANGE[1]])
def test_frame_times_at_the_ends_of_the_range_read_and_resample(tmp_path, value):
    motion = load_bvh(write(tmp_path, SIMPLE.replace("0.0333333", repr(value))))
    assert motion.frame_time == value
    assert motion.resampled(30.0).num_frames >= 2


def test_fuzzed_shared_files_raise_only_bvh_error(shared_data):
    """A few hundred inputs of bench/fuzz_bvh.py (mutated files of all three families, another seed
    than the bench's): every one reads and prepares, or raises BvhError."""
    import warnings

    from bench_modules import bench_module

    fuzz_bvh = bench_module("fuzz_bvh")
    with warnings.catch_warnings():
        found, examples, tried = fuzz_bvh.run_range((fuzz_bvh.seed_texts(shared_data), 12, 0, 300))
    readable = found.pop("ok", 0)
    assert tried == 300 and not found, examples
    assert readable > 30  # the mutations leave enough files readable to exercise the motion too


def test_parse_bvh_reads_bytes_like_the_file(tmp_path):
    path = write(tmp_path, SIMPLE)
    np.testing.assert_array_equal(parse_bvh(SIMPLE.encode(), str(path)).world_positions(),
                                  load_bvh(path).world_positions())
