"""Material the product has never seen, as a stranger brings it: songs in every common sample
format, rate and container, cut off, renamed, clipped, offset, very loud or very quiet, without a
beat or with silence around them; BVH from other tools (rotation orders, units, up axes, frame
rates, Unreal/Blender/Mixamo naming, a dancer far from the origin, no end sites, Windows line
endings, trailing garbage, a wrong frame count); configs with typos and unknown sensors; a serial
adapter unplugged and plugged back at its stable name; a Wii Remote stream full of junk.

Every input is made here, in ``tmp_path``: synthetic known-answer songs (a drum pattern at a known
tempo) and the shared clips transformed on the fly. For each, what a user would expect: the same
dance (beats within 30 ms of the clean file's, the same skeleton standing), or a clear error
naming the file and the cause, or a warning, while the rest goes on.
"""

from __future__ import annotations

import io
import json
import os
import pty
import queue
import re
import shutil
import subprocess
import time
import tty
from contextlib import redirect_stdout
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import soundfile

import variants as V
from appliance.engine import EngineSettings
from appliance.errors import AnalysisError, ConfigError
from appliance.motion import figure_height, find_joint, load_bvh, save_bvh
from appliance.sensors import Sample, SensorReader, SensorState, take_samples
from appliance.sensors import witmotion as wit
from offline_tools.audio_io import declared_seconds, load_audio
from offline_tools.cli import main as dancebox_build
from offline_tools.music_analysis import analyse_music

SR = 22050
BPM = 120.0
HAS_FFMPEG = shutil.which("ffmpeg") is not None


def _beats_match(a: np.ndarray, b: np.ndarray, tolerance: float = 0.03) -> float:
    """Share of the beats of ``a`` with a beat of ``b`` within ``tolerance`` seconds."""
    if not len(a) or not len(b):
        return 0.0
    return float(np.mean(np.min(np.abs(a[:, None] - b[None, :]), axis=1) <= tolerance))


@pytest.fixture(scope="module")
def drums() -> np.ndarray:
    """16 s of kick, snare, hats and bass at 120 BPM, mono float32 at 22050 Hz (4/4, 8 bars)."""
    return V.click_track(BPM, 16.0, sr=SR)


@pytest.fixture(scope="module")
def clean(drums, tmp_path_factory):
    """The analysis of the clean drum track (the answer every variant must give again)."""
    path = tmp_path_factory.mktemp("clean") / "drums.wav"
    soundfile.write(path, drums, SR, subtype="PCM_16")
    return analyse_music(path)


def test_the_clean_drum_track_has_its_known_beat(clean):
    period = (clean.beats[-1] - clean.beats[0]) / (len(clean.beats) - 1)  # beats fall on 23 ms frames
    assert period == pytest.approx(60.0 / BPM, abs=0.005)
    assert clean.meter == 4 and len(clean.beats) >= 28


# ------------------------------------------------------------------------------ audio formats
SUBTYPES = ("PCM_U8", "PCM_16", "PCM_24", "PCM_32", "FLOAT")


@pytest.mark.parametrize("rate", [8000, 22050, 44100, 48000, 96000])
def test_every_rate_and_sample_format_decodes_to_the_same_song(rate, drums, tmp_path):
    """8/16/24/32-bit and float WAV, mono and stereo, at every common rate: the same mono signal
    at the analysis rate (8 kHz loses the top octave only), at full scale, the same length."""
    import librosa

    source = librosa.resample(drums, orig_sr=SR, target_sr=rate) if rate != SR else drums
    band = librosa.resample(librosa.resample(drums, orig_sr=SR, target_sr=min(rate, SR)),
                            orig_sr=min(rate, SR), target_sr=SR)[:len(drums)]
    for channels in (1, 2):
        frames = source if channels == 1 else np.stack([source, source], axis=1)
        for subtype in SUBTYPES:
            path = tmp_path / f"{rate}_{channels}_{subtype}.wav"
            soundfile.write(path, frames, rate, subtype=subtype)
            audio = load_audio(path)
            what = f"{rate} Hz, {channels} channel(s), {subtype}"
            assert audio.source_rate == rate and audio.channels == channels and audio.sample_rate == SR, what
            assert abs(len(audio.samples) - len(drums)) <= SR * 0.01, what
            n = min(len(band), len(audio.samples))
            r = np.corrcoef(band[:n], audio.samples[:n])[0, 1]
            assert r > 0.99, f"{what}: correlation {r:.4f} with the source"
            assert np.abs(audio.samples).max() == pytest.approx(np.abs(band).max(), rel=0.05), what
            assert not audio.warnings, what


