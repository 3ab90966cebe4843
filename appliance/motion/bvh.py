"""BVH reading and writing.

Reads the BVH found in the wild: any rotation order per joint, 3 or 6 channels (or any subset of
the six) on any joint, ``End Site`` in any letter case, tabs, CRLF, blank lines, scientific
notation, a UTF-8 byte order mark. Every malformed file raises :class:`BvhError` naming the file,
the line and what was expected, whatever the bytes: the hierarchy is read with a loop, not by
recursion, so a joint nested thousands deep is no special case; numbers are ASCII decimals (``float``
would take ``'٣'``, ``int`` refuses ``'³'`` after ``isdigit`` accepted it); the frame time lies in
:data:`FRAME_TIME_RANGE` and every value within :data:`MAX_ABS_VALUE`, so that resampling and
kinematics never meet a frame rate or a length they cannot represent.

Position channels are meant two ways in the wild: *added* to the joint's OFFSET (the root OFFSET
holds the hip height and the channels are small) or *replacing* it (Blender's importer, Mixamo,
exporters writing position channels on every joint equal to the OFFSET). ``position_mode="auto"``
decides per joint by which reading keeps the channel values closest to the OFFSET; ``"add"`` and
``"replace"`` force one. :func:`save_bvh` writes zero OFFSETs on every joint that has position
channels, so that both readings of the saved file agree.
"""

from __future__ import annotations

import os
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import BvhError
from . import quaternions as quat
from .motion import Motion
from .skeleton import children_of, end_sites_by_joint

_CHANNELS = {
    "xposition": ("pos", 0), "yposition": ("pos", 1), "zposition": ("pos", 2),
    "xrotation": ("rot", "X"), "yrotation": ("rot", "Y"), "zrotation": ("rot", "Z"),
}
POSITION_MODES = ("auto", "add", "replace")
# Seconds per frame accepted: 10 kHz to 0.1 Hz. Capture runs at 24-1000 fps; outside this range a
# file is broken (1e-320 or 1e308 once made resampling divide by zero or overflow).
FRAME_TIME_RANGE = (1e-4, 10.0)
# Largest magnitude of any OFFSET or channel value: 1e9 mm is 1000 km, 1e9 degrees 2.8 million turns.
# Beyond it nothing is a capture, and squares in the kinematics would head for overflow.
MAX_ABS_VALUE = 1e9
MAX_CHANNELS = 6
_NUMBER = re.compile(r"[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")
_WHOLE = re.compile(r"[+]?[0-9]+")


@dataclass
class _Joint:
    name: str
    parent: int
    line: int  # of the name, for messages
    offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    channels: list[str] = field(default_factory=list)
    channels_line: int | None = None


class _Tokens:
    """Whitespace tokens of the HIERARCHY section, each with its line number."""

    def __init__(self, lines: list[str], path: str):
        self.path = path
        self.items: list[tuple[str, int]] = []
        self.motion_line: int | None = None
        for number, line in enumerate(lines, start=1):
            stripped = line.strip()
            if stripped.upper() == "MOTION":
                self.motion_line = number
                break
            for token in stripped.replace("{", " { ").replace("}", " } ").split():
                self.items.append((token, number))
        self.pos = 0

    def error(self, message: str) -> BvhError:
        line = self.items[min(self.pos, len(self.items) - 1)][1] if self.items else 1
        return BvhError(message, self.path, line)

    def peek(self) -> str | None:
        return self.items[self.pos][0] if self.pos < len(self.items) else None

    def line(self) -> int:
        return self.items[min(self.pos, len(self.items) - 1)][1] if self.items else 1

    def take(self, what: str) -> str:
        if self.pos >= len(self.items):
            last = self.items[-1][1] if self.items else 1
            raise BvhError(f"expected {what} but the hierarchy ends", self.path, last)
        token = self.items[self.pos][0]
        self.pos += 1
        return token

    def expect(self, literal: str) -> None:
        token = self.take(f"'{literal}'")
        if token.upper() != literal.upper():
            self.pos -= 1
            raise self.error(f"expected '{literal}', found '{token}'")

    def number(self, what: str) -> float:
        token = self.take(what)
        if not _NUMBER.fullmatch(token):
            self.pos -= 1
            finite = " finite" if token.lower().lstrip("+-") in ("nan", "inf", "infinity") else ""
            raise self.error(f"expected {what} (a{finite} number), found '{token[:40]}'")
        value = float(token)
        if not abs(value) <= MAX_ABS_VALUE:
            self.pos -= 1
            raise self.error(f"expected {what} (a finite number within +-{MAX_ABS_VALUE:g}), found '{token}'")
        return value


