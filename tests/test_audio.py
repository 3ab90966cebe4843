"""Song decoding, finding the song beside its database, the null and ALSA playback clocks."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap
import wave

import numpy as np
import pytest

from appliance import audio
from appliance.audio import NullPlayer, VirtualClock, decode_song, find_song_file
from appliance.errors import AudioError, DatabaseError


def write_wav(path, samples: np.ndarray, rate: int = 22050, width: int = 2) -> None:
    with wave.open(str(path), "wb") as handle:
        handle.setnchannels(samples.shape[1])
        handle.setsampwidth(width)
        handle.setframerate(rate)
        if width == 1:
            handle.writeframes((samples.astype(np.int32) // 256 + 128).astype(np.uint8).tobytes())
        else:
            handle.writeframes(samples.astype("<i2").tobytes())


def tone(seconds: float = 0.5, rate: int = 22050, channels: int = 2) -> np.ndarray:
    t = np.arange(int(seconds * rate)) / rate
    mono = (12000 * np.sin(2 * np.pi * 440 * t)).astype(np.int16)
    return np.repeat(mono[:, None], channels, axis=1)


def test_wav_decodes_exactly(tmp_path):
    samples = tone()
    write_wav(tmp_path / "a.wav", samples)
    song = decode_song(tmp_path / "a.wav")
    assert song.rate == 22050 and song.channels == 2 and song.samples.dtype == np.int16
    np.testing.assert_array_equal(song.samples, samples)
    assert song.duration == pytest.approx(0.5)


def test_8_bit_wav_is_scaled_to_16_bits(tmp_path):
    samples = tone(channels=1)
    write_wav(tmp_path / "a.wav", samples, width=1)
    song = decode_song(tmp_path / "a.wav")
    assert np.abs(song.samples[:, 0].astype(int) - samples[:, 0]).max() <= 256


@pytest.mark.skipif(shutil.which("ffmpeg") is None, reason="needs ffmpeg to make a FLAC")
def test_other_formats_through_soundfile_or_ffmpeg(tmp_path):
    write_wav(tmp_path / "a.wav", tone(1.0))
    subprocess.run(["ffmpeg", "-v", "error", "-y", "-i", str(tmp_path / "a.wav"), str(tmp_path / "a.flac")], check=True)
    song = decode_song(tmp_path / "a.flac")
    assert song.duration == pytest.approx(1.0, abs=0.01)
    via_ffmpeg = audio._decode_ffmpeg(str(tmp_path / "a.flac"))  # the path a box without soundfile takes
    assert via_ffmpeg.rate == 44100 and via_ffmpeg.duration == pytest.approx(1.0, abs=0.01)
    (tmp_path / "junk.ogg").write_bytes(b"not audio at all" * 10)
    with pytest.raises(AudioError, match="junk.ogg"):
        decode_song(tmp_path / "junk.ogg")


def test_missing_song(tmp_path):
    with pytest.raises(AudioError, match="does not exist"):
        decode_song(tmp_path / "none.wav")


def test_song_is_found_beside_the_database(tmp_path):
    songs = tmp_path / "songs"
    songs.mkdir()
    (songs / "salsa-2026.dbx").write_bytes(b"")
    write_wav(songs / "My Song.wav", tone(0.1))
    assert find_song_file(str(songs / "salsa-2026.dbx"), {"name": "My Song"}) == str(songs / "My Song.wav")
    write_wav(songs / "salsa-2026.flac", tone(0.1))  # by the database's own name
    assert find_song_file(str(songs / "salsa-2026.dbx"), {"name": "other"}) == str(songs / "salsa-2026.flac")
    # deploy's current.dbx symlink: the song sits beside the target
    os.symlink(songs / "salsa-2026.dbx", tmp_path / "current.dbx")
    assert find_song_file(str(tmp_path / "current.dbx"), {}) == str(songs / "salsa-2026.flac")
    assert find_song_file(str(tmp_path / "current.dbx"), {}, "/x/configured.wav") == "/x/configured.wav"
    with pytest.raises(AudioError, match=r"looked in .* for .*nothing\.wav.*set \[song\] song_file"):
        find_song_file(str(tmp_path / "lonely.dbx"), {"name": "nothing"})


def test_null_player_on_a_virtual_clock():
    clock = VirtualClock(100.0)
    player = NullPlayer(10.0, clock)
    assert player.position() == 0.0 and not player.finished
    player.start()
    clock.advance(2.5)
    assert player.position() == 2.5
    clock.advance(20.0)
    assert player.position() == 10.0 and player.finished
    player.start()  # from the top again
    assert player.position() == 0.0 and not player.finished
    clock.advance(1.0)
    player.stop()
    clock.advance(5.0)
    assert player.position() == 1.0 and not player.playing
    with pytest.raises(AudioError):
        NullPlayer(0.0)


ALSA_SCRIPT = textwrap.dedent("""
    import json, sys, time
    import numpy as np
    from appliance.audio import AlsaPlayer, Song
    from appliance.errors import AudioError
    song = Song(np.zeros((22050, 2), np.int16), 22050)  # 1 s of silence
    try:
        AlsaPlayer(song, device="no-such-card")
    except AudioError as exc:
        missing = str(exc)
    player = AlsaPlayer(song, device="default", latency=0.05)
    t0 = time.monotonic()
    player.start()
    positions = []
    while not player.finished and time.monotonic() - t0 < 5:
        positions.append((time.monotonic() - t0, player.position()))
        time.sleep(0.02)
    player.close()
    print(json.dumps({"missing": missing, "positions": positions, "finished": player.finished or positions[-1][1] >= 1.0}))
