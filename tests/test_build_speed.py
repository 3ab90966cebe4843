"""The compiled build builds the same database as the numpy code it replaced, on a real library and song.

The numpy versions of every stage the compiled kernels replaced are kept here as the reference,
as they were: the correlation's normalisation, the best scale per position, the local maxima,
forward kinematics and junction features, the per-row choice of transitions and the merge of the
frame pool. One build runs with them patched in, one without; the databases must be the same bytes.
The library is a mixed one (salsa takes and modern ones retargeted onto them) repeated three times,
as ``bench_table1`` repeats its library, so that equal candidates and equal junction costs (ties)
occur, and small K and transition limits make every cut-off matter.
"""

from __future__ import annotations

import shutil
from collections.abc import Sequence
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from appliance.motion.motion import forward_kinematics
from offline_tools import build, candidates, connectivity
from offline_tools.build import BuildSettings, build_from_analyses
from offline_tools.candidates import CandidateSettings, MotionStream, _fast_length
from offline_tools.connectivity import ConnectivitySettings, junction_features, pairwise_costs

SALSA = ("60_01_scaled.bvh", "61_03_scaled.bvh")
MODERN = ("005_02.bvh", "005_03.bvh", "005_04.bvh")


# ============================================================== the numpy code, as it was
def reference_correlate_many(stream: MotionStream, templates: Sequence[np.ndarray]) -> np.ndarray:
    total = len(stream.feature)
    out = np.full((len(templates), total), -np.inf)
    if total == 0 or not templates:
        return out
    length = _fast_length(total)
    centred = [np.asarray(t, dtype=np.float64) - np.mean(t) for t in templates]
    kernels = np.zeros((len(templates), length))
    for i, t in enumerate(centred):
        n = min(len(t), length)
        kernels[i, :n] = t[:n]
    numerators = np.fft.irfft(stream.spectrum(length)[None, :] * np.conj(np.fft.rfft(kernels, axis=1)),
                              length, axis=1)
    sums, squares = stream.window_sums()
    positions = np.arange(total)
    clip_of = np.searchsorted(stream.clip_starts, positions, side="right") - 1
    clip_end = stream.clip_starts[np.minimum(clip_of + 1, stream.num_clips)]
    for i, t in enumerate(centred):
        n = len(t)
        norm = float(np.sqrt(np.dot(t, t)))
        valid = positions + n <= clip_end
        if n > total or not valid.any():
            continue
        p = positions[valid]
        s1 = sums[p + n] - sums[p]
        variance = np.maximum(squares[p + n] - squares[p] - s1 * s1 / n, 0.0)
        denominator = norm * np.sqrt(variance)
        flat = denominator <= 1e-9 * max(n, 1)
        score = np.where(flat, 0.0, numerators[i, p] / np.where(flat, 1.0, denominator))
        out[i, p] = np.clip(score, -1.0, 1.0)
    return out


def reference_best_over_scales(scores, threshold, top, which):
    which[:] = np.argmax(scores, axis=0)
    top[:] = scores[which, np.arange(scores.shape[1])]
    return int((scores >= threshold).sum())


def reference_suppress_non_maxima(score: np.ndarray, radius: int) -> np.ndarray:
    finite = np.isfinite(score)
    if radius <= 0:
        return np.flatnonzero(finite)
    padded = np.pad(np.where(finite, score, -np.inf), radius, constant_values=-np.inf)
    windows = np.lib.stride_tricks.sliding_window_view(padded, 2 * radius + 1)
    peak = finite & (score >= windows.max(axis=1))
    earlier = windows[:, :radius].max(axis=1)
    return np.flatnonzero(peak & (score > earlier))


