"""Real rendering through EGL offscreen (Mesa llvmpipe here), checked by pixels; the other
backends' behaviour where their hardware is missing."""

from __future__ import annotations

import os
import shutil
import subprocess
import threading
import wave

import numpy as np
import pytest

from appliance.display import DisplayError, Scene, open_display
from appliance.display.video import VideoWriter
from display_helpers import TPOSE_HEIGHT, TPOSE_NAMES, TPOSE_PARENTS, figure_mask, tpose

WIDTH, HEIGHT = 640, 360


@pytest.fixture
def offscreen():
    display = open_display("offscreen", WIDTH, HEIGHT)
    yield display
    display.close()


def scene(positions=None, **fields) -> Scene:
    return Scene(tpose() if positions is None else positions, TPOSE_PARENTS, TPOSE_HEIGHT,
                 joint_names=TPOSE_NAMES, **fields)


def test_tpose_draws_where_expected(offscreen):
    offscreen.draw(scene())
    image = offscreen.snapshot()
    assert image.shape == (HEIGHT, WIDTH, 3) and image.dtype == np.uint8
    mask = figure_mask(image)
    rows, cols = np.nonzero(mask)
    assert mask.sum() > 0.02 * mask.size
    # The camera centres the figure, upright, inside the frame.
    assert abs(cols.mean() - WIDTH / 2) < 0.05 * WIDTH
    assert 0.1 * HEIGHT < rows.min() and rows.max() < 0.95 * HEIGHT
    assert rows.max() - rows.min() > 0.5 * HEIGHT
    # Arms spread wider than the body is tall at the shoulders: the widest row is the arms.
    widths = mask.sum(axis=1)
    arm_row = int(np.argmax(widths))
    assert rows.min() < arm_row < (rows.min() + rows.max()) / 2
    # Background: the corners and the sky above the head carry no figure.
    assert not mask[: rows.min()].any()
    assert not mask[:, : int(0.2 * WIDTH)].any() and not mask[:, int(0.8 * WIDTH):].any()


def test_left_arm_reaches_to_the_screen_right_facing_the_camera(offscreen):
    # The figure faces +Z, towards the camera, so its left (+X) is on the image's right.
    offscreen.draw(scene(tpose(left_arm_x=120.0)))
    cols = np.nonzero(figure_mask(offscreen.snapshot()))[1]
    centre = (cols.min() + cols.max()) / 2
    spine_col = np.median(cols)
    assert cols.max() - spine_col > 1.25 * (spine_col - cols.min())
    assert centre > spine_col


def test_moving_the_figure_changes_the_pixels(offscreen):
    offscreen.draw(scene())
    before = offscreen.snapshot()
    raised = tpose()
    raised[6:8, 1] += np.float32([20, 45])  # left forearm up
    offscreen.draw(scene(raised))
    after = offscreen.snapshot()
    assert np.any(before != after, axis=2).sum() > 500
    # The figure changed in the upper half, on the right (its left arm); the camera reframes
    # a little for the raised hand, so compare the figure's silhouettes.
    changed = figure_mask(before) ^ figure_mask(after)
    rows, cols = np.nonzero(changed)
    assert changed.sum() > 300
    assert np.median(rows) < HEIGHT / 2 and np.median(cols) > WIDTH / 2


def test_walking_across_the_floor_is_followed(offscreen):
    for step in range(40):
        walked = tpose()
        walked[:, 0] += 5.0 * step
        offscreen.draw(scene(walked, time=step / 30))
    cols = np.nonzero(figure_mask(offscreen.snapshot()))[1]
    # Lagging behind but following: the figure stays near the middle, a little to the right.
    assert WIDTH / 2 - 0.02 * WIDTH < cols.mean() < 0.75 * WIDTH


def test_halted_message_draws_text(offscreen):
    empty = Scene(np.zeros((0, 3), np.float32), np.zeros(0, int), TPOSE_HEIGHT)
    offscreen.draw(empty)
    calm = offscreen.snapshot()
    offscreen.draw(Scene(empty.positions, empty.parents, TPOSE_HEIGHT,
                         halted="sensor hid://057e:0306 not found: is the Wii Remote switched on?"))
    halted = offscreen.snapshot()
    white = np.all(halted > 200, axis=2)
    red = (halted[..., 0] > 180) & (halted[..., 1] < 120) & (halted[..., 2] < 120)
    assert white.sum() > 300 and red.sum() > 300
    assert not np.all(calm > 200, axis=2).any()
    rows = np.nonzero(white)[0]
    assert 0.3 * HEIGHT < rows.mean() < 0.7 * HEIGHT  # centred on screen