def test_24_bit_mono_at_96_khz_and_stereo_float_at_8_khz_dance_to_the_same_beats(drums, clean, tmp_path):
    import librosa

    high = tmp_path / "hi.wav"
    soundfile.write(high, librosa.resample(drums, orig_sr=SR, target_sr=96000), 96000, subtype="PCM_24")
    low = tmp_path / "lo.wav"
    y8 = librosa.resample(drums, orig_sr=SR, target_sr=8000)
    soundfile.write(low, np.stack([y8, -y8 * 0.5], axis=1), 8000, subtype="FLOAT")
    for path in (high, low):
        music = analyse_music(path)
        assert _beats_match(clean.beats, music.beats) > 0.95, path.name
        assert music.meter == clean.meter


@pytest.mark.parametrize("subtype", SUBTYPES + ("DOUBLE",))
def test_the_box_plays_every_sample_format_at_full_level(subtype, drums, tmp_path):
    """The box decodes the song itself (appliance/audio.py, int16 for the sound card): a float WAV,
    the default export of many editors, once came out as silence (libsndfile hands float samples
    to an int16 read unscaled). Every format plays the song at its level; float above full scale
    is clipped, not wrapped."""
    from appliance.audio import decode_song

    expected = np.round(np.clip(drums, -1, 1) * 32767)
    for gain in (1.0, 4.0) if subtype in ("FLOAT", "DOUBLE") else (1.0,):
        path = tmp_path / f"{subtype}_{gain}.wav"
        soundfile.write(path, np.stack([drums, drums], axis=1) * gain, SR, subtype=subtype)
        song = decode_song(path)
        assert song.rate == SR and song.samples.shape == (len(drums), 2) and song.samples.dtype == np.int16
        got = song.samples[:, 0].astype(float)
        if gain == 1.0:
            step = 256 if subtype == "PCM_U8" else 2  # 8 bits: a step of 1/128
            assert np.abs(got - expected).max() <= step, subtype
        else:
            assert np.abs(got).max() >= 32766 and np.corrcoef(got, np.clip(drums * gain, -1, 1))[0, 1] > 0.999


def _containers(drums: np.ndarray, folder: Path) -> dict[str, Path]:
    """The drum track as FLAC, OGG and (with ffmpeg) MP3, and two of them under a wrong extension."""
    out = {"flac": folder / "s.flac", "ogg": folder / "s.ogg"}
    soundfile.write(out["flac"], np.stack([drums, drums], axis=1), SR)
    soundfile.write(out["ogg"], drums, SR)
    if HAS_FFMPEG:
        out["mp3"] = folder / "s.mp3"
        subprocess.run(["ffmpeg", "-nostdin", "-y", "-loglevel", "error", "-i", str(out["flac"]), "-b:a", "192k",
                        str(out["mp3"])], check=True)
        out["mp3 named .wav"] = folder / "really_an_mp3.wav"
        shutil.copy(out["mp3"], out["mp3 named .wav"])
    out["flac named .mp3"] = folder / "really_a_flac.mp3"
    shutil.copy(out["flac"], out["flac named .mp3"])
    return out


def test_flac_ogg_mp3_and_wrong_extensions_dance_to_the_same_beats(drums, clean, tmp_path):
    """The file's bytes, not its name, decide how it is decoded; lossy codecs keep the beats."""
    for what, path in _containers(drums, tmp_path).items():
        music = analyse_music(path)
        assert music.duration == pytest.approx(clean.duration, abs=0.1), what
        assert _beats_match(clean.beats, music.beats) > 0.95, f"{what}: beats {music.beats[:4]}"
        assert not music.warnings, what


# ----------------------------------------------------------------------- damaged song files
def _cut(path: Path, share: float) -> Path:
    data = path.read_bytes()
    out = path.with_name("cut_" + path.name)
    out.write_bytes(data[:int(len(data) * share)])
    return out


