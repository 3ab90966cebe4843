"""The benches' simulated visitor steps cleanly: every half second of a calm passage reads calm and
every half second of an energetic one reads energetic, as the engine reads a hand (bench/_data.py).

The response is measured as the bars the dance takes after a step of the visitor; a calm passage
with a lively second in it, or an energetic one that starts still, moves the step and makes the
measure the take's, not the engine's.
"""

from __future__ import annotations

import numpy as np
import pytest

from bench_modules import bench_module


@pytest.fixture(scope="module")
def passages():
    return bench_module("_data")


def test_every_half_second_of_a_passage_is_on_its_side_of_the_step(passages, shared_data):
    middle = np.log10(passages.STEP_G2)
    for kind, pool, calm in (("calm", passages.CALM, True), ("energetic", passages.ENERGETIC, False)):
        for passage in pool:
            halves = passages.passage_decades(shared_data, passage)
            assert len(halves) >= 2 * (passage[2] - passage[1]) - 1, passage
            wrong = np.flatnonzero(halves >= middle) if calm else np.flatnonzero(halves < middle)
            assert len(wrong) == 0, (f"{kind} passage {passage} reads {np.round(halves[wrong], 2)} decades "
                                     f"at {wrong * 0.5} s, across the step at {middle:.2f}")


def test_the_passages_side_tells_a_lively_second_from_calm_salsa(passages, shared_data):
    """The check can fail: the span the benches used before, 60_14 at 8-14 s, holds a lively second."""
    halves = passages.passage_decades(shared_data, ("mocap/cmu_60_61_salsa/60_14_scaled.bvh", 8.0, 14.0))
    assert (halves >= np.log10(passages.STEP_G2)).any()


def test_the_dance_bench_names_its_takes_by_the_passages(passages, shared_data, tmp_path):
    """A take cached by an earlier bench run from other passages is never read back as this one."""
    bench_dance = bench_module("bench_dance")
    stale = tmp_path / "take_calm_first_6.0s.jsonl"   # the name a take had before the key
    stale.write_text("not a take\n")
    urls = bench_dance.make_takes(shared_data, 6.0, tmp_path)
    assert all(url.endswith(f"_{passages.PASSAGES_KEY}.jsonl") for url in urls), urls
    from appliance.engine.render import load_sensor

    samples = load_sensor(urls[0])
    assert samples.shape[1] == 4 and samples[-1, 0] >= 6.0