def reference_cheapest_under(a, b, threshold, limit):
    cost = pairwise_costs(a, b)
    rows, cols = np.nonzero(cost < threshold)
    values = cost[rows, cols]
    empty = np.ones(len(cost), dtype=bool)
    empty[rows] = False
    lonely = np.flatnonzero(empty)
    nearest = np.argmin(cost[lonely], axis=1) if len(lonely) else np.zeros(0, dtype=np.int64)
    rows = np.concatenate([rows, lonely])
    cols = np.concatenate([cols, nearest])
    values = np.concatenate([values, cost[lonely, nearest]])
    fallback = np.concatenate([np.zeros(len(values) - len(lonely), np.uint8), np.ones(len(lonely), np.uint8)])
    order = np.lexsort((values, rows))
    rows, cols, values, fallback = rows[order], cols[order], values[order], fallback[order]
    starts = np.searchsorted(rows, np.arange(len(cost)))
    keep = (np.arange(len(rows)) - starts[rows]) < limit
    return rows[keep], cols[keep], values[keep], fallback[keep]


def reference_junction_feature_rows(rotations, root, offsets, parents, fps, scale, height, velocity_weight):
    kept = rotations.shape[2]
    positions = forward_kinematics(rotations.reshape(-1, kept, 4), root.reshape(-1, 3), offsets, parents)
    positions = positions.reshape(rotations.shape[:2] + (kept, 3))
    ends = junction_features(positions[:, 1], positions[:, 0], rotations[:, 1, 0], fps, scale, height,
                             velocity_weight)
    starts = junction_features(positions[:, 2], positions[:, 2] - (positions[:, 3] - positions[:, 2]),
                               rotations[:, 2, 0], fps, scale, height, velocity_weight)
    return ends, starts


def reference_merged_ranges(clip, start, frames):
    order = np.lexsort((start, clip))
    group = np.empty(len(order), dtype=np.int64)
    group_clip, group_lo, group_hi = [], [], []
    i = 0
    while i < len(order):
        c = clip[order[i]]
        lo, hi = start[order[i]], start[order[i]] + frames[order[i]]
        members = [i]
        i += 1
        while i < len(order) and clip[order[i]] == c and start[order[i]] <= hi:
            hi = max(hi, start[order[i]] + frames[order[i]])
            members.append(i)
            i += 1
        group[members] = len(group_clip)
        group_clip.append(c), group_lo.append(lo), group_hi.append(hi)
    return order, group, np.array(group_clip), np.array(group_lo), np.array(group_hi)


def numpy_reference(monkeypatch: pytest.MonkeyPatch) -> None:
    """Put the numpy code back in place of the compiled kernels."""
    kernels = SimpleNamespace(best_over_scales=reference_best_over_scales)
    monkeypatch.setattr(candidates, "correlate_many", reference_correlate_many)
    monkeypatch.setattr(candidates, "suppress_non_maxima", reference_suppress_non_maxima)
    monkeypatch.setattr(candidates, "_kernels", lambda: kernels)
    monkeypatch.setattr(connectivity, "cheapest_under", reference_cheapest_under)
    monkeypatch.setattr(build, "junction_feature_rows", reference_junction_feature_rows)
    monkeypatch.setattr(build, "merged_ranges", reference_merged_ranges)


# ===================================================================== the real build
@pytest.fixture(scope="module")
def mixed_library(shared_data, tmp_path_factory):
    from offline_tools.library import load_library
    from offline_tools.retarget import onto_one_skeleton

    folder = tmp_path_factory.mktemp("mixed")
    for sub, names in (("cmu_60_61_salsa", SALSA), ("cmu_005_modern_dance", MODERN)):
        for name in names:
            shutil.copy(shared_data / "mocap" / sub / name, folder / name)
    mp = pytest.MonkeyPatch()
    mp.setenv("DANCEBOX_CACHE", str(tmp_path_factory.mktemp("cache")))
    try:
        mixed = onto_one_skeleton(load_library([folder], jobs=2), "daz")
    finally:
        mp.undo()
    assert len(mixed.clips) == len(SALSA) + len(MODERN)
    copies = [replace(c, path=f"{c.path}#{k}") if k else c for k in range(3) for c in mixed.clips]
    return mixed.family, copies


@pytest.fixture(scope="module")
def music(shared_data):
    from offline_tools.music_analysis import analyse_music

    return analyse_music(shared_data / "music" / "gtzan" / "blues.00017.wav")