def test_a_song_file_cut_off_is_said_not_danced_to_in_silence(drums, tmp_path, capsys):
    """A half-copied WAV or FLAC decodes half the song without a word from libsndfile or ffmpeg:
    the header's length is compared with what decodes, and the user is told."""
    long = np.tile(drums, 2)  # 32 s: half of it is still a song
    wav, flac = tmp_path / "song.wav", tmp_path / "song.flac"
    soundfile.write(wav, long, SR, subtype="PCM_16")
    soundfile.write(flac, long, SR)
    for path in (wav, flac):
        assert declared_seconds(path.read_bytes()) == pytest.approx(32.0, abs=0.01)
        whole = load_audio(path)
        assert not whole.warnings
        cut = _cut(path, 0.5)
        audio = load_audio(cut)
        assert audio.duration == pytest.approx(16.0, abs=1.0)
        assert len(audio.warnings) == 1 and "cut off" in audio.warnings[0] and "32.0 s" in audio.warnings[0]
        assert audio.warnings[0].startswith(str(cut))
    code = dancebox_build(["music", str(_cut(wav, 0.5)), "--json"])
    out, err = capsys.readouterr()
    assert code == 0 and "warning:" in err and "cut off" in err
    assert "cut off" in json.loads(out.splitlines()[-1])["warnings"][0]


@pytest.mark.skipif(not HAS_FFMPEG, reason="ffmpeg makes the mp3")
def test_an_mp3_cut_below_the_minimum_says_it_was_cut_off(drums, tmp_path):
    flac = tmp_path / "s.flac"
    soundfile.write(flac, np.tile(drums, 2), SR)
    mp3 = tmp_path / "s.mp3"
    subprocess.run(["ffmpeg", "-nostdin", "-y", "-loglevel", "error", "-i", str(flac), str(mp3)], check=True)
    with pytest.raises(AnalysisError, match=r"at least 8 s.*header says 32\.0 s.*cut off"):
        analyse_music(_cut(mp3, 0.15))


def test_a_streaming_wav_without_a_length_is_no_warning(drums, tmp_path):
    """Recorders that stream write 0 or 0xFFFFFFFF as the data size: no length declared, no warning."""
    path = tmp_path / "stream.wav"
    soundfile.write(path, drums, SR, subtype="PCM_16")
    data = bytearray(path.read_bytes())
    at = data.index(b"data")
    data[at + 4:at + 8] = b"\xff\xff\xff\xff"
    path.write_bytes(bytes(data))
    assert declared_seconds(bytes(data)) is None
    audio = load_audio(path)
    assert audio.duration == pytest.approx(16.0, abs=0.05) and not audio.warnings


@pytest.mark.parametrize("make, message", [
    (lambda p, y: p.write_bytes(b"RIFF\x24\x00\x00\x00WAVEfmt "), "cannot decode as audio"),
    (lambda p, y: soundfile.write(p, y[:5 * SR], SR, format="WAV"), r"5\.00 s long; at least 8 s"),
    (lambda p, y: soundfile.write(p, 0.5 * np.sin(2 * np.pi * 440 * np.arange(16 * SR) / SR), SR, format="WAV"),
     "no steady beat found"),
    (lambda p, y: soundfile.write(p, y * 1e-5, SR, format="WAV", subtype="FLOAT"), "the audio is silent"),
    (lambda p, y: p.write_text("<html><body>404 Not Found</body></html>"), "is a text file"),
])
def test_songs_that_cannot_be_danced_say_why(make, message, drums, tmp_path, capsys):
    """A header-only WAV, a 5 s song, a sustained tone (no beat), a muted export, an HTML error
    page saved as .mp3: one line naming the file and the cause, exit code 2, no traceback."""
    path = tmp_path / "song.mp3"
    make(path, drums)
    assert dancebox_build(["music", str(path)]) == 2
    err = capsys.readouterr().err
    assert re.search(message, err) and str(path) in err and "Traceback" not in err


def test_silence_before_and_after_the_music_gets_no_beats(drums, clean, tmp_path):
    """30 s of digital silence, the music, 30 s of silence: beats only where the music is, the
    segments still cover the whole file (the dance goes on through the silence)."""
    path = tmp_path / "padded.flac"
    gap = np.zeros(30 * SR, dtype=np.float32)
    soundfile.write(path, np.concatenate([gap, drums, gap]), SR)
    music = analyse_music(path)
    assert music.duration == pytest.approx(76.0, abs=0.05)
    assert music.beats[0] > 29.5 and music.beats[-1] < 46.5, (music.beats[0], music.beats[-1])
    assert _beats_match(clean.beats + 30.0, music.beats) > 0.95
    assert music.segments[0, 0] == 0.0 and music.segments[-1, 1] == pytest.approx(music.duration)


