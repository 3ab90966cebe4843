"""``dancebox run``: the box's main loop, for weeks on end.

One thread owns all state (Klipper's reactor, in small): each tick it drains the sensor readers'
queues, answers control requests, asks the player where the music is, asks the engine for the pose
at exactly that song time, draws it (the GL context lives on this thread), writes the optional
outputs, pings the systemd watchdog and sleeps until the next tick. Because every frame asks the
playback clock, the dance cannot drift from the music however late a frame is; a late frame is
counted and logged, never silently skipped.

Nothing a user can get wrong stops the service: a bad config, a corrupt or missing database, a
missing sound card leave the daemon up in a *halted* state that shows the message on the display,
in ``STATUS=`` and in ``dancebox ctl status``, and it retries (on a changed file or after a while).
A sensor that goes away is not a halt: the dance goes on at a neutral intensity until it returns.

Signals: ``SIGHUP`` re-reads the config (a bad one is refused, the running one kept); ``SIGTERM``
and ``SIGINT`` end the loop cleanly.
"""

from __future__ import annotations

import argparse
import collections
import logging
import os
import queue
import signal
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from . import config as config_mod
from .config import Config, ConfigError
from .errors import AudioError, DanceboxError, DatabaseError
from .notify import Notifier, setup_logging

log = logging.getLogger("dancebox.daemon")

DB_RETRY_S = 30.0       # a corrupt database is retried at once when its file changes, else this often
AUDIO_RETRY_S = 5.0     # a missing sound card is looked for again this often
STATUS_EVERY_S = 2.0
BUDGET_LOG_EVERY_S = 10.0
RESYNC_S = 0.5          # a sensor clock further than this from the song clock is re-anchored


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
    from .audio import find_song_file, open_player
    from .database import file_sha256, load_database
    from .engine import DanceEngine

    song_cfg, audio_cfg = cfg.section("song"), cfg.section("audio")
    db = load_database(database, verify=song_cfg["verify"])
    song = db.header.get("song", {})
    song_file = _song_file(cfg, database, song, find_song_file)
    if song_file and song_cfg["verify"] and song.get("sha256"):
        actual = file_sha256(song_file)
        if actual != song["sha256"]:
            raise DatabaseError(f"{song_file} is not the song {database} was built for (SHA-256 "
                                f"{actual[:12]}..., the database expects {song['sha256'][:12]}...): "
                                "set [song] song_file to the right file or rebuild the database")
    duration = float(song.get("duration") or (db.segments[-1, 1] if db.num_segments else 0.0))
    player = open_player(audio_cfg["backend"], duration=duration, song_path=song_file,
                         device=audio_cfg["device"], latency=audio_cfg["latency"],
                         volume=audio_cfg["volume"], clock=clock)
    engine = DanceEngine(db, cfg.engine_settings(), seed=cfg["engine.seed"])
    return Session(db=db, engine=engine, player=player, database=database, song_file=song_file,
                   name=str(song.get("name") or os.path.basename(database)),
                   figure_height=_figure_height(db),
                   parents=np.asarray(db.parents, dtype=np.int32), joint_names=list(db.joint_names))


def _figure_height(db) -> float:
    """The header's figure height, checked against the rest skeleton (it scales the camera)."""
    from .motion.skeleton import figure_height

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


# ---------------------------------------------------------------------------------- timing
class FrameStats:
    """Frame times: fps over the last second, frames over budget (counted and logged, never hidden)."""

    def __init__(self, fps: float):
        self.set_fps(fps)
        self.frames = 0
        self.over_budget = 0
        self.fps = 0.0
        self.worst_s = 0.0
        self._window_start = time.monotonic()
        self._window_frames = 0
        self._log_at = self._window_start + BUDGET_LOG_EVERY_S
        self._log_over = 0
        self._log_worst = 0.0

    def set_fps(self, fps: float) -> None:
        self.period = 1.0 / fps

    def record(self, work_s: float, now: float) -> None:
        self.frames += 1
        self._window_frames += 1
        self.worst_s = max(self.worst_s, work_s)
        if work_s > self.period:
            self.over_budget += 1
            self._log_over += 1
            self._log_worst = max(self._log_worst, work_s)
        if now - self._window_start >= 1.0:
            self.fps = self._window_frames / (now - self._window_start)
            self._window_start, self._window_frames = now, 0
        if now >= self._log_at:
            if self._log_over:
                log.warning("%d frames over the %.1f ms budget in the last %.0f s (worst %.1f ms, %d in all)",
                            self._log_over, 1e3 * self.period, BUDGET_LOG_EVERY_S, 1e3 * self._log_worst,
                            self.over_budget)
            self._log_at, self._log_over, self._log_worst = now + BUDGET_LOG_EVERY_S, 0, 0.0


