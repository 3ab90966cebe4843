"""``dancebox run``: the box's main loop, for weeks on end.

One thread owns all state (Klipper's reactor, in small): each tick it drains the sensors, answers
control requests, asks the song part for the pose at exactly the player's position, draws it (the
GL context lives on this thread), writes the optional outputs, pings the systemd watchdog and
sleeps until the next tick. Because every frame asks the playback clock, the dance cannot drift
from the music however late a frame is; a late frame is counted and logged, never skipped silently.

The work is done by parts (``appliance/parts/``), one per job, each built from its own config
sections and answering ``status()`` with its own keys: :class:`Playlist` (the song), :class:`SensorHub`,
:class:`Screen`, :class:`Outputs` and :class:`ControlPort`. The daemon keeps the loop, the halted state
and the table from config section to part; it calls parts only through their guard, so an exception
of any type inside one becomes that part's fault (in status and on the screen) and the loop goes on.

Nothing a user can get wrong stops the service: a bad config, a corrupt or missing database or
song file, a missing sound card leave the daemon up in a *halted* state that shows the message on
the display, in ``STATUS=`` and in ``dancebox ctl status``, and it retries (on a changed file or after
a while). A sensor that goes away is not a halt: the dance goes on at a neutral intensity.

Signals: ``SIGHUP`` re-reads the config (a bad one is refused, the running one kept); ``SIGTERM``
and ``SIGINT`` end the loop cleanly. Nothing else ends it (and ``--duration``).
"""

from __future__ import annotations

import argparse
import collections
import logging
import os
import signal
import threading
import time
from contextlib import nullcontext
from typing import Any, Callable

import numpy as np

from . import config as config_mod
from .config import Config, ConfigError
from .frame_stats import FrameStats
from .health import rss_mb as _rss_mb  # one reading of /proc/self/statm for the whole box
from .notify import Notifier, setup_logging
from .parts import ControlPort, Outputs, Playlist, Screen, SensorHub, SensorLink, Session, open_session
from .parts.base import describe
from .parts.playlist import file_signature

__all__ = ["Daemon", "FrameStats", "SensorLink", "Session", "open_session"]

log = logging.getLogger("dancebox.daemon")

STATUS_EVERY_S = 2.0
# The watchdog's allowance for a known-slow step on the main loop (Notifier.grace): the frames
# up to the first one with the dancer drawn (shader compilation on a software renderer) and a
# `ctl load`. A hang there is still caught, after this long instead of WatchdogSec.
SLOW_STEP_GRACE_S = 300.0
DEFAULT_STATE_DIR = "/var/lib/dancebox"

# Which part a config section belongs to; [buttons] and [logging] are the daemon's own.
SECTION_PARTS: dict[str, tuple[str, ...]] = {
    "song": ("playlist",), "audio": ("playlist",), "engine": ("playlist",),
    "sensor": ("sensors",), "display": ("screen",), "outputs": ("outputs",), "control": ("control",),
    "buttons": (), "logging": (),
}
# The installation's sections (schedule, health, OSC input, Bluetooth; appliance/installation.py),
# and the ones it also reads: a change to any of them reconfigures it.
INSTALLATION_SECTIONS = {"health", "schedule", "osc_input", "bluetooth", "display", "engine"}


