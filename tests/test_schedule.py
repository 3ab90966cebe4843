"""Opening hours across midnight, a boot in the middle of a slot, the dark screen outside the hours,
and the attract loop when nobody moves the remote: the schedule alone and in the daemon's loop."""

from __future__ import annotations

import datetime as dt

import numpy as np
import pytest

from appliance.audio import VirtualClock
from appliance.config import ConfigError, parse_config
from appliance.daemon import Daemon
from appliance.schedule import Schedule, parse_weekly

from engine_fixtures import synthetic_database

BASE = {"audio.backend": "null", "display.backend": "none", "sensor.url": ["none"], "control.socket": ""}
# 2026-12-18 is a Friday.
FRI = dt.date(2026, 12, 18)


def at(day_offset: int, hhmm: str) -> dt.datetime:
    hours, minutes = map(int, hhmm.split(":"))
    return dt.datetime.combine(FRI + dt.timedelta(days=day_offset), dt.time(hours, minutes))


def schedule(text: str) -> Schedule:
    return Schedule(parse_config(text).section("schedule"))


def test_a_friday_night_slot_crosses_midnight_into_saturday():
    s = schedule('[schedule]\non = { fri = "20:00", sat = "14:00" }\noff = { fri = "02:00", sat = "18:00" }\n')
    assert not s.is_open(at(0, "19:59"))
    assert s.is_open(at(0, "20:00")) and s.is_open(at(0, "23:59"))
    assert s.is_open(at(1, "00:00")) and s.is_open(at(1, "01:59"))  # Saturday morning: Friday's slot
    assert not s.is_open(at(1, "02:00")) and not s.is_open(at(1, "13:59"))
    assert s.is_open(at(1, "14:00")) and not s.is_open(at(1, "18:00"))
    assert not s.is_open(at(2, "01:00"))  # Sunday: closed, and Saturday's slot did not cross midnight
    assert not s.is_open(at(-1, "21:00"))  # Thursday: closed
    assert s.next_change(at(0, "21:00")) == at(1, "02:00")
    assert s.next_change(at(1, "03:00")) == at(1, "14:00")
    assert s.next_change(at(1, "18:30")) == at(7, "20:00")  # next Friday


def test_every_day_times_and_a_slot_ending_exactly_at_midnight():
    s = schedule('[schedule]\non = "18:00"\noff = "24:00"\n')
    assert [s.is_open(at(d, "18:00")) for d in range(7)] == [True] * 7
    assert s.is_open(at(0, "23:59")) and not s.is_open(at(1, "00:00"))
    night = schedule('[schedule]\non = "22:00"\noff = "06:00"\n')
    assert night.is_open(at(3, "03:00")) and night.is_open(at(3, "22:30")) and not night.is_open(at(3, "12:00"))
    assert schedule("").is_open(at(0, "04:00")) and schedule("").next_change(at(0, "04:00")) is None


def test_schedule_mistakes_are_config_errors_with_their_line():
    with pytest.raises(ConfigError) as err:
        parse_config('[schedule]\non = { fri = "20:00" }\noff = { sat = "02:00" }\n')
    text = str(err.value)
    assert "fri has an 'on' time but no 'off' time" in text and "sat has an 'off' time" in text
    with pytest.raises(ConfigError, match=r"^line 2: schedule.on: fri: expected a time \"HH:MM\".*'25:00'$"):
        parse_config('[schedule]\non = { fri = "25:00" }\noff = { fri = "02:00" }\n')
    with pytest.raises(ConfigError, match="unknown weekday 'fry'"):
        parse_config('[schedule]\non = { fry = "10:00" }\noff = { fry = "12:00" }\n')
    assert parse_weekly(dt.time(9, 30)) == {d: "09:30" for d in ("mon", "tue", "wed", "thu", "fri", "sat", "sun")}


# ---------------------------------------------------------------------------------- in the daemon
@pytest.fixture(scope="module")
def db(tmp_path_factory):
    return synthetic_database(tmp_path_factory.mktemp("db") / "song.dbx")


class Wall:
    """Local time that moves with the virtual clock, from a chosen start."""

    def __init__(self, clock: VirtualClock, start: dt.datetime):
        self.clock, self.start = clock, start

    def __call__(self) -> dt.datetime:
        return self.start + dt.timedelta(seconds=self.clock())


def make(db, clock, start: dt.datetime, **overrides) -> Daemon:
    daemon = Daemon(None, {**BASE, "song.database": str(db), **overrides}, clock=clock)
    daemon.installation.wall = Wall(clock, start)
    daemon.installation.monotonic = clock
    daemon.installation.last_movement = clock()
    daemon.start()
    return daemon


def run_for(daemon: Daemon, clock: VirtualClock, seconds: float, dt_s: float = 1 / 10) -> None:
    for _ in range(int(round(seconds / dt_s))):
        clock.advance(dt_s)
        daemon.step()


NIGHT = {"schedule.on": {"fri": "23:59"}, "schedule.off": {"fri": "00:01"}}