def test_compiled_build_writes_the_same_database_as_the_numpy_code(mixed_library, music, tmp_path, monkeypatch):
    family, clips = mixed_library
    settings = BuildSettings(candidates=CandidateSettings(max_per_segment=150),
                             connectivity=ConnectivitySettings(max_per_candidate=12, chunk_rows=100))
    fast = build_from_analyses(music, clips, family, tmp_path / "fast.dbx", settings)
    with monkeypatch.context() as patch:
        numpy_reference(patch)
        slow = build_from_analyses(music, clips, family, tmp_path / "slow.dbx", settings)
    c, t = fast.candidates, fast.transitions
    # every cut-off was reached: K per segment, the transition limit, and fallbacks
    assert (c.per_segment == 150).any() and (np.diff(t.offsets) == 12).any() and t.fallback.any()
    # ties occurred: repeated clips give equal junctions, so equal costs in one row
    row = np.repeat(np.arange(len(t.offsets) - 1), np.diff(t.offsets))
    assert ((row[1:] == row[:-1]) & (np.diff(t.cost) == 0)).any()
    for name in ("segment_offsets", "clip", "start", "frames", "scale", "score", "best_score", "above_threshold"):
        np.testing.assert_array_equal(getattr(c, name), getattr(slow.candidates, name), err_msg=name)
    for name in ("offsets", "target", "cost", "fallback"):
        np.testing.assert_array_equal(getattr(t, name), getattr(slow.transitions, name), err_msg=name)
    assert fast.summary["sha256"] == slow.summary["sha256"]  # the same database, byte for byte
    assert (tmp_path / "fast.dbx").read_bytes() == (tmp_path / "slow.dbx").read_bytes()


def test_compiled_pieces_equal_the_numpy_ones_on_edge_cases():
    rng = np.random.default_rng(7)
    score = np.round(rng.normal(size=400), 1)  # many equal values: plateaus and ties
    score[rng.random(400) < 0.2] = -np.inf
    for radius in (0, 1, 3, 8):
        np.testing.assert_array_equal(candidates.suppress_non_maxima(score, radius),
                                      reference_suppress_non_maxima(score, radius))
    a = rng.integers(0, 3, size=(37, 5)).astype(np.float32)  # few distinct rows: equal costs everywhere
    b = rng.integers(0, 3, size=(29, 5)).astype(np.float32)
    for threshold, limit in ((1.5, 4), (2.5, 3), (0.5, 64), (1e-3, 2)):
        for got, want in zip(connectivity.cheapest_under(a, b, threshold, limit),
                             reference_cheapest_under(a, b, threshold, limit)):
            np.testing.assert_array_equal(got, want)
    clip = rng.integers(0, 4, size=60)
    start = rng.integers(0, 300, size=60)
    frames = rng.integers(1, 40, size=60)
    for got, want in zip(build.merged_ranges(clip, start, frames), reference_merged_ranges(clip, start, frames)):
        np.testing.assert_array_equal(got, want)


# ================================================ the pool's kinematics from the clips' cached ones
def _bare(db):
    """``db`` without its stored engine arrays: the engine computes them from the pool's kinematics."""
    from appliance.database import SCHEMA

    return replace(db, arrays={name: db.arrays[name] for name in SCHEMA})