# ---------------------------------------------------------------------------------- reading
def load_bvh(path: str | os.PathLike, position_mode: str = "auto") -> Motion:
    """Read a BVH file.

    Parameters
    ----------
    path : str or PathLike
        The file.
    position_mode : {"auto", "add", "replace"}
        How position channels combine with OFFSETs (see the module docstring).

    Returns
    -------
    Motion

    Raises
    ------
    BvhError
        The file is missing, unreadable or malformed; the message names file, line and expectation.
    """
    if position_mode not in POSITION_MODES:
        raise BvhError(f"position_mode must be one of {', '.join(POSITION_MODES)}, not {position_mode!r}")
    path = str(path)
    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise BvhError(f"cannot read the file: {exc.strerror or exc}", path) from None
    return parse_bvh(raw, path, position_mode)


def parse_bvh(raw: bytes, path: str = "<bytes>", position_mode: str = "auto") -> Motion:
    """Read BVH from bytes (what :func:`load_bvh` does after reading the file).

    Parameters
    ----------
    raw : bytes
        The file's content, UTF-8 (a byte order mark is skipped; undecodable bytes are replaced).
    path : str
        Named in messages and as the motion's name.
    position_mode : {"auto", "add", "replace"}

    Raises
    ------
    BvhError
        Whatever the bytes, when they are not a BVH this reader takes; names path, line and reason.
    """
    if position_mode not in POSITION_MODES:
        raise BvhError(f"position_mode must be one of {', '.join(POSITION_MODES)}, not {position_mode!r}")
    text = raw.decode("utf-8-sig", errors="replace")  # -sig: a byte order mark is no part of 'HIERARCHY'
    lines = text.splitlines()
    tokens = _Tokens(lines, path)
    joints, end_parents, end_offsets = _parse_hierarchy(tokens)
    if tokens.motion_line is None:
        raise BvhError("expected a MOTION section after the hierarchy, but the file ends", path, len(lines))
    num_frames, frame_time, first_data = _parse_motion_header(lines, tokens.motion_line, path)
    num_channels = sum(len(j.channels) for j in joints)
    data = _parse_frames(lines, first_data, num_frames, num_channels, path)
    return _build_motion(joints, end_parents, end_offsets, data, frame_time, position_mode, path)