@pytest.mark.parametrize("name, level", [("clipped", "clip"), ("dc_offset", "dc"), ("hot_float", 1000.0),
                                         ("-60 dB", 1e-3)])
def test_clipping_dc_offset_and_extreme_levels_keep_the_beats(name, level, drums, clean, tmp_path):
    """A limiter-crushed master, a DC offset of 0.6, float samples at +60 dB (a DAW's unnormalised
    bounce) and a track 60 dB down: the same beats as the clean track."""
    path = tmp_path / f"{name}.wav"
    if level == "clip":
        soundfile.write(path, np.clip(drums * 20, -1, 1), SR, subtype="PCM_16")
    elif level == "dc":
        soundfile.write(path, drums * 0.35 + 0.6, SR, subtype="PCM_16")
    else:
        soundfile.write(path, (drums * level).astype(np.float32), SR, subtype="FLOAT")
    music = analyse_music(path)
    assert _beats_match(clean.beats, music.beats) > 0.95, f"{name}: beats {music.beats[:4]}"


def test_noise_without_a_beat_still_builds_a_steady_grid(tmp_path):
    """White noise has no beat to find; the analysis does not crash and lays a steady grid (the
    dance keeps going) rather than beats that jump around."""
    path = tmp_path / "noise.wav"
    soundfile.write(path, 0.3 * np.random.default_rng(0).standard_normal(16 * SR), SR, subtype="PCM_16")
    music = analyse_music(path)
    periods = np.diff(music.beats)
    assert len(music.beats) >= 8 and np.ptp(periods) < 0.25 * np.median(periods)


@pytest.mark.xfail(strict=True, reason="the tracker keeps one tempo for the whole song (librosa's DP at "
                   "the global tempo): after a tempo change the beats follow the old tempo; --beats FILE "
                   "gives the real ones")
def test_a_tempo_change_halfway_is_followed(tmp_path):
    path = tmp_path / "change.wav"
    soundfile.write(path, np.concatenate([V.click_track(90, 20, sr=SR), V.click_track(140, 20, sr=SR)]), SR)
    music = analyse_music(path)
    late = music.beats[music.beats > 24.0]
    assert (late[-1] - late[0]) / (len(late) - 1) == pytest.approx(60 / 140, rel=0.05)


# ------------------------------------------------------------------------------ BVH variants
UNREAL = {"hip": "pelvis", "abdomen": "spine_01", "chest": "spine_03", "neck": "neck_01", "head": "head",
          "leftEye": "eye_l", "rightEye": "eye_r"}
for _daz, _new in (("Collar", "clavicle"), ("Shldr", "upperarm"), ("ForeArm", "lowerarm"), ("Hand", "hand"),
                   ("Thumb1", "thumb_01"), ("Thumb2", "thumb_02"), ("Index1", "index_01"), ("Index2", "index_02"),
                   ("Mid1", "middle_01"), ("Mid2", "middle_02"), ("Ring1", "ring_01"), ("Ring2", "ring_02"),
                   ("Pinky1", "pinky_01"), ("Pinky2", "pinky_02"), ("Buttock", "buttock"), ("Thigh", "thigh"),
                   ("Shin", "calf"), ("Foot", "foot")):
    UNREAL.update({f"l{_daz}": f"{_new}_l", f"r{_daz}": f"{_new}_r"})
# Blender's naming (Rigify-like metarig): "thigh.L", "upperarm.R", a bare "spine".
BLENDER = {k: re.sub(r"_([lr])$", lambda m: "." + m.group(1).upper(), v.replace("_01", "").replace("_03", ".003"))
           for k, v in UNREAL.items()}


def _renamed(motion, table):
    return replace(motion, joint_names=[table.get(n, n) for n in motion.joint_names])


def _far_walk(motion):
    """The dancer 100 figure heights from the origin and walking 25 more over the clip."""
    h = figure_height(motion)
    path = motion.root_translation.copy()
    path[:, 0] += 100 * h + np.linspace(0, 25 * h, len(path))
    path[:, 2] += 60 * h
    return replace(motion, root_translation=path)


