"""The matching cost, its oracle, the indexed search, windows and playback."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from phasematch.matching import (
    MatchConfig,
    WindowConfig,
    build_database,
    build_index,
    index_load,
    index_save,
    index_search,
    index_verify,
    match_playback,
    oracle_search,
    query_from_embedding,
    query_from_sequence,
)
from phasematch.matching.synthetic import synthetic_database, synthetic_queries


@pytest.fixture(scope="module")
def synth():
    s = synthetic_database(6000, fps=60.0, seed=1)
    db = build_database(s.manifold, s.frequency, s.pose, s.clip_starts, s.clip_lengths, s.fps)
    return s, db, build_index(db, MatchConfig())


@pytest.mark.parametrize("scaled", [True, False])
@pytest.mark.parametrize("posed", [True, False])
def test_index_answers_the_oracles_optimum_in_every_mode(synth, scaled, posed):
    s, db, index = synth
    queries, poses = synthetic_queries(s.amplitude, s.frequency, s.pose, 120, fps=30.0,
                                       scaled=scaled, seed=3)
    report = index_verify(index, queries, poses if posed else None)
    assert report["agreement"] >= 0.99
    assert report["worst_excess"] <= 0.01


def test_exact_search_always_equals_the_oracle(synth):
    s, db, index = synth
    queries, poses = synthetic_queries(s.amplitude, s.frequency, s.pose, 60, fps=30.0, seed=5)
    for q, pose in zip(queries, poses):
        got, want = index_search(index, q, pose, exact=True), oracle_search(db, q, pose)
        assert got.frame == want.frame and got.cost == pytest.approx(want.cost)


def test_invalid_windows_and_far_frequencies_are_never_returned(synth):
    s, db, index = synth
    queries, poses = synthetic_queries(s.amplitude, s.frequency, s.pose, 200, fps=30.0, seed=7)
    for q, pose in zip(queries, poses):
        m = index_search(index, q, pose)
        if m is None:
            continue
        assert db.cycle.valid[m.frame]
        ratio = max(q.frequency / db.frequency[m.frame], db.frequency[m.frame] / q.frequency)
        assert ratio <= MatchConfig().max_frequency_ratio + 1e-9
        # the window ends inside its clip
        c = np.searchsorted(db.clip_starts, m.frame, side="right") - 1
        assert m.frame + db.cycle.frames[m.frame] <= db.clip_starts[c] + db.clip_lengths[c] - 1


def test_cost_terms_add_up_and_follow_the_weights(synth):
    s, db, index = synth
    q, poses = synthetic_queries(s.amplitude, s.frequency, s.pose, 1, fps=30.0, seed=9)
    base = oracle_search(db, q[0], poses[0])
    heavy = oracle_search(db, q[0], poses[0], MatchConfig(lambda_pose=50.0))
    assert base.cost == pytest.approx(base.phase_cost + base.pose_cost + base.frequency_cost)
    assert 1.0 <= base.frequency_cost <= 1.5
    assert heavy.pose_cost / 50.0 <= base.pose_cost / 0.5 + 1e-9  # a heavier pose weight never matches a worse pose
    no_pose = oracle_search(db, q[0], None)
    assert no_pose.pose_cost == 0.0 and no_pose.cost <= base.cost


def test_cycle_length_is_one_over_frequency_for_a_constant_gait():
    fps, f, n = 60.0, 2.0, 600
    phase = (np.arange(n) * f / fps) % 1.0
    amplitude = np.tile(np.random.default_rng(0).normal(size=(1, 10, 2)), (n, 1, 1))
    manifold = amplitude[..., 0] * np.cos(2 * np.pi * phase)[:, None] + amplitude[..., 1] * np.sin(2 * np.pi * phase)[:, None]
    db = build_database(manifold, np.full(n, f), np.zeros((n, 3)), np.array([0]), np.array([n]), fps)
    inner = db.cycle.valid
    np.testing.assert_allclose(db.cycle.frames[inner], fps / f, rtol=1e-6)
    assert not db.cycle.valid[-int(fps / f):].any()  # past the clip end: never candidates
    # A query built from the same frames is that database window exactly (Algorithm 1).
    q = query_from_sequence(phase, np.full(n, f), amplitude, fps, 100)
    np.testing.assert_allclose(q.window, db.cycle.vectors[100], atol=1e-5)
    # and so, up to the linear interpolation between frames, is the online extrapolation
    q2 = query_from_embedding(phase[100], f, amplitude[100], fps)
    np.testing.assert_allclose(q2.window, db.cycle.vectors[100], atol=0.03)
    assert q.frames == pytest.approx(fps / f)


@given(cycle=st.floats(10, 200), query=st.floats(10, 200), frame=st.integers(0, 10_000))
@settings(max_examples=50, deadline=None)
def test_playback_covers_the_window_at_its_rate(cycle, query, frame):
    rate, frames = match_playback(frame, cycle, query)
    assert rate == pytest.approx(cycle / query)
    assert len(frames) == max(1, round(query))
    assert frames[0] == frame and frames[-1] < frame + cycle + 1e-9
    np.testing.assert_allclose(np.diff(frames), rate)


def test_save_and_load_give_the_same_answers(synth, tmp_path):
    s, db, index = synth
    files = index_save(index, tmp_path / "idx")
    assert "matching.json" in files and all((tmp_path / "idx" / f).exists() for f in files)
    loaded = index_load(tmp_path / "idx")
    queries, poses = synthetic_queries(s.amplitude, s.frequency, s.pose, 30, fps=30.0, seed=11)
    for q, pose in zip(queries, poses):
        a, b = index_search(index, q, pose), index_search(loaded, q, pose)
        assert a.frame == b.frame and a.cost == b.cost
    assert WindowConfig().samples * 10 == db.cycle.vectors.shape[1]