def _parse_hierarchy(tokens: _Tokens) -> tuple[list[_Joint], list[int], list[np.ndarray]]:
    first = tokens.peek()
    if first is None:
        raise BvhError("expected 'HIERARCHY' but the file is empty", tokens.path, 1)
    tokens.expect("HIERARCHY")
    joints: list[_Joint] = []
    end_parents: list[int] = []
    end_offsets: list[np.ndarray] = []
    keyword = tokens.take("'ROOT'")
    if keyword.upper() != "ROOT":
        tokens.pos -= 1
        raise tokens.error(f"expected 'ROOT', found '{keyword}'")
    open_joints = [_open_joint(tokens, -1, joints)]  # a stack, not recursion: any depth reads
    while open_joints:
        index = open_joints[-1]
        joint = joints[index]
        keyword = tokens.take("'OFFSET', 'CHANNELS', 'JOINT', 'End Site' or '}'")
        upper = keyword.upper()
        if upper == "OFFSET":
            joint.offset = np.array([tokens.number(f"OFFSET {axis} of joint '{joint.name}'") for axis in "xyz"])
        elif upper == "CHANNELS":
            if joint.channels_line is not None:
                tokens.pos -= 1
                raise tokens.error(f"a second CHANNELS line in joint '{joint.name}' "
                                   f"(the first is on line {joint.channels_line})")
            joint.channels_line = tokens.items[tokens.pos - 1][1]
            _parse_channels(tokens, joint)
        elif upper == "JOINT":
            open_joints.append(_open_joint(tokens, index, joints))
        elif upper == "END":
            site = tokens.take("'Site'")
            if site.upper() != "SITE":
                tokens.pos -= 1
                raise tokens.error(f"expected 'Site' after 'End', found '{site}'")
            end_parents.append(index)
            end_offsets.append(_parse_end_site(tokens, joint.name))
        elif upper == "}":
            open_joints.pop()
        else:
            tokens.pos -= 1
            raise tokens.error(
                f"expected 'OFFSET', 'CHANNELS', 'JOINT', 'End Site' or '}}' in joint '{joint.name}', "
                f"found '{keyword}'")
    if tokens.peek() is not None:
        extra = tokens.peek()
        if extra.upper() == "ROOT":
            raise tokens.error("a second ROOT: files with several skeletons are not supported")
        raise tokens.error(f"expected 'MOTION' after the hierarchy, found '{extra}'")
    return joints, end_parents, end_offsets


def _open_joint(tokens: _Tokens, parent: int, joints: list[_Joint]) -> int:
    """Read a joint's name (the rest of its line) and its '{'; returns the new joint's index."""
    name_line = tokens.line()
    name_parts = []
    while tokens.peek() is not None and tokens.peek() != "{" and tokens.items[tokens.pos][1] == name_line:
        name_parts.append(tokens.take("a joint name"))
    if not name_parts:
        raise tokens.error("expected a joint name")
    joints.append(_Joint(" ".join(name_parts), parent, name_line))
    tokens.expect("{")
    return len(joints) - 1


def _parse_channels(tokens: _Tokens, joint: _Joint) -> None:
    count_token = tokens.take("a channel count")
    if not _WHOLE.fullmatch(count_token) or int(count_token) > MAX_CHANNELS:
        tokens.pos -= 1
        raise tokens.error(f"expected a channel count of 0 to {MAX_CHANNELS} after CHANNELS, found '{count_token}'")
    for _ in range(int(count_token)):
        channel = tokens.take(f"a channel name of joint '{joint.name}'")
        if channel.lower() not in _CHANNELS:
            tokens.pos -= 1
            raise tokens.error(
                f"unknown channel name '{channel}' on joint '{joint.name}' "
                "(expected Xposition, Yposition, Zposition, Xrotation, Yrotation or Zrotation)")
        joint.channels.append(channel.lower())
    _check_channels(tokens, joint)


def _check_channels(tokens: _Tokens, joint: _Joint) -> None:
    if len(set(joint.channels)) != len(joint.channels):
        raise tokens.error(f"joint '{joint.name}' names a channel twice: {' '.join(joint.channels)}")


def _parse_end_site(tokens: _Tokens, owner: str) -> np.ndarray:
    tokens.expect("{")
    offset = np.zeros(3)
    while True:
        keyword = tokens.take("'OFFSET' or '}' in an End Site")
        if keyword.upper() == "OFFSET":
            offset = np.array([tokens.number(f"End Site OFFSET {a} of joint '{owner}'") for a in "xyz"])
        elif keyword == "}":
            return offset
        else:
            tokens.pos -= 1
            raise tokens.error(f"expected 'OFFSET' or '}}' in the End Site of '{owner}', found '{keyword}'")