TEXT_EDITS = {
    "crlf_tabs": lambda b: b.replace(b"\n", b"\r\n").replace(b" ", b"\t"),
    "trailing_text": lambda b: b + b"\n# exported by SomeMocap 3.1\nEND\n",
    "trailing_binary": lambda b: b + bytes(range(256)) * 4,
    "no_end_sites": lambda b: re.sub(rb"\s*End Site\s*\{[^}]*\}", b"", b),
    "frames_fewer_than_rows": lambda b: re.sub(rb"Frames: (\d+)", lambda m: b"Frames: %d" % (int(m.group(1)) - 60), b),
}
BROKEN = {  # name: (edit, what the error must say)
    "frames_more_than_rows": (lambda b: re.sub(rb"Frames: (\d+)", lambda m: b"Frames: %d" % (int(m.group(1)) + 60), b),
                              "truncated motion block"),
    "comma_frame_time": (lambda b: re.sub(rb"Frame Time: 0\.", b"Frame Time: 0,", b), "expected seconds after 'Frame Time:'"),
    "msvc_nan": (lambda b: _first_value(b, b"-1.#IND00"), "expected a number"),
    "utf16": (lambda b: b.decode().encode("utf-16"), "expected 'HIERARCHY'"),
    "one_frame": (lambda b: _one_frame(b), "need at least 2"),
}


def _first_value(data: bytes, token: bytes) -> bytes:
    """The first value of the third frame line replaced by ``token`` (a Windows exporter's NaN)."""
    head, rows = data.split(b"Frame Time:", 1)
    lines = rows.split(b"\n")
    values = lines[3].split(b" ")
    values[0] = token
    lines[3] = b" ".join(values)
    return head + b"Frame Time:" + b"\n".join(lines)


def _one_frame(data: bytes) -> bytes:
    head, rows = data.split(b"Frame Time:", 1)
    lines = rows.split(b"\n")
    return re.sub(rb"Frames: \d+", b"Frames: 1", head) + b"Frame Time:" + b"\n".join(lines[:2]) + b"\n"


@pytest.fixture(scope="module")
def stranger_library(tmp_path_factory, shared_data):
    """One folder per variant of a 12 s shared salsa cut, and what each must read as."""
    root = tmp_path_factory.mktemp("stranger_bvh")
    source = V.source_clips(shared_data, "daz")[0]
    motions = {"base": source, "unreal": _renamed(source, UNREAL), "blender": _renamed(source, BLENDER),
               "mixamo": V.mixamo_from_daz(source), "z_up": V.z_up(source), "metres": V.rescaled(source, 0.01),
               "inches": V.rescaled(source, 1 / 2.54), "walk_far": _far_walk(source),
               "two_frames": V.clip(source, 3.0, 2 / source.fps)}
    for order in ("ZXY", "XYZ", "YXZ"):
        motions[f"all_{order}"] = replace(source, rotation_orders=[order] * source.num_joints)
    for fps in (24, 30, 60, 120):
        motions[f"fps_{fps}"] = source.resampled(fps)
    files = {}
    for name, motion in motions.items():
        files[name] = root / name / f"{name}.bvh"
        files[name].parent.mkdir()
        save_bvh(motion, files[name])
    plain = files["base"].read_bytes()
    for name, edit in TEXT_EDITS.items():
        files[name] = root / name / f"{name}.bvh"
        files[name].parent.mkdir()
        files[name].write_bytes(edit(plain))
    broken = {}
    for name, (edit, message) in BROKEN.items():
        broken[name] = (root / "broken" / f"{name}.bvh", message)
        broken[name][0].parent.mkdir(exist_ok=True)
        broken[name][0].write_bytes(edit(plain))
    return {"root": root, "files": files, "broken": broken, "source": source}


def _cli_json(argv: list[str]) -> tuple[int, dict]:
    buffer = io.StringIO()
    with redirect_stdout(buffer):
        code = dancebox_build(argv + ["--json"])
    return code, json.loads([line for line in buffer.getvalue().splitlines() if line.startswith("{")][-1])


