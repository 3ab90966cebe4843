"""OSC output presets received by real receivers on loopback (python-osc servers, liblo's oscdump),
and the VMC stream decoded back into the pose that was sent."""

from __future__ import annotations

import shutil
import subprocess
import threading
import time

import numpy as np
import pytest

from appliance.engine.engine import ForwardKinematics, PoseFrame
from appliance.motion import load_bvh
from appliance.motion.skeleton import figure_height, to_y_up
from appliance.osc_formats import (FIGURE_M, VMC_PORT, camera_space, humanoid_bones, osceleton_coordinates,
                                   port_for)
from appliance.outputs import OscSender


class Receiver:
    """A python-osc UDP server on loopback that keeps every message it gets, in order."""

    def __init__(self):
        from pythonosc.dispatcher import Dispatcher
        from pythonosc.osc_server import BlockingOSCUDPServer

        self.messages: list[tuple[str, list]] = []
        self._got = threading.Condition()
        dispatcher = Dispatcher()
        dispatcher.set_default_handler(self._handle)
        self.server = BlockingOSCUDPServer(("127.0.0.1", 0), dispatcher)  # one thread: in order
        self.port = self.server.server_address[1]
        self._thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self._thread.start()

    def _handle(self, address, *args):
        with self._got:
            self.messages.append((address, list(args)))
            self._got.notify_all()

    def wait_for(self, count: int, timeout: float = 5.0) -> list[tuple[str, list]]:
        with self._got:
            self._got.wait_for(lambda: len(self.messages) >= count, timeout)
            return list(self.messages)

    def close(self):
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture(scope="module")
def dancer(modern_bvh):
    """A real CC-skeleton dance pose (the shared CMU modern dance, Y up) as the engine's frame."""
    motion = to_y_up(load_bvh(modern_bvh))
    fk = ForwardKinematics(motion.parents, motion.offsets)
    frame_index = 120
    rotations, root = motion.rotations[frame_index], motion.root_translation[frame_index]
    frame = PoseFrame(t=4.0, rotations=rotations, root=root, positions=fk.positions(rotations, root),
                      user_intensity=0.25, motion_intensity=0.75, segment=2, candidate=0, clip="005_03", d=1.0)
    return motion, frame, figure_height(motion)


def send(fmt: str, motion, frame, height, port: int) -> OscSender:
    sender = OscSender("127.0.0.1", port, rate=30.0, fmt=fmt, skeleton=motion, figure_height=height)
    assert sender.send(frame, now=100.0)
    return sender


def test_humanoid_names_of_both_shared_skeletons(modern_bvh, salsa_bvh):
    cc = load_bvh(modern_bvh)
    bones = humanoid_bones(cc.joint_names, cc.parents)
    named = {bone: cc.joint_names[j] for j, bone in bones.items()}
    assert named["Hips"] == "CC_Base_Hip" and named["LeftUpperLeg"] == "CC_Base_L_Thigh"
    assert named["LeftLowerLeg"] == "CC_Base_L_Calf" and named["RightHand"] == "CC_Base_R_Hand"
    assert (named["Spine"], named["Chest"], named["UpperChest"]) == ("CC_Base_Waist", "CC_Base_Spine01",
                                                                      "CC_Base_Spine02")
    assert named["LeftIndexProximal"] == "CC_Base_L_Index1" and named["RightLittleDistal"] == "CC_Base_R_Pinky3"
    assert "CC_Base_L_ThighTwist01" not in named.values()
    daz = load_bvh(salsa_bvh)
    named = {bone: daz.joint_names[j] for j, bone in humanoid_bones(daz.joint_names, daz.parents).items()}
    assert named["LeftUpperLeg"] == "lThigh"  # not lButtock: the thigh carries the rotation
    assert (named["Spine"], named["Chest"], named["Neck"]) == ("abdomen", "chest", "neck")
    assert named["LeftUpperArm"] == "lShldr" and named["LeftShoulder"] == "lCollar"
    assert len(set(named)) == len(named)