@dataclass
class SensorLink:
    """One sensor reader, its queue, its state and the offset from its clock to song time."""

    url: str
    reader: Any
    queue: queue.Queue
    state: str = "idle"
    detail: str = ""
    offset: float | None = None
    samples: int = 0


# ---------------------------------------------------------------------------------- the daemon
class Daemon:
    """The appliance.

    Parameters
    ----------
    config_path : str or None
        The TOML file (None: defaults only).
    overrides : dict
        ``{"section.key": value}`` from the command line; they stay on top of the file on reload.
    notifier : Notifier, optional
    clock : callable, optional
        Clock of the null audio backend (a :class:`~appliance.audio.VirtualClock` in benches).
    """

    def __init__(self, config_path: str | None, overrides: dict[str, Any] | None = None, *,
                 notifier: Notifier | None = None, clock: Callable[[], float] | None = None,
                 config_missing_ok: bool = False):
        self.config_path = config_path
        self.overrides = dict(overrides or {})
        self.notifier = notifier or Notifier()
        self.clock = clock
        self.config_missing_ok = config_missing_ok
        self.config, self.config_error = self._read_config()
        self.session: Session | None = None
        self.song_error: str | None = None
        self.display = None
        self.display_error: str | None = None
        self.control = None
        self.links: list[SensorLink] = []
        self.sensor_present = False
        self.bvh = None
        self.osc = None
        self.notes: collections.deque[str] = collections.deque(maxlen=4)  # recent warnings for status
        self.stats = FrameStats(self.config["display.fps"])
        self.playlist_index = 0
        self.last_frame = None
        self.snapshots: collections.deque[str] = collections.deque()
        self.started = time.monotonic()
        self._stop = threading.Event()
        self._reload_requested = False
        self._retry_at = 0.0
        self._watched: dict[str, tuple | None] = {}
        self._status: dict[str, Any] = {}
        self._status_at = 0.0
        self.waiting_for_start = False
        from .installation import Installation
        self.installation = Installation(self)  # schedule, health, OSC input: appliance/installation.py

    # ------------------------------------------------------------------ config
    def _read_config(self) -> tuple[Config, str | None]:
        """The config file with the command line on top; on error the defaults and the message."""
        error = None
        try:
            if self.config_path is None:
                base = config_mod.defaults()
            else:
                base = config_mod.load_config(self.config_path, missing_ok=self.config_missing_ok)
        except ConfigError as exc:
            base, error = config_mod.defaults(), str(exc)
            base.path = self.config_path
        return base.with_values(self.overrides), error

    @property
    def halted(self) -> str | None:
        """The message shown while the daemon cannot dance (None when it can)."""
        if self.config_error:
            return f"bad config: {self.config_error}"
        return self.song_error

    # ------------------------------------------------------------------ start and stop
    def start(self) -> None:
        """Open everything that can be opened; send READY=1 (also when halted, so no crash loop)."""
        setup_logging(self.config["logging.level"])
        if self.config_error:
            log.error("halted: %s", self.config_error)
        self._open_display()
        self._open_control()
        self.installation.configure(self.config)
        self._load_songs()  # opens the outputs too, once a song is there
        self._open_sensors()
        self._publish_status()
        self.notifier.ready(self.status_line())
        log.info("ready: %s", self.status_line())

    def stop(self) -> None:
        """Ask the loop to end (safe from a signal handler or another thread)."""
        self._stop.set()

    def close(self) -> None:
        self.notifier.stopping()
        for link in self.links:
            link.reader.stop()
        self.links = []
        for part in (self.installation, self.bvh, self.osc, self.control, self.session, self.display):
            if part is not None:
                try:
                    part.close()
                except Exception as exc:  # closing must reach every part
                    log.warning("closing %s: %s", type(part).__name__, exc)
        self.bvh = self.osc = self.control = self.session = self.display = None
        self.notifier.close()

    def install_signal_handlers(self) -> None:
        signal.signal(signal.SIGTERM, lambda *_: self.stop())
        signal.signal(signal.SIGINT, lambda *_: self.stop())
        signal.signal(signal.SIGHUP, lambda *_: self.request_reload())

    def request_reload(self) -> None:
        self._reload_requested = True

    def run(self, duration: float | None = None) -> int:
        """Start, loop until stopped (or for `duration` seconds), close. Returns the exit code."""
        self.start()
        end = None if duration is None else time.monotonic() + duration
        next_tick = time.monotonic()
        try:
            while not self._stop.is_set():
                self.step()
                now = time.monotonic()
                if end is not None and now >= end:
                    break
                next_tick += self.stats.period
                if next_tick < now:  # late: start the schedule again from now, no burst of frames
                    next_tick = now
                self._stop.wait(next_tick - now)
        finally:
            log.info("stopping after %d frames (%d over budget)", self.stats.frames, self.stats.over_budget)
            self.close()
        return 0

    # ------------------------------------------------------------------ one tick
    def step(self) -> None:
        """One frame: inputs, requests, retries, pose, drawing, outputs, watchdog, status."""
        began = time.monotonic()
        if self._reload_requested:
            self._reload_requested = False
            self.reload()
        self._serve_requests()
        self._retry_if_due(began)
        self._drain_sensors()
        self.installation.tick()
        previous = self.last_frame
        frame = self._advance()
        self._draw(frame)
        if frame is not None and frame is not previous:  # a fresh pose, not a held one
            self._write_outputs(frame)
        self.notifier.watchdog()
        now = time.monotonic()
        self.stats.record(now - began, now)
        if now - self._status_at >= STATUS_EVERY_S or self.stats.frames == 1:
            self._status_at = now
            self.notifier.status(self.status_line())
        self._publish_status()

    def _advance(self):
        """The engine's pose at the player's position, or None when there is nothing to dance."""
        session = self.session
        if session is None or self.halted:
            return None
        player = session.player
        if self.waiting_for_start:
            return self.last_frame
        if player.finished:
            self._song_ended()
            session = self.session
            if session is None or self.waiting_for_start:
                return self.last_frame
        try:
            self.last_frame = session.engine.frame(session.player.position())
        except Exception as exc:  # an engine bug must not take the box down: halt and say so
            log.exception("the engine failed")
            self._drop_session(f"engine error: {type(exc).__name__}: {exc}")
            return None
        return self.last_frame

    def _song_ended(self) -> None:
        if self.installation.song_ended():  # restarting: memory past the ceiling
            return
        playlist = self.config["song.playlist"]
        if len(playlist) > 1:
            nxt = self.playlist_index + 1
            if nxt >= len(playlist) and not self.config["song.loop"]:
                self._wait_for_start("the playlist has ended")
                return
            self._switch_to(nxt % len(playlist))
        elif self.config["song.loop"]:
            self._play_from_top()
        else:
            self._wait_for_start("the song has ended")

    def _wait_for_start(self, why: str) -> None:
        log.info("%s: press %s to start again", why, self.config["buttons.start"])
        self.waiting_for_start = True
        if self.session is not None:
            self.session.player.stop()

    def _play_from_top(self) -> None:
        session = self.session
        if session is None:
            return
        session.player.start()
        session.engine.restart(session.player.position())
        for link in self.links:
            link.offset = None  # the song clock jumped back: re-anchor the sensors
        self.waiting_for_start = False

    # ------------------------------------------------------------------ songs
    def _databases(self) -> list[str]:
        return list(self.config["song.playlist"]) or [self.config["song.database"]]

    def _load_songs(self) -> None:
        """Load the current playlist entry (or the database); on failure halt with the reason."""
        if self.config_error:
            return
        databases = self._databases()
        self.playlist_index = min(self.playlist_index, len(databases) - 1)
        self._try_open(databases[self.playlist_index])

    def _try_open(self, database: str) -> bool:
        try:
            session = open_session(self.config, database, clock=self.clock)
        except DanceboxError as exc:
            self._drop_session(str(exc))
            self._watch(database)
            retry = AUDIO_RETRY_S if isinstance(exc, AudioError) else DB_RETRY_S
            self._retry_at = time.monotonic() + retry
            return False
        self._install(session)
        return True

    def _install(self, session: Session) -> None:
        if self.session is not None:
            self.session.close()
        self.session, self.song_error, self.last_frame = session, None, None
        self._watched.clear()
        session.engine.set_sensor_present(self.sensor_present)
        log.info("song %s from %s (%s)", session.name, session.database, session.player.describe())
        self._open_outputs()
        if self.config["song.autostart"]:
            self._play_from_top()
        else:
            self._wait_for_start("waiting for the start button")

    def _drop_session(self, message: str) -> None:
        log.error("halted: %s", message)
        if self.session is not None:
            self.session.close()
        self.session, self.song_error, self.last_frame = None, message, None

    def _switch_to(self, index: int) -> None:
        databases = self._databases()
        self.playlist_index = index
        if not self._try_open(databases[index]):
            self.notes.append(f"skipped {databases[index]}: {self.song_error}")

    def _watch(self, path: str) -> None:
        self._watched[path] = _file_signature(path)

    def _retry_if_due(self, now: float) -> None:
        """While halted: retry when a watched file changed, or when the retry time has come."""
        if self.config_error:
            if self.config_path and _file_signature(self.config_path) != self._watched.get(self.config_path, ()):
                self._watched[self.config_path] = _file_signature(self.config_path)
                self.reload()
            return
        if self.session is not None or not self.song_error:
            return
        changed = any(_file_signature(p) != sig for p, sig in self._watched.items())
        if changed or now >= self._retry_at:
            log.info("trying the song again (%s)", "file changed" if changed else "retry")
            self._load_songs()

    # ------------------------------------------------------------------ config changes
    def reload(self) -> dict:
        """Re-read the config file; a bad one is refused and the running config kept."""
        self.notifier.reloading()
        new, error = self._read_config()
        if error:
            if self.config_error:  # still broken: stay halted with the new message
                self.config_error = error
                return {"ok": False, "error": error}
            log.error("reload refused, keeping the running config: %s", error)
            self.notes.append(f"reload refused: {error.splitlines()[0]}")
            self.notifier.ready(self.status_line())
            return {"ok": False, "error": f"reload refused, keeping the running config: {error}"}
        # Halted (bad config before, or no song): a reload is also the operator's "try again".
        retry_song = self.config_error is not None or self.session is None
        self.config_error = None
        problems = self.apply(new, force_song=retry_song)
        log.info("config reloaded from %s", self.config_path)
        self.notifier.ready(self.status_line())
        return {"ok": not problems, **({"error": "; ".join(problems)} if problems else {})}

    def apply(self, new: Config, *, force_song: bool = False) -> list[str]:
        """Make `new` the running config, re-opening only what changed.

        Returns
        -------
        list of str
            What could not be applied (a song that does not load: the old one plays on and its
            [song] and [audio] settings stay in the running config).
        """
        old, self.config = self.config, new
        changed = new.changed_sections(old)
        problems: list[str] = []
        if "logging" in changed:
            logging.getLogger().setLevel(new["logging.level"].upper())
        if "display" in changed:
            self.stats.set_fps(new["display.fps"])
            if _display_reopen_needed(old, new):
                self._open_display()
        if "control" in changed:
            self._open_control()
        if force_song or changed & {"song", "audio"} or (self.session is None and "engine" in changed):
            problems += self._reload_song(old)
        elif "engine" in changed and self.session is not None:
            self.session.engine.update_settings(**new.engine_settings().as_dict())
        if "outputs" in changed:
            self._open_outputs()
        if changed & {"health", "schedule", "osc_input", "bluetooth", "display", "engine"}:
            self.installation.configure(new)
        if "sensor" in changed:
            self._open_sensors()
        return problems

    def _reload_song(self, old: Config) -> list[str]:
        """Open the (new) song; when one is playing and the new one fails, keep the old one."""
        if self.session is None:
            self.playlist_index = 0
            self._load_songs()
            return []
        try:
            session = open_session(self.config, self._databases()[0], clock=self.clock)
        except DanceboxError as exc:
            log.error("cannot switch songs, keeping %s: %s", self.session.name, exc)
            self.notes.append(f"kept {self.session.name}: {str(exc).splitlines()[0]}")
            values = self.config.as_dict()
            values["song"], values["audio"] = old.section("song"), old.section("audio")
            self.config = Config(values, self.config.path, self.config.mtime, self.config.given)
            return [f"kept {self.session.name}: {exc}"]
        self.playlist_index = 0
        self._install(session)
        return []

    def set_value(self, key: str, value: Any) -> dict:
        """``ctl set``: check with the schema, then apply like a reload."""
        try:
            new = self.config.with_values({key: value})
        except ConfigError as exc:
            return {"ok": False, "error": str(exc)}
        problems = self.apply(new)
        if problems:
            return {"ok": False, "error": "; ".join(problems)}
        return {"ok": True, "key": key, "value": new[key]}

    def load(self, path: str) -> dict:
        """``ctl load``: switch to another database; a bad one is refused, the song plays on."""
        try:
            new = self.config.with_values({"song.database": path, "song.playlist": []})
        except ConfigError as exc:
            return {"ok": False, "error": str(exc)}
        if self.session is not None:
            try:
                session = open_session(new, path, clock=self.clock)
            except DanceboxError as exc:
                return {"ok": False, "error": f"not loaded, {self.session.name} plays on: {exc}"}
            self.config, self.playlist_index = new, 0
            self._install(session)
        else:
            self.config, self.playlist_index = new, 0
            if not self._try_open(path):
                return {"ok": False, "error": self.song_error}
        return {"ok": True, "song": self.session.name, "database": path}

    def calibrate(self) -> dict:
        if self.session is None:
            return {"ok": False, "error": "no song is loaded"}
        # A new visitor: the engine learns their range of movement afresh.
        self.session.engine.recalibrate()
        log.info("sensor recalibrated")
        return {"ok": True}

    # ------------------------------------------------------------------ requests and buttons
    def _serve_requests(self) -> None:
        if self.control is None:
            return
        for request in self.control.pending():
            message = request.message
            try:
                reply = self._handle(message)
            except Exception as exc:  # a request must never take the loop down
                log.exception("control request %r failed", message.get("cmd"))
                reply = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
            request.answer(reply)

    def _handle(self, message: dict) -> dict:
        cmd = message["cmd"]
        if cmd == "set":
            if "key" not in message or "value" not in message:
                return {"ok": False, "error": "set needs a key and a value"}
            return self.set_value(str(message["key"]), message["value"])
        if cmd == "load":
            return self.load(str(message.get("path", "")))
        if cmd == "reload":
            return self.reload()
        if cmd == "calibrate":
            return self.calibrate()
        return {"ok": False, "error": f"unknown command {cmd!r}"}

    def _button(self, name: str) -> None:
        buttons = {v.lower(): k for k, v in self.config.section("buttons").items() if v}
        action = buttons.get(name.lower())
        self.installation.saw_button()
        if action is None or self.session is None:
            return
        log.info("button %s: %s", name, action)
        if action == "start":
            self._play_from_top()
        elif action == "recalibrate":
            self.calibrate()
        elif action in ("gain_up", "gain_down"):
            self._change_gain(1.25 if action == "gain_up" else 0.8)

    def _change_gain(self, factor: float) -> None:
        """How strongly the user steers: eq. 4's alpha and eq. 6's beta, within their ranges."""
        current = self.config.section("engine")
        updates = {}
        for key in ("alpha", "beta"):
            value = min(current[key] * factor, 10.0)
            updates[f"engine.{key}"] = round(max(value, 0.05), 4)
        try:
            self.apply(self.config.with_values(updates))
        except ConfigError as exc:
            log.warning("gain change refused: %s", exc)
            return
        log.info("gain: alpha %.3g, beta %.3g", self.config["engine.alpha"], self.config["engine.beta"])

    # ------------------------------------------------------------------ sensors
    def _open_sensors(self) -> None:
        from .sensors import SensorReader

        for link in self.links:
            link.reader.stop()
        self.links = []
        for url in self.config["sensor.url"]:
            if url == "none":  # no sensor on purpose: neutral intensity, nothing to read
                continue
            out: queue.Queue = queue.Queue(maxsize=10000)
            try:
                reader = SensorReader(url, out)
            except DanceboxError as exc:
                self.notes.append(f"sensor {url}: {exc}")
                log.error("sensor %s cannot be used: %s", url, exc)
                continue
            reader.start()
            self.links.append(SensorLink(url, reader, out))
        self._update_presence()

    def _drain_sensors(self) -> None:
        from .sensors import ButtonEvent, Sample, SensorState

        position = self.session.player.position() if self.session is not None else 0.0
        batch: list[np.ndarray] = []
        for link in self.links:
            samples = []
            while True:
                try:
                    item = link.queue.get_nowait()
                except queue.Empty:
                    break
                if isinstance(item, Sample):
                    samples.append(item)
                elif isinstance(item, ButtonEvent):
                    if item.pressed:
                        self._button(item.button)
                elif isinstance(item, SensorState):
                    link.state, link.detail = item.state, item.detail
                    if item.state != "connected":
                        link.offset = None
            if samples:
                batch.append(self._to_song_time(link, samples, position))
        self._update_presence()
        if batch:
            self.installation.saw_samples(np.concatenate(batch))
        if batch and self.session is not None and not self.waiting_for_start:
            samples = np.concatenate(batch)
            self.session.engine.push_samples(samples[np.argsort(samples[:, 0], kind="stable")])

    def _to_song_time(self, link: SensorLink, samples: list, position: float) -> np.ndarray:
        """``(N, 4)`` samples on song time: the device's spacing kept, the newest one at "now".

        The anchor is set when the sensor (re)connects or its clock jumps (a song loop, a
        replayed take starting over); samples never land in the song's future.
        """
        array = np.asarray(samples, dtype=np.float64)
        newest = array[-1, 0]
        if link.offset is None or abs(newest + link.offset - position) > RESYNC_S:
            link.offset = position - newest
        array[:, 0] = np.minimum(array[:, 0] + link.offset, position)
        link.samples += len(array)
        return array

    def _update_presence(self) -> None:
        present = any(link.state == "connected" for link in self.links)
        if present != self.sensor_present:
            self.sensor_present = present
            log.info("sensor %s", "present" if present else "absent: dancing at a neutral intensity")
            if self.session is not None:
                self.session.engine.set_sensor_present(present)

    # ------------------------------------------------------------------ display and outputs
    def _open_display(self) -> None:
        from .display import open_display
        from .display.null import NullDisplay

        if self.display is not None:
            self.display.close()
        d = self.config.section("display")
        try:
            self.display, self.display_error = open_display(d["backend"], d["width"], d["height"]), None
        except DanceboxError as exc:
            # Without a screen the box still dances (OSC, BVH, sound); say so everywhere.
            self.display_error = str(exc)
            log.error("display %s unavailable, drawing nowhere: %s", d["backend"], exc)
            self.display = NullDisplay(d["width"], d["height"])
        self.snapshots.clear()

    def _draw(self, frame) -> None:
        from .display import Scene, write_png

        scene = self._scene(frame, Scene)
        try:
            self.display.draw(scene)
        except DanceboxError as exc:
            self.notes.append(f"display: {exc}")
            log.error("display failed, drawing nowhere from now on: %s", exc)
            from .display.null import NullDisplay
            self.display.close()
            self.display, self.display_error = NullDisplay(self.display.width, self.display.height), str(exc)
            return
        d = self.config.section("display")
        every = d["snapshot_every"]
        if d["snapshot_dir"] and every and (self.display.frames_drawn - 1) % every == 0:
            self._snapshot(d, write_png)

    def _snapshot(self, d: dict, write_png) -> None:
        path = os.path.join(d["snapshot_dir"], f"frame-{self.display.frames_drawn:07d}.png")
        try:
            os.makedirs(d["snapshot_dir"], exist_ok=True)
            write_png(path, self.display.snapshot())
        except (OSError, DanceboxError) as exc:
            self.notes.append(f"snapshot: {exc}")
            return
        self.snapshots.append(path)
        while len(self.snapshots) > d["snapshot_keep"]:
            try:
                os.unlink(self.snapshots.popleft())
            except OSError:
                pass

    def _scene(self, frame, Scene):
        session = self.session
        if self.installation.blank():
            return Scene(positions=np.zeros((0, 3), np.float32), parents=np.zeros(0, np.int32),
                         figure_height=170.0, dark=True)
        if frame is None or session is None:
            return Scene(positions=np.zeros((0, 3), np.float32), parents=np.zeros(0, np.int32),
                         figure_height=170.0, status=self.status_line(), halted=self.halted)
        return Scene(positions=np.asarray(frame.positions, np.float32), parents=session.parents,
                     figure_height=session.figure_height, status=self.status_line(),
                     user_intensity=float(frame.user_intensity),
                     motion_intensity=float(frame.motion_intensity), halted=self.halted,
                     joint_names=session.joint_names, time=float(frame.t))

    def _open_outputs(self) -> None:
        from .outputs import BvhRecorder, OscSender

        for part in (self.bvh, self.osc):
            if part is not None:
                part.close()
        self.bvh = self.osc = None
        out = self.config.section("outputs")
        if self.session is None:
            return
        try:
            if out["bvh_record"]:
                self.bvh = BvhRecorder(out["bvh_record"], self.session.db.skeleton(), self.config["display.fps"],
                                       seconds=out["bvh_seconds"], keep=out["bvh_keep"])
            if out["osc_host"]:
                from .osc_formats import port_for
                port = port_for(out["osc_format"], out["osc_port"], "outputs.osc_port" in self.config.given)
                self.osc = OscSender(out["osc_host"], port, rate=out["osc_rate"], prefix=out["osc_prefix"],
                                     fmt=out["osc_format"], skeleton=self.session.db.skeleton(),
                                     figure_height=self.session.figure_height)
        except DanceboxError as exc:
            # An optional output that cannot start is switched off with a clear line, not a halt.
            self.notes.append(str(exc))
            log.error("output disabled: %s", exc)

    def _write_outputs(self, frame) -> None:
        if self.bvh is not None:
            self.bvh.add(frame.rotations, frame.root)
        if self.osc is not None:
            self.osc.send(frame)

    def _open_control(self) -> None:
        from .control import ControlError, ControlServer

        if self.control is not None:
            self.control.close()
            self.control = None
        c = self.config.section("control")
        if not c["socket"]:
            return
        try:
            self.control = ControlServer(c["socket"], self.status, group=c["group"]).start()
        except ControlError as exc:
            self.notes.append(str(exc))
            log.error("no control socket: %s", exc)

    # ------------------------------------------------------------------ status
    def sensor_summary(self) -> str:
        if not self.links:
            return "none"
        return ", ".join(link.state for link in self.links)

    def status_line(self) -> str:
        """One line for the display and ``STATUS=``: song, position, sensor, fps, or the halt."""
        if self.halted:
            return f"halted: {self.halted.splitlines()[0]}{self.installation.status_suffix()}"
        session = self.session
        if session is None:
            return "starting"
        where = "waiting for start" if self.waiting_for_start else \
            f"{session.player.position():5.1f}/{session.player.duration:.0f} s"
        return (f"{session.name} {where} | sensor {self.sensor_summary()} | {self.stats.fps:.0f} fps"
                f"{self.installation.status_suffix()}")

    def _publish_status(self) -> None:
        """Build the status dict once per frame; the control thread only reads the reference."""
        session, frame = self.session, self.last_frame
        self._status = {
            "song": session.name if session else None,
            "database": session.database if session else None,
            "position": round(session.player.position(), 3) if session else None,
            "duration": session.player.duration if session else None,
            "playing": bool(session and session.player.playing and not self.waiting_for_start),
            "audio": session.player.describe() if session else self.config["audio.backend"],
            "fps": round(self.stats.fps, 2),
            "frames": self.stats.frames,
            "over_budget": self.stats.over_budget,
            "sensor": self.sensor_summary(),
            "sensors": [{"url": l.url, "state": l.state, "detail": l.detail, "samples": l.samples}
                        for l in self.links],
            "sensor_present": self.sensor_present,
            "user_intensity": round(float(frame.user_intensity), 4) if frame is not None else None,
            "motion_intensity": round(float(frame.motion_intensity), 4) if frame is not None else None,
            "segment": int(frame.segment) if frame is not None else None,
            "halted": self.halted,
            "display": self.display.kind if self.display is not None else None,
            "display_error": self.display_error,
            "notes": list(self.notes),
            "config": self.config_path,
            "uptime": round(time.monotonic() - self.started, 1),
            "rss_mb": _rss_mb(),
            **self.installation.status(),  # health, schedule, osc_input
        }

    def status(self) -> dict:
        """The latest status (safe to call from any thread)."""
        return dict(self._status)


