"""Decoding a song file into one mono signal at the analysis rate.

soundfile (libsndfile) reads wav, flac, ogg and, from libsndfile 1.1 on, mp3. Anything it refuses
goes to librosa/audioread (ffmpeg), so an odd mp3 or m4a still decodes on a workstation that has it.
Every failure becomes an `AnalysisError` that names the file, why, and what is needed.
"""

from __future__ import annotations

import hashlib
import io
import os
from dataclasses import dataclass

import numpy as np

from appliance.errors import AnalysisError

SUPPORTED_FORMATS = "wav, flac, ogg or mp3"


@dataclass(frozen=True)
class DecodedAudio:
    """A song decoded to mono float32 at the requested rate.

    Attributes
    ----------
    samples : np.ndarray [shape=(N,), dtype=float32]
        Mono signal (channel mean), nominally in [-1, 1].
    sample_rate : int
        Rate of `samples` in Hz (the analysis rate asked for).
    source_rate : int
        Rate of the file itself in Hz.
    channels : int
        Channels in the file.
    sha256 : str
        Hex SHA-256 of the file's bytes (identifies the song in the database).
    warnings : tuple of str
        What decoded but looks wrong (a file cut short), one sentence each.
    """

    samples: np.ndarray
    sample_rate: int
    source_rate: int
    channels: int
    sha256: str
    warnings: tuple[str, ...] = ()

    @property
    def duration(self) -> float:
        """Length in seconds."""
        return len(self.samples) / float(self.sample_rate)


def load_audio(path: str | os.PathLike, *, sr: int = 22050) -> DecodedAudio:
    """Decode `path` to mono float32 at `sr` Hz.

    Parameters
    ----------
    path : str or PathLike
        A wav, flac, ogg or mp3 file.
    sr : int
        Target sample rate in Hz.

    Returns
    -------
    DecodedAudio

    Raises
    ------
    AnalysisError
        The file is missing, empty, not audio in a format we can decode, or holds NaN/inf samples.
    """
    path = os.fspath(path)
    if sr <= 0:
        raise AnalysisError(f"{path}: sample rate must be positive, got sr={sr}")
    data = _read_bytes(path)
    _refuse_non_audio(path, data)
    digest = hashlib.sha256(data).hexdigest()
    try:
        samples, source_rate, channels = _decode_soundfile(data)
    except Exception as sf_error:  # libsndfile raises its own types; any refusal means "try audioread"
        samples, source_rate, channels = _decode_audioread(path, sf_error)
    if samples.size == 0:
        raise AnalysisError(f"{path}: decodes to no samples at all; expected a {SUPPORTED_FORMATS} song")
    if not np.all(np.isfinite(samples)):
        raise AnalysisError(f"{path}: decoded samples contain NaN or infinity; the file is corrupt")
    notes = _truncation_warning(path, data, samples.size / source_rate)
    if source_rate != sr:
        import librosa  # heavy; only needed when rates differ

        samples = librosa.resample(samples, orig_sr=source_rate, target_sr=sr)
    return DecodedAudio(np.ascontiguousarray(samples, dtype=np.float32), sr, source_rate, channels, digest, notes)


def _truncation_warning(path: str, data: bytes, decoded_seconds: float) -> tuple[str, ...]:
    """A warning when the file's header promises more audio than decodes: a copy or download cut
    off. The decoders read what is there without a word, and the dance would end early."""
    declared = declared_seconds(data)
    if declared is None or decoded_seconds >= declared - max(0.5, 0.02 * declared):
        return ()
    return (f"{path}: the file's header says {declared:.1f} s of audio but only the first "
            f"{decoded_seconds:.1f} s decode: the file was cut off (an interrupted copy or download?)",)


def declared_seconds(data: bytes) -> float | None:
    """The length in seconds a song file's header declares, or None when it declares none.

    WAV: the ``data`` chunk's size (0 or 0xFFFFFFFF, as streaming recorders write, mean unknown);
    FLAC: STREAMINFO's total samples; other formats: libsndfile's reading of the header (an mp3's
    Xing/Info frame count), when it can read one.
    """
    if data[:4] == b"RIFF" and data[8:12] == b"WAVE":
        return _wav_declared_seconds(data)
    if data[:4] == b"fLaC" and len(data) >= 26 and data[4] & 0x7F == 0:  # STREAMINFO comes first
        info = data[8:26]
        rate = (info[10] << 12) | (info[11] << 4) | (info[12] >> 4)
        total = ((info[13] & 0x0F) << 32) | int.from_bytes(info[14:18], "big")
        return total / rate if rate and total else None
    try:
        import soundfile

        with _quiet_stderr():
            info = soundfile.info(io.BytesIO(data))
    except Exception:  # no header libsndfile knows: nothing declared
        return None
    return info.frames / info.samplerate if 0 < info.frames < 2**62 and info.samplerate else None


