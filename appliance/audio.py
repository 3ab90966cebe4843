"""Song playback and the song clock the dance follows.

The engine is driven from :meth:`Player.position`: every displayed frame asks the player where the
music is, so dance and music cannot drift apart however frames are timed. Backends:

- ``alsa``: :class:`AlsaPlayer` plays the decoded song through PortAudio (``sounddevice`` on
  Debian's ``libportaudio2``); its position is the sample at the DAC, from the stream's own clock.
- ``null``: :class:`NullPlayer`, silent, on a wall clock (boxes without sound) or on a
  :class:`VirtualClock` a test or a bench advances by hand.

Decoding: WAV with the standard ``wave`` module; other formats with ``soundfile`` when installed,
else through an ``ffmpeg`` subprocess. The box never imports librosa.
"""

from __future__ import annotations

import logging
import os
import shutil
import subprocess
import threading
import time
import wave
from dataclasses import dataclass
from typing import Callable

import numpy as np

from .errors import AudioError

log = logging.getLogger(__name__)

_WALL_SLACK_S = 0.25
# SCHED_FIFO priority of PortAudio's callback thread: above every ordinary thread on the box (a
# busy loop per CPU broke up most seconds of the sound of the booted box at normal priority),
# below the kernel's threaded interrupts (50). The unit's LimitRTPRIO= allows it.
AUDIO_RT_PRIORITY = 10
AUDIO_EXTENSIONS = (".wav", ".flac", ".ogg", ".mp3", ".m4a", ".aac", ".opus")


# ---------------------------------------------------------------------------------- decoding
@dataclass
class Song:
    """Decoded audio.

    Attributes
    ----------
    samples : np.ndarray [shape=(N, C), dtype=int16]
        Interleaved frames; int16 halves the memory of float32 (a 90 s stereo song is 16 MB).
    rate : int
        Frames per second.
    path : str
    """

    samples: np.ndarray
    rate: int
    path: str = ""

    @property
    def duration(self) -> float:
        return len(self.samples) / float(self.rate)

    @property
    def channels(self) -> int:
        return self.samples.shape[1]


def decode_song(path: str | os.PathLike) -> Song:
    """Decode an audio file to int16 frames.

    Raises
    ------
    AudioError
        The file is missing, or no decoder on this box reads it.
    """
    path = str(path)
    if not os.path.isfile(path):
        raise AudioError(f"{path}: the song file does not exist")
    if path.lower().endswith(".wav"):
        try:
            return _decode_wav(path)
        except (wave.Error, EOFError) as exc:
            log.debug("wave cannot read %s (%s); trying other decoders", path, exc)
    try:
        import soundfile
    except ImportError:
        return _decode_ffmpeg(path)
    try:
        data, rate = _read_int16(soundfile, path)
    except RuntimeError as exc:  # soundfile.LibsndfileError derives from RuntimeError
        if shutil.which("ffmpeg"):
            return _decode_ffmpeg(path)
        raise AudioError(f"{path}: cannot decode the song: {exc}") from None
    return Song(np.ascontiguousarray(data), int(rate), path)


def _read_int16(soundfile, path: str) -> tuple[np.ndarray, int]:
    """``(frames, channels)`` int16 and the rate. libsndfile hands float samples (a 32-bit float
    WAV, the default export of many editors) to an int16 read unscaled, as -1, 0 or 1: silence.
    Those are read as float and scaled here; everything else straight as int16 (half the memory)."""
    if soundfile.info(path).subtype in ("FLOAT", "DOUBLE"):
        data, rate = soundfile.read(path, dtype="float32", always_2d=True)
        return (np.clip(data, -1.0, 1.0) * 32767.0).astype(np.int16), rate
    return soundfile.read(path, dtype="int16", always_2d=True)


def _decode_wav(path: str) -> Song:
    with wave.open(path, "rb") as handle:
        width, channels, rate = handle.getsampwidth(), handle.getnchannels(), handle.getframerate()
        raw = handle.readframes(handle.getnframes())
    if width == 2:
        data = np.frombuffer(raw, dtype="<i2")
    elif width == 1:  # unsigned 8-bit
        data = ((np.frombuffer(raw, dtype=np.uint8).astype(np.int16) - 128) << 8)
    elif width in (3, 4):
        bytes_ = np.frombuffer(raw, dtype=np.uint8).reshape(-1, width)
        data = (bytes_[:, -2].astype(np.int16) | (bytes_[:, -1].astype(np.int16) << 8))  # top 16 bits
    else:
        raise AudioError(f"{path}: WAV with {8 * width}-bit samples is not supported")
    return Song(np.ascontiguousarray(data.reshape(-1, channels)), rate, path)