def test_a_box_booted_inside_a_slot_plays_at_once_and_stops_after_midnight(db):
    clock = VirtualClock()
    daemon = make(db, clock, at(0, "23:59"), **NIGHT)
    try:
        daemon.step()
        assert daemon.status()["playing"] and not daemon.installation.closed
        run_for(daemon, clock, 110.0)  # Saturday 00:00:50: still Friday's slot
        assert daemon.status()["playing"] and daemon.status()["schedule"]["open"]
        run_for(daemon, clock, 20.0)   # 00:01:10: closed
        status = daemon.status()
        assert not status["playing"] and status["schedule"]["closed"]
        assert status["schedule"]["next_change"] == "2026-12-25T23:59"
        assert daemon.status_line().endswith("| closed")
        assert daemon._scene(daemon.last_frame).dark
        daemon._button("A")  # the remote's start button while closed: stopped again within a second
        run_for(daemon, clock, 1.5)
        assert not daemon.status()["playing"]
    finally:
        daemon.close()


def test_a_box_booted_outside_the_hours_stays_dark_until_they_begin(db):
    clock = VirtualClock()
    daemon = make(db, clock, at(0, "23:58"), **NIGHT)
    try:
        daemon.step()
        assert not daemon.status()["playing"] and daemon.installation.blank()
        run_for(daemon, clock, 61.0)  # 23:59:01: open, the autostart song starts
        assert daemon.status()["playing"] and not daemon.installation.blank()
        frames_before = daemon.stats.frames
        run_for(daemon, clock, 2.0)
        assert daemon.last_frame is not None and daemon.stats.frames > frames_before
    finally:
        daemon.close()


def test_screen_commands_run_when_the_hours_end_and_begin(db, tmp_path):
    clock = VirtualClock()
    marks = tmp_path / "marks"
    daemon = make(db, clock, at(0, "23:59"), **NIGHT,
                  **{"schedule.screen_off_command": f"sh -c 'echo off >> {marks}'",
                     "schedule.screen_on_command": f"sh -c 'echo on >> {marks}'"})
    try:
        run_for(daemon, clock, 130.0, dt_s=1.0)
        import time
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and not (marks.exists() and marks.read_text().strip()):
            time.sleep(0.05)
        assert marks.read_text().split() == ["off"]
    finally:
        daemon.close()


def still(n: int, t0: float) -> np.ndarray:
    return np.column_stack([t0 + np.arange(n) / 100.0, np.zeros(n), np.ones(n), np.zeros(n)])


def shaking(n: int, t0: float) -> np.ndarray:
    wave = 0.8 * np.sin(np.arange(n) / 3.0)
    return np.column_stack([t0 + np.arange(n) / 100.0, wave, np.ones(n) + wave, np.zeros(n)])


def test_attract_loop_after_nobody_moved_the_remote_and_back_on_movement(db):
    clock = VirtualClock()
    daemon = make(db, clock, at(0, "12:00"), **{"schedule.attract_after_s": 30.0, "schedule.attract_intensity": 0.1,
                                                 "song.loop": False})
    installation = daemon.installation
    try:
        run_for(daemon, clock, 5.0)
        installation.saw_samples(still(200, 0.0))  # a remote lying on the table is not a visitor
        run_for(daemon, clock, 20.0)
        assert not installation.attract
        engine = daemon.session.engine
        assert engine.settings.neutral_intensity == pytest.approx(0.5)
        run_for(daemon, clock, 6.0)  # 31 s idle
        assert installation.attract and daemon.status()["schedule"]["attract"]
        assert engine.settings.neutral_intensity == pytest.approx(0.1) and not engine.user.present
        assert "attract" in daemon.status_line()
        # The song (loop off) ends during the attract loop: it starts again by itself.
        run_for(daemon, clock, daemon.session.player.duration + 1.0)
        assert daemon.status()["playing"]
        low = [daemon.session.engine.frame(daemon.session.player.position()).user_intensity for _ in range(1)]
        assert low[0] == pytest.approx(0.1, abs=0.05)
        installation.saw_samples(shaking(200, 0.0))  # a visitor picks the remote up
        run_for(daemon, clock, 0.5)
        assert not installation.attract
        assert daemon.session.engine.settings.neutral_intensity == pytest.approx(0.5)
        assert daemon.session.engine.user.present == daemon.sensors.present
    finally:
        daemon.close()


def test_an_operators_stop_is_not_undone_by_the_attract_loop(db):
    clock = VirtualClock()
    daemon = make(db, clock, at(0, "12:00"), **{"schedule.attract_after_s": 5.0})
    try:
        run_for(daemon, clock, 1.0)
        daemon.installation._command("stop", None, "test")
        run_for(daemon, clock, 10.0)
        assert daemon.installation.attract and not daemon.status()["playing"]
        daemon.installation._command("start", None, "test")
        run_for(daemon, clock, 0.5)
        assert daemon.status()["playing"]
    finally:
        daemon.close()


def test_outside_the_hours_the_offscreen_frame_is_black_and_comes_back(db):
    from appliance.display import open_display
    try:
        open_display("offscreen", 64, 48).close()
    except Exception as exc:  # no EGL here
        pytest.skip(f"no offscreen display: {exc}")
    clock = VirtualClock()
    daemon = make(db, clock, at(0, "23:59"), **NIGHT,
                  **{"display.backend": "offscreen", "display.width": 64, "display.height": 48})
    try:
        run_for(daemon, clock, 1.0)
        lit = daemon.display.snapshot()
        assert lit.max() > 40  # floor, dancer, status line
        run_for(daemon, clock, 125.0, dt_s=1.0)  # past 00:01: closed
        assert daemon.installation.blank()
        assert daemon.display.snapshot().max() == 0
    finally:
        daemon.close()
