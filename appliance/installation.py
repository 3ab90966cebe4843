"""What an unattended installation adds to the daemon's loop, in one place.

The parts, each built from its own config section with ``configure(section)``, ``status()`` and
``close()``: :class:`~appliance.health.Health` (``[health]``), :class:`~appliance.schedule.Schedule`
(``[schedule]``), :class:`~appliance.osc_control.OscControl` (``[osc_input]``), the screen's
connector (:mod:`appliance.screen`), the read-only root check (:mod:`appliance.rootfs`) and the
remote's reconnection (:mod:`appliance.bluetooth`). :class:`Installation` ties them to the daemon
through a handful of calls the daemon makes (``configure``, ``tick``, ``saw_samples``,
``saw_button``, ``song_ended``, ``blank``, ``status_suffix``, ``status``, ``close``) and a handful
of daemon actions it uses (start, stop, next song, gain, the engine's neutral intensity).

One rule between them: the schedule wins. Outside the hours nothing plays and the screen is dark,
whatever OSC or the remote asks; inside them an operator's ``stop`` holds until a ``start``, and the
attract loop plays only when nobody stopped the show on purpose.
"""

from __future__ import annotations

import datetime as dt
import logging
import os
import shlex
import subprocess
import sys
import time
from typing import Any, Callable

import numpy as np

from .errors import DanceboxError

log = logging.getLogger(__name__)

MOVE_G = 0.15          # |a| this far from 1 g is a visitor moving the remote (a still one reads 1 g +- 0.03)
SCHEDULE_EVERY_S = 1.0
STATUS_EVERY_S = 1.0   # the parts' status reads files (sysfs, remotes.json): once a second, not per frame
RESTARTS_ENV = "DANCEBOX_RESTARTS"