def _decode_ffmpeg(path: str, rate: int = 44100) -> Song:
    ffmpeg = shutil.which("ffmpeg")
    if ffmpeg is None:
        raise AudioError(f"{path}: only WAV can be decoded on this box (install soundfile or ffmpeg "
                         "for other formats), or convert the song to WAV")
    command = [ffmpeg, "-v", "error", "-nostdin", "-i", path, "-f", "s16le", "-acodec", "pcm_s16le",
               "-ac", "2", "-ar", str(rate), "-"]
    result = subprocess.run(command, capture_output=True, check=False)
    if result.returncode != 0 or not result.stdout:
        why = result.stderr.decode(errors="replace").strip().splitlines()[-1:] or ["no audio"]
        raise AudioError(f"{path}: ffmpeg cannot decode the song: {why[0]}")
    data = np.frombuffer(result.stdout, dtype="<i2")
    return Song(data[: len(data) // 2 * 2].reshape(-1, 2).copy(), rate, path)


def find_song_file(database_path: str, song_header: dict, configured: str = "") -> str:
    """Where the song of a database is: the configured file, else beside the database.

    Beside the database means a file named as the header's ``song.name`` (with or without an
    audio extension), or one with the database's own stem and an audio extension.

    Raises
    ------
    AudioError
        Nothing found; the message lists where it looked.
    """
    if configured:
        return configured
    # The database may be a symlink (deploy's current.dbx): look beside it and beside its target.
    places = dict.fromkeys(os.path.dirname(p) for p in (os.path.abspath(database_path),
                                                        os.path.realpath(database_path)))
    stems = (os.path.splitext(os.path.basename(p))[0] for p in (database_path, os.path.realpath(database_path)))
    name = str(song_header.get("name") or "")
    bases = [b for b in dict.fromkeys((name, os.path.splitext(name)[0], *stems)) if b]
    tried = []
    for folder in places:
        for base in bases:
            for candidate in [base] + [base + ext for ext in AUDIO_EXTENSIONS]:
                full = os.path.join(folder, candidate)
                tried.append(candidate)
                if os.path.isfile(full) and candidate.lower().endswith(AUDIO_EXTENSIONS):
                    return full
    folder = " and ".join(places)
    raise AudioError(f"no song file for {database_path}: looked in {folder} for "
                     f"{', '.join(dict.fromkeys(tried))}; set [song] song_file")


# ---------------------------------------------------------------------------------- clocks
class VirtualClock:
    """A clock that only moves when told to (tests, benches, offline runs)."""

    def __init__(self, start: float = 0.0):
        self.t = float(start)

    def __call__(self) -> float:
        return self.t

    def advance(self, dt: float) -> float:
        self.t += float(dt)
        return self.t


class Player:
    """A song playing. Subclasses supply the clock; the daemon only uses this interface.

    Attributes
    ----------
    duration : float
        Length of the song in seconds.
    playing : bool
        `start` was called and the song has not been stopped.
    """

    backend = "abstract"

    def __init__(self, duration: float):
        if not duration > 0:
            raise AudioError(f"song duration {duration!r} s: expected a positive length")
        self.duration = float(duration)
        self.playing = False

    def start(self) -> None:
        """Play from the top (again, when already playing)."""
        raise NotImplementedError

    def position(self) -> float:
        """Seconds into the song of the sound being heard now, in [0, duration]."""
        raise NotImplementedError

    @property
    def finished(self) -> bool:
        return self.playing and self.position() >= self.duration

    def stop(self) -> None:
        self.playing = False

    def close(self) -> None:
        self.stop()

    def describe(self) -> str:
        return self.backend


class NullPlayer(Player):
    """Silent playback on `clock` (``time.monotonic`` by default, or a :class:`VirtualClock`)."""

    backend = "null"

    def __init__(self, duration: float, clock: Callable[[], float] | None = None):
        super().__init__(duration)
        self.clock = clock or time.monotonic
        self._origin = 0.0
        self._stopped_at = 0.0

    def start(self) -> None:
        self._origin = self.clock()
        self.playing = True

    def position(self) -> float:
        if not self.playing:
            return self._stopped_at
        return min(max(self.clock() - self._origin, 0.0), self.duration)

    def stop(self) -> None:
        self._stopped_at = self.position() if self.playing else self._stopped_at
        self.playing = False


class AlsaPlayer(Player):
    """The song through a sound card with PortAudio (`sounddevice`).

    The position is taken from the stream: each callback records which song frame reaches the
    DAC at which stream time, and `position` extrapolates from there with the stream's clock
    (:func:`heard_position`), so it is the sound being heard, latency included, and it never
    runs ahead of the card.

    Raises
    ------
    AudioError
        PortAudio is missing or the device cannot be opened (names the device and lists the
        ones there are).
    """

    backend = "alsa"

    def __init__(self, song: Song, device: str = "", latency: float = 0.1, volume: float = 1.0):
        super().__init__(song.duration)
        try:
            import sounddevice
        except (ImportError, OSError) as exc:
            raise AudioError(f"no PortAudio on this box ({exc}): install libportaudio2 and "
                             "sounddevice, or set [audio] backend = \"null\"") from None
        self._sd = sounddevice
        self.song = song
        self.device = _device_spec(device)
        self.latency = latency
        self.volume = volume
        self._lock = threading.Lock()
        self._next_frame = 0  # next song frame the callback writes
        self._pacer = CardPacer(song.rate)
        self._anchor: tuple[float, int] | None = None  # (DAC time, song frame at that time)
        self._last_position = 0.0
        self._started_at = 0.0
        self.underruns = 0
        self.realtime = "not started"  # the callback thread's scheduling, once it runs
        self._rt_thread: int | None = None
        self._stream = self._open_stream()
        # For a host API that gives no DAC time: the written frame is heard a buffer later.
        self._output_latency = float(getattr(self._stream, "latency", latency) or latency)

    def _open_stream(self):
        try:
            return self._sd.OutputStream(samplerate=self.song.rate, channels=self.song.channels,
                                         dtype="int16", device=self.device, latency=self.latency,
                                         callback=self._callback)
        except Exception as exc:  # PortAudioError, ValueError for an unknown device name
            try:
                names = [d["name"] for d in self._sd.query_devices() if d["max_output_channels"] > 0]
            except Exception:
                names = []
            listing = ", ".join(names) if names else "none"
            raise AudioError(f"cannot open audio device {self.device or 'default'!r}: {exc} "
                             f"(output devices here: {listing}; is the sound card plugged in?)") from None

    def _callback(self, outdata: np.ndarray, frames: int, time_info, status) -> None:
        if self._rt_thread != threading.get_ident():  # PortAudio starts a thread per start()
            self._rt_thread = threading.get_ident()
            self.realtime = ask_realtime(AUDIO_RT_PRIORITY)
        if status.output_underflow:
            self.underruns += 1
        with self._lock:
            start = self._next_frame
            chunk = self.song.samples[start:start + frames]
            self._next_frame = start + len(chunk)
            dac = time_info.outputBufferDacTime or time_info.currentTime + self._output_latency
            # Only a callback that wrote song frames moves the anchor: the silence written after
            # the last frame would hold the clock a buffer short of the end for ever, and the
            # song would never finish (a box stood at 29.96 s of a 30.01 s song).
            if len(chunk):
                self._anchor = (dac, start)
        outdata[:len(chunk)] = chunk if self.volume == 1.0 else (chunk * self.volume).astype(np.int16)
        outdata[len(chunk):] = 0
        # A card that takes samples faster than it plays them (ALSA's null PCM, a broken driver)
        # never blocks the callback, which then spins, and at real-time priority it starves
        # every other thread on its CPU: the dance's own too (the kernel's real-time throttling
        # may be off). Sleeping the excess paces it at real time.
        wait = self._pacer.excess(frames, time.monotonic(), self._output_latency)
        if wait > 0.0:
            time.sleep(wait)

    def start(self) -> None:
        if self._stream.active:
            self._stream.abort()
        with self._lock:
            self._next_frame, self._anchor, self._last_position = 0, None, 0.0
        self._pacer = CardPacer(self.song.rate)
        self._started_at = time.monotonic()
        try:
            self._stream.start()
        except Exception as exc:
            raise AudioError(f"cannot start audio on {self.device or 'default'!r}: {exc}") from None
        self.playing = True

    def position(self) -> float:
        with self._lock:
            anchor = self._anchor
        if not self.playing or anchor is None:
            return self._last_position
        heard = heard_position(anchor, self._stream.time, self.song.rate)
        # Never report ahead of what was written (the frames an underrun lost are written).
        written = self._next_frame / self.song.rate
        # A device that eats samples faster than real time (ALSA's null PCM, a broken driver)
        # must not fast-forward the dance: the wall clock bounds the card's clock from above.
        wall = time.monotonic() - self._started_at + _WALL_SLACK_S
        position = min(heard, written, wall, self.duration)
        self._last_position = max(self._last_position, position)  # monotonic within one play
        return self._last_position

    @property
    def finished(self) -> bool:
        return self.playing and self._next_frame >= len(self.song.samples) and self.position() >= self.duration - 1e-3

    def stop(self) -> None:
        if self._stream.active:
            self._stream.abort()
        self.playing = False

    def close(self) -> None:
        self.stop()
        self._stream.close()

    def describe(self) -> str:
        return f"alsa:{self.device or 'default'}"


class CardPacer:
    """How long the audio callback should wait so that a card never takes frames faster than
    real time, counted over windows of ``window_s`` of the wall clock.

    A real card blocks the callback until its buffer has room: the frames it took in a window are
    the window's length plus at most a buffer. One that does not block is caught within the
    window it starts. Counted per window, not since the start: a card's crystal may run a few
    hundred parts per million off the wall clock, which over an hour-long piece would add up to
    more than any buffer and hold back a card that is working.

    Parameters
    ----------
    rate : int
        Frames per second.
    window_s : float
        Seconds of wall clock per window.
    """

    def __init__(self, rate: int, window_s: float = 5.0):
        self.rate, self.window_s = rate, window_s
        self._since: float | None = None
        self._frames = 0
        self._carried = 0.0  # seconds ahead when the window began, at most a buffer

    def excess(self, frames: int, now: float, buffer_s: float) -> float:
        """Seconds to wait after handing over ``frames`` more at wall time ``now`` (0 if none),
        for a card with ``buffer_s`` seconds of buffer."""
        if self._since is None:
            self._since = now
        elif now - self._since >= self.window_s:
            # What a full buffer holds carries over, so a card that never blocks is not let a
            # buffer ahead again each window; what drift added beyond it does not.
            self._carried = min(max(self._ahead(now), 0.0), buffer_s)
            self._since, self._frames = now, 0
        self._frames += frames
        ahead = self._ahead(now)
        if ahead <= 2.0 * buffer_s + 0.02:
            return 0.0
        return min(ahead - buffer_s, 0.1)

    def _ahead(self, now: float) -> float:
        return self._carried + self._frames / self.rate - (now - self._since)


def ask_realtime(priority: int) -> str:
    """Run the calling thread (PortAudio's callback thread) first-in-first-out at `priority`,
    ahead of every ordinary thread on the box, and say what it got.

    Without it the callback waits its turn behind whatever else wants the CPU, and the card runs
    dry. Refused (no ``LimitRTPRIO=``, or no such call here), it stays as it was: logged once,
    the sound plays on, as before, only less safely under load.
    """
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as exc:  # EPERM without the rlimit; no SCHED_FIFO off Linux
        why = getattr(exc, "strerror", None) or str(exc)
        log.warning("audio thread: no real-time priority (%s); under CPU load the sound may break"
                    " up (the dancebox unit sets LimitRTPRIO=%d for it)", why, priority)
        return f"normal ({why})"
    log.info("audio thread: real-time priority %d (SCHED_FIFO)", priority)
    return f"SCHED_FIFO {priority}"


def heard_position(anchor: tuple[float, int], now: float, rate: int) -> float:
    """Seconds into the song of the frame at the DAC at stream time `now`.

    Parameters
    ----------
    anchor : (float, int)
        A callback's DAC time of its first frame (stream clock, seconds) and that song frame.
    now : float
        The stream's clock now.
    rate : int
        Frames per second.

    The card plays the frames it was given one after another, so the frame heard now is the
    anchor's moved by ``now - dac``: backwards while the anchor's frame still waits in the
    buffer. The newest callback's frame always does (it is written a buffer ahead of the DAC):
    holding the clock at it instead ran the dance ahead of the sound by most of the buffer, 0.07 s
    with the shipped 0.1 s and 0.41 s with 0.5 s on the booted box. Before the first frame is
    heard this is negative; after an underrun (silence the card was restarted on) it is behind
    the last frame heard: the caller keeps its clock from going back.
    """
    dac_time, frame = anchor
    return frame / rate + (now - dac_time)


def _device_spec(device: str) -> str | int | None:
    if not device:
        return None
    return int(device) if device.isdigit() else device


def open_player(backend: str, *, duration: float, song_path: str | None = None, device: str = "",
                latency: float = 0.1, volume: float = 1.0,
                clock: Callable[[], float] | None = None) -> Player:
    """The configured player. ``null`` needs only the duration; ``alsa`` decodes `song_path`.

    Raises
    ------
    AudioError
        Unknown backend, undecodable song, or a device that cannot be opened.
    """
    if backend == "null":
        return NullPlayer(duration, clock)
    if backend == "alsa":
        if not song_path:
            raise AudioError("the alsa audio backend needs the song file ([song] song_file)")
        return AlsaPlayer(decode_song(song_path), device=device, latency=latency, volume=volume)
    raise AudioError(f"audio backend {backend!r}: expected 'alsa' or 'null'")