def test_cached_clip_kinematics_write_the_engine_arrays_of_the_pool_itself(mixed_library, music, tmp_path,
                                                                          monkeypatch):
    from appliance.database import ENGINE_SCHEMA, load_database
    from appliance.engine import precompute
    from appliance.engine.precompute import engine_arrays

    family, clips = mixed_library
    monkeypatch.setenv("DANCEBOX_CACHE", str(tmp_path / "cache"))
    runs = []
    real_run = precompute.PoolKinematics.run
    monkeypatch.setattr(precompute.PoolKinematics, "run",
                        lambda self, r, t: runs.append(len(r)) or real_run(self, r, t))
    cold = build_from_analyses(music, clips, family, tmp_path / "cold.dbx")
    # once per distinct clip the pool uses (the library holds each three times), over all its frames
    distinct = len(SALSA) + len(MODERN)
    used = sorted(set((cold.candidates.clip % distinct).tolist()))
    assert len(used) >= 3 and sorted(runs) == sorted(clips[c].motion.num_frames for c in used)
    assert len(list((tmp_path / "cache").glob("frames-*.entry"))) == len(used)
    runs.clear()
    warm = build_from_analyses(music, clips, family, tmp_path / "warm.dbx")
    assert runs == []   # every clip's kinematics came from the cache
    uncached = build_from_analyses(music, clips, family, tmp_path / "uncached.dbx", use_cache=False)
    assert cold.summary["sha256"] == warm.summary["sha256"] == uncached.summary["sha256"]

    db = load_database(tmp_path / "warm.dbx")
    c = cold.candidates
    _, _, group_clip, group_lo, group_hi = build.merged_ranges(c.clip, c.start, c.frames)
    whole = (group_lo == 0) & (group_hi == np.array([clips[k].motion.num_frames for k in group_clip]))
    assert len(group_clip) > 1 and not whole.all()   # seams, and ranges that are parts of their clips
    fresh = engine_arrays(_bare(db))   # forward kinematics, speeds, leg chains and headings of the pool itself
    for name, (dtype, _) in ENGINE_SCHEMA.items():
        np.testing.assert_array_equal(getattr(db, name), np.asarray(fresh[name]).astype(dtype), err_msg=name)


def test_a_changed_clip_or_a_damaged_entry_is_computed_again(mixed_library, music, tmp_path, monkeypatch):
    family, clips = mixed_library
    clips = clips[:len(SALSA) + len(MODERN)]
    monkeypatch.setenv("DANCEBOX_CACHE", str(tmp_path / "cache"))
    first = build_from_analyses(music, clips, family, tmp_path / "a.dbx")
    for entry in (tmp_path / "cache").glob("frames-*.entry"):
        entry.write_bytes(entry.read_bytes()[:100])   # cut short
    again = build_from_analyses(music, clips, family, tmp_path / "b.dbx")
    assert again.summary["sha256"] == first.summary["sha256"]
    turned = replace(clips[0].motion, rotations=clips[0].motion.rotations[:, :, [0, 2, 1, 3]] * [1.0, 1.0, 1.0, -1.0])
    changed = [replace(clips[0], motion=turned)] + clips[1:]
    other = build_from_analyses(music, changed, family, tmp_path / "c.dbx")
    assert other.summary["sha256"] != first.summary["sha256"]
    uncached = build_from_analyses(music, changed, family, tmp_path / "d.dbx", use_cache=False)
    assert other.summary["sha256"] == uncached.summary["sha256"]   # not the first clip's stale entry


def test_gathered_ranges_give_the_kinematics_of_the_whole_run(shared_data, tmp_path):
    """Any cut of a run into ranges, gathered with the steps across the cuts, is the run's own."""
    from appliance.database import load_database
    from appliance.engine.precompute import PoolKinematics, engine_arrays
    from engine_fixtures import real_database

    files = sorted((shared_data / "mocap" / "cmu_005_modern_dance").glob("*.bvh"))[:2]
    db = load_database(real_database(tmp_path / "modern.dbx", files, seconds=16.0, max_frames=900))
    rotations, roots = np.asarray(db.pool_rotations), np.asarray(db.pool_root)
    kinematics = PoolKinematics(db, chunk=97)   # batches that cut the run too
    whole = kinematics.run(rotations, roots)
    cuts = [0, 1, 2, 150, 151, 400, len(rotations)]
    gathered = kinematics.gather([(whole, lo, hi) for lo, hi in zip(cuts[:-1], cuts[1:])], rotations, roots)
    for name, value in whole.arrays().items():
        np.testing.assert_array_equal(getattr(gathered, name), value, err_msg=name)
    assert whole.has_facing and whole.chain_steps.shape[1] > whole.contact_heights.shape[1] == 2
    with_frames, without = engine_arrays(_bare(db), whole), engine_arrays(_bare(db))
    for name, value in without.items():
        np.testing.assert_array_equal(np.asarray(with_frames[name]), np.asarray(value), err_msg=name)
    with pytest.raises(ValueError, match="joint_steps"):
        engine_arrays(_bare(db), kinematics.run(rotations[:-1], roots[:-1]))


