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
from appliance.audio import CardPacer, NullPlayer, VirtualClock, decode_song, find_song_file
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


def test_a_card_that_takes_samples_at_once_is_paced_at_real_time_and_a_working_one_never_waits():
    rate, period, buffer = 48000, 480, 0.1
    # A card whose crystal runs 300 ppm fast, for two hours: it is working, never held back.
    pacer, now = CardPacer(rate), 0.0
    for _ in range(int(2 * 3600 / 0.01)):
        assert pacer.excess(period, now, buffer) == 0.0
        now += period / rate / 1.0003
    # One that takes everything at once (50 us a callback): waits hold it near real time (within
    # two buffers, and what each window's start forgets of the buffer's second half).
    pacer, now, handed = CardPacer(rate), 0.0, 0
    while now < 60.0:
        handed += period
        now += 50e-6 + pacer.excess(period, now, buffer)
    assert now <= handed / rate <= now * 1.03 + 2 * buffer + 0.03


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
    t0, cpu0 = time.monotonic(), time.process_time()
    player.start()
    positions = []
    while not player.finished and time.monotonic() - t0 < 5:
        positions.append((time.monotonic() - t0, player.position()))
        time.sleep(0.02)
    finished, final = player.finished, player.position()
    time.sleep(0.5)  # the card goes on taking silence after the song
    cpu = (time.process_time() - cpu0) / (time.monotonic() - t0)
    player.close()
    print(json.dumps({"missing": missing, "positions": positions, "finished": finished,
                      "realtime": player.realtime, "cpu": cpu,
                      "final": final}))
""")


def _run_on_null_pcm(tmp_path, script: str):
    """Run `script` in a fresh Python whose ALSA default is the null PCM (a real ALSA device with no
    sound card, through PortAudio's ALSA host API; PortAudio reads the config when it starts, hence
    the child); its last stdout line, as JSON."""
    pytest.importorskip("sounddevice")
    (tmp_path / ".asoundrc").write_text("pcm.!default { type null }\n")
    env = dict(os.environ, HOME=str(tmp_path))
    result = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, timeout=30,
                            cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert result.returncode == 0, result.stderr.decode()[-2000:]
    import json
    return json.loads(result.stdout.decode().strip().splitlines()[-1])


def test_alsa_player_on_alsa_null_pcm(tmp_path):
    out = _run_on_null_pcm(tmp_path, ALSA_SCRIPT)
    assert "cannot open audio device 'no-such-card'" in out["missing"] and "output devices here" in out["missing"]
    positions = np.array(out["positions"])
    assert len(positions) > 10
    assert np.all(np.diff(positions[:, 1]) >= 0), "the song clock never goes back"
    # The null PCM swallows samples faster than real time: the clock must still not run ahead.
    assert np.all(positions[:, 1] <= positions[:, 0] + audio._WALL_SLACK_S + 0.05)
    assert positions[-1, 1] > 0.85 and out["final"] == pytest.approx(1.0, abs=1e-3)
    # And the song ends: the callbacks that write silence after its last frame must not hold the
    # clock a buffer short of the end (a box stood still at 29.96 of a 30.01 s song).
    assert out["finished"], f"the song never finished; the clock stopped at {positions[-1, 1]:.3f} s"
    # The null PCM takes samples as fast as they come: unpaced, the callback spun a whole CPU at
    # real-time priority and starved the reading thread (no positions at all on a busy machine).
    assert out["cpu"] < 0.3, f"the audio callback used {out['cpu']:.0%} of a CPU"
    # The callback thread asked for real-time priority (granted or, without the rlimit, not).
    assert out["realtime"] == f"SCHED_FIFO {audio.AUDIO_RT_PRIORITY}" or out["realtime"].startswith("normal (")


END_SCRIPT = textwrap.dedent("""
    import json, time, types
    import numpy as np
    from appliance.audio import AlsaPlayer, Song
    rate, period, buffer = 8000, 400, 800  # 0.05 s periods, 0.1 s of buffer
    player = AlsaPlayer(Song(np.ones((rate // 2, 1), np.int16), rate), device="default")
    stream = types.SimpleNamespace(time=0.0, active=False)
    player._stream, player.playing, player._started_at = stream, True, time.monotonic() - 100
    quiet = types.SimpleNamespace(output_underflow=False)
    out = np.zeros((period, 1), np.int16)
    seen = []
    for k in range(30):  # 1.5 s of callbacks for a 0.5 s song: the card goes on after its end
        stream.time = k * period / rate
        times = types.SimpleNamespace(outputBufferDacTime=stream.time + buffer / rate, currentTime=stream.time)
        player._callback(out, period, times, quiet)
        stream.time += period / rate * 0.99  # asked just before the next callback
        seen.append((stream.time, player.position(), player.finished))
    print(json.dumps(seen))
""")


def test_the_song_finishes_though_the_card_is_fed_silence_after_it(tmp_path):
    seen = _run_on_null_pcm(tmp_path, END_SCRIPT)
    # The last song frame reaches the DAC at 0.5 s + the 0.1 s buffer: finished from then on.
    assert not any(done for t, _, done in seen if t < 0.59)
    assert all(done and position == pytest.approx(0.5) for t, position, done in seen if t > 0.62), seen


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


def test_heard_position_is_the_frame_at_the_dac_between_callbacks():
    # A card as PortAudio's ALSA host API drives it: started on a buffer of silence, a callback
    # whenever a period is free (late by up to most of the buffer), each told when its first
    # frame reaches the DAC. Between callbacks the newest one's frame still waits in the buffer.
    rate, buffer, period = 44100, 4410, 1102
    rng = np.random.default_rng(7)
    callbacks = []  # (time, DAC time, first song frame)
    for k in range(40):
        at = (k + 1) * period / rate + rng.uniform(0, (buffer - period) / rate * 0.9)
        queued = buffer + k * period - int(at * rate)
        callbacks.append((at, at + queued / rate, k * period))
    for t in np.sort(rng.uniform(callbacks[0][0], callbacks[-1][0], 300)):
        _, dac, frame = max((c for c in callbacks if c[0] <= t), key=lambda c: c[0])
        at_dac = (int(t * rate) - buffer) / rate  # the song frame the card plays at t
        assert audio.heard_position((dac, frame), t, rate) == pytest.approx(at_dac, abs=1.5 / rate)


def test_ask_realtime_changes_only_the_calling_thread_and_says_what_it_got():
    import threading
    if not hasattr(os, "sched_setscheduler"):
        pytest.skip("no sched_setscheduler here")
    before = os.sched_getscheduler(0)
    seen = {}

    def audio_thread():
        seen["said"] = audio.ask_realtime(audio.AUDIO_RT_PRIORITY)
        seen["policy"] = os.sched_getscheduler(0)
        seen["priority"] = os.sched_getparam(0).sched_priority

    thread = threading.Thread(target=audio_thread)
    thread.start()
    thread.join()
    if seen["said"].startswith("SCHED_FIFO"):
        assert (seen["policy"], seen["priority"]) == (os.SCHED_FIFO, audio.AUDIO_RT_PRIORITY)
    else:
        assert seen["said"].startswith("normal (") and seen["policy"] == before
    assert os.sched_getscheduler(0) == before  # the rest of the daemon stays as it was
