"""The visitor is felt within a bar: steps both ways, an energetic visitor from the first second.

Real material end to end: a database built from shared salsa clips, mirrored visitor takes made
from captured dancers' right hands (calm salsa, energetic modern dance) written as WitMotion
recordings and replayed through the box's own serial driver, the engine on a virtual clock. The
passages are the benches' (bench/_data.py), every half second of each on its side of the step. The
dance's motion intensity is the mean joint angular speed over a trailing beat, as in
bench/bench_dance.py.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from appliance.database import SongDatabase
from appliance.engine import DanceEngine, EngineSettings
from appliance.engine.render import load_sensor, render_frames
from appliance.engine.user_intensity import UserIntensity
from appliance.sensors import recording
from bench_modules import bench_module
from engine_fixtures import real_database

TEMPO = 120.0
BAR_S = 4 * 60.0 / TEMPO
SONG_S, STEP_S = 48.0, 16.0     # calm / energetic / calm (and its mirror), steps at 16 s and 32 s
FPS = 30.0


# The benches' calm and energetic passages, each clean on its side of the step, and their spans.
PASSAGES = bench_module("_data")


def _take(shared, tmp, name, order) -> np.ndarray:
    """A take of thirds from ``order``'s pools, as a WitMotion recording replayed by the driver."""
    from offline_tools.sensor_take import make_take, simulate_force

    lengths = (STEP_S, STEP_S, SONG_S - 2 * STEP_S + 1.0)
    specs = [spec for pool, seconds in zip(order, lengths) for spec in PASSAGES.passage_specs(shared, pool, seconds)]
    header, records = make_take(simulate_force(specs, "right_hand", 100.0), "witmotion", 100.0)
    path = tmp / f"{name}.jsonl"
    recording.write_take(path, header, records)
    return load_sensor(f"replay://{path}")


@pytest.fixture(scope="module")
def world(tmp_path_factory, shared_data):
    tmp = tmp_path_factory.mktemp("response")
    files = sorted((shared_data / "mocap" / "cmu_60_61_salsa").glob("*.bvh"))[:8]
    db = SongDatabase.load(real_database(tmp / "salsa.dbx", files, seconds=SONG_S, tempo=TEMPO,
                                         max_frames=2400, stride=10))
    calm, energetic = PASSAGES.CALM, PASSAGES.ENERGETIC
    takes = {"calm_first": _take(shared_data, tmp, "calm_first", (calm, energetic, calm[::-1])),
             "lively_first": _take(shared_data, tmp, "lively_first", (energetic, calm, energetic[::-1]))}
    runs = {name: _dance(db, samples, EngineSettings()) for name, samples in takes.items()}
    levels = {name: level for name, (level, _) in runs.items()}
    answers = [t for _, times in runs.values() for t in times]
    # Bar decisions alone (no answer on the beat between them), to show what the answer is for.
    at_bars = {name: _dance(db, samples, AT_BARS)[0] for name, samples in takes.items()}
    return db, levels, at_bars, answers


AT_BARS = EngineSettings(react_change=0.0)


def _dance(db, samples: np.ndarray, settings: EngineSettings) -> tuple[np.ndarray, list[float]]:
    """Per frame ``(F,)``: mean joint angular speed of the rendered dance over a trailing beat; and
    the times of the answers between decisions."""
    engine = DanceEngine(db, settings, seed=0)
    engine.set_sensor_present(True)
    run = render_frames(engine, samples, 0.0, FPS, int(SONG_S * FPS))
    # Reactions are logged as decisions of kind "beat" (the default schedule is "bar"); off, only
    # the opening's second look is one.
    answers = [d["t"] for d in run["decisions"] if d["kind"] == "beat"]
    assert (len(answers) > 1) == (settings.react_change > 0.0), answers
    dance = replace(db.skeleton(run["rotations"], run["root"]), frame_time=1.0 / FPS)
    speed = dance.angular_speed().mean(axis=1)
    beat = int(round(60.0 / TEMPO * FPS))
    sums = np.concatenate([[0.0], np.cumsum(speed)])
    index = np.arange(1, len(speed) + 1)
    low = np.maximum(index - beat, 0)
    return (sums[index] - sums[low]) / (index - low), answers


def _bars_to_half(level: np.ndarray, step_t: float, old: float, new: float) -> float:
    """Bars from ``step_t`` until ``level`` is half-way from ``old`` to ``new`` and still is a quarter bar later."""
    t = np.arange(len(level)) / FPS
    beyond = (level - 0.5 * (old + new)) * np.sign(new - old) >= 0.0
    hold = int(round(0.25 * BAR_S * FPS))
    held = beyond & np.concatenate([beyond[hold:], np.ones(hold, dtype=bool)])
    crossed = np.flatnonzero((t >= step_t) & held)
    return float((t[crossed[0]] - step_t) / BAR_S) if len(crossed) else np.inf


def _median(level: np.ndarray, t0: float, t1: float) -> float:
    t = np.arange(len(level)) / FPS
    return float(np.median(level[(t >= t0) & (t < t1)]))


def _levels_around(level: np.ndarray, step: int) -> tuple[float, float, float]:
    """The time of ``step`` (1 or 2), the dance's level before it and its level once settled after."""
    at = step * STEP_S
    return at, _median(level, at - 0.75 * STEP_S, at), _median(level, at + 2.0 * BAR_S, min(at + STEP_S, SONG_S))