def reference_candidate_peaks(db, fastest):
    """The pass over every candidate's frames that ``engine.candidate_peaks`` replaced."""
    starts = np.asarray(db.cand_start, dtype=np.int64) + 1
    stops = np.maximum(starts + np.asarray(db.cand_frames, dtype=np.int64) - 1, starts + 1)
    bounds = np.stack([starts, np.minimum(stops, len(fastest))], axis=1).ravel()
    return np.maximum.reduceat(np.append(fastest, 0.0), np.minimum(bounds, len(fastest)))[::2]


def test_candidate_peaks_from_the_table_of_maxima_equal_a_pass_over_each_candidate():
    from appliance.engine.engine import candidate_peaks

    rng = np.random.default_rng(3)
    for trial in range(400):   # candidates of 0, 1, 2... frames, past the pool's end, at its last frame
        pool = int(rng.integers(1, 80))
        count = int(rng.integers(0, 25))
        db = SimpleNamespace(cand_start=rng.integers(0, pool + 3, count), cand_frames=rng.integers(0, 70, count))
        fastest = np.round(rng.random(pool), 1)   # equal values
        np.testing.assert_array_equal(candidate_peaks(db, fastest), reference_candidate_peaks(db, fastest),
                                      err_msg=str(trial))



def test_a_file_digest_is_remembered_by_its_stat_and_a_changed_file_hashed_again(tmp_path, monkeypatch):
    import hashlib
    import os

    from offline_tools import motion_analysis
    from offline_tools.motion_analysis import known_digest

    hashed = []
    real = motion_analysis.file_digest
    monkeypatch.setattr(motion_analysis, "file_digest", lambda p: hashed.append(p) or real(p))
    motion_analysis._DIGEST_MEMOS.clear()
    cache, clip = tmp_path / "cache", tmp_path / "take.bvh"
    clip.write_bytes(b"HIERARCHY one")
    assert known_digest(clip, cache) == hashlib.sha256(b"HIERARCHY one").hexdigest()
    assert known_digest(clip, cache) and len(hashed) == 2   # just written: not trusted to its stat yet
    os.utime(clip, (1_700_000_000, 1_700_000_000))
    known_digest(clip, cache)
    motion_analysis._DIGEST_MEMOS.clear()   # another process: it reads digests.json
    assert known_digest(clip, cache) == hashlib.sha256(b"HIERARCHY one").hexdigest() and len(hashed) == 3
    clip.write_bytes(b"HIERARCHY two")   # the same size, another modification time
    os.utime(clip, (1_700_000_100, 1_700_000_100))
    assert known_digest(clip, cache) == hashlib.sha256(b"HIERARCHY two").hexdigest() and len(hashed) == 4
    (cache / "digests.json").write_text("{not json")
    motion_analysis._DIGEST_MEMOS.clear()
    assert known_digest(clip, cache) == hashlib.sha256(b"HIERARCHY two").hexdigest()   # a damaged memo: hashed
    assert known_digest(clip, None) and len(hashed) == 6   # no cache folder: always hashed


def test_a_damaged_motion_entry_is_analysed_again(tmp_path, monkeypatch, salsa_bvh):
    from offline_tools.motion_analysis import analyse_file

    monkeypatch.setenv("DANCEBOX_CACHE", str(tmp_path / "cache"))
    fresh = analyse_file(salsa_bvh)
    (entry,) = (tmp_path / "cache").glob("motion-*.entry")
    whole = entry.read_bytes()
    for damaged in (whole[:len(whole) // 2], b"DBXENTRY" + whole[8:16] + b"{]" + whole[18:], b"", b"x" * 64):
        entry.write_bytes(damaged)
        again = analyse_file(salsa_bvh)
        assert not again.from_cache
        np.testing.assert_array_equal(again.analysis.keyframes, fresh.analysis.keyframes)
    cached = analyse_file(salsa_bvh)   # the last recomputation wrote a good entry again
    assert cached.from_cache and entry.read_bytes() == whole
    np.testing.assert_array_equal(cached.motion.rotations, fresh.motion.rotations)
