"""Generators of motion and music the product has not seen, made from the shared data.

dancebox is scored on held-out songs and capture with other skeletons, frame rates, units and
up axes. Each generator here takes shared data (a :class:`Motion`, a decoded song) and writes a file
a real exporter could have written: Mixamo (position channels on every joint that restate the
OFFSET, the "replace" reading), game pipelines (a dummy root above the hips, 6 channels on every
joint, Bandai Namco style), CMU's original naming with a different Euler order per joint, a
Z-up world, other frame rates, inches or millimetres, a leading T-pose; songs at other rates, channel
counts and containers, with leading silence, in 3/4, very slow or very fast.

Skeleton edits are exact: a joint is dropped only when its rotation never changes (its offset then
folds into its children), and an inserted joint has identity rotation, so every remaining joint
keeps its world position frame for frame. That lets the tests compare a variant with its source.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from appliance.motion import Motion, load_bvh, save_bvh
from appliance.motion import quaternions as quat
from appliance.motion.skeleton import children_of, end_sites_by_joint

MIXAMO_PREFIX = "mixamorig:"


# ------------------------------------------------------------------------------ skeleton edits
@dataclass
class _Joint:
    """One joint while a skeleton is being edited; ``rotations`` is ``(F, 4)``."""

    name: str
    parent: int
    offset: np.ndarray
    rotations: np.ndarray
    order: str
    ends: list[np.ndarray]


def _joints_of(motion: Motion) -> list[_Joint]:
    joints = [_Joint(n, int(p), motion.offsets[j].copy(), motion.rotations[:, j].copy(),
                     motion.rotation_orders[j], []) for j, (n, p) in enumerate(zip(motion.joint_names, motion.parents))]
    for parent, offset in zip(motion.end_site_parents, motion.end_site_offsets):
        joints[int(parent)].ends.append(np.asarray(offset, dtype=float).copy())
    return joints


def _motion_of(joints: list[_Joint], like: Motion) -> Motion:
    """A Motion from edited joints (kept in an order where parents come before children)."""
    order: list[int] = []

    def visit(j: int) -> None:
        order.append(j)
        for c, joint in enumerate(joints):
            if joint.parent == j:
                visit(c)

    visit(next(j for j, joint in enumerate(joints) if joint.parent < 0))
    new_index = {old: new for new, old in enumerate(order)}
    ends = [(new_index[j], e) for j in order for e in joints[j].ends]
    return replace(
        like,
        joint_names=[joints[j].name for j in order],
        parents=np.array([new_index[joints[j].parent] if joints[j].parent >= 0 else -1 for j in order]),
        offsets=np.array([joints[j].offset for j in order]),
        rotations=np.stack([joints[j].rotations for j in order], axis=1),
        translations=None,
        end_site_parents=np.array([p for p, _ in ends], dtype=np.int64),
        end_site_offsets=np.array([e for _, e in ends]).reshape(-1, 3),
        rotation_orders=[joints[j].order for j in order],
    )


def edit_skeleton(motion: Motion, names: dict[str, str | None], *,
                  inserts: tuple[tuple[str, str, str], ...] = (),
                  end_site_joints: dict[str, str] | None = None,
                  end_sites: dict[str, tuple[float, float, float]] | None = None) -> Motion:
    """Rename, drop, insert and extend joints of ``motion`` without changing where any joint goes.

    Parameters
    ----------
    names : dict
        Old name -> new name; ``None`` drops the joint. A dropped joint with children must have a
        constant rotation (it folds into the children); a dropped leaf takes its subtree with it.
        Joints not named keep their name.
    inserts : tuple of (new, parent, child)
        A joint with identity rotation placed halfway along the bone from ``parent`` to ``child``
        (new names).
    end_site_joints : dict, optional
        Joint (new name) -> name of a joint created at the joint's first End Site, with identity
        rotation and an End Site a third as long beyond it (a foot's End Site becomes a toe).
    end_sites : dict, optional
        Joint (new name) -> End Site offset to add (a head top, a hand tip).
    """
    joints = _joints_of(motion)
    alive = [True] * len(joints)
    for j in range(len(joints) - 1, -1, -1):  # children first, so leaf chains go whole
        new = names.get(joints[j].name, joints[j].name)
        if new is not None:
            joints[j].name = new
            continue
        children = [c for c, joint in enumerate(joints) if alive[c] and joint.parent == j]
        if children:
            spread = quat.qangle(quat.qmul(quat.qconj(joints[j].rotations[:1]), joints[j].rotations)).max()
            if spread > 1e-6:
                raise ValueError(f"cannot drop {joints[j].name}: it rotates ({np.degrees(spread):.1f} deg)")
            rest = joints[j].rotations[0]
            for c in children:
                joints[c].parent = joints[j].parent
                joints[c].offset = joints[j].offset + quat.qrot(rest, joints[c].offset)
                joints[c].rotations = quat.qmul(rest[None], joints[c].rotations)
        alive[j] = False
    keep = [j for j in range(len(joints)) if alive[j]]
    remap = {old: new for new, old in enumerate(keep)}
    frames = motion.num_frames
    edited = [replace(joints[j], parent=remap.get(joints[j].parent, -1)) for j in keep]
    by_name = {joint.name: i for i, joint in enumerate(edited)}
    for new, parent, child in inserts:
        p, c = by_name[parent], by_name[child]
        half = edited[c].offset / 2
        edited.append(_Joint(new, p, half.copy(), quat.identity((frames,)), edited[c].order, []))
        edited[c].parent, edited[c].offset = len(edited) - 1, half.copy()
        by_name[new] = len(edited) - 1
    for owner, new in (end_site_joints or {}).items():
        joint = edited[by_name[owner]]
        tip = joint.ends.pop(0)
        edited.append(_Joint(new, by_name[owner], tip, quat.identity((frames,)), joint.order, [tip / 3]))
        by_name[new] = len(edited) - 1
    for owner, offset in (end_sites or {}).items():
        edited[by_name[owner]].ends.append(np.asarray(offset, dtype=float))
    return _motion_of(edited, motion)


def _daz_side_map(template: dict[str, str]) -> dict[str, str]:
    """Daz ``l``/``r`` names -> names built from ``template`` (``{side}`` = Left/Right)."""
    out = {}
    for letter, side in (("l", "Left"), ("r", "Right")):
        for daz, new in template.items():
            out[letter + daz] = new.format(side=side)
    return out


def mixamo_from_daz(motion: Motion) -> Motion:
    """A Daz/SecondLife clip on Mixamo's skeleton: ``mixamorig:`` names, buttocks folded, toes, cm."""
    names = {"hip": "Hips", "abdomen": "Spine", "chest": "Spine1", "neck": "Neck", "head": "Head",
             "leftEye": "LeftEye", "rightEye": "RightEye"}
    names.update(_daz_side_map({
        "Collar": "{side}Shoulder", "Shldr": "{side}Arm", "ForeArm": "{side}ForeArm", "Hand": "{side}Hand",
        "Thumb1": "{side}HandThumb1", "Thumb2": "{side}HandThumb2", "Index1": "{side}HandIndex1",
        "Index2": "{side}HandIndex2", "Mid1": "{side}HandMiddle1", "Mid2": "{side}HandMiddle2",
        "Ring1": "{side}HandRing1", "Ring2": "{side}HandRing2", "Pinky1": "{side}HandPinky1",
        "Pinky2": "{side}HandPinky2", "Thigh": "{side}UpLeg", "Shin": "{side}Leg", "Foot": "{side}Foot"}))
    names = {k: MIXAMO_PREFIX + v for k, v in names.items()}
    names.update({"lButtock": None, "rButtock": None})
    edited = edit_skeleton(motion, names, end_site_joints={
        MIXAMO_PREFIX + "LeftFoot": MIXAMO_PREFIX + "LeftToeBase",
        MIXAMO_PREFIX + "RightFoot": MIXAMO_PREFIX + "RightToeBase"})
    return rescaled(edited, 100.0)


def cmu_from_daz(motion: Motion, orders: tuple[str, ...] = ("XYZ", "YZX", "ZYX", "XZY", "YXZ", "ZXY")) -> Motion:
    """A Daz clip with CMU's original names (LowerBack, Spine, Spine1, LHipJoint, ...), no fingers or
    eyes, toes from the foot End Sites, and Euler orders cycling through ``orders`` joint by joint."""
    names = {"hip": "Hips", "abdomen": "LowerBack", "chest": "Spine1", "neck": "Neck", "head": "Head",
             "leftEye": None, "rightEye": None}
    names.update(_daz_side_map({"Collar": "{side}Shoulder", "Shldr": "{side}Arm", "ForeArm": "{side}ForeArm",
                                "Hand": "{side}Hand", "Thigh": "{side}UpLeg", "Shin": "{side}Leg",
                                "Foot": "{side}Foot"}))
    for letter in "lr":
        names[letter + "Buttock"] = letter.upper() + "HipJoint"
        for finger in ("Thumb", "Index", "Mid", "Ring", "Pinky"):
            names[f"{letter}{finger}1"] = names[f"{letter}{finger}2"] = None
    height = float(np.ptp(motion.world_positions()[0, :, 1]))
    edited = edit_skeleton(
        motion, names, inserts=(("Spine", "LowerBack", "Spine1"),),
        end_site_joints={"LeftFoot": "LeftToeBase", "RightFoot": "RightToeBase"},
        end_sites={"Head": (0.0, 0.1 * height, 0.0), "LeftHand": (0.05 * height, 0, 0),
                   "RightHand": (-0.05 * height, 0, 0)})
    return replace(edited, rotation_orders=[orders[j % len(orders)] for j in range(edited.num_joints)])


# --------------------------------------------------------------------------- whole-clip edits
def rescaled(motion: Motion, factor: float) -> Motion:
    """Every length times ``factor`` (units change: m -> cm is 100, m -> inches 1 / 0.0254)."""
    return replace(motion, offsets=motion.offsets * factor, root_translation=motion.root_translation * factor,
                   translations=None if motion.translations is None else motion.translations * factor,
                   end_site_offsets=motion.end_site_offsets * factor)


def z_up(motion: Motion) -> Motion:
    """The same dance in a Z-up world, rest pose included (as a Z-up exporter writes it).

    Every joint's frame is conjugated by the rotation that takes +Y to +Z, so world positions are
    the source's rotated, and the rest pose's legs lie along -Z.
    """
    q = quat.from_axis_angle(np.array([1.0, 0.0, 0.0]), np.array(np.pi / 2))  # +Y -> +Z
    rotations = quat.qmul(quat.qmul(q, motion.rotations), quat.qconj(q))
    return replace(motion, offsets=quat.qrot(q, motion.offsets), rotations=rotations,
                   root_translation=quat.qrot(q, motion.root_translation),
                   end_site_offsets=quat.qrot(q, motion.end_site_offsets).reshape(-1, 3))


def with_leading_tpose(motion: Motion, seconds: float = 1.0, blend_seconds: float = 0.4) -> Motion:
    """The clip preceded by ``seconds`` of the rest pose (identity rotations, feet on the floor) and a
    ``blend_seconds`` slerp into the dance, as capture sessions start."""
    hold = int(round(seconds * motion.fps))
    blend = max(1, int(round(blend_seconds * motion.fps)))
    rest = replace(motion, rotations=quat.identity((1, motion.num_joints)), root_translation=np.zeros((1, 3)),
                   translations=None)
    rest_positions = rest.world_positions()[0]
    floor = motion.world_positions()[:, :, 1].min(axis=1).mean()
    start = motion.root_translation[0].copy()
    start[1] = floor - rest_positions[:, 1].min()  # standing on the dance's floor
    first = motion.rotations[0]
    t = (np.arange(blend) + 1) / (blend + 1)
    blended = quat.slerp(np.broadcast_to(quat.identity((motion.num_joints,)), first.shape), first, t[:, None, None])
    rotations = np.concatenate([quat.identity((hold, motion.num_joints)), blended, motion.rotations])
    root = np.concatenate([np.tile(start, (hold, 1)),
                           start + (motion.root_translation[0] - start) * t[:, None], motion.root_translation])
    return replace(motion, rotations=rotations, root_translation=root, translations=None)


def clip(motion: Motion, start_s: float, seconds: float) -> Motion:
    """``seconds`` of ``motion`` from ``start_s``."""
    a = int(round(start_s * motion.fps))
    return motion.slice(a, min(motion.num_frames, a + int(round(seconds * motion.fps))))


# -------------------------------------------------------------------------------- BVH writers
def save_bvh_positions_everywhere(motion: Motion, path: str | os.PathLike, precision: int = 6) -> None:
    """Write BVH as Mixamo and Blender do: 6 channels on every joint, each joint's position channels
    restating its OFFSET, and the root's OFFSET holding its first-frame position while its channels
    hold the whole position (the "replace" reading; the "add" reading would float the dancer)."""
    children = children_of(motion.parents)
    ends = end_sites_by_joint(motion)
    fmt = f"{{:.{precision}f}}"
    lines, columns = ["HIERARCHY"], []

    def write(j: int, depth: int) -> None:
        pad = "\t" * depth
        lines.append(f"{pad}{'ROOT' if j == 0 else 'JOINT'} {motion.joint_names[j]}")
        lines.append(pad + "{")
        offset = motion.root_translation[0] if j == 0 else motion.offsets[j]
        lines.append(pad + "\tOFFSET " + " ".join(fmt.format(v) for v in offset))
        order = motion.rotation_orders[j]
        lines.append(pad + "\tCHANNELS 6 Xposition Yposition Zposition " + " ".join(f"{a}rotation" for a in order))
        position = motion.root_translation if j == 0 else np.broadcast_to(motion.offsets[j], (motion.num_frames, 3))
        columns.extend([position, np.degrees(np.unwrap(quat.to_euler(motion.rotations[:, j], order), axis=0))])
        for c in children[j]:
            write(c, depth + 1)
        for end in ends.get(j, []):
            lines.extend([pad + "\tEnd Site", pad + "\t{",
                          pad + "\t\tOFFSET " + " ".join(fmt.format(v) for v in end), pad + "\t}"])
        lines.append(pad + "}")

    write(0, 0)
    lines += ["MOTION", f"Frames: {motion.num_frames}", f"Frame Time: {motion.frame_time:.7f}"]
    table = np.concatenate(columns, axis=1)
    row = " ".join([f"%.{precision}f"] * table.shape[1])
    Path(path).write_text("\n".join(lines) + "\n" + "\n".join(row % tuple(r) for r in table) + "\n")


def save_bvh_game_exporter(motion: Motion, path: str | os.PathLike, precision: int = 6) -> None:
    """Write BVH as game pipelines do (Bandai Namco's dataset, many Unity and Unreal exporters): a
    dummy ROOT ``joint_Root`` (zero OFFSET, never moving) above the body, 6 channels on every joint
    (``Zrotation Xrotation Yrotation``), each joint's position channels restating its OFFSET, and
    the body root's channels holding its place while its OFFSET holds another rest place (three
    figure heights behind, as Bandai Namco's hips hold Z = -452 cm)."""
    from appliance.motion import figure_height

    children = children_of(motion.parents)
    ends = end_sites_by_joint(motion)
    fmt = f"{{:.{precision}f}}"
    rest_place = motion.root_translation[0] + np.array([0.0, 0.0, -3.0 * figure_height(motion)])
    channels = "CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation"
    lines = ["HIERARCHY", "ROOT joint_Root", "{", "\tOFFSET 0 0 0", "\t" + channels]
    columns = [np.zeros((motion.num_frames, 6))]

    def write(j: int, depth: int) -> None:
        pad = "\t" * depth
        lines.extend([f"{pad}JOINT {motion.joint_names[j]}", pad + "{"])
        offset = rest_place if j == 0 else motion.offsets[j]
        lines.extend([pad + "\tOFFSET " + " ".join(fmt.format(v) for v in offset), pad + "\t" + channels])
        position = motion.root_translation if j == 0 else np.broadcast_to(motion.offsets[j], (motion.num_frames, 3))
        columns.extend([position, np.degrees(np.unwrap(quat.to_euler(motion.rotations[:, j], "ZXY"), axis=0))])
        for c in children[j]:
            write(c, depth + 1)
        for end in ends.get(j, []):
            lines.extend([pad + "\tEnd Site", pad + "\t{",
                          pad + "\t\tOFFSET " + " ".join(fmt.format(v) for v in end), pad + "\t}"])
        lines.append(pad + "}")

    write(0, 1)
    lines += ["}", "MOTION", f"Frames: {motion.num_frames}", f"Frame Time: {motion.frame_time:.7f}"]
    table = np.concatenate(columns, axis=1)
    row = " ".join([f"%.{precision}f"] * table.shape[1])
    Path(path).write_text("\n".join(lines) + "\n" + "\n".join(row % tuple(r) for r in table) + "\n")


BROKEN_BVH = "HIERARCHY\nROOT Hips\n{\n\tOFFSET 0 0 0\n\tCHANNELS 6 Xposition Yposition Zposition\n"


# ------------------------------------------------------------------------------ motion variants
@dataclass(frozen=True)
class MotionVariant:
    """A library folder written by :func:`write_motion_variant` and what a reader must find in it."""

    name: str
    folder: Path
    convention: str          # family prefix expected: daz, cc_base, mixamo, cmu
    fps: float               # frame rate written in the files
    joints: int
    height: float            # figure height in the files' units (for the floor/standing checks)
    files: int
    broken: int = 0          # files that must be reported as errors
    skeleton: str | None = None  # --skeleton choice for a mixed library


def source_clips(data: Path, family: str, seconds: float = 12.0) -> list[Motion]:
    """Two short cuts of shared clips of one family (``daz`` or ``cc_base``), for small libraries."""
    if family == "daz":
        picks = [("cmu_60_61_salsa/60_01_scaled.bvh", 2.0), ("cmu_60_61_salsa/61_03_scaled.bvh", 2.0)]
    else:
        picks = [("cmu_005_modern_dance/005_18.bvh", 0.0), ("cmu_005_modern_dance/005_04.bvh", 0.0)]
    out = []
    for rel, start in picks:
        motion = clip(load_bvh(data / "mocap" / rel), start, seconds)
        out.append(replace(motion, name=Path(rel).stem))
    return out


def write_motion_variant(name: str, data: Path, root: Path) -> MotionVariant:
    """Write the library of variant ``name`` (see :data:`MOTION_VARIANTS`) under ``root / name``."""
    from appliance.motion import figure_height

    folder = root / name
    folder.mkdir(parents=True, exist_ok=True)
    family = "cc_base" if name in ("z_up_cc", "millimetres_cc") else "daz"
    sources = source_clips(data, family)
    writer = save_bvh
    broken = 0
    skeleton = None
    if name == "mixamo":
        clips, convention, writer = [mixamo_from_daz(m) for m in sources], "mixamo", save_bvh_positions_everywhere
    elif name == "game_exporter":
        clips, convention, writer = [rescaled(m, 100.0) for m in sources], "daz", save_bvh_game_exporter
    elif name == "cmu_orders":
        clips, convention = [cmu_from_daz(m) for m in sources], "cmu"
    elif name == "z_up_cc":
        clips, convention = [z_up(m) for m in sources], "cc_base"
    elif name.startswith("fps_"):
        fps = float(name.split("_")[1])
        clips, convention = [m.resampled(fps) for m in sources], "daz"
    elif name == "inches":
        clips, convention = [rescaled(m, 1 / 0.0254) for m in sources], "daz"
    elif name == "millimetres_cc":
        clips, convention = [rescaled(m, 10.0) for m in sources], "cc_base"
    elif name == "tpose_start":
        clips, convention = [with_leading_tpose(m) for m in sources], "daz"
    elif name == "mixed_broken":
        others = source_clips(data, "cc_base", seconds=6.0)[:1]
        clips, convention, skeleton = sources + others, "daz", "daz"
        (folder / "broken.bvh").write_text(BROKEN_BVH)
        broken = 1
    else:
        raise KeyError(f"unknown motion variant {name!r}; variants are {', '.join(MOTION_VARIANTS)}")
    for motion in clips:
        writer(motion, folder / f"{motion.name}.bvh")
    first = clips[0]
    return MotionVariant(name=name, folder=folder, convention=convention, fps=first.fps, joints=first.num_joints,
                         height=figure_height(first), files=len(clips), broken=broken, skeleton=skeleton)


MOTION_VARIANTS = ("mixamo", "game_exporter", "cmu_orders", "z_up_cc", "fps_120", "fps_30", "fps_24", "fps_100", "inches",
                   "millimetres_cc", "tpose_start", "mixed_broken")


# ------------------------------------------------------------------------------- song variants
def click_track(bpm: float, seconds: float, sr: int = 22050, meter: int = 4, seed: int = 0) -> np.ndarray:
    """A drum-and-bass pattern at ``bpm``: kick on the downbeat, snare on the others, hats between,
    a bass note that changes every bar (so bars and phrases exist). Mono float32 ``(N,)``."""
    rng = np.random.default_rng(seed)
    n = int(seconds * sr)
    y = np.zeros(n)
    period = 60.0 / bpm
    t = np.arange(int(0.25 * sr)) / sr
    kick = np.sin(2 * np.pi * (50 + 80 * np.exp(-t * 30)) * t) * np.exp(-t * 12)
    snare = rng.standard_normal(len(t)) * np.exp(-t * 25) * 0.5
    hat = rng.standard_normal(len(t)) * np.exp(-t * 80) * 0.2
    notes = (55.0, 65.4, 73.4, 49.0)
    for beat, start in enumerate(np.arange(0, seconds, period)):
        i = int(start * sr)
        sound = kick if beat % meter == 0 else snare + 0.4 * kick
        y[i:i + len(t)] += sound[:n - i]
        j = int((start + period / 2) * sr)
        if j < n:
            y[j:j + len(t)] += hat[:n - j]
        if beat % meter == 0:
            length = min(n - i, int(period * meter * sr))
            tt = np.arange(length) / sr
            y[i:i + length] += 0.25 * np.sin(2 * np.pi * notes[(beat // meter) % 4] * tt)
    return (0.8 * y / np.abs(y).max()).astype(np.float32)


@dataclass(frozen=True)
class SongVariant:
    name: str
    path: Path
    bpm: float | None        # true tempo when known (synthetic tracks)
    meter: int | None = None
    silence: float = 0.0     # seconds of silence at the start


SONG_VARIANTS = ("mono_8k_wav", "stereo_48k_flac", "mp3", "silence_20s", "waltz_ogg", "slow_60bpm", "fast_180bpm")


def _excerpt(data: Path, seconds: float, sr: int) -> np.ndarray:
    """``seconds`` of a shared song, stereo ``(N, 2)`` float32 at ``sr`` (for format variants)."""
    import librosa
    import soundfile

    y, rate = soundfile.read(data / "music" / "gtzan" / "disco.00004.wav", dtype="float32", always_2d=True)
    y = y[: int(seconds * rate)]
    if rate != sr:
        y = librosa.resample(y.T, orig_sr=rate, target_sr=sr).T
    if y.shape[1] == 1:  # make a real stereo image: the right channel a little delayed
        y = np.concatenate([y, np.roll(y, int(0.0007 * sr))], axis=1)
    return np.ascontiguousarray(y, dtype=np.float32)


def write_song_variant(name: str, data: Path, root: Path, seconds: float = 14.0) -> SongVariant:
    """Write song variant ``name`` (see :data:`SONG_VARIANTS`) into ``root``."""
    import soundfile

    root.mkdir(parents=True, exist_ok=True)
    if name == "mono_8k_wav":
        path = root / "mono8k.wav"
        soundfile.write(path, _excerpt(data, seconds, 8000).mean(axis=1), 8000, subtype="PCM_16")
        return SongVariant(name, path, None)
    if name == "stereo_48k_flac":
        path = root / "stereo48k.flac"
        soundfile.write(path, _excerpt(data, seconds, 48000), 48000, format="FLAC")
        return SongVariant(name, path, None)
    if name == "mp3":
        path = root / "song.mp3"
        soundfile.write(path, _excerpt(data, seconds, 44100), 44100, format="MP3")
        return SongVariant(name, path, None)
    if name == "silence_20s":
        path = root / "late_start.wav"
        music = _excerpt(data, seconds, 22050)
        soundfile.write(path, np.concatenate([np.zeros((20 * 22050, 2), np.float32), music]), 22050)
        return SongVariant(name, path, None, silence=20.0)
    if name == "waltz_ogg":
        path = root / "waltz.ogg"
        y, rate = soundfile.read(data / "music" / "librosa_data" / "147793__setuniman__sweet-waltz-0i-22mi.hq.ogg",
                                 dtype="float32", always_2d=True)
        soundfile.write(path, y[: int(20 * rate)], rate, format="OGG")
        return SongVariant(name, path, None, meter=3)
    if name in ("slow_60bpm", "fast_180bpm"):
        bpm = 60.0 if name == "slow_60bpm" else 180.0
        path = root / f"{name}.wav"
        soundfile.write(path, click_track(bpm, 16.0 if bpm == 60 else seconds), 22050)
        return SongVariant(name, path, bpm, meter=4)
    raise KeyError(f"unknown song variant {name!r}; variants are {', '.join(SONG_VARIANTS)}")