def test_status_line_and_meters_draw(offscreen):
    offscreen.draw(scene())
    plain = offscreen.snapshot()
    offscreen.draw(scene(status="song.wav  wiimote ok  30 fps", user_intensity=1.0, motion_intensity=0.5))
    shown = offscreen.snapshot()
    top = np.all(shown[: HEIGHT // 12] > 200, axis=2)
    assert top.sum() > 100 and not np.all(plain[: HEIGHT // 12] > 200, axis=2).any()
    # The user meter (orange) is full, the motion meter (teal) half as long.
    bottom = shown[int(0.8 * HEIGHT):, : WIDTH // 2].astype(int)
    orange = (bottom[..., 0] > 200) & (bottom[..., 1] > 110) & (bottom[..., 1] < 190) & (bottom[..., 2] < 90)
    teal = (bottom[..., 1] > 160) & (bottom[..., 2] > 150) & (bottom[..., 0] < 120)
    assert orange.sum() > 1.6 * teal.sum() > 0


def test_two_skeleton_sizes_look_alike(offscreen):
    offscreen.draw(scene())
    centimetres = figure_mask(offscreen.snapshot())
    metres = open_display("offscreen", WIDTH, HEIGHT)
    try:
        metres.draw(Scene(tpose() / 100, TPOSE_PARENTS, TPOSE_HEIGHT / 100, joint_names=TPOSE_NAMES))
        in_metres = figure_mask(metres.snapshot())
    finally:
        metres.close()
    overlap = (centimetres & in_metres).sum() / (centimetres | in_metres).sum()
    assert overlap > 0.9


def test_bad_scene_and_wrong_thread_are_refused(offscreen):
    with pytest.raises(DisplayError, match="positions"):
        offscreen.draw(Scene(np.zeros((3, 2)), np.array([-1, 0, 1]), 1.0))
    failures = []
    worker = threading.Thread(target=lambda: _capture(failures, offscreen.draw, scene()))
    worker.start()
    worker.join()
    assert failures and "thread" in str(failures[0])
    offscreen.close()
    with pytest.raises(DisplayError, match="after close"):
        offscreen.snapshot()


def test_two_framebuffers_give_the_frame_before_the_last():
    display = open_display("offscreen", WIDTH, HEIGHT, framebuffers=2)
    try:
        display.draw(scene())
        with pytest.raises(DisplayError, match="two frames drawn"):
            display.previous_rgba()
        first = display.snapshot_rgba().copy()
        walked = tpose()
        walked[:, 0] += 60.0  # far enough that the camera, lagging, leaves the figure off centre
        display.draw(scene(walked, time=1 / 30))
        assert np.array_equal(display.previous_rgba(), first)
        assert not np.array_equal(display.snapshot_rgba(), first)
    finally:
        display.close()
    with pytest.raises(DisplayError, match="framebuffers must be 1 or 2"):
        open_display("offscreen", WIDTH, HEIGHT, framebuffers=3)


def test_a_skeleton_beyond_one_batch_of_bones_draws_the_same(offscreen, monkeypatch):
    # Drivers with little vertex uniform space get the capsules in several draws.
    from appliance.display import renderer

    offscreen.draw(scene())
    whole = offscreen.snapshot()
    monkeypatch.setattr(renderer, "_bones_per_batch", lambda vectors: 4)
    batched = open_display("offscreen", WIDTH, HEIGHT)
    try:
        assert batched._renderer._batch_bones == 4
        batched.draw(scene())
        assert np.array_equal(batched.snapshot(), whole)
    finally:
        batched.close()


def _capture(failures, call, *args):
    try:
        call(*args)
    except DisplayError as exc:
        failures.append(exc)


def test_none_display_takes_frames():
    display = open_display("none", 320, 200)
    display.draw(scene(status="x"))
    assert display.kind == "none" and display.frames_drawn == 1
    assert display.snapshot().shape == (200, 320, 3)
    assert display.last_scene.status == "x"
    display.close()


def test_hdmi_without_drm_device_says_so():
    if os.path.exists("/dev/dri/card0"):
        pytest.skip("this machine has a DRM device")
    with pytest.raises(DisplayError, match=r"hdmi display: no DRM device .*offscreen"):
        open_display("hdmi")
    with pytest.raises(DisplayError, match=r"/dev/dri/card1 does not exist"):
        open_display("hdmi", device="/dev/dri/card1")


def test_window_without_desktop_says_so(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(DisplayError, match="no desktop session"):
        open_display("window")


def test_window_with_an_unreachable_x_server_says_so(monkeypatch):
    monkeypatch.setenv("DISPLAY", ":97")
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(DisplayError, match=r"window display \(x11\): SDL cannot start video"):
        open_display("window")


def test_unknown_kind_and_option_are_named():
    with pytest.raises(DisplayError, match="did you mean 'offscreen'"):
        open_display("ofscreen")
    with pytest.raises(DisplayError, match="unknown option.*fullscreen"):
        open_display("offscreen", fullscreen=True)


def test_sdl_backend_code_draws_and_snapshots():
    # The window and hdmi backends share this class; SDL's own "offscreen" video driver runs it
    # here for real (context, swap, redraw-to-read) without a screen.
    from appliance.display._sdl import SdlGlDisplay

    display = SdlGlDisplay(WIDTH, HEIGHT, video_driver="offscreen", fullscreen=False, title="test",
                           vsync=False, camera_azimuth=0.0, what="sdl offscreen")
    try:
        display.draw(scene())
        image = display.snapshot()
    finally:
        display.close()
    mask = figure_mask(image)
    assert mask.sum() > 0.02 * mask.size
    assert abs(np.nonzero(mask)[1].mean() - WIDTH / 2) < 0.05 * WIDTH


def test_video_with_song_has_both_streams(offscreen, tmp_path):
    song = tmp_path / "song.wav"
    with wave.open(str(song), "wb") as out:
        out.setnchannels(1)
        out.setsampwidth(2)
        out.setframerate(22050)
        tone = (np.sin(np.arange(22050) * 2 * np.pi * 440 / 22050) * 8000).astype("<i2")
        out.writeframes(tone.tobytes())
    path = tmp_path / "dance.mp4"
    with VideoWriter(path, WIDTH, HEIGHT, 15, audio=song) as video:
        for step in range(15):
            moved = tpose()
            moved[:, 0] += step
            offscreen.draw(scene(moved))
            video.write(offscreen.snapshot())
    probe = subprocess.run(
        ["ffprobe", "-v", "error", "-show_entries", "stream=codec_type,codec_name", "-of", "csv=p=0", str(path)],
        capture_output=True, text=True, check=True,
    ).stdout.split()
    assert sorted(probe) == ["aac,audio", "h264,video"]


def test_video_refuses_odd_sizes_and_wrong_frames(tmp_path):
    with pytest.raises(DisplayError, match="even"):
        VideoWriter(tmp_path / "x.mp4", 641, 360, 30)
    with pytest.raises(DisplayError, match="does not exist"):
        VideoWriter(tmp_path / "x.mp4", 640, 360, 30, audio=tmp_path / "none.wav")
    with VideoWriter(tmp_path / "x.mp4", 64, 32, 30) as video:
        with pytest.raises(DisplayError, match=r"expected a \(32, 64, 3\) uint8 frame"):
            video.write(np.zeros((32, 64, 4), np.uint8))
        video.write(np.zeros((32, 64, 3), np.uint8))


def test_an_mp3_song_is_muxed_as_it_is_and_a_wav_one_as_aac(tmp_path):
    # MP4 holds MP3 sound: copying it spares the AAC encoder; WAV cannot go in as it is.
    song = tmp_path / "song.wav"
    with wave.open(str(song), "wb") as out:
        out.setnchannels(1)
        out.setsampwidth(2)
        out.setframerate(22050)
        out.writeframes((np.sin(np.arange(44100) * 2 * np.pi * 440 / 22050) * 8000).astype("<i2").tobytes())
    mp3 = tmp_path / "song.mp3"
    subprocess.run(["ffmpeg", "-v", "error", "-i", str(song), "-c:a", "libmp3lame", str(mp3)], check=True)
    codecs = {}
    for audio in (song, mp3):
        path = tmp_path / f"{audio.suffix[1:]}.mp4"
        with VideoWriter(path, 64, 32, 15, audio=audio) as video:
            for _ in range(15):
                video.write(np.zeros((32, 64, 3), np.uint8))
        codecs[audio.suffix] = subprocess.run(
            ["ffprobe", "-v", "error", "-select_streams", "a:0", "-show_entries", "stream=codec_name",
             "-of", "csv=p=0", str(path)], capture_output=True, text=True, check=True).stdout.strip()
    assert codecs == {".wav": "aac", ".mp3": "mp3"}


def test_an_mp3_with_side_data_is_still_copied(shared_data):
    # ffprobe lists such a stream as "mp3," (the shared songs carry ReplayGain side data).
    from appliance.display.video import _audio_codec

    song = shared_data / "music" / "arcade_anttis" / "1918.mp3"
    assert _audio_codec(shutil.which("ffmpeg"), song) == ["-c:a", "copy"]