def _wav_declared_seconds(data: bytes) -> float | None:
    """Seconds a RIFF/WAVE header declares (``(block_align, rate)`` from ``fmt ``, size from ``data``)."""
    import struct

    at, block_align, rate = 12, 0, 0
    while at + 8 <= len(data):
        chunk, size = data[at:at + 4], struct.unpack_from("<I", data, at + 4)[0]
        if chunk == b"fmt " and at + 20 <= len(data):
            rate, block_align = struct.unpack_from("<I", data, at + 12)[0], struct.unpack_from("<H", data, at + 20)[0]
        elif chunk == b"data":
            if not (block_align and rate) or size in (0, 0xFFFFFFFF):
                return None
            return size // block_align / rate
        at += 8 + size + (size & 1)  # chunks are padded to an even length
    return None


def _read_bytes(path: str) -> bytes:
    if not os.path.exists(path):
        raise AnalysisError(f"{path}: song file not found")
    if os.path.isdir(path):
        raise AnalysisError(f"{path}: is a directory, expected a {SUPPORTED_FORMATS} song file")
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as e:
        raise AnalysisError(f"{path}: cannot read the song file ({e.strerror})") from e
    if not data:
        raise AnalysisError(f"{path}: the song file is empty (0 bytes)")
    return data


# How the audio formats we read begin (RIFF/WAVE, AIFF, FLAC, Ogg, an ID3 tag, an MPEG frame sync).
_AUDIO_MAGIC = (b"RIFF", b"RF64", b"FORM", b"fLaC", b"OggS", b"ID3", b"caff", b".snd", b"wvpk", b"MAC ")


def _refuse_non_audio(path: str, data: bytes) -> None:
    """A file that is plainly text (a renamed .txt, an HTML error page) is refused before any decoder
    runs, so the user reads one line instead of a decoder's resync notes."""
    head = data[:512]
    if head.startswith(_AUDIO_MAGIC) or (len(head) > 1 and head[0] == 0xFF and head[1] & 0xE0 == 0xE0):
        return
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError:
        return  # binary: let the decoders judge (m4a, wma, a headerless mp3 stream...)
    if text and all(c.isprintable() or c in "\r\n\t" for c in text):
        first = text.strip().splitlines()[0][:40] if text.strip() else ""
        raise AnalysisError(f"{path}: is a text file (it starts {first!r}), not audio; expected a "
                            f"{SUPPORTED_FORMATS} song")


def _decode_soundfile(data: bytes) -> tuple[np.ndarray, int, int]:
    import soundfile

    # libsndfile's mp3 decoder prints resync notes straight to the process's stderr: keep them out
    # of the user's terminal (a failure is reported in one line below).
    with _quiet_stderr():
        frames, rate = soundfile.read(io.BytesIO(data), dtype="float32", always_2d=True)
    return frames.mean(axis=1), int(rate), int(frames.shape[1])


class _quiet_stderr:
    """Send file descriptor 2 to /dev/null for the duration (C libraries write there directly)."""

    def __enter__(self):
        import sys

        try:
            sys.stderr.flush()
            self._saved = os.dup(2)
            null = os.open(os.devnull, os.O_WRONLY)
            os.dup2(null, 2)
            os.close(null)
        except OSError:  # no real descriptor 2 (embedded use): nothing to hide
            self._saved = None
        return self

    def __exit__(self, *exc) -> None:
        if self._saved is not None:
            os.dup2(self._saved, 2)
            os.close(self._saved)


def _decode_audioread(path: str, sf_error: Exception) -> tuple[np.ndarray, int, int]:
    import warnings

    import librosa

    try:
        with warnings.catch_warnings():
            # librosa warns that it fell back to audioread; we already know, and say so on failure.
            warnings.simplefilter("ignore")
            with _quiet_stderr():  # librosa tries libsndfile again first, with the same notes
                frames, rate = librosa.load(path, sr=None, mono=False)
    except Exception as ar_error:
        name = os.path.basename(path)
        fallback = ("no decoder recognises it (audioread tried ffmpeg and its other backends)"
                    if type(ar_error).__name__ == "NoBackendError" else _short(ar_error, name))
        raise AnalysisError(
            f"{path}: cannot decode as audio (libsndfile: {_short(sf_error, name)}; "
            f"ffmpeg: {fallback}); expected a {SUPPORTED_FORMATS} file"
        ) from None
    frames = np.atleast_2d(frames)
    return frames.mean(axis=0), int(rate), int(frames.shape[0])


def _short(error: Exception, name: str = "") -> str:
    import re

    text = str(error).strip().splitlines()
    line = text[0] if text else type(error).__name__
    # soundfile reads from memory here: its message names a BytesIO object, not the file.
    line = re.sub(r"(Error opening )?<_io\.BytesIO object at 0x[0-9a-fA-F]+>:?\s*", "", line) or line
    return line[:160]