def test_dancebox_preset_is_one_bundle_of_todays_messages(dancer):
    motion, frame, height = dancer
    receiver = Receiver()
    try:
        send("dancebox", motion, frame, height, receiver.port).close()
        got = dict(receiver.wait_for(4))
        assert set(got) == {"/dancebox/frame", "/dancebox/positions", "/dancebox/rotations", "/dancebox/joints"}
        assert got["/dancebox/frame"][3] == 2 and got["/dancebox/joints"] == motion.joint_names
        np.testing.assert_allclose(np.reshape(got["/dancebox/positions"], (-1, 3)), frame.positions, rtol=1e-5)
    finally:
        receiver.close()


def test_osceleton_preset_sends_joint_sifff_per_joint(dancer):
    motion, frame, height = dancer
    receiver = Receiver()
    try:
        send("osceleton", motion, frame, height, receiver.port).close()
        got = receiver.wait_for(16)
        assert got[0] == ("/new_skel", [1])
        joints = {args[0]: args for address, args in got[1:] if address == "/joint"}
        assert set(joints) == {"head", "neck", "torso", "l_shoulder", "l_elbow", "l_hand", "r_shoulder",
                               "r_elbow", "r_hand", "l_hip", "l_knee", "l_foot", "r_hip", "r_knee", "r_foot"}
        head = joints["head"]
        assert head[1] == 1 and all(isinstance(v, float) for v in head[2:])
        j = motion.joint_names.index("CC_Base_Head")
        expected = osceleton_coordinates(camera_space(frame.positions[j:j + 1], FIGURE_M / height))[0]
        np.testing.assert_allclose(head[2:], expected, rtol=1e-5)
        # The head is above the feet: OSCeleton's y grows downwards.
        assert head[3] < joints["l_foot"][3] and head[3] < joints["r_foot"][3]
        assert 0.0 < head[2] < 1.0 and 0.0 < head[3] < 1.0
    finally:
        receiver.close()


def test_kinectv2_preset_sends_per_joint_addresses_in_metres(dancer):
    motion, frame, height = dancer
    receiver = Receiver()
    try:
        send("kinectv2", motion, frame, height, receiver.port).close()
        got = dict(receiver.wait_for(20))
        assert "/bodies/1/joints/Head" in got and "/bodies/1/joints/SpineBase" in got
        assert {"/bodies/1/joints/HandLeft", "/bodies/1/joints/WristLeft", "/bodies/1/joints/SpineShoulder",
                "/bodies/1/joints/FootRight", "/bodies/1/joints/KneeLeft"} <= set(got)
        x, y, z, state = got["/bodies/1/joints/Head"]
        assert state == "Tracked"
        foot = got["/bodies/1/joints/AnkleLeft"]
        # A figure scaled to 1.7 m: the head is well above the ankle.
        assert 1.2 < y - foot[1] < 1.8
        j = motion.joint_names.index("CC_Base_Head")
        np.testing.assert_allclose([x, y, z], camera_space(frame.positions[j:j + 1], FIGURE_M / height)[0], rtol=1e-5)
    finally:
        receiver.close()


def test_flat_preset_is_one_array_per_frame(dancer):
    motion, frame, height = dancer
    receiver = Receiver()
    try:
        sender = send("flat", motion, frame, height, receiver.port)
        assert sender.send(frame, now=100.2)
        sender.close()
        got = receiver.wait_for(2)
        assert [address for address, _ in got] == ["/dancebox/flat", "/dancebox/flat"]
        values = np.asarray(got[0][1])
        joints = len(motion.joint_names)
        assert values.shape == (4 + 7 * joints,)
        assert values[:4].tolist() == pytest.approx([4.0, 0.25, 0.75, 2.0])
        np.testing.assert_allclose(values[4:4 + 3 * joints].reshape(-1, 3), frame.positions, rtol=1e-5, atol=1e-4)
        np.testing.assert_allclose(values[4 + 3 * joints:].reshape(-1, 4), frame.rotations, atol=1e-6)
    finally:
        receiver.close()