""")


def test_alsa_player_on_alsa_null_pcm(tmp_path):
    pytest.importorskip("sounddevice")
    # A real ALSA device without a sound card: the null PCM, through PortAudio's ALSA host API.
    (tmp_path / ".asoundrc").write_text("pcm.!default { type null }\n")
    env = dict(os.environ, HOME=str(tmp_path))
    result = subprocess.run([sys.executable, "-c", ALSA_SCRIPT], env=env, capture_output=True, timeout=30,
                            cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert result.returncode == 0, result.stderr.decode()[-2000:]
    import json
    out = json.loads(result.stdout.decode().strip().splitlines()[-1])
    assert "cannot open audio device 'no-such-card'" in out["missing"] and "output devices here" in out["missing"]
    positions = np.array(out["positions"])
    assert len(positions) > 10
    assert np.all(np.diff(positions[:, 1]) >= 0), "the song clock never goes back"
    # The null PCM swallows samples faster than real time: the clock must still not run ahead.
    assert np.all(positions[:, 1] <= positions[:, 0] + audio._WALL_SLACK_S + 0.05)
    assert positions[-1, 1] == pytest.approx(1.0, abs=0.05)


def test_the_daemon_refuses_a_song_file_that_is_not_the_databases(tmp_path):
    from appliance.config import defaults
    from appliance.daemon import open_session
    from appliance.database import file_sha256, load_database, write_database

    from engine_fixtures import synthetic_database

    write_wav(tmp_path / "right.wav", tone(0.3))
    write_wav(tmp_path / "wrong.wav", tone(0.4))
    source = load_database(synthetic_database(tmp_path / "raw.dbx"))
    header = {k: v for k, v in source.header.items() if k not in ("format", "version", "arrays")}
    header["song"] = dict(header["song"], sha256=file_sha256(tmp_path / "right.wav"))
    write_database(tmp_path / "song.dbx", header, dict(source.arrays))
    cfg = defaults().with_values({"audio.backend": "null", "song.song_file": str(tmp_path / "wrong.wav")})
    with pytest.raises(DatabaseError, match="wrong.wav is not the song .* was built for"):
        open_session(cfg, str(tmp_path / "song.dbx"))
    session = open_session(cfg.with_values({"song.song_file": str(tmp_path / "right.wav")}), str(tmp_path / "song.dbx"))
    assert session.song_file.endswith("right.wav") and session.player.duration == pytest.approx(8.0)
    session.close()