class Installation:
    """The installation's parts, attached to a daemon.

    Parameters
    ----------
    daemon : Daemon
    wall : callable () -> datetime, optional
        Local wall-clock time (the schedule's clock; tests give a fixed or moving one).
    monotonic : callable () -> float, optional
        Seconds for idle time (tests give the virtual clock).
    """

    def __init__(self, daemon, *, wall: Callable[[], dt.datetime] | None = None,
                 monotonic: Callable[[], float] | None = None):
        from .bluetooth import RemoteKeeper
        from .health import Health
        from .osc_control import OscControl
        from .schedule import Schedule
        from .screen import ScreenWatch

        self.daemon = daemon
        self.wall = wall or dt.datetime.now
        self.monotonic = monotonic or time.monotonic
        self.health = Health({}, started=daemon.started, over_budget=lambda: daemon.stats.over_budget)
        self.schedule = Schedule()
        self.osc = OscControl()
        self.screen = ScreenWatch()
        self.remotes = RemoteKeeper()
        self.restarts = int(os.environ.get(RESTARTS_ENV, "0") or 0)
        self.closed = False              # outside the schedule's hours
        self.stopped = False             # an operator's stop (OSC) holds until a start
        self.override: float | None = None   # OSC /intensity
        self._applied: tuple[Any, float | None] = (None, None)  # (engine, intensity) in force
        self.last_movement = self.monotonic()
        self._schedule_at = 0.0
        self.exec = os.execv             # replaced in tests
        self.parts_error: dict[str, str] = {}
        self.storage: dict[str, Any] = {}
        self._status: dict[str, Any] | None = None
        self._status_key: tuple = ()
        self._status_at = 0.0

    # ------------------------------------------------------------------ config
    def configure(self, config) -> None:
        """(Re)configure every part from its section; a part that cannot start is off, with a note."""
        self.health.configure(config.section("health"))
        self.schedule.configure(config.section("schedule"))
        self.screen.configure(config.section("display"))
        self.remotes.configure(config.section("bluetooth"))
        try:
            self.osc.configure(config.section("osc_input"))
            self.parts_error.pop("osc_input", None)
        except DanceboxError as exc:
            self.parts_error["osc_input"] = str(exc)
            self.daemon.notes.append(str(exc))
            log.error("OSC input disabled: %s", exc)
        self._check_storage(config.section("health"))
        self._applied = (None, None)  # engine settings may have been re-applied: apply again
        self._schedule_at = 0.0

    def _check_storage(self, health: dict[str, Any]) -> None:
        from .rootfs import check

        self.storage = check(health["read_only_root"], data_dir=health["data_dir"])
        for text in self.storage["problems"]:
            log.error("storage: %s", text)
        if self.storage["active"] and not self.storage["problems"]:
            log.info("read-only root active; %s writable on %s", health["data_dir"], self.storage["data_mount"])

    # ------------------------------------------------------------------ per frame
    def tick(self) -> None:
        """Once per frame, after the sensors were drained and before the pose is asked."""
        for command in self.osc.pending():
            self._command(command.action, command.value, command.sender)
        now = self.monotonic()
        if now >= self._schedule_at:
            self._schedule_at = now + SCHEDULE_EVERY_S
            self._follow_schedule()
        self._apply_intensity()
        self._watch_screen(now)
        if self.daemon.links:  # only with a sensor configured (sensor url "none": nothing to reconnect)
            self.remotes.tick(now, self.daemon.sensors.present)

    def _watch_screen(self, now: float) -> None:
        """The hdmi display found no screen at start: open it once one is switched on."""
        d = self.daemon
        if d.config["display.backend"] != "hdmi" or not d.screen.fault:
            return
        if self.screen.appeared(now):
            log.info("a screen appeared on %s: opening the display", self.screen.status()["connector"])
            d.screen.reopen()

    def _follow_schedule(self) -> None:
        d = self.daemon
        open_now = self.schedule.is_open(self.wall())
        if not open_now:
            if not self.closed:
                self.closed = True
                self._screen_command(self.schedule.screen_off_command)
            # Also a song loaded or started while closed (ctl load, the remote's A) stops again.
            if d.session is not None and not d.waiting_for_start:
                change = self.schedule.next_change(self.wall())
                d.playlist.wait_for_start(f"closed by the schedule until {change:%a %H:%M}" if change else "closed")
            return
        if self.closed:
            self.closed = False
            self._screen_command(self.schedule.screen_on_command)
            log.info("the schedule opens the show")
            if d.config["song.autostart"] and not self.stopped:
                self._play_from_top()
        if self.closed or self.stopped or d.session is None:
            return
        if self.attract and d.waiting_for_start:
            log.info("attract loop: nobody has moved the remote for %.0f s", self.idle_s)
            self._play_from_top()

    @property
    def idle_s(self) -> float:
        return self.monotonic() - self.last_movement

    @property
    def attract(self) -> bool:
        return not self.closed and self.schedule.idle(self.idle_s)

    def _apply_intensity(self) -> None:
        """OSC's override, else the attract loop's low intensity, else the visitor's."""
        session = self.daemon.session
        if session is None:
            return
        engine = session.engine
        wanted = self.override if self.override is not None else (
            self.schedule.attract_intensity if self.attract else None)
        if wanted is not None:
            engine.set_sensor_present(False)  # every frame: the daemon sets presence when it changes
        if self._applied == (engine, wanted):
            return
        neutral = wanted if wanted is not None else self.daemon.config.engine_settings().neutral_intensity
        engine.update_settings(neutral_intensity=float(neutral))
        if wanted is None:
            engine.set_sensor_present(self.daemon.sensors.present)
        self._applied = (engine, wanted)

    def _command(self, action: str, value: float | None, sender: str) -> None:
        d = self.daemon
        log.info("OSC %s%s from %s", action, "" if value is None else f" {value:g}", sender)
        if action == "start":
            self.stopped = False
            if not self.closed:
                self._play_from_top()
        elif action == "stop":
            self.stopped = True
            d.playlist.wait_for_start("stopped over OSC")
        elif action == "next":
            self.stopped = False
            if not self.closed:
                databases = d.playlist.databases()
                if len(databases) > 1:
                    if d.playlist.switch_to(d.playlist.index + 1):
                        d.sensors.reanchor()
                else:
                    self._play_from_top()
        elif action == "intensity":
            self.override = None if value is None or value < 0 else float(value)
        elif action == "gain":
            d._change_gain(float(value))

    def _play_from_top(self) -> None:
        if self.daemon.playlist.play_from_top():
            self.daemon.sensors.reanchor()  # the song clock jumped back

    # ------------------------------------------------------------------ inputs and events
    def saw_samples(self, samples: np.ndarray) -> None:
        """Sensor samples ``(N, 4)`` (t, ax, ay, az in g): a visitor moving resets the idle time."""
        if len(samples) and np.max(np.abs(np.linalg.norm(samples[:, 1:4], axis=1) - 1.0)) > MOVE_G:
            self.last_movement = self.monotonic()

    def saw_button(self) -> None:
        self.last_movement = self.monotonic()

    def song_ended(self) -> bool:
        """At the end of a song: True when the daemon restarts itself (memory past the ceiling)."""
        if not self.health.restart_due():
            return False
        self.restart(f"resident memory {self.health.status()['rss_mb']:.0f} MB is past the "
                     f"{self.health.memory_limit_mb:.0f} MB ceiling")
        return True

    def restart(self, why: str) -> None:
        """Close everything and start this program again in the same process (same PID for systemd)."""
        log.warning("restarting cleanly between songs: %s", why)
        d = self.daemon
        d.notifier.reloading()  # systemd: a reload, not a stop; READY=1 follows from the new program
        d.notifier.stopping = lambda: True  # close() must not tell systemd the service is stopping
        d.close()
        env = dict(os.environ, **{RESTARTS_ENV: str(self.restarts + 1)})
        os.environ.update(env)
        argv = [sys.executable, "-m", "appliance", *sys.argv[1:]]
        try:
            self.exec(argv[0], argv)
        except OSError as exc:
            log.error("cannot restart (%s): exiting for systemd to start the service again", exc)
            raise SystemExit(1) from None

    # ------------------------------------------------------------------ screen and status
    def blank(self) -> bool:
        """The screen stays dark (outside the hours, with ``screen_off``)."""
        return self.closed and self.schedule.screen_off

    def _screen_command(self, command: str) -> None:
        if not command:
            return
        try:  # never waits: a TV slow to answer CEC must not hold up a frame
            subprocess.Popen(shlex.split(command), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL, start_new_session=True)
        except OSError as exc:
            log.warning("screen command %r failed: %s", command, exc)

    def status_suffix(self) -> str:
        """What the screen's status line adds: only when something is wrong or unusual."""
        words = list(self.health.problems()) + [p.split(":")[0] for p in self.storage.get("problems", [])]
        if self.closed:
            words.append("closed")
        elif self.override is not None:
            words.append(f"intensity held at {self.override:.2f}")
        elif self.attract:
            words.append("attract")
        return (" | " + ", ".join(words)) if words else ""

    def status(self) -> dict[str, Any]:
        """The parts' status, rebuilt once a second or as soon as something in it changed."""
        key = (self.health.samples, self.closed, self.stopped, self.override, self.attract, self.restarts,
               id(self.daemon.display), self.osc.received + self.osc.rejected, self.remotes.attempts,
               id(self.storage))
        now = time.monotonic()
        if self._status is None or key != self._status_key or now - self._status_at >= STATUS_EVERY_S:
            self._status, self._status_key, self._status_at = self._build_status(), key, now
        # Uptime is read per call (a clock, no file): a status cached at start must not say 0 s.
        self._status["health"]["uptime_s"] = round(time.monotonic() - self.health.started, 1)
        return self._status

    def _build_status(self) -> dict[str, Any]:
        health = self.health.status()
        health["restarts"] = self.restarts
        schedule = self.schedule.status(self.wall(), self.idle_s)
        schedule.update(closed=self.closed, stopped=self.stopped, intensity_override=self.override)
        return {"health": health, "schedule": schedule, "osc_input": self.osc.status(), "storage": self.storage,
                "screen": self.screen.status(self.daemon.display), "bluetooth": self.remotes.status()}

    def close(self) -> None:
        for part in (self.osc, self.schedule, self.screen, self.remotes, self.health):
            try:
                part.close()
            except Exception as exc:  # closing must reach every part
                log.warning("closing %s: %s", type(part).__name__, exc)
