"""MP4 output for ``dancebox render --video``: raw RGB frames piped into Debian's ``ffmpeg``.

ffmpeg is a separate process, so encoding runs on the other core while the renderer draws; its
messages go to a temporary file (a pipe could fill up and stall both sides) and are quoted in
the error if it fails. The pipe into ffmpeg is widened to hold a whole frame where the system
allows it: with the default 64 KiB a write waits until ffmpeg has encoded the frame before and read
nearly all of this one, so the renderer and the encoder take turns instead of working at once.
"""

from __future__ import annotations

import fcntl
import os
import shutil
import subprocess
import tempfile

import numpy as np

from ..errors import DisplayError


class VideoWriter:
    """Encode frames to an H.264 MP4, optionally with a song as the sound track.

    Parameters
    ----------
    path : str or PathLike
        Output ``.mp4`` file.
    width, height : int
        Frame size; both must be even (yuv420p).
    fps : float
        Frames per second of the frames written.
    audio : str or PathLike or None
        Audio file muxed in: an MP3 or AAC song as it is (MP4 holds both), any other as AAC;
        the video is cut to the shorter of the two.
    audio_offset : float
        Seconds into the audio file at which the first frame plays.
    quality : int
        x264 CRF (lower is better and larger; 18-28 is sensible).
    rgba_bottom_up : bool
        Frames are ``(height, width, 4)`` RGBA with the bottom row first, as GL reads them
        (:meth:`OffscreenDisplay.snapshot_rgba`): ffmpeg flips them and drops the alpha in the same
        pass that converts to YUV, which is cheaper than doing it in numpy.
    preset : str
        x264 speed preset; ``veryfast`` encodes a 960x540 frame in a few milliseconds.
    threads : int
        x264 threads; 0 lets x264 choose (frame threads on every core). One thread costs less CPU
        per frame (no threads to feed and join; at ``ultrafast`` it decodes to the same frames) and leaves
        the other core to the renderer, which keeps it busy.

    Examples
    --------
    >>> with VideoWriter("out.mp4", 1280, 720, 30, audio="song.wav") as video:  # doctest: +SKIP
    ...     for frame in frames:
    ...         video.write(frame)
    """

    def __init__(self, path, width: int, height: int, fps: float, audio=None,
                 audio_offset: float = 0.0, quality: int = 20, rgba_bottom_up: bool = False,
                 preset: str = "veryfast", threads: int = 1):
        ffmpeg = find_ffmpeg()
        if width % 2 or height % 2:
            raise DisplayError(f"video: frame size {width}x{height} must be even for H.264 (yuv420p)")
        if not fps > 0:
            raise DisplayError(f"video: frames per second must be positive, got {fps}")
        song_in, song_out = _song_options(ffmpeg, audio, audio_offset)
        self.path = os.fspath(path)
        self.width, self.height = int(width), int(height)
        self.frames = 0
        self._channels = 4 if rgba_bottom_up else 3
        command = [ffmpeg, "-hide_banner", "-loglevel", "error", "-y",
                   "-f", "rawvideo", "-pix_fmt", "rgba" if rgba_bottom_up else "rgb24",
                   "-s", f"{width}x{height}", "-r", f"{fps:g}", "-i", "pipe:0", *song_in, "-map", "0:v:0"]
        if rgba_bottom_up:
            command += ["-vf", "vflip"]
        command += [*song_out, "-c:v", "libx264", "-preset", preset, "-crf", str(int(quality)), "-threads", str(int(threads)),
                    "-pix_fmt", "yuv420p", "-movflags", "+faststart", self.path]
        self._log = tempfile.TemporaryFile()
        try:
            self._process = subprocess.Popen(command, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL,
                                             stderr=self._log)
        except OSError as exc:
            self._log.close()
            raise DisplayError(f"video: cannot start ffmpeg ({exc})") from exc
        _widen_pipe(self._process.stdin.fileno(), self.width * self.height * self._channels)

    def write(self, frame: np.ndarray) -> None:
        """Append one frame, np.ndarray [shape=(height, width, 3), dtype=uint8] (``(.., 4)`` RGBA bottom
        row first with ``rgba_bottom_up``)."""
        frame = np.asarray(frame)
        if frame.shape != (self.height, self.width, self._channels) or frame.dtype != np.uint8:
            raise DisplayError(
                f"video: expected a ({self.height}, {self.width}, {self._channels}) uint8 frame, "
                f"got {frame.shape} {frame.dtype}"
            )
        try:
            self._process.stdin.write(np.ascontiguousarray(frame).data)
        except (BrokenPipeError, ValueError):
            raise DisplayError(f"video: ffmpeg stopped while writing {self.path}: {self._ffmpeg_says()}") from None
        self.frames += 1

    def close(self) -> None:
        """Finish the file; raise DisplayError if ffmpeg failed."""
        if self._process.stdin.closed:
            return
        try:
            self._process.stdin.close()
        except BrokenPipeError:
            pass
        code = self._process.wait()
        message = self._ffmpeg_says()
        self._log.close()
        if code != 0:
            raise DisplayError(f"video: ffmpeg failed on {self.path} (exit {code}): {message}")

    def _ffmpeg_says(self) -> str:
        self._log.seek(0)
        return last_words(self._log.read().decode(errors="replace"))

    def __enter__(self) -> "VideoWriter":
        return self

    def __exit__(self, kind, value, traceback) -> None:
        if kind is None:
            self.close()
            return
        # Already failing: stop ffmpeg without masking the original error.
        self._process.kill()
        self._process.wait()
        self._log.close()