def test_vmc_stream_decodes_back_into_the_pose_that_was_sent(dancer):
    motion, frame, height = dancer
    receiver = Receiver()
    try:
        send("vmc", motion, frame, height, receiver.port).close()
        joints = len(motion.joint_names)
        got = receiver.wait_for(3 + joints)
        assert got[0] == ("/VMC/Ext/OK", [1]) and got[1][0] == "/VMC/Ext/T"
        assert got[2] == ("/VMC/Ext/Root/Pos", ["root", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
        bones = [args for address, args in got if address == "/VMC/Ext/Bone/Pos"]
        names = [b[0] for b in bones]
        assert names[0] == "Hips" and {"LeftUpperLeg", "RightLowerArm", "Head", "Spine", "Chest"} <= set(names)
        # Undo Unity's axes (X mirrored) and units, then forward kinematics on the received bones.
        local = np.array([b[1:4] for b in bones]) * [-1.0, 1.0, 1.0]
        xyzw = np.array([b[4:8] for b in bones])
        rotations = np.column_stack([xyzw[:, 3], xyzw[:, 0], -xyzw[:, 1], -xyzw[:, 2]])
        scale = FIGURE_M / height
        rebuilt = ForwardKinematics(motion.parents, local[:, :] / scale).positions(rotations, local[0] / scale)
        error = np.abs(rebuilt - frame.positions).max() / height
        assert error < 1e-5, f"VMC round trip off by {error:.2e} of the figure's height"
    finally:
        receiver.close()


def test_vmc_uses_its_own_port_unless_one_is_configured():
    assert port_for("vmc", 9000, port_given=False) == VMC_PORT == 39539
    assert port_for("vmc", 40000, port_given=True) == 40000
    assert port_for("osceleton", 9000, port_given=False) == 9000


@pytest.mark.skipif(shutil.which("oscdump") is None, reason="liblo-tools (oscdump) is not installed")
@pytest.mark.parametrize("fmt, expect", [
    ("dancebox", "/dancebox/positions "), ("osceleton", '/joint sifff "head" 1 '),
    ("kinectv2", "/bodies/1/joints/Head fffs "), ("flat", "/dancebox/flat ffff"),
    ("vmc", '/VMC/Ext/Bone/Pos sfffffff "Hips" ')])
def test_each_preset_reaches_liblo_oscdump(dancer, fmt, expect, tmp_path):
    motion, frame, height = dancer
    import socket
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    dump = subprocess.Popen(["oscdump", "-L", str(port)], stdout=subprocess.PIPE, text=True)
    try:
        sender = OscSender("127.0.0.1", port, rate=30.0, fmt=fmt, skeleton=motion, figure_height=height)
        lines: list[str] = []
        reader = threading.Thread(target=lambda: lines.extend(iter(dump.stdout.readline, "")), daemon=True)
        reader.start()
        deadline = time.monotonic() + 10.0
        now = 100.0
        while time.monotonic() < deadline and not any(expect in line for line in lines):
            sender.send(frame, now=now)  # until oscdump is listening (it starts in its own time)
            now += 1.0
            time.sleep(0.05)
        sender.close()
        assert any(expect in line for line in lines), f"oscdump printed {lines[:5]}"
    finally:
        dump.terminate()
        dump.wait(5)


def test_the_daemon_streams_the_configured_preset(tmp_path):
    from appliance.audio import VirtualClock
    from appliance.daemon import Daemon
    from engine_fixtures import synthetic_database

    db = synthetic_database(tmp_path / "song.dbx")
    receiver = Receiver()
    clock = VirtualClock()
    daemon = Daemon(None, {"audio.backend": "null", "display.backend": "none", "sensor.url": ["none"],
                           "control.socket": "", "song.database": str(db), "outputs.osc_host": "127.0.0.1",
                           "outputs.osc_port": receiver.port, "outputs.osc_format": "vmc"}, clock=clock)
    try:
        daemon.start()
        for _ in range(3):
            clock.advance(0.5)
            daemon.step()
            time.sleep(0.05)
        got = receiver.wait_for(3 + 5)
        bones = [args for address, args in got if address == "/VMC/Ext/Bone/Pos"]
        assert bones[0][0] == "Hips" and {b[0] for b in bones} >= {"j1", "j4"}  # unnamed joints keep their names
        assert daemon.outputs.osc.address == ("127.0.0.1", receiver.port)
    finally:
        daemon.close()
        receiver.close()