def _display_reopen_needed(old: Config, new: Config) -> bool:
    keys = ("backend", "width", "height")
    return any(old[f"display.{k}"] != new[f"display.{k}"] for k in keys)


def _file_signature(path: str) -> tuple | None:
    try:
        st = os.stat(path)
    except OSError:
        return None
    return (st.st_mtime_ns, st.st_size, st.st_ino)


def _rss_mb() -> float:
    try:
        with open("/proc/self/statm") as handle:
            pages = int(handle.read().split()[1])
        return round(pages * os.sysconf("SC_PAGE_SIZE") / 2**20, 1)
    except (OSError, ValueError, IndexError):
        return 0.0


# ---------------------------------------------------------------------------------- command line
def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``dancebox run`` to the command line."""
    p = subparsers.add_parser("run", help="run the appliance (what the systemd service starts)")
    p.add_argument("--config", default=None, help=f"TOML config (default {config_mod.DEFAULT_PATH}, "
                   "used only if it exists)")
    p.add_argument("--db", help="song database, instead of [song] database and playlist")
    p.add_argument("--song-file", help="the song's audio file, instead of [song] song_file")
    p.add_argument("--sensor", action="append", help="sensor URL (repeat for several)")
    p.add_argument("--audio", choices=("null", "alsa"), help="audio backend")
    p.add_argument("--display", choices=("hdmi", "window", "offscreen", "none"), help="display backend")
    p.add_argument("--width", type=int, help="display width in pixels")
    p.add_argument("--height", type=int, help="display height in pixels")
    p.add_argument("--fps", type=float, help="frames per second")
    p.add_argument("--snapshot-dir", help="write PNG frames here")
    p.add_argument("--snapshot-every", type=int, help="a PNG every N frames")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument("--socket", help="control socket path ('' for none)")
    p.set_defaults(handler=_run_command)


def overrides_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """``{"section.key": value}`` for the options given on the command line."""
    mapping = {"db": "song.database", "song_file": "song.song_file", "sensor": "sensor.url",
               "audio": "audio.backend", "display": "display.backend", "width": "display.width",
               "height": "display.height", "fps": "display.fps", "snapshot_dir": "display.snapshot_dir",
               "snapshot_every": "display.snapshot_every", "socket": "control.socket"}
    out = {key: getattr(args, name) for name, key in mapping.items() if getattr(args, name) is not None}
    if "song.database" in out:
        out["song.playlist"] = []
    return out


def _run_command(args: argparse.Namespace) -> int:
    overrides = overrides_from_args(args)
    try:
        config_mod.defaults().with_values(overrides)  # a bad option is the operator's typo: say so now
    except ConfigError as exc:
        raise ConfigError(exc.problems, path="command line") from None
    path = args.config or config_mod.DEFAULT_PATH
    daemon = Daemon(path, overrides, config_missing_ok=args.config is None)
    daemon.install_signal_handlers()
    return daemon.run(args.duration)