def _parse_motion_header(lines: list[str], motion_line: int, path: str) -> tuple[int, float, int]:
    """Frames and Frame Time after MOTION; returns them and the index of the first data line."""
    values: dict[str, tuple[str, int]] = {}
    index = motion_line  # lines[motion_line] is the line after MOTION (0-based)
    while index < len(lines) and len(values) < 2:
        stripped = lines[index].strip()
        index += 1
        if not stripped:
            continue
        key, sep, value = stripped.partition(":")
        key = " ".join(key.lower().split())
        if not sep or key not in ("frames", "frame time"):
            break_line = index
            missing = "Frames:" if "frames" not in values else "Frame Time:"
            raise BvhError(f"expected '{missing}' after MOTION, found '{stripped[:40]}'", path, break_line)
        values[key] = (value.strip(), index)
    for key, label in (("frames", "Frames:"), ("frame time", "Frame Time:")):
        if key not in values:
            raise BvhError(f"missing '{label}' line after MOTION", path, index)
    frames_text, frames_line = values["frames"]
    time_text, time_line = values["frame time"]
    if not _WHOLE.fullmatch(frames_text):
        raise BvhError(f"expected a whole number after 'Frames:', found '{frames_text}'", path, frames_line)
    num_frames = int(frames_text)
    if num_frames < 1:
        raise BvhError(f"expected at least one frame, 'Frames:' says {num_frames}", path, frames_line)
    low, high = FRAME_TIME_RANGE
    if not _NUMBER.fullmatch(time_text):
        raise BvhError(f"expected seconds after 'Frame Time:', found '{time_text}'", path, time_line)
    frame_time = float(time_text)
    if not low <= frame_time <= high:
        raise BvhError(f"expected a positive 'Frame Time:' of {low:g} to {high:g} seconds ({1 / low:g} to "
                       f"{1 / high:g} frames per second), found '{time_text}'", path, time_line)
    return num_frames, frame_time, index


def _parse_frames(lines: list[str], first: int, num_frames: int, num_channels: int, path: str) -> np.ndarray:
    """The motion block as ``(frames, channels)`` float64, checked line by line."""
    data_lines: list[str] = []
    numbers: list[int] = []
    index = first
    while index < len(lines) and len(data_lines) < num_frames:
        line = lines[index]
        index += 1
        if line.strip():
            data_lines.append(line)
            numbers.append(index)
    if len(data_lines) < num_frames:
        raise BvhError(
            f"truncated motion block: 'Frames:' declares {num_frames} frames but only "
            f"{len(data_lines)} frame lines follow (the file may have been cut off while copying)",
            path, len(lines))
    if num_channels == 0:
        return np.zeros((num_frames, 0))
    for line, number in zip(data_lines, numbers):
        count = len(line.split())
        if count != num_channels:
            raise BvhError(
                f"wrong number of values on a frame line: expected {num_channels} (the hierarchy's "
                f"channel count), found {count}", path, number)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            flat = np.fromstring(" ".join(data_lines), dtype=np.float64, sep=" ")
    except ValueError:  # numpy >= 2.3 raises on a token it cannot read; older ones stop short
        flat = np.zeros(0)
    if flat.size != num_frames * num_channels or not np.all(np.abs(flat) <= MAX_ABS_VALUE):
        _raise_bad_value(data_lines, numbers, path)
    return flat.reshape(num_frames, num_channels)


def _raise_bad_value(data_lines: list[str], numbers: list[int], path: str) -> None:
    """Find the token that spoiled the fast read and raise its line and column."""
    for line, number in zip(data_lines, numbers):
        for column, token in enumerate(line.split(), start=1):
            if token.lower().lstrip("+-") in ("nan", "inf", "infinity"):
                raise BvhError(f"expected a finite number in column {column}, found '{token}'", path, number)
            if not _NUMBER.fullmatch(token):
                raise BvhError(f"expected a number in column {column}, found '{token[:40]}'", path, number)
            if not abs(float(token)) <= MAX_ABS_VALUE:
                raise BvhError(f"expected a finite number within +-{MAX_ABS_VALUE:g} in column {column}, "
                               f"found '{token[:40]}'", path, number)
    # Every token is a number, yet numpy read something else: a separator it does not take.
    for line, number in zip(data_lines, numbers):
        if not line.isascii():
            raise BvhError("a frame line holds characters other than ASCII numbers and spaces", path, number)
    raise BvhError("the motion block could not be read as numbers", path, numbers[0] if numbers else None)