def find_ffmpeg() -> str:
    """The ffmpeg on PATH; DisplayError saying how to install it when there is none."""
    ffmpeg = shutil.which("ffmpeg")
    if ffmpeg is None:
        raise DisplayError("video: ffmpeg not found on PATH; install Debian's ffmpeg package")
    return ffmpeg


def join_segments(segments, path, audio=None, audio_offset: float = 0.0, duration: float | None = None) -> None:
    """Join video-only MP4 ``segments`` into ``path`` by stream copy, muxing in ``audio`` if given.

    The segments must be written by `VideoWriter` with the same size, rate and encoder options (the
    pieces of one video drawn in parallel): ffmpeg's concat demuxer then copies their frames one
    after the other without re-encoding, so joining costs next to nothing. ``audio`` and
    ``audio_offset`` mean what they mean for `VideoWriter`: the song from that second on, MP3 and
    AAC copied, anything else encoded to AAC, and the result cut to the shorter of the two.
    ``duration`` (seconds, the frames' own) cuts the sound where the pictures end: ``-shortest``
    alone lets it run a few hundred milliseconds on when the video is copied.

    Raises
    ------
    DisplayError
        No ffmpeg, a missing audio file, or ffmpeg failing (its message quoted).
    """
    ffmpeg = find_ffmpeg()
    song_in, song_out = _song_options(ffmpeg, audio, audio_offset)
    path, segments = os.fspath(path), [os.path.abspath(os.fspath(s)) for s in segments]
    if not segments:
        raise DisplayError(f"video: no pieces to join into {path}")
    # The list goes beside the segments: they are temporary, and removed with it.
    with tempfile.NamedTemporaryFile("w", suffix=".txt", dir=os.path.dirname(segments[0]),
                                     prefix=".dancebox-concat-", delete=False) as listing:
        for segment in segments:
            quoted = segment.replace("'", "'\\''")
            listing.write(f"file '{quoted}'\n")
    command = [ffmpeg, "-hide_banner", "-loglevel", "error", "-y", "-f", "concat", "-safe", "0", "-i", listing.name,
               *song_in, "-map", "0:v:0", "-c:v", "copy", *song_out]
    if audio is not None and duration is not None:
        command += ["-t", f"{duration:.6f}"]
    command += ["-movflags", "+faststart", path]
    try:
        done = subprocess.run(command, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE, text=True)
    except OSError as exc:
        raise DisplayError(f"video: cannot start ffmpeg ({exc})") from exc
    finally:
        os.unlink(listing.name)
    if done.returncode != 0:
        raise DisplayError(f"video: ffmpeg failed joining the pieces of {path} (exit {done.returncode}): "
                           f"{last_words(done.stderr)}")


def last_words(text: str) -> str:
    """A process's last five lines of ``text`` on one line, for an error message."""
    return " | ".join(text.strip().splitlines()[-5:]) or "no message"


def _song_options(ffmpeg: str, audio, audio_offset: float) -> tuple[list[str], list[str]]:
    """ffmpeg's input and output options that mux ``audio`` in from ``audio_offset`` on (both
    empty without audio): the song's codec copied or encoded (:func:`_audio_codec`), the result
    cut to the shorter of sound and pictures.

    Raises
    ------
    DisplayError
        ``audio`` is not a file.
    """
    if audio is None:
        return [], []
    if not os.path.isfile(audio):
        raise DisplayError(f"video: audio file {os.fspath(audio)} does not exist")
    return (["-ss", f"{audio_offset:.3f}", "-i", os.fspath(audio)],
            ["-map", "1:a:0", *_audio_codec(ffmpeg, audio), "-shortest"])


def _widen_pipe(fd: int, frame_bytes: int) -> None:
    """Make the pipe ``fd`` hold ``frame_bytes`` (Linux; up to /proc/sys/fs/pipe-max-size, 1 MiB by
    default); where that is refused the pipe keeps its size, which is only slower."""
    if not hasattr(fcntl, "F_SETPIPE_SZ"):
        return
    try:
        fcntl.fcntl(fd, fcntl.F_SETPIPE_SZ, frame_bytes)
    except OSError:
        try:
            with open("/proc/sys/fs/pipe-max-size", encoding="ascii") as limit:
                fcntl.fcntl(fd, fcntl.F_SETPIPE_SZ, int(limit.read()))
        except (OSError, ValueError):
            pass


# Sound MP4 holds as it is: copying it spares the AAC encoder (5.4 CPU s for a 172 s song, a fifth of
# ffmpeg's work on a 640x360 video: perf on bench/bench_video.py's song) and a second lossy generation.
_COPIED_AUDIO = ("mp3", "aac")


def _audio_codec(ffmpeg: str, audio) -> list[str]:
    """ffmpeg's audio codec options for ``audio``: copy MP3 and AAC, encode anything else to AAC."""
    probe = shutil.which("ffprobe") or os.path.join(os.path.dirname(ffmpeg), "ffprobe")
    try:
        found = subprocess.run([probe, "-v", "error", "-select_streams", "a:0", "-show_entries",
                                "stream=codec_name", "-of", "csv=p=0", os.fspath(audio)],
                               capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        found = ""  # no ffprobe: encode, which works for any input
    # "mp3,": a stream with side data (ReplayGain, as many MP3s carry) gets a trailing comma.
    found = found.replace(",", " ").split()[0] if found.split() else ""
    if found in _COPIED_AUDIO:
        return ["-c:a", "copy"]
    return ["-c:a", "aac", "-b:a", "192k"]
