"""The song part: the loaded song (database, engine, player), the playlist, and their faults.

It owns everything that can stop the dance itself: a database that is missing, corrupt or
inconsistent, a song file that is not there, a sound card that went away, an engine that throws.
A song that cannot be opened halts the box with the reason and is retried (at once when one of
its files changes, else every ``DB_RETRY_S``); an engine fault holds the pose shown, keeps the
song's position and retries at the next beat: the song never restarts because of one.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from ..config import Config
from ..errors import AudioError, DanceboxError, DatabaseError
from .base import Part, describe

log = logging.getLogger("dancebox.daemon")

DB_RETRY_S = 30.0       # a corrupt database is retried at once when its file changes, else this often
AUDIO_RETRY_S = 5.0     # a missing sound card is looked for again this often
ENGINE_RETRY_S = 1.0    # an engine fault is retried at the next beat, at the latest after this


# ---------------------------------------------------------------------------------- one song
@dataclass
class Session:
    """A loaded song: its database, the engine dancing to it and the player that is its clock."""

    db: Any
    engine: Any
    player: Any
    database: str
    song_file: str | None
    name: str
    figure_height: float
    parents: np.ndarray
    joint_names: list[str]

    def close(self) -> None:
        self.player.close()


def open_session(cfg: Config, database: str, *, clock: Callable[[], float] | None = None) -> Session:
    """Load `database`, check its song file, build the engine and the player.

    Raises
    ------
    DatabaseError, AudioError, ConfigError
        What is wrong, where, and what to do about it.
    """
    from ..audio import find_song_file, open_player
    from ..database import file_sha256, load_database
    from ..engine import DanceEngine

    song_cfg, audio_cfg = cfg.section("song"), cfg.section("audio")
    db = load_database(database, verify=song_cfg["verify"])
    song = db.header.get("song", {})
    configured = cfg["song.song_file"]
    if configured and not os.path.isfile(configured):
        raise AudioError(f"[song] song_file {configured} does not exist (a typo? the song is "
                         "played as soon as the file is there)")
    song_file = _song_file(cfg, database, song, find_song_file)
    if song_file and song_cfg["verify"] and song.get("sha256"):
        try:
            actual = file_sha256(song_file)
        except OSError as exc:
            raise AudioError(f"cannot read the song file {song_file}: {exc.strerror or exc}") from None
        if actual != song["sha256"]:
            raise DatabaseError(f"{song_file} is not the song {database} was built for (SHA-256 "
                                f"{actual[:12]}..., the database expects {str(song['sha256'])[:12]}...): "
                                "set [song] song_file to the right file or rebuild the database")
    duration = float(song.get("duration") or (db.segments[-1, 1] if db.num_segments else 0.0))
    player = open_player(audio_cfg["backend"], duration=duration, song_path=song_file,
                         device=audio_cfg["device"], latency=audio_cfg["latency"],
                         volume=audio_cfg["volume"], clock=clock)
    try:
        engine = DanceEngine(db, cfg.engine_settings(), seed=cfg["engine.seed"])
        session = Session(db=db, engine=engine, player=player, database=database, song_file=song_file,
                          name=str(song.get("name") or os.path.basename(database)),
                          figure_height=_figure_height(db),
                          parents=np.asarray(db.parents, dtype=np.int32), joint_names=list(db.joint_names))
    except BaseException:
        player.close()  # a database the engine cannot use must not leave the sound card open
        raise
    return session


def _figure_height(db) -> float:
    """The header's figure height, checked against the rest skeleton (it scales the camera)."""
    from ..motion.skeleton import figure_height

    measured = figure_height(db.skeleton())
    stated = float(db.header.get("skeleton", {}).get("figure_height") or 0.0)
    if stated > 0 and 0.33 < stated / measured < 3.0:
        return stated
    if stated > 0:
        log.warning("%s: header figure_height %.3g does not fit the skeleton (%.3g tall at rest); "
                    "using the skeleton's", db.path, stated, measured)
    return measured