@pytest.mark.parametrize("take, step, direction", [
    ("calm_first", 1, "up"), ("calm_first", 2, "down"), ("lively_first", 1, "down"), ("lively_first", 2, "up")])
def test_a_step_of_the_visitor_shows_half_way_within_a_bar(world, take, step, direction):
    db, levels, _, _ = world
    level = levels[take]
    at, old, new = _levels_around(level, step)
    assert (new > old) == (direction == "up"), f"the dance did not follow the visitor {direction}: {old:.2f} -> {new:.2f}"
    # A step of the dance, not its noise. The calm-first take's first third dances at about 0.46
    # (0.38-0.41 in its last): the opening is chosen before the visitor is heard and eq. 4 follows
    # changes, so its step up is the smallest, 19-20 % on this database with any alpha of 1-1.5.
    assert abs(new - old) > 0.15 * max(old, new)
    assert _bars_to_half(level, at, old, new) <= 1.0


def test_a_visitor_energetic_from_the_first_second_gets_energetic_dance_in_the_first_bar(world):
    _, levels, _, _ = world
    calm = _median(levels["calm_first"], 0.25 * STEP_S, STEP_S)
    lively = _median(levels["lively_first"], 0.25 * STEP_S, STEP_S)
    assert lively > 1.2 * calm
    assert _bars_to_half(levels["lively_first"], 0.0, calm, lively) <= 1.0


def _turned_hand(sway_g: float, seconds: float = 8.0, stop_at: float = 4.0, rate: float = 100.0) -> np.ndarray:
    """``(N, 4)``: hard shaking pointing one way, then a gentle sway along gravity turned 90 degrees."""
    rng = np.random.default_rng(3)
    t = np.arange(int(seconds * rate)) / rate
    shaking = t < stop_at
    accel = np.where(shaking[:, None], [0.6, 1.0, 0.0], [1.0, 0.0, 0.0])
    accel[shaking] += rng.normal(size=(int(shaking.sum()), 3))
    later = t[~shaking]
    accel[~shaking] += sway_g * np.column_stack([np.sin(2 * np.pi * later), np.cos(2.6 * np.pi * later),
                                                 np.zeros(len(later))])
    return np.column_stack([t, accel])


def test_a_visitor_who_calms_to_a_sway_reads_calm_in_the_next_second_whichever_way_the_remote_points():
    # A swaying hand is never held still (its reading's magnitude swings 0.2 g about 1 g), yet its
    # reading is near 1 g, so gravity is re-read: the sway reads calm a second after the shaking.
    user = UserIntensity(EngineSettings())
    user.push(_turned_hand(0.2))
    assert user.level(4.0, 1.0) > 0.9
    assert user.level(5.0, 1.0) < 0.15


def test_the_meter_reads_neutral_until_the_visitor_has_been_heard():
    # The first sample is gravity alone: read as it is, everyone would open on the stillest dance.
    user = UserIntensity(EngineSettings())
    samples = _turned_hand(0.0)
    user.push(samples[:1])
    assert user.meter(0.0) == EngineSettings().neutral_intensity
    user.push(samples[1:60])
    assert user.meter(0.59) > 0.9


def test_answering_on_the_beat_is_what_brings_the_steps_within_a_bar(world):
    """The same takes with bar decisions alone: the steps come later (the answer on the beat is what
    the within-a-bar figures above are owed to, not the takes)."""
    _, levels, at_bars, _ = world
    bars = {}
    for name, settings_levels in (("beat", levels), ("bar", at_bars)):
        spent = []
        for take, step in (("calm_first", 1), ("calm_first", 2), ("lively_first", 1), ("lively_first", 2)):
            level = settings_levels[take]
            at, old, new = _levels_around(level, step)
            spent.append(_bars_to_half(level, at, old, new))
        bars[name] = spent
    # On this database a step just after a bar line waits that bar out (1.15 bars) without the answer.
    assert max(bars["bar"]) > 1.0 >= max(bars["beat"]), bars
    assert sum(bars["beat"]) < sum(bars["bar"]), bars


def test_the_visitor_is_looked_at_on_every_beat_and_half_way_between(world):
    """A visitor who stops is read late by the half-second look (the hand's last motion is in it):
    the answer comes on the first beat or half-beat after the look can tell, not a beat later."""
    db, _, _, answered = world
    beats = np.asarray(db.beats)
    halves = beats[:-1] + 0.5 * np.diff(beats)
    assert answered
    # Each answer is on the first frame at or after a look.
    looks = np.sort(np.concatenate([beats, halves]))
    since = np.array([t - looks[looks <= t + 1e-9].max() for t in answered])
    assert (since < 1.0 / FPS + 1e-6).all(), answered
    assert any(np.abs(halves - t).min() < 1.0 / FPS + 1e-6 for t in answered), answered


def test_looks_are_the_beats_and_the_points_half_way_not_across_a_pause():
    from appliance.engine.engine import _look_times

    beats = np.array([1.0, 1.5, 2.0, 2.5, 6.0, 6.5])
    assert np.allclose(_look_times(beats, 0.5), [1.0, 1.25, 1.5, 1.75, 2.0, 2.25, 2.5, 6.0, 6.25, 6.5])
    assert np.allclose(_look_times(np.array([3.0]), 0.5), [3.0])
