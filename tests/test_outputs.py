"""BVH recording of the live dance (rolling, bounded) and OSC over a real UDP socket."""

from __future__ import annotations

import socket

import numpy as np
import pytest

from appliance.database import load_database
from appliance.engine import DanceEngine
from appliance.motion import load_bvh
from appliance.outputs import BvhRecorder, OscSender

from engine_fixtures import synthetic_database


@pytest.fixture(scope="module")
def engine(tmp_path_factory):
    db = load_database(synthetic_database(tmp_path_factory.mktemp("db") / "song.dbx"))
    return db, DanceEngine(db)


def test_bvh_recorder_rolls_and_keeps_a_bounded_number_of_files(tmp_path, engine):
    db, dance = engine
    recorder = BvhRecorder(str(tmp_path / "rec"), db.skeleton(), fps=30.0, seconds=1.0, keep=2)
    frames = [dance.frame(i / 30.0) for i in range(100)]  # 3.3 s: three full files and a part
    for i, frame in enumerate(frames):
        recorder.add(frame.rotations, frame.root)
        if i % 30 == 29:
            recorder.wait()  # a live loop makes a file a minute; here the writer gets its time
    recorder.close()
    assert recorder.dropped_files == 0
    files = sorted((tmp_path / "rec").glob("dance-*.bvh"))
    assert recorder.files_written == 4 and len(files) == 2  # the oldest two were removed
    last = load_bvh(files[-1])
    assert last.num_frames == 10 and last.fps == pytest.approx(30.0, rel=1e-4)
    assert last.joint_names == db.joint_names
    # What was recorded is what was danced: the last frame's root and pose read back.
    np.testing.assert_allclose(last.root_translation[-1], frames[-1].root, atol=1e-4)
    np.testing.assert_allclose(last.world_positions()[-1], frames[-1].positions, atol=1e-3)


def test_osc_bundles_reach_a_udp_listener(engine):
    from pythonosc.osc_bundle import OscBundle

    db, dance = engine
    listener = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    listener.bind(("127.0.0.1", 0))
    listener.settimeout(2.0)
    port = listener.getsockname()[1]
    sender = OscSender("127.0.0.1", port, rate=10.0, joint_names=db.joint_names)
    try:
        frame = dance.frame(1.0)
        assert sender.send(frame, now=50.0)
        assert not sender.send(frame, now=50.05)  # 10 Hz: too soon
        bundle = OscBundle(listener.recv(65536))
        messages = {m.address: m.params for m in bundle}
        assert set(messages) == {"/dancebox/frame", "/dancebox/positions", "/dancebox/rotations", "/dancebox/joints"}
        t, user, motion, segment = messages["/dancebox/frame"]
        assert t == pytest.approx(frame.t) and segment == frame.segment
        np.testing.assert_allclose(np.reshape(messages["/dancebox/positions"], (-1, 3)), frame.positions, rtol=1e-5, atol=1e-5)
        assert len(messages["/dancebox/rotations"]) == 4 * len(db.joint_names)
        assert messages["/dancebox/joints"] == db.joint_names
        assert sender.send(dance.frame(1.2), now=50.2)
        assert "/dancebox/joints" not in {m.address for m in OscBundle(listener.recv(65536))}  # once a second
    finally:
        sender.close()
        listener.close()