def test_every_variant_is_listed_and_every_broken_file_named_with_its_line(stranger_library, monkeypatch, tmp_path):
    monkeypatch.setenv("DANCEBOX_CACHE", str(tmp_path / "cache"))
    lib = stranger_library
    code, listing = _cli_json(["library", str(lib["root"]), "--jobs", "2"])
    assert code == 1  # errors were found, and said
    by_name = {Path(f["path"]).stem: f for f in listing["files"]}
    assert set(by_name) == set(lib["files"]), sorted(set(lib["files"]) ^ set(by_name))
    errors = {Path(e["path"]).stem: e for e in listing["errors"]}
    assert set(errors) == set(lib["broken"])
    for name, (path, message) in lib["broken"].items():
        assert message in errors[name]["error"] and str(path) in errors[name]["where"], errors[name]
    source = lib["source"]
    for name, f in by_name.items():
        fps = float(name.split("_")[1]) if name.startswith("fps_") else source.fps
        assert f["fps"] == pytest.approx(fps, rel=1e-3), name
        if name != "two_frames":
            assert f["intensity_max"] > f["intensity_min"] > 0, name
    frames = {name: f["frames"] for name, f in by_name.items()}
    assert frames["frames_fewer_than_rows"] == source.num_frames - 60  # as declared; the rest is ignored
    assert frames["two_frames"] == 2 and frames["crlf_tabs"] == frames["trailing_binary"] == source.num_frames
    families = {name: f["skeleton"].split("-")[0] for name, f in by_name.items()}
    assert families["mixamo"] == "mixamo" and families["base"] == families["all_XYZ"] == "daz"


@pytest.mark.parametrize("name", ["unreal", "blender", "all_YXZ", "metres", "z_up", "walk_far", "no_end_sites",
                                  "trailing_binary", "fps_24"])
def test_variant_joints_are_found_by_role_and_the_figure_stands(name, stranger_library):
    """Whatever the naming, order, units, up axis or place, the body parts are found and the figure
    read back is the source's, scaled: hips above the feet, head above the hips, on the floor."""
    from appliance.motion.skeleton import rooted_at_body, to_y_up

    source = stranger_library["source"]
    motion = to_y_up(rooted_at_body(load_bvh(stranger_library["files"][name])))
    scale = {"metres": 0.01, "inches": 1 / 2.54}.get(name, 1.0)
    height = figure_height(motion)
    assert height == pytest.approx(figure_height(source) * scale, rel=0.01)
    roles = {role: find_joint(motion, role) for role in ("hips", "head", "left_hand", "right_hand", "left_foot",
                                                         "right_foot", "left_shin", "right_forearm")}
    assert len(set(roles.values())) == len(roles), roles
    y = motion.world_positions()[..., 1]
    feet = y[:, [roles["left_foot"], roles["right_foot"]]]
    assert np.median(y[:, roles["hips"]] - feet.mean(axis=1)) / height > 0.3
    assert np.median(y[:, roles["head"]] - y[:, roles["hips"]]) / height > 0.2
    assert abs(np.median(feet.min(axis=1)) - np.median(y.min(axis=1))) / height < 0.15


@pytest.mark.parametrize("names, families", [(("unreal", "blender", "base"), 3), (("inches", "walk_far"), 1)])
def test_a_library_of_strangers_builds_and_renders_a_standing_dance(names, families, stranger_library, drums,
                                                                   tmp_path, monkeypatch):
    """Unreal and Blender naming beside Daz naming (three families, two retargeted); the same
    skeleton in inches beside a dancer 100 heights from the origin: one database, and a dance
    that stands, on the floor, where the camera can follow it."""
    from test_unseen_variants import _assert_standing, _stance

    from appliance.cli import main as dancebox
    from appliance.database import SongDatabase
    from offline_tools.build import BuildSettings, build_database
    from offline_tools.candidates import CandidateSettings

    monkeypatch.setenv("DANCEBOX_CACHE", str(tmp_path / "cache"))
    library = tmp_path / "library"
    library.mkdir()
    for name in names:
        os.symlink(stranger_library["files"][name].parent, library / name)
    song = tmp_path / "song.ogg"
    soundfile.write(song, drums, SR)
    settings = BuildSettings(candidates=replace(CandidateSettings(), max_per_segment=40))
    result = build_database(song, [str(library)], tmp_path / "song.dbx", settings)
    assert result.summary["library_errors"] == [] and result.summary["music_warnings"] == []
    mix = result.summary["skeleton_mix"]
    assert len(mix) == families and sum(m["retargeted"] for m in mix.values()) == families - 1, mix
    assert all(m["candidates"] > 0 for m in mix.values()), mix
    db = SongDatabase.load(tmp_path / "song.dbx")
    height = figure_height(db.skeleton())
    dance = tmp_path / "dance.bvh"
    buffer = io.StringIO()
    with redirect_stdout(buffer):
        assert dancebox(["render", "--db", str(tmp_path / "song.dbx"), "--out", str(dance), "--seconds", "8",
                         "--json"]) == 0
    motion = load_bvh(dance)
    assert motion.duration == pytest.approx(8.0, abs=0.05)
    _assert_standing(_stance(motion, height), f"dance from {', '.join(names)}")
    hips = motion.world_positions()[:, find_joint(motion, "hips")]
    assert np.all(np.isfinite(hips))