def _build_motion(joints: list[_Joint], end_parents: list[int], end_offsets: list[np.ndarray],
                  data: np.ndarray, frame_time: float, position_mode: str, path: str) -> Motion:
    num_frames = data.shape[0]
    num_joints = len(joints)
    offsets = np.array([j.offset for j in joints])
    rotations = np.empty((num_frames, num_joints, 4))
    local_translation = np.broadcast_to(offsets, (num_frames, num_joints, 3)).copy()
    animated_joints = []
    orders = []
    by_order: dict[str, tuple[list[int], list[int]]] = {}  # order -> (joints, their columns)
    column = 0
    for index, joint in enumerate(joints):
        rot_columns, order, pos_columns = [], "", {}
        for channel in joint.channels:
            kind, axis = _CHANNELS[channel]
            if kind == "rot":
                rot_columns.append(column)
                order += axis
            else:
                pos_columns[axis] = column
            column += 1
        if len(order) not in (0, 3) or (order and len(set(order)) != 3):
            raise BvhError(f"joint '{joint.name}' has rotation channels '{order}': expected none or all "
                           "three axes once each", path, joint.channels_line or joint.line)
        orders.append(order or "ZXY")
        if order:
            by_order.setdefault(order, ([], []))
            by_order[order][0].append(index)
            by_order[order][1].extend(rot_columns)
        else:
            rotations[:, index] = quat.identity((num_frames,))
        if pos_columns:
            axes = sorted(pos_columns)
            channel_values = data[:, [pos_columns[a] for a in axes]]
            mode = position_mode if position_mode != "auto" else _guess_position_mode(
                offsets[index, axes], channel_values)
            if mode == "add":
                local_translation[:, index, axes] += channel_values
            else:  # axes without a channel keep their OFFSET under either reading
                local_translation[:, index, axes] = channel_values
            if index != 0:
                animated_joints.append(index)
    for order, (indices, columns) in by_order.items():  # one vectorized conversion per Euler order
        angles = np.radians(data[:, columns]).reshape(num_frames, len(indices), 3)
        rotations[:, indices] = quat.from_euler(angles, order)
    translations = None
    if animated_joints:
        moving = [j for j in animated_joints
                  if np.ptp(local_translation[:, j], axis=0).max() > 1e-9 * max(1.0, np.abs(offsets).max())]
        # Joints whose channels only restate a constant offset fold into the skeleton.
        for j in animated_joints:
            offsets[j] = local_translation[0, j]
        if moving:
            translations = local_translation
    return Motion(
        joint_names=[j.name for j in joints],
        parents=np.array([j.parent for j in joints]),
        offsets=offsets,
        rotations=quat.make_continuous(quat.qnormalize(rotations), axis=0),
        root_translation=local_translation[:, 0].copy(),
        frame_time=frame_time,
        translations=translations,
        end_site_parents=np.array(end_parents, dtype=np.int64),
        end_site_offsets=np.array(end_offsets).reshape(-1, 3),
        rotation_orders=orders,
        name=os.path.basename(path),
    )