# ---------------------------------------------------------------------------------- the daemon
class Daemon:
    """The appliance: the loop, the halted state, and the parts by name.

    Parameters
    ----------
    config_path : str or None
        The TOML file (None: defaults only).
    overrides : dict
        ``{"section.key": value}`` from the command line; they stay on top of the file on reload.
    notifier : Notifier, optional
    clock : callable, optional
        Clock of the null audio backend (a :class:`~appliance.audio.VirtualClock` in benches).
    config_missing_ok : bool
        A missing config file means the defaults (``dancebox run`` without ``--config``).
    state_dir : str, optional
        The only folder paths given over the control socket may name; default the service's
        ``$STATE_DIRECTORY`` (systemd's StateDirectory=), else /var/lib/dancebox.
    """

    def __init__(self, config_path: str | None, overrides: dict[str, Any] | None = None, *,
                 notifier: Notifier | None = None, clock: Callable[[], float] | None = None,
                 config_missing_ok: bool = False, state_dir: str | None = None):
        self.config_path = config_path
        self.overrides = dict(overrides or {})
        self.notifier = notifier or Notifier()
        self.config_missing_ok = config_missing_ok
        self.state_dir = state_dir or (os.environ.get("STATE_DIRECTORY", "").split(":")[0] or DEFAULT_STATE_DIR)
        self.config, self.config_error = self._read_config()
        self.notes: collections.deque[str] = collections.deque(maxlen=4)  # recent warnings for status
        self.stats = FrameStats(self.config["display.fps"])
        self.started = time.monotonic()
        self.outputs = Outputs()
        self.playlist = Playlist(clock=clock, on_song=self._song_changed)
        self.sensors = SensorHub()
        self.screen = Screen()
        self.control = ControlPort(self.status, self.state_dir)
        self._commands = {"set": self.set_value, "load": self.load, "reload": self.reload,
                          "calibrate": self.calibrate}
        self.parts = {part.name: part for part in
                      (self.control, self.screen, self.playlist, self.outputs, self.sensors)}
        self._stop = threading.Event()
        self._reload_requested = False
        self._config_signature = file_signature(config_path) if config_path else None
        self._status: dict[str, Any] = {}
        self._status_at = 0.0
        from .installation import Installation

        self.installation = Installation(self)  # schedule, health, OSC input, Bluetooth
        self.playlist.before_next_song = self.installation.song_ended

    # ------------------------------------------------------------------ views the tests and benches use
    @property
    def session(self) -> Session | None:
        return self.playlist.session

    @property
    def links(self) -> list[SensorLink]:
        return self.sensors.links

    @property
    def last_frame(self):
        return self.playlist.last_frame

    @property
    def waiting_for_start(self) -> bool:
        return self.playlist.waiting_for_start

    @property
    def display(self):
        return self.screen.display

    # ------------------------------------------------------------------ config
    def _read_config(self) -> tuple[Config, str | None]:
        """The config file with the command line on top; on error the defaults and the message."""
        error = None
        try:
            if self.config_path is None:
                base = config_mod.defaults()
            else:
                base = config_mod.load_config(self.config_path, missing_ok=self.config_missing_ok)
            return base.with_values(self.overrides), None
        except Exception as exc:  # ConfigError, or anything the file makes the reader trip on
            error = describe(exc)
        base = config_mod.defaults()
        base.path = self.config_path
        return base.with_values(self.overrides), error

    @property
    def halted(self) -> str | None:
        """The message shown while the daemon cannot dance (None when it can)."""
        if self.config_error:
            return f"bad config: {self.config_error}"
        return self.playlist.error

    # ------------------------------------------------------------------ start and stop
    def start(self) -> None:
        """Open every part that can be opened; send READY=1 (also when halted, so no crash loop)."""
        setup_logging(self.config["logging.level"])
        if self.config_error:
            log.error("halted: %s", self.config_error)
        self._publish_status()  # a client that connects during the start gets a status, not {}
        for name in ("screen", "control", "outputs"):
            self._configure(self.parts[name])
        if not self.config_error:
            self._configure(self.playlist)
        else:
            self.playlist.config = self.config  # known, not opened: a bad config dances nothing
        self._configure(self.sensors)
        self._guarded("installation", self.installation.configure, self.config)
        self._publish_status()
        self.notifier.ready(self.status_line())
        log.info("ready: %s", self.status_line())

    def _configure(self, part, **options) -> list[str]:
        problems = part.guard("configure", part.configure, self.config, default=None, **options)
        if problems is None:  # the part itself failed: its fault says how
            return [part.fault or f"{part.name} could not be configured"]
        for problem in problems:
            self.notes.append(problem.splitlines()[0])
        return problems

    def stop(self) -> None:
        """Ask the loop to end (safe from a signal handler or another thread)."""
        self._stop.set()

    def close(self) -> None:
        self.notifier.stopping()
        self._guarded("installation", self.installation.close)
        for part in (self.sensors, self.outputs, self.control, self.playlist, self.screen):
            part.guard("close", part.close)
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
            warm = False
            while not self._stop.is_set():
                with self.notifier.grace(SLOW_STEP_GRACE_S) if not warm else nullcontext():
                    self._guarded("frame", self.step)  # the last line of defence: the loop never ends on a fault
                warm = warm or (self.session is not None and self.playlist.last_frame is not None)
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
        """One frame: config, requests, inputs, pose, drawing, outputs, watchdog, status.

        Every stage is guarded on its own, so a fault in one never skips the watchdog."""
        began = time.monotonic()
        self._guarded("reload", self._reload_if_asked)
        self._guarded("control", self.control.serve, self._commands)
        self._guarded("sensors", self._drain_sensors)
        self._guarded("installation", self.installation.tick)
        previous = self.playlist.last_frame
        frame = None if self.config_error else self.playlist.guard("tick", self.playlist.tick, began)
        self.screen.guard("draw", self._draw, frame)
        if frame is not None and frame is not previous:  # a fresh pose, not a held one
            self.outputs.guard("write", self.outputs.write, frame)
        self._note_part_messages()
        self.notifier.watchdog()
        now = time.monotonic()
        self.stats.record(now - began, now)
        if now - self._status_at >= STATUS_EVERY_S or self.stats.frames == 1:
            self._status_at = now
            self.notifier.status(self.status_line())
        self._guarded("status", self._publish_status)

    def _guarded(self, what: str, call: Callable[..., Any], *args: Any) -> None:
        """The daemon's own stages: a bug is logged once per distinct message and the loop goes on."""
        try:
            call(*args)
        except Exception as exc:
            message = f"{what}: {describe(exc)}"
            if message not in self.notes:
                log.exception("%s failed", what)
                self.notes.append(message)

    def _note_part_messages(self) -> None:
        while self.playlist.notes:
            self.notes.append(self.playlist.notes.pop(0))

    def _reload_if_asked(self) -> None:
        if self._reload_requested:
            self._reload_requested = False
            self.reload()
        elif self.config_error and self.config_path:
            # Halted on a bad file: read it again as soon as it changes (the operator's fix).
            signature = file_signature(self.config_path)
            if signature != self._config_signature:
                self._config_signature = signature
                self.reload()

    def _song_changed(self, session: Session | None) -> None:
        self.outputs.guard("follow", self.outputs.follow, session)
        if session is not None:
            self.sensors.reanchor()

    # ------------------------------------------------------------------ sensors and buttons
    def _drain_sensors(self) -> None:
        samples, buttons, presence = self.sensors.tick(time.monotonic(), self.playlist.position)
        if presence is not None:
            self.playlist.guard("sensor presence", self.playlist.set_sensor_present, presence)
        if samples is not None:
            self._guarded("installation", self.installation.saw_samples, samples)
            self.playlist.guard("sensor samples", self.playlist.push_samples, samples)
        for button in buttons:
            self._button(button)

    def _button(self, name: str) -> None:
        buttons = {v.lower(): k for k, v in self.config.section("buttons").items() if v}
        action = buttons.get(name.lower())
        self.installation.saw_button()
        if action is None or self.session is None:
            return
        log.info("button %s: %s", name, action)
        if action == "start":
            if self.playlist.play_from_top():
                self.sensors.reanchor()  # the song clock jumped back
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

    # ------------------------------------------------------------------ config changes
    def reload(self) -> dict:
        """Re-read the config file; a bad one is refused and the running config kept."""
        self.notifier.reloading()
        if self.config_path:
            self._config_signature = file_signature(self.config_path)
        new, error = self._read_config()
        if error:
            if self.config_error:  # still broken: stay halted with the new message
                self.config_error = error
                self.notifier.ready(self.status_line())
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

    def apply(self, new: Config, *, force_song: bool = False, touched: tuple[str, ...] = ()) -> list[str]:
        """Make `new` the running config, reconfiguring only the parts whose sections changed.

        Returns
        -------
        list of str
            What could not be applied (a song that does not load: the old one plays on and its
            [song] and [audio] settings stay in the running config).

        A part owning a `touched` section is reconfigured even when nothing changed (``ctl set``
        of the same take after fixing the file), except the song, which would start over.
        """
        old, self.config = self.config, new
        changed = new.changed_sections(old)
        if "logging" in changed:
            logging.getLogger().setLevel(new["logging.level"].upper())
        if "display" in changed:
            self.stats.set_fps(new["display.fps"])
        names = {name for section in changed for name in SECTION_PARTS.get(section, ())}
        names |= {name for section in touched for name in SECTION_PARTS.get(section, ()) if name != "playlist"}
        if force_song:
            names.add("playlist")
        problems: list[str] = []
        for name in ("control", "screen", "playlist", "outputs", "sensors"):  # outputs follow the song
            if name in names:
                options = {"force": force_song} if name == "playlist" else {}
                problems += self._configure(self.parts[name], **options)
        self.config = self.playlist.running(self.config)
        if changed & INSTALLATION_SECTIONS:
            self._guarded("installation", self.installation.configure, self.config)
        return problems

    def set_value(self, key: str, value: Any) -> dict:
        """``ctl set``: check with the schema, then apply like a reload; ok only if it took."""
        try:
            new = self.config.with_values({key: value})
        except ConfigError as exc:
            return {"ok": False, "error": str(exc)}
        problems = self.apply(new, touched=(key.partition(".")[0],))
        if problems:
            return {"ok": False, "error": "; ".join(problems)}
        return {"ok": True, "key": key, "value": new[key]}

    def load(self, path: str) -> dict:
        """``ctl load``: switch to another database; a bad one is refused, the song plays on."""
        try:
            new = self.config.with_values({"song.database": path, "song.playlist": []})
        except ConfigError as exc:
            return {"ok": False, "error": str(exc)}
        with self.notifier.grace(SLOW_STEP_GRACE_S):
            reply = self.playlist.load(path, new)
        self.config = self.playlist.running(self.config)
        return reply

    def calibrate(self) -> dict:
        return self.playlist.calibrate()

    # ------------------------------------------------------------------ the screen's scene
    def _draw(self, frame) -> None:
        self.screen.draw(self._scene(frame))

    def _scene(self, frame):
        from .display import Scene

        session = self.session
        if self.installation.blank():  # outside the opening hours, with the screen off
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

    # ------------------------------------------------------------------ status
    def faults(self) -> list[str]:
        """Why parts are degraded though the box dances (the halt aside)."""
        return [part.fault.splitlines()[0] for part in self.parts.values()
                if part.fault and not part.fault.startswith("halted:")]

    def status_line(self) -> str:
        """One line for the display and ``STATUS=``: song, position, sensor, fps, or the halt."""
        if self.halted:
            return f"halted: {self.halted.splitlines()[0]}{self.installation.status_suffix()}"
        session = self.session
        if session is None:
            return "starting"
        where = "waiting for start" if self.waiting_for_start else \
            f"{session.player.position():5.1f}/{session.player.duration:.0f} s"
        line = f"{session.name} {where} | sensor {self.sensors.summary()} | {self.stats.fps:.0f} fps"
        faults = self.faults()
        return line + (f" | {faults[0]}" if faults else "") + self.installation.status_suffix()

    def _publish_status(self) -> None:
        """Build the status dict once per frame (the union of the parts' status); the control
        thread only reads the reference."""
        status: dict[str, Any] = {}
        for part in self.parts.values():
            status.update(part.guard("status", part.status, default={}) or {})
        status.update({
            "fps": round(self.stats.fps, 2),
            "frames": self.stats.frames,
            "over_budget": self.stats.over_budget,
            "state": self._state(),
            "halted": self.halted,
            "faults": self.faults(),
            "notes": list(self.notes),
            "config": self._config_source(),
            "state_dir": self.state_dir,
            "uptime": round(time.monotonic() - self.started, 1),
            # When this status was made (wall clock): on a slow box it can be a frame old, and
            # `position` is the song's place at this moment, not at the moment it is read.
            "published_at": round(time.time(), 3),
            "rss_mb": _rss_mb(),
        })
        status.update(self.installation.status())  # health, schedule, osc_input, storage, screen, bluetooth
        self._status = status

    def _state(self) -> str:
        """One word: starting, halted, waiting (for the start button), degraded or dancing."""
        if self.halted:
            return "halted"
        if self.session is None:
            return "starting"
        if self.waiting_for_start:
            return "waiting"
        return "degraded" if self.faults() else "dancing"

    def _config_source(self) -> str:
        """The file that was read, or why none was (never a path that was not read)."""
        if self.config_path is None:
            return "defaults (no config file)"
        if self.config.mtime is None and not self.config_error:
            return f"defaults ({self.config_path} does not exist)"
        return self.config_path

    def status(self) -> dict:
        """The latest status (safe to call from any thread)."""
        return dict(self._status)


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
