"""OSC message layouts that media servers already read: ``[outputs] osc_format``.

Each preset turns one :class:`~appliance.engine.engine.PoseFrame` into OSC messages
``(address, args)``; :class:`~appliance.outputs.OscSender` sends them (as one bundle or one
datagram per message, as the preset's receivers expect).

============  =============================================================================
preset        messages per frame
============  =============================================================================
dancebox      one bundle: ``{prefix}/frame`` t, user, motion, segment; ``{prefix}/positions`` J*3;
              ``{prefix}/rotations`` J*4 (w, x, y, z); ``{prefix}/joints`` names once a second
osceleton     ``/joint sifff`` name, user, x, y, z per joint, OSCeleton's names (``head``,
              ``l_hand`` ...) and its default normalised coordinates; ``/new_skel i`` once
kinectv2      one bundle of ``/bodies/{id}/joints/{Joint} fffs`` x, y, z, "Tracked" (KinectV2-OSC's
              joint names, camera space in metres)
flat          one message ``{prefix}/flat``: t, user, motion, segment, then J*3 positions, then
              J*4 rotations (w, x, y, z): one channel per value in TouchDesigner's OSC In CHOP
vmc           one bundle of the VMC protocol: ``/VMC/Ext/OK 1``, ``/VMC/Ext/T``, ``/VMC/Ext/Root/Pos``,
              ``/VMC/Ext/Bone/Pos sfffffff`` per bone (Unity humanoid names, local position and
              rotation, Unity's left-handed axes, metres), default port 39539
============  =============================================================================

The Kinect-style presets place a virtual sensor :data:`SENSOR_DISTANCE_M` in front of the dancer
(on +Z) at :data:`SENSOR_HEIGHT_M`, looking at it; the figure is scaled to :data:`FIGURE_M` tall,
since databases come in centimetres, inches or metres.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .motion.skeleton import split_side

FORMATS = ("dancebox", "osceleton", "kinectv2", "flat", "vmc")
VMC_PORT = 39539
FIGURE_M = 1.7
SENSOR_DISTANCE_M = 2.5
SENSOR_HEIGHT_M = 1.0

Message = tuple[str, list[Any]]

# ------------------------------------------------------------------ humanoid bone names
# Unity's HumanBodyBones for one side, with the joint-name parts (after split_side) that play it,
# the preferred first (a Daz "lThigh" is the thigh, its "lButtock" only when there is no thigh).
_SIDED = {
    "UpperLeg": ("thigh", "upleg", "upperleg", "buttock", "hip"),
    "LowerLeg": ("shin", "calf", "leg", "lowerleg", "knee", "lowleg"),
    "Foot": ("foot", "ankle"),
    "Toes": ("toebase", "toe", "toes", "toe_base", "ball"),
    "Shoulder": ("collar", "clavicle", "shoulder"),
    "UpperArm": ("shldr", "upperarm", "arm", "uparm"),
    "LowerArm": ("forearm", "lowerarm", "elbow", "lowarm"),
    "Hand": ("hand", "wrist"),
    "Eye": ("eye",),
}
_FINGERS = {"thumb": "Thumb", "index": "Index", "mid": "Middle", "middle": "Middle", "ring": "Ring",
            "pinky": "Little", "little": "Little"}
_PHALANX = {"1": "Proximal", "2": "Intermediate", "3": "Distal"}
_CENTRE = {
    "Neck": ("neck", "neck1", "necktwist01", "neck01"),
    "Head": ("head",),
    "Jaw": ("jaw", "jawroot"),
}
# The spine between hips and neck, nearest the hips first: Spine, Chest, UpperChest.
_SPINE_PARTS = ("lowerback", "abdomen", "waist", "spine", "spine0", "spine01", "spine1", "spine02", "spine2",
                "spine03", "spine3", "chest", "upperchest", "chest2")


def humanoid_bones(joint_names: list[str], parents: np.ndarray) -> dict[int, str]:
    """Unity humanoid bone name (``HumanBodyBones``) of each joint that plays one.

    Parameters
    ----------
    joint_names : list of str [length J]
    parents : np.ndarray [shape=(J,)]

    Returns
    -------
    dict
        Joint index -> bone name; the root is always ``Hips``. Joints without a humanoid role
        (twist bones, a CC "Pelvis" below the hip) are left out.
    """
    depth = _depths(parents)
    parts = [split_side(name) for name in joint_names]
    found: dict[str, tuple[tuple[int, int], int]] = {}  # bone -> (priority, depth), joint

    def offer(bone: str, rank: int, joint: int) -> None:
        key = (rank, int(depth[joint]))
        if bone not in found or key < found[bone][0]:
            found[bone] = (key, joint)

    for j, (side, part) in enumerate(parts):
        if side is not None:
            prefix = "Left" if side == "left" else "Right"
            for bone, names in _SIDED.items():
                if part in names:
                    offer(prefix + bone, names.index(part), j)
            finger = _finger(part)
            if finger:
                offer(prefix + finger, 0, j)
        else:
            for bone, names in _CENTRE.items():
                if part in names:
                    offer(bone, names.index(part), j)
    bones = {joint: bone for bone, (_, joint) in found.items()}
    spine = sorted((j for j, (side, part) in enumerate(parts)
                    if side is None and part in _SPINE_PARTS and j != 0 and j not in bones),
                   key=lambda j: (depth[j], j))
    for joint, bone in zip(spine, ("Spine", "Chest", "UpperChest")):
        bones[joint] = bone
    bones.pop(0, None)
    bones[0] = "Hips"
    return dict(sorted(bones.items()))


def _finger(part: str) -> str | None:
    for word, finger in _FINGERS.items():
        if part.startswith(word) and part[len(word):] in _PHALANX:
            return finger + _PHALANX[part[len(word):]]
    return None


def _depths(parents: np.ndarray) -> np.ndarray:
    depth = np.zeros(len(parents), dtype=np.int64)
    for j, p in enumerate(parents):
        depth[j] = 0 if p < 0 else depth[p] + 1
    return depth


# ------------------------------------------------------------------ Kinect-style names
_KINECT = {
    "Hips": "SpineBase", "Spine": "SpineMid", "Neck": "Neck", "Head": "Head",
    "LeftUpperArm": "ShoulderLeft", "LeftLowerArm": "ElbowLeft", "LeftHand": "WristLeft",
    "RightUpperArm": "ShoulderRight", "RightLowerArm": "ElbowRight", "RightHand": "WristRight",
    "LeftUpperLeg": "HipLeft", "LeftLowerLeg": "KneeLeft", "LeftFoot": "AnkleLeft", "LeftToes": "FootLeft",
    "RightUpperLeg": "HipRight", "RightLowerLeg": "KneeRight", "RightFoot": "AnkleRight",
    "RightToes": "FootRight",
}
_OSCELETON = {
    "Head": "head", "Neck": "neck", "Spine": "torso", "LeftUpperArm": "l_shoulder",
    "LeftLowerArm": "l_elbow", "LeftHand": "l_hand", "RightUpperArm": "r_shoulder",
    "RightLowerArm": "r_elbow", "RightHand": "r_hand", "LeftUpperLeg": "l_hip", "LeftLowerLeg": "l_knee",
    "LeftFoot": "l_foot", "RightUpperLeg": "r_hip", "RightLowerLeg": "r_knee", "RightFoot": "r_foot",
}


def _renamed(bones: dict[int, str], table: dict[str, str], extra: dict[str, str] | None = None) -> list[tuple[int, str]]:
    by_bone = {bone: joint for joint, bone in bones.items()}
    pairs = [(by_bone[b], name) for b, name in table.items() if b in by_bone]
    # KinectV2 has SpineShoulder (the top of the spine) and both a wrist and a hand joint.
    for bone, name in (extra or {}).items():
        if bone in by_bone:
            pairs.append((by_bone[bone], name))
    return pairs


def camera_space(positions: np.ndarray, scale: float) -> np.ndarray:
    """World positions ``(J, 3)`` in the virtual Kinect's camera space ``(J, 3)``, metres.

    X to the sensor's left, Y up, Z away from the sensor (Kinect's convention).
    """
    metres = np.asarray(positions, dtype=np.float64) * scale
    return np.stack([-metres[:, 0], metres[:, 1] - SENSOR_HEIGHT_M, SENSOR_DISTANCE_M - metres[:, 2]], axis=1)


def osceleton_coordinates(camera: np.ndarray) -> np.ndarray:
    """Camera space ``(J, 3)`` metres -> OSCeleton's default output ``(J, 3)``.

    OSCeleton maps OpenNI millimetres as x = (1280 - X) / 2560, y = (960 - Y) / 1920,
    z = Z * 7.8125 / 10000: x and y about 0..1 across the view (y down), z about 0..7.
    """
    mm = camera * 1000.0
    return np.stack([(1280.0 - mm[:, 0]) / 2560.0, (960.0 - mm[:, 1]) / 1920.0, mm[:, 2] * 7.8125 / 10000.0], axis=1)


# ------------------------------------------------------------------ the presets
@dataclass
class Layout:
    """What one preset needs of the skeleton, computed once per song."""

    joint_names: list[str]
    parents: np.ndarray          # (J,)
    offsets: np.ndarray          # (J, 3) rest offsets, database units
    scale: float                 # database units -> metres (figure scaled to FIGURE_M)
    prefix: str = "/dancebox"
    body_id: int = 1


class Preset:
    """One OSC layout: ``messages(frame, with_names)`` gives ``[(address, args), ...]``."""

    name = ""
    bundle = True
    # Bundles of many small messages are split to stay below this many bytes: one Ethernet frame,
    # no IP fragments, and within the 8 KiB buffers of common receivers (python-osc, uOSC).
    split_bytes: int | None = None

    def __init__(self, layout: Layout):
        self.layout = layout

    def messages(self, frame, with_names: bool) -> list[Message]:
        raise NotImplementedError


class DanceboxPreset(Preset):
    name = "dancebox"

    def messages(self, frame, with_names: bool) -> list[Message]:
        p = self.layout.prefix
        out = [(p + "/frame", [float(frame.t), float(frame.user_intensity), float(frame.motion_intensity),
                               int(frame.segment)]),
               (p + "/positions", _floats(frame.positions)),
               (p + "/rotations", _floats(frame.rotations))]
        if with_names and self.layout.joint_names:
            out.append((p + "/joints", list(self.layout.joint_names)))
        return out


class FlatPreset(Preset):
    name = "flat"
    bundle = False

    def messages(self, frame, with_names: bool) -> list[Message]:
        head = [float(frame.t), float(frame.user_intensity), float(frame.motion_intensity), float(frame.segment)]
        return [(self.layout.prefix + "/flat", head + _floats(frame.positions) + _floats(frame.rotations))]


class OsceletonPreset(Preset):
    name = "osceleton"
    bundle = False  # OSCeleton sends plain messages; some Processing sketches ignore bundles

    def __init__(self, layout: Layout):
        super().__init__(layout)
        self.joints = _renamed(humanoid_bones(layout.joint_names, layout.parents), _OSCELETON)
        self._announced = False

    def messages(self, frame, with_names: bool) -> list[Message]:
        coords = osceleton_coordinates(camera_space(frame.positions, self.layout.scale))
        user = int(self.layout.body_id)
        out: list[Message] = []
        if not self._announced or with_names:
            self._announced = True
            out.append(("/new_skel", [user]))
        out += [("/joint", [name, user, *map(float, coords[j])]) for j, name in self.joints]
        return out


class KinectV2Preset(Preset):
    name = "kinectv2"
    split_bytes = 1400

    def __init__(self, layout: Layout):
        super().__init__(layout)
        bones = humanoid_bones(layout.joint_names, layout.parents)
        extra = {"Chest": "SpineShoulder", "LeftHand": "HandLeft", "RightHand": "HandRight"}
        if "UpperChest" in bones.values():
            extra["UpperChest"] = "SpineShoulder"
            extra.pop("Chest")
        self.joints = _renamed(bones, _KINECT, extra)

    def messages(self, frame, with_names: bool) -> list[Message]:
        camera = camera_space(frame.positions, self.layout.scale)
        base = f"/bodies/{int(self.layout.body_id)}/joints/"
        return [(base + name, [*map(float, camera[j]), "Tracked"]) for j, name in self.joints]


class VmcPreset(Preset):
    """The VMC protocol (Virtual Motion Capture): what Unity (EVMC4U), Unreal and Blender receive.

    The root transform stays at the origin; ``Hips`` carries the root position. Every joint is
    sent as a bone with its local position (rest offset) and local rotation, the humanoid ones
    under their Unity names, the others under their own names (receivers skip names they do not
    know), so a receiver can rebuild the whole pose by forward kinematics.
    """

    name = "vmc"
    split_bytes = 1400

    def __init__(self, layout: Layout):
        super().__init__(layout)
        bones = humanoid_bones(layout.joint_names, layout.parents)
        self.bone_names = [bones.get(j, name) for j, name in enumerate(layout.joint_names)]
        self._offsets = to_unity_positions(layout.offsets * layout.scale)

    def messages(self, frame, with_names: bool) -> list[Message]:
        rotations = to_unity_rotations(np.asarray(frame.rotations, np.float64))
        local = self._offsets.copy()
        local[0] = to_unity_positions(np.asarray(frame.root, np.float64)[None] * self.layout.scale)[0]
        out: list[Message] = [("/VMC/Ext/OK", [1]), ("/VMC/Ext/T", [float(frame.t)]),
                              ("/VMC/Ext/Root/Pos", ["root", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])]
        for j, name in enumerate(self.bone_names):
            w, x, y, z = rotations[j]
            out.append(("/VMC/Ext/Bone/Pos", [name, *map(float, local[j]), float(x), float(y), float(z), float(w)]))
        return out


def to_unity_positions(positions: np.ndarray) -> np.ndarray:
    """Right-handed Y-up ``(N, 3)`` -> Unity's left-handed Y-up ``(N, 3)``: X mirrored."""
    out = np.array(positions, dtype=np.float64)
    out[:, 0] *= -1.0
    return out


def to_unity_rotations(rotations: np.ndarray) -> np.ndarray:
    """Quaternions ``(N, 4)`` (w, x, y, z) mirrored like :func:`to_unity_positions`.

    Mirroring X keeps the angle and turns the axis into (x, -y, -z) (an axis is a pseudo-vector).
    """
    out = np.array(rotations, dtype=np.float64)
    out[:, 2:] *= -1.0
    return out


PRESETS: dict[str, type[Preset]] = {p.name: p for p in (DanceboxPreset, OsceletonPreset, KinectV2Preset,
                                                         FlatPreset, VmcPreset)}


def make_preset(name: str, layout: Layout) -> Preset:
    """The preset called `name` (one of :data:`FORMATS`)."""
    try:
        return PRESETS[name](layout)
    except KeyError:
        raise ValueError(f"unknown OSC format {name!r}: expected one of {', '.join(FORMATS)}") from None


def port_for(name: str, port: int, port_given: bool) -> int:
    """The UDP port: VMC receivers listen on 39539 unless the config names another port."""
    return VMC_PORT if name == "vmc" and not port_given else int(port)


def _floats(values: np.ndarray) -> list[float]:
    return np.asarray(values, np.float32).ravel().tolist()