def _guess_position_mode(offset: np.ndarray, values: np.ndarray) -> str:
    """'replace' when the channel values sit around the OFFSET, 'add' when they sit around zero.

    ``offset`` is ``(A,)`` for the animated axes, ``values`` ``(F, A)``. Each axis votes by how much
    closer its median lies to one reading than to the other, in units of its own spread: a root that
    travels across the floor wanders far from any OFFSET on the ground axes and says little there,
    while the hips stay near one height, so the up axis decides. (Comparing the whole 3-D median
    let the travel win: a Mixamo dancer starting 60 cm off-centre read as "add", hips at twice
    their height.) An axis whose OFFSET is zero reads the same both ways and votes nothing.

    One sign outweighs the vote: a channel whose median restates an OFFSET component (within 25 %),
    keeping to a band narrower than half that component, is a replacement. Under "add" that joint would sit at twice its offset, a coincidence;
    while channels near zero under "replace" only mean the body is near the origin, which is where
    captures are made. (Bandai Namco's hips restate the hip height in Y, but their OFFSET also holds
    Z = -452 cm, another rest place: the vote read "add", hips at 187 cm.)
    """
    if np.linalg.norm(offset) < 1e-9:
        return "add"  # both readings agree
    median = np.median(values, axis=0)
    spread = np.percentile(values, 75, axis=0) - np.percentile(values, 25, axis=0)
    tight = np.abs(offset) > 2 * spread  # the channel keeps to a band narrower than the offset
    if np.any(tight & (np.abs(median - offset) <= 0.25 * np.abs(offset))):
        return "replace"
    closer_to_offset = np.abs(median) - np.abs(median - offset)
    votes = closer_to_offset / (spread + 1e-3 * np.abs(offset).max())
    return "replace" if votes.sum() > 0 else "add"


# ---------------------------------------------------------------------------------- writing
def save_bvh(motion: Motion, path: str | os.PathLike, *, precision: int = 6) -> None:
    """Write ``motion`` as BVH.

    Every joint that carries position channels (the root, and joints with animated translations)
    gets a zero OFFSET and channels holding its whole local translation, so readers that add the
    channels to the OFFSET and readers that replace it (Blender, Mixamo tools) see the same dancer.
    Euler angles are written in each joint's original channel order, unwrapped over time.
    """
    positioned = {0} | (set(range(1, motion.num_joints)) if motion.translations is not None else set())
    children = children_of(motion.parents)
    ends = end_sites_by_joint(motion)
    fmt = f"{{:.{precision}f}}"
    out: list[str] = ["HIERARCHY"]
    columns: list[np.ndarray] = []
    local = motion.local_translations()

    def open_joint(j: int, depth: int) -> None:
        pad = "\t" * depth
        keyword = "ROOT" if j == 0 else "JOINT"
        out.append(f"{pad}{keyword} {motion.joint_names[j]}")
        out.append(pad + "{")
        offset = np.zeros(3) if j in positioned else motion.offsets[j]
        out.append(pad + "\tOFFSET " + " ".join(fmt.format(v) for v in offset))
        order = motion.rotation_orders[j]
        names = [f"{a}rotation" for a in order]
        if j in positioned:
            names = ["Xposition", "Yposition", "Zposition"] + names
            columns.append(local[:, j])
        euler = np.degrees(np.unwrap(quat.to_euler(motion.rotations[:, j], order), axis=0))
        columns.append(euler)
        out.append(pad + f"\tCHANNELS {len(names)} " + " ".join(names))

    def close_joint(j: int, depth: int) -> None:
        pad = "\t" * depth
        for end in ends.get(j, []):
            out.append(pad + "\tEnd Site")
            out.append(pad + "\t{")
            out.append(pad + "\t\tOFFSET " + " ".join(fmt.format(v) for v in end))
            out.append(pad + "\t}")
        out.append(pad + "}")

    stack = [(0, 0, False)]  # (joint, depth, children written): a loop, so any depth writes
    while stack:
        j, depth, done = stack.pop()
        if done:
            close_joint(j, depth)
            continue
        open_joint(j, depth)
        stack.append((j, depth, True))
        stack.extend((child, depth + 1, False) for child in reversed(children[j]))

    out.append("MOTION")
    out.append(f"Frames: {motion.num_frames}")
    out.append(f"Frame Time: {motion.frame_time:.7f}")
    table = np.concatenate(columns, axis=1)
    row_fmt = " ".join([f"%.{precision}f"] * table.shape[1])
    body = "\n".join(row_fmt % tuple(row) for row in table)
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w", newline="\n") as handle:
        handle.write("\n".join(out) + "\n" + body + "\n")
    os.replace(tmp, path)