def _song_file(cfg: Config, database: str, song: dict, find_song_file) -> str | None:
    """The song's audio file; the null backend dances without one (it only needs the length)."""
    try:
        return find_song_file(database, song, cfg["song.song_file"])
    except AudioError:
        if cfg["audio.backend"] == "null":
            return None
        raise


def _identity(path: str) -> tuple | None:
    """The file behind `path` (symlinks such as current.dbx followed) and its signature."""
    try:
        real = os.path.realpath(path)
    except (OSError, ValueError):
        return None
    signature = file_signature(real)
    return None if signature is None else (real, signature)


def file_signature(path: str) -> tuple | None:
    try:
        st = os.stat(path)
    except (OSError, ValueError):
        return None
    return (st.st_mtime_ns, st.st_size, st.st_ino)


# ---------------------------------------------------------------------------------- the part
class Playlist(Part):
    """The song being danced, the playlist around it, and the halt when there is none.

    Parameters
    ----------
    clock : callable, optional
        Clock of the null audio backend (a :class:`~appliance.audio.VirtualClock` in tests).
    on_song : callable (Session or None) -> None
        Told when the song changes (the outputs follow the song's skeleton).
    """

    name = "playlist"
    sections = ("song", "audio", "engine")

    def __init__(self, *, clock: Callable[[], float] | None = None,
                 on_song: Callable[[Session | None], None] = lambda session: None):
        super().__init__()
        self.clock = clock
        self.on_song = on_song
        self.config: Config | None = None
        self.session: Session | None = None
        self.error: str | None = None          # the halt: no song can be danced
        self.index = 0
        self.last_frame = None
        self.waiting_for_start = False
        self.sensor_present = False
        self.reopens = 0
        self._opened: tuple | None = None  # (real path, signature) of the database playing
        self.notes: list[str] = []             # for the daemon's recent notes
        self._retry_at = 0.0
        self._engine_retry_at: float | None = None
        self._watched: dict[str, tuple | None] = {}
        # Asked at a song's end before the next one starts; True: do not go on (a clean restart).
        self.before_next_song: Callable[[], bool] | None = None

    # ------------------------------------------------------------------ config
    def configure(self, config: Config, *, force: bool = False) -> list[str]:
        """Run with `config`; the song is (re)opened when [song] or [audio] changed or on `force`."""
        old, self.config = self.config, config
        if old is None or self.session is None:  # halted (or starting): this is the "try again"
            self.index = 0 if old is not None else self.index
            self._load_current()
            return []
        changed = config.changed_sections(old)
        if force or changed & {"song", "audio"}:
            return self._switch_keeping(old)
        if "engine" in changed:
            self.session.engine.update_settings(**config.engine_settings().as_dict())
        return []

    def running(self, config: Config) -> Config:
        """`config` with the [song] and [audio] the playlist actually runs (a refused song keeps the old)."""
        if self.config is None:
            return config
        values = config.as_dict()
        values["song"], values["audio"] = self.config.section("song"), self.config.section("audio")
        return Config(values, config.path, config.mtime, config.given)

    def _switch_keeping(self, old: Config) -> list[str]:
        """Open the new song; when it fails, the one playing plays on with its old settings."""
        try:
            session = open_session(self.config, self.databases()[0], clock=self.clock)
        except Exception as exc:
            message = describe(exc)
            log.error("cannot switch songs, keeping %s: %s", self.session.name, message)
            self.notes.append(f"kept {self.session.name}: {message.splitlines()[0]}")
            values = self.config.as_dict()
            values["song"], values["audio"] = old.section("song"), old.section("audio")
            self.config = Config(values, self.config.path, self.config.mtime, self.config.given)
            return [f"kept {self.session.name}: {message}"]
        self.index = 0
        self._install(session)
        return []

    def databases(self) -> list[str]:
        return list(self.config["song.playlist"]) or [self.config["song.database"]]

    # ------------------------------------------------------------------ opening
    def _load_current(self) -> None:
        databases = self.databases()
        self.index = min(self.index, len(databases) - 1)
        self.try_open(databases[self.index])

    def try_open(self, database: str, config: Config | None = None) -> bool:
        """Open `database` (with `config`, default the running one); on failure halt and retry."""
        try:
            session = open_session(config or self.config, database, clock=self.clock)
        except Exception as exc:  # every type: a NUL in a path, a builder bug, a missing card
            retry = AUDIO_RETRY_S if isinstance(exc, AudioError) else DB_RETRY_S
            self.drop(describe(exc), retry, exc)
            self._watch(database, (config or self.config)["song.song_file"])
            return False
        if config is not None:
            self.config = config
        self._install(session)
        return True

    def _install(self, session: Session) -> None:
        if self.session is not None:
            self.session.close()
        self._opened = _identity(session.database)
        self.session, self.error, self.last_frame = session, None, None
        self._engine_retry_at = None
        self._watched.clear()
        self.clear_fault()
        self.reopens += 1
        session.engine.set_sensor_present(self.sensor_present)
        log.info("song %s from %s (%s)", session.name, session.database, session.player.describe())
        self.on_song(session)
        if self.config["song.autostart"]:
            self.play_from_top()
        else:
            self.wait_for_start("waiting for the start button")

    def drop(self, message: str, retry_s: float, exc: BaseException | None = None) -> None:
        """Halt with `message`; the song is tried again after `retry_s` (or when a file changes)."""
        self.set_fault(f"halted: {message}", exc)
        if self.session is not None:
            self._close_session()
            self.on_song(None)
        self.session, self.error, self.last_frame = None, message, None
        self._retry_at = time.monotonic() + retry_s

    def _close_session(self) -> None:
        try:
            self.session.close()
        except Exception as exc:  # the old song's player may be the very thing that failed
            log.warning("closing %s: %s", self.session.name, describe(exc))

    def _watch(self, *paths: str) -> None:
        for path in paths:
            if path:
                self._watched[path] = file_signature(path)

    def retry_if_due(self, now: float) -> None:
        """While halted: try again when a watched file changed, or when the retry time has come."""
        if self.session is not None or not self.error:
            return
        changed = any(file_signature(p) != sig for p, sig in self._watched.items())
        if changed or now >= self._retry_at:
            log.info("trying the song again (%s)", "file changed" if changed else "retry")
            self._load_current()

    def load(self, path: str, config: Config) -> dict:
        """``ctl load``: switch to `path` (with `config`); a bad one is refused, the song plays on."""
        if self.session is not None and self._opened == _identity(path) is not None:
            # The very file already playing (a halted box picks up a deployed current.dbx by
            # itself before the deploy's `ctl load` arrives): opening it again blocked the loop
            # for a minute on a slow box while the sound card ran dry.
            self.config = config
            return {"ok": True, "song": self.session.name, "database": path, "already_playing": True}
        if self.session is not None:
            try:
                session = open_session(config, path, clock=self.clock)
            except Exception as exc:
                return {"ok": False, "error": f"not loaded, {self.session.name} plays on: {describe(exc)}"}
            self.config, self.index = config, 0
            self._install(session)
        else:
            self.index = 0
            if not self.try_open(path, config):
                self.config = config  # halted either way: retry what the operator asked for
                return {"ok": False, "error": self.error}
        return {"ok": True, "song": self.session.name, "database": path}

    # ------------------------------------------------------------------ every frame
    def tick(self, now: float):
        """The pose at the player's position: a fresh frame, the held one, or None (halted)."""
        self.retry_if_due(now)
        session = self.session
        if session is None:
            return None
        if self.waiting_for_start:
            return self.last_frame
        if session.player.finished:
            self._song_ended()
            if self.session is None or self.waiting_for_start:
                return self.last_frame
        return self._frame(self.session)

    def _frame(self, session: Session):
        position = session.player.position()
        if self._engine_retry_at is not None:
            if position < self._engine_retry_at:
                return self.last_frame  # hold the pose shown until the next decision
            session.engine.restart(position)  # pick up from the held pose, at the song's place
        try:
            frame = session.engine.frame(position)
        except Exception as exc:  # an engine bug must not stop the song: hold, say so, retry
            self._engine_retry_at = self._next_decision(session, position)
            self.set_fault(f"engine error at {position:.1f} s (holding the pose, retrying at "
                           f"{self._engine_retry_at:.1f} s): {describe(exc)}", exc,
                           cause=f"engine: {describe(exc)}")
            return self.last_frame
        if self._engine_retry_at is not None:
            self._engine_retry_at = None
            self.clear_fault()
        self.last_frame = frame
        return frame

    @staticmethod
    def _next_decision(session: Session, position: float) -> float:
        """The next beat after `position` (where the engine decides anyway), within ENGINE_RETRY_S."""
        beats = np.asarray(session.db.beats, dtype=np.float64)
        later = beats[beats > position + 0.05]
        if len(later) and later[0] < position + ENGINE_RETRY_S:
            return float(later[0])
        return position + ENGINE_RETRY_S

    def _song_ended(self) -> None:
        if self.before_next_song is not None and self.before_next_song():  # the daemon restarts itself
            return
        playlist = self.config["song.playlist"]
        if len(playlist) > 1:
            nxt = self.index + 1
            if nxt >= len(playlist) and not self.config["song.loop"]:
                self.wait_for_start("the playlist has ended")
                return
            self.index = nxt % len(playlist)
            if not self.try_open(playlist[self.index]):
                self.notes.append(f"skipped {playlist[self.index]}: {self.error}")
        elif self.config["song.loop"]:
            self.play_from_top()
        else:
            self.wait_for_start("the song has ended")

    def switch_to(self, index: int) -> bool:
        """Play the playlist's song `index` (modulo its length) from the top; False if it failed."""
        databases = self.databases()
        self.index = index % len(databases)
        return self.try_open(databases[self.index])

    def wait_for_start(self, why: str) -> None:
        log.info("%s: press %s to start again", why, self.config["buttons.start"])
        self.waiting_for_start = True
        if self.session is not None:
            self.session.player.stop()

    def play_from_top(self) -> bool:
        """Start the song from 0:00 (the start button, a loop). True when there is a song."""
        session = self.session
        if session is None:
            return False
        session.player.start()
        session.engine.restart(session.player.position())
        self._engine_retry_at = None
        self.waiting_for_start = False
        return True

    # ------------------------------------------------------------------ inputs
    def push_samples(self, samples: np.ndarray) -> None:
        """``(N, 4)`` sensor samples on song time, for the engine (not while waiting)."""
        if self.session is not None and not self.waiting_for_start and len(samples):
            self.session.engine.push_samples(samples)

    def set_sensor_present(self, present: bool) -> None:
        self.sensor_present = present
        if self.session is not None:
            self.session.engine.set_sensor_present(present)

    def calibrate(self) -> dict:
        if self.session is None:
            return {"ok": False, "error": "no song is loaded"}
        # A new visitor: the engine learns their range of movement afresh.
        self.session.engine.recalibrate()
        log.info("sensor recalibrated")
        return {"ok": True}

    @property
    def position(self) -> float:
        return self.session.player.position() if self.session is not None else 0.0

    def close(self) -> None:
        if self.session is not None:
            self._close_session()
        self.session = None

    def status(self) -> dict[str, Any]:
        session, frame = self.session, self.last_frame
        return {
            "song": session.name if session else None,
            "database": session.database if session else None,
            "position": round(session.player.position(), 3) if session else None,
            "duration": session.player.duration if session else None,
            "playing": bool(session and session.player.playing and not self.waiting_for_start),
            "audio": session.player.describe() if session else (self.config["audio.backend"] if self.config else None),
            "user_intensity": round(float(frame.user_intensity), 4) if frame is not None else None,
            "motion_intensity": round(float(frame.motion_intensity), 4) if frame is not None else None,
            "segment": int(frame.segment) if frame is not None else None,
            "song_opens": self.reopens,
            "engine_error": self.fault if self._engine_retry_at is not None else None,
        }