# ------------------------------------------------------------------------------- configs
@pytest.mark.parametrize("text, expected", [
    ("[engine]\nalpah = 1.2\n", r"line 2: engine\.alpah: unknown key.*did you mean 'engine\.alpha'"),
    ("[sensr]\nurl = \"hid://\"\n", r"line 1: sensr: unknown section \[sensr\] \(did you mean \[sensor\]\?\)"),
    ("[engine]\nalpha = \"1.5\"\n", r"line 2: engine\.alpha: expected a number"),
    ("[song]\nloop = \"yes\"\n", r"line 2: song\.loop: expected a boolean"),
    ("[sensor]\nurl = \"bluetooth://wiimote\"\n", r"line 2: sensor\.url: .*unknown kind 'bluetooth'"),
    ("[sensor]\nurl = \"wiimote\"\n", r"line 2: sensor\.url: .*unknown kind"),
    ("[sensor]\nurl = [\"hid://\", \"serial:///dev/ttyUSB0?baud=fast\"]\n", r"sensor\.url: entry 2: .*baud='fast'"),
    ("[sensor]\nurl = \"serial:///dev/ttyUSB0?protocl=line\"\n", r"unknown option\(s\) protocl"),
    ("[sensor]\nurl = \"serial:///dev/ttyUSB0?protocol=nmea\"\n", r"serial protocol must be one of"),
])
def test_config_mistakes_name_key_line_and_fix(text, expected, tmp_path):
    from appliance.config import load_config

    path = tmp_path / "config.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as caught:
        load_config(path)
    assert re.search(expected, str(caught.value)), str(caught.value)
    assert str(path) in str(caught.value)


def test_a_config_with_only_some_sections_takes_defaults_and_a_take_not_yet_there_is_no_error(tmp_path):
    from appliance.config import load_config

    path = tmp_path / "config.toml"
    path.write_text(f'[sensor]\nurl = "replay://{tmp_path / "later.jsonl"}?speed=2"\n')
    config = load_config(path)
    assert config["sensor.url"] == [f"replay://{tmp_path / 'later.jsonl'}?speed=2"]
    assert config["engine.alpha"] == EngineSettings().alpha and config["display.fps"] == 30.0
    assert load_config(tmp_path / "empty.toml", missing_ok=True)["audio.backend"] == "alsa"


def test_the_daemon_with_an_unknown_sensor_stays_up_and_shows_the_line(tmp_path):
    from engine_fixtures import synthetic_database

    from appliance.audio import VirtualClock
    from appliance.daemon import Daemon

    db = synthetic_database(tmp_path / "song.dbx")
    path = tmp_path / "config.toml"
    path.write_text(f'[song]\ndatabase = "{db}"\n[audio]\nbackend = "null"\n[display]\nbackend = "none"\n'
                    '[control]\nsocket = ""\n[sensor]\nurl = "wiimote://"\n')
    clock = VirtualClock()
    daemon = Daemon(str(path), clock=clock)
    daemon.start()
    try:
        for _ in range(5):
            clock.advance(1 / 30)
            daemon.step()
        status = daemon.status()
        assert "line 10: sensor.url" in status["halted"] and "unknown kind 'wiimote'" in status["halted"]
        path.write_text(path.read_text().replace("wiimote://", "none"))
        assert daemon.reload() == {"ok": True}
        clock.advance(1 / 30)
        daemon.step()
        assert daemon.halted is None
        reply = daemon.set_value("sensor.url", "blutooth://remote")  # `dancebox ctl set`: refused, said
        assert reply["ok"] is False and "unknown kind 'blutooth'" in reply["error"]
        assert daemon.config["sensor.url"] == ["none"] and daemon.halted is None
    finally:
        daemon.close()


