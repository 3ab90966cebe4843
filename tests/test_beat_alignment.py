"""The dance hits the music's beats: the beat clock, the warp read on it, and a known-answer render.

Bailando's beat alignment (``evaluate.beat_alignment``) looks, for each music beat, for a moment the
body stops (a local minimum of the mean joint speed) near it. The engine plays everything on a
clock that slows into every beat (:class:`~appliance.engine.timewarp.BeatClock`); these tests pin
its shape and show that a dance rendered on a steady 120 BPM song then stops on the beats, far
more often than the library's own dance laid on the song at random.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from appliance.database import SongDatabase
from appliance.engine import DanceEngine, EngineSettings
from appliance.engine.timewarp import BeatClock, Warp
from engine_fixtures import real_database
from offline_tools.evaluate import beat_alignment, kinematic_beats, random_baseline

BEATS = np.array([0.5, 1.0, 1.5, 2.1, 2.6, 3.0])   # uneven on purpose


# ------------------------------------------------------------------------------ the clock
@pytest.mark.parametrize("ease", [0.0, 0.4, 0.8, 0.95])
def test_beat_clock_is_monotone_and_passes_through_every_beat(ease):
    clock = BeatClock(BEATS, ease)
    t = np.linspace(0.0, 3.5, 7001)
    tau = np.array([clock(x) for x in t])
    assert np.all(np.diff(tau) > 0.0)
    np.testing.assert_allclose([clock(b) for b in BEATS], BEATS, atol=1e-12)
    # Song time before the first beat and after the last one.
    np.testing.assert_allclose([clock(0.2), clock(3.3)], [0.2, 3.3])


def test_beat_clock_slows_into_the_beats_and_makes_up_between():
    ease = 0.8
    clock = BeatClock(BEATS, ease)
    h = 1e-6
    for b0, b1 in zip(BEATS[:-1], BEATS[1:]):
        on = (clock(b0 + h) - clock(b0)) / h   # from the right: before the first beat is song time
        mid = 0.5 * (b0 + b1)
        between = (clock(mid + h) - clock(mid - h)) / (2 * h)
        assert on == pytest.approx(1.0 - ease, abs=1e-4)
        if b0 > BEATS[0]:   # on an inner beat the rate is the same from both sides: no jerk
            assert (clock(b0) - clock(b0 - h)) / h == pytest.approx(1.0 - ease, abs=1e-4)
        assert between == pytest.approx(1.0 + ease / 2.0, abs=1e-4)
        assert clock.rate(b0) == pytest.approx(1.0 - ease) and clock.rate(mid) == pytest.approx(1.0 + ease / 2)
        # One beat of the clock per beat of the song: the mean rate over the interval is 1.
        assert clock(b1) - clock(b0) == pytest.approx(b1 - b0)


def test_beat_clock_repeats_with_the_song_and_changes_live():
    clock = BeatClock(BEATS, 0.6, period=4.0)
    for t in (0.7, 1.8, 2.95):
        assert clock(t + 8.0) == pytest.approx(clock(t) + 8.0, abs=1e-9)
    clock.ease = 0.0
    assert clock(1.8) == 1.8


def test_warp_on_the_beat_clock_keeps_its_anchors_and_eases_its_rate_there():
    times = np.array([0.0, 1.0, 2.1, 3.5])        # anchors at the segment's ends and two beats
    frames = np.array([0.0, 62.0, 120.0, 210.0])
    plain, clock = Warp(times, frames), BeatClock(BEATS, 0.7)
    eased = Warp(times, frames, clock)
    np.testing.assert_allclose([eased(t) for t in times], frames)     # anchored keyframes stay on their beats
    t = np.linspace(0.0, 3.5, 3501)
    f = np.array([eased(x) for x in t])
    assert np.all(np.diff(f) > 0.0) and f[0] == 0.0 and f[-1] == 210.0
    h = 1e-6
    for b in BEATS:
        side = h if b < BEATS[-1] else -h   # inside the beats (song time outside them)
        rate = (eased(b + side) - eased(b)) / side
        assert rate == pytest.approx(0.3 * (plain(b + side) - plain(b)) / side, rel=1e-3)
    assert eased.shifted(10.0).clock is clock


# ------------------------------------------------------------------------------ known answer
@pytest.fixture(scope="module")
def steady_120(tmp_path_factory, shared_data) -> SongDatabase:
    """Real salsa clips on a steady 120 BPM song (the beats of a click track, 0.5 s apart)."""
    files = sorted((shared_data / "mocap" / "cmu_60_61_salsa").glob("*.bvh"))[:2]
    path = tmp_path_factory.mktemp("db") / "steady120.dbx"
    return SongDatabase.load(real_database(path, files, seconds=16.0, tempo=120.0, max_frames=1200, stride=20))


def _render_alignment(db: SongDatabase, settings: EngineSettings, fps: float = 60.0) -> tuple[float, int]:
    engine = DanceEngine(db, settings)
    engine.set_sensor_present(False)
    count = int(float(db.segments[-1, 1]) * fps)
    frames = [engine.frame(k / fps) for k in range(count)]
    dance = replace(db.skeleton(np.array([f.rotations for f in frames]), np.array([f.root for f in frames])),
                    frame_time=1.0 / fps)
    beats = np.asarray(db.beats)
    beats = beats[beats <= (count - 1) / fps]
    return beat_alignment(beats, kinematic_beats(dance.world_positions(), fps), 0.05), engine.governed_frames


def test_the_dance_stops_on_the_beats_of_a_steady_song(steady_120):
    """Known answer: on a 120 BPM song the dance's stops land on the beats.

    Random real dance (the library laid on the song at random offsets) scores about 0.15 here;
    the shipped engine at least 0.65 and 3.5x that, and clearly more than the same engine whose
    clock does not ease into the beats (whose warp only moves the source's own stops).
    """
    eased, governed = _render_alignment(steady_120, EngineSettings())
    plain, _ = _render_alignment(steady_120, EngineSettings(beat_ease=0.0))
    base = random_baseline(steady_120, 0.05)["beat_alignment"]
    assert 0.05 < base < 0.3
    assert eased >= 0.65 and eased >= 3.5 * base, (eased, base)
    assert eased >= plain + 0.15, (eased, plain)
    assert governed < 0.05 * 16.0 * 60.0   # the faster stretches between beats rarely need holding back