# ------------------------------------------------------------------------------ sensors
def _drain_until(q: queue.Queue, done, timeout: float) -> list:
    items, deadline = [], time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            items.append(q.get(timeout=0.05))
        except queue.Empty:
            continue
        if done(items):
            return items
    raise AssertionError(f"timed out; states: {[i.state for i in items if isinstance(i, SensorState)]}")


def test_a_serial_adapter_unplugged_and_plugged_back_at_its_stable_name_streams_again(tmp_path):
    """A real pty behind a stable name (as the udev rule's /dev/dancebox-imu): the adapter goes
    (the pty closes, the link goes), the reader waits; a new adapter appears under the same name
    (another pty): the reader reconnects by itself and the samples flow again."""
    link = tmp_path / "dancebox-imu"

    def plug() -> tuple[int, int]:
        master, slave = pty.openpty()
        tty.setraw(slave)
        if link.is_symlink():
            link.unlink()
        os.symlink(os.ttyname(slave), link)
        return master, slave

    master, slave = plug()
    q: queue.Queue = queue.Queue()
    reader = SensorReader(f"serial://{link}?protocol=witmotion", q, backoff=(0.02, 0.1), read_timeout=0.05)
    reader.start()
    try:
        _drain_until(q, lambda items: any(isinstance(i, SensorState) and i.state == "connected" for i in items), 10)
        os.write(master, b"\x13\x37" + wit.accel_packet(0.0, 0.0, 1.0) * 3)
        got = _drain_until(q, lambda items: sum(isinstance(i, Sample) for i in items) >= 3, 10)
        assert [round(s.az, 3) for s in got if isinstance(s, Sample)][:3] == [1.0, 1.0, 1.0]
        os.close(slave)
        os.close(master)  # unplugged: the tty is gone, and udev removes the link
        link.unlink()
        _drain_until(q, lambda items: any(isinstance(i, SensorState) and i.state == "waiting" for i in items), 10)
        time.sleep(0.3)  # a few failed reopens while nothing is there
        master, slave = plug()
        _drain_until(q, lambda items: any(isinstance(i, SensorState) and i.state == "connected" for i in items), 10)
        os.write(master, wit.accel_packet(0.5, -0.5, 0.25) * 2)
        got = _drain_until(q, lambda items: any(isinstance(i, Sample) for i in items), 10)
        sample = next(i for i in got if isinstance(i, Sample))
        assert (sample.ax, sample.ay, sample.az) == (0.5, -0.5, 0.25) and reader.state == "connected"
    finally:
        reader.stop()
        for fd in (master, slave):
            try:
                os.close(fd)
            except OSError:
                pass


def test_a_wiimote_stream_with_junk_reports_gives_exactly_the_clean_samples(tmp_path):
    """A recorded Wii Remote take with junk between the reports (unknown report ids, reports cut
    short, empty reads, bytes of a Bluetooth stack's debris): every clean sample, none invented."""
    clean = Path(__file__).resolve().parent / "data" / "wiimote_wrist_gap.jsonl"
    lines = clean.read_text().splitlines()
    rng = np.random.default_rng(7)
    junk = [bytes([0x00]), bytes([0x99, 0x01, 0x02]), bytes([0xFF] * 30), bytes([0x31, 0x00]),
            bytes([0x33, 0x00, 0x00, 0x80]), bytes([0x37]) + bytes(5), bytes([0x3D, 1, 2]),
            bytes([0x42]) + rng.integers(0, 256, 40, dtype=np.uint8).tobytes()]
    out = [lines[0]]
    for k, line in enumerate(lines[1:]):
        out.append(line)
        record = json.loads(line)
        if record.get("dir") == "in" and k % 3 == 0:
            out.append(json.dumps({"t": record["t"], "dir": "in", "hex": junk[k % len(junk)].hex()}))
    dirty = tmp_path / "dirty.jsonl"
    dirty.write_text("\n".join(out) + "\n")
    expected, got = take_samples(clean), take_samples(dirty)
    assert len(expected) > 100
    assert got.shape == expected.shape and np.array_equal(got, expected)
