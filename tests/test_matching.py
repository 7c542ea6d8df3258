"""The matching cost, its oracle, the indexed search, windows and playback."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from phasematch.matching import (
    DEFAULT_POLICY,
    MODES,
    FrameControls,
    MatchConfig,
    ModePolicy,
    NoCandidate,
    Query,
    QuerySource,
    SearchPolicy,
    TagFilter,
    WindowConfig,
    agreement,
    build_database,
    build_index,
    build_windows,
    calibrate,
    calibration_filters,
    cost_terms,
    index_load,
    index_save,
    manifold_point,
    match_playback,
    oracle_search,
    query_from_embedding,
    query_from_sequence,
    sample_queries,
    search,
    top_k,
)
from phasematch.matching.bounds import index_rows, index_vectors
from phasematch.matching.cost import cost_rows
from phasematch.matching.probe import query_searches
from phasematch.matching.synthetic import synthetic_database, synthetic_queries

EXACT = replace(DEFAULT_POLICY, exact=True)  # verify's path: every answer the oracle's


def search_one(index, q, pose=None, policy=None, trace=None):
    """One query through search (policy None: the index's own, the oracle fallback on)."""
    return search(index, [q], [pose], policy, traces=None if trace is None else [trace])[0]


@pytest.fixture(scope="module")
def synth():
    s = synthetic_database(6000, fps=60.0, seed=1)
    db = build_database(s.manifold, s.frequency, s.pose, s.clip_starts, s.clip_lengths, s.fps)
    return s, db, build_index(db, MatchConfig())


@pytest.mark.parametrize("scaled", [True, False])
@pytest.mark.parametrize("posed", [True, False])
@pytest.mark.parametrize(("exact", "seed"), [(True, 3), (False, 13)], ids=["exact", "server"])
def test_index_answers_the_oracles_optimum_in_every_mode(synth, scaled, posed, exact, seed):
    """exact=True is verify's proven path; exact=False the server's fast one."""
    s, _db, index = synth
    queries, poses = synthetic_queries(s.amplitude, s.frequency, s.pose, 120, fps=30.0,
                                       scaled=scaled, seed=seed)
    report = agreement(index, queries, poses if posed else None, EXACT if exact else None)
    assert report["agreement"] >= 0.99
    assert report["worst_excess"] <= 0.01


def test_exact_search_always_equals_the_oracle(synth):
    s, db, index = synth
    queries, poses = synthetic_queries(s.amplitude, s.frequency, s.pose, 60, fps=30.0, seed=5)
    for q, pose in zip(queries, poses):
        got, want = search_one(index, q, pose, EXACT), oracle_search(db, q, pose)
        assert got.frame == want.frame and got.cost == pytest.approx(want.cost)


@pytest.mark.parametrize("fallback", [True, False])
def test_searching_many_queries_at_once_answers_as_searching_each(synth, fallback):
    """The server searches a round of requests together: mixed modes, with and without a
    start pose, must give each query exactly its own answer searched alone."""
    s, _, index = synth
    queries, poses = [], []
    for scaled, seed in ((True, 21), (False, 22)):
        q, p = synthetic_queries(s.amplitude, s.frequency, s.pose, 40, fps=30.0, scaled=scaled,
                                 seed=seed)
        queries += q
        poses += [p[i] if i % 2 else None for i in range(len(q))]
    order = np.random.default_rng(0).permutation(len(queries))  # the modes interleaved
    queries, poses = [queries[i] for i in order], [poses[i] for i in order]
    traces = [{} for _ in queries]
    policy = replace(index.policy, oracle_fallback=fallback)
    together = search(index, queries, poses, policy, traces=traces)
    for q, pose, got, trace in zip(queries, poses, together, traces):
        alone_trace: dict = {}
        alone = search_one(index, q, pose, policy, alone_trace)
        assert (got.frame, got.cost) == (alone.frame, alone.cost)
        assert trace == alone_trace and trace["nprobe"] > 0
    with pytest.raises(ValueError, match="start poses"):
        search(index, queries, poses[:-1])


def test_searches_in_several_threads_answer_as_one_thread(synth):
    """Each thread reuses its own faiss parameters (their frequency range is set before
    each scan): searches running at once must not see each other's range."""
    from concurrent.futures import ThreadPoolExecutor

    s, _, index = synth
    groups = [synthetic_queries(s.amplitude, s.frequency, s.pose, 30, fps=30.0, seed=seed)[0]
              for seed in (31, 32, 33, 34)]
    alone = [[search_one(index, q).frame for q in qs] for qs in groups]

    def search_all(qs):
        return [m.frame for _ in range(5) for m in search(index, qs)]

    with ThreadPoolExecutor(4) as pool:
        together = list(pool.map(search_all, groups))
    assert together == [frames * 5 for frames in alone]


def test_lists_count_their_ids_in_any_range_as_a_binary_search_of_the_keys(synth):
    """The eligible count of each list (ids in a frequency range) comes from a table of
    counts per cell of ids plus the ids counted from the cell's start: it must equal the
    count found by bisecting the sorted keys, at cell edges and ends too."""
    _, _, index = synth
    rng = np.random.default_rng(5)
    for name in ("cycle", "cycle_pose"):
        mi = index.modes[name]
        n, lists = mi.frame.size, np.arange(mi.ivf.nlist)
        cut = [0, 1, n - 1, n, mi._cell, mi._cell - 1, mi._cell + 1, *rng.integers(0, n, 50)]
        for x in cut:
            want = mi.keys.searchsorted(lists * n + x) - mi.keys.searchsorted(lists * n)
            assert np.array_equal(mi.count_below(int(x), lists), want), (name, x)


def _list_members(index, mi):
    """Each list's members' y rows (float64, from the database's windows)."""
    db = index.database
    x = index_rows(db, db.windows(mi.scaled), mi.frame, mi.posed, index.config)
    y = index_vectors(x - mi.mean, mi.basis, mi.layout)
    if mi.fweight > 0:
        y = np.concatenate([y, mi.fweight * np.log(mi.frequency)[:, None]], axis=1)
    n = mi.frame.size
    lists, ids = mi.keys // n, mi.keys % n
    return [y[ids[lists == lst]] for lst in range(mi.ivf.nlist)]


@pytest.mark.parametrize("name", ["fixed", "fixed_pose", "cycle_pose"])
def test_two_block_bounds_are_below_every_member_and_pick_the_least(synth, name):
    """two_block_bound ranks lists for the fixed modes' first round: it must be a lower
    bound of every member's distance over the ranked coordinates (else it would rank a
    list holding near windows last), and bound_lists must pick the least not taken."""
    s, _, index = synth
    mi = index.modes[name]
    members = _list_members(index, mi)
    queries, poses = synthetic_queries(s.amplitude, s.frequency, s.pose, 8, fps=30.0,
                                       scaled=mi.scaled, seed=41)
    searches = query_searches(index, queries, list(poses) if mi.posed else [None] * len(queries))
    tight = 0
    for found in searches:
        head, tail = mi.centroid_distances(found.y32)
        bound = mi.two_block_bound(head.copy(), tail.copy())
        y = found.y[: mi._rank]
        for lst, rows in enumerate(members):
            if rows.size == 0:
                assert bound[lst] == np.inf
                continue
            least = np.square(rows[:, : mi._rank] - y).sum(1).min()
            assert bound[lst] <= least * (1 + 1e-4) + 1e-4, (lst, bound[lst], least)
            tight += bound[lst] > 0.25 * least
        taken = np.arange(0, mi.ivf.nlist, 3)
        picked, bounds = mi.bound_lists(head, tail, taken, 10)
        assert np.array_equal(bounds[taken], np.full(taken.size, np.inf))
        rest = np.setdiff1d(np.arange(mi.ivf.nlist), np.concatenate([taken, picked]))
        assert picked.size == 10 and not np.isin(picked, taken).any()
        assert np.all(np.diff(bound[picked]) >= 0) and bound[picked].max() <= bound[rest].min()
    assert tight > 0  # a bound of 0 everywhere would pass the first check: it must rank


@pytest.mark.parametrize("posed", [True, False])
def test_the_walk_answers_the_cheapest_of_the_nearest_window_and_its_neighbours(synth, posed):
    """walk=W also evaluates the valid windows within W frames of the first round's window
    of the least index distance.  With k=1 that window is the whole first round and, with
    max_rounds=1 (nothing after it), the answer without the walk: with the walk the
    answer must be the cheapest of it and its neighbours, by the oracle's arithmetic."""
    s, db, index = synth
    queries, poses = synthetic_queries(s.amplitude, s.frequency, s.pose, 40, fps=30.0,
                                       scaled=False, seed=43)
    base = replace(index.policy, oracle_fallback=False, max_rounds=1)

    def walking(walk):
        mode = replace(base.mode(False, posed), k=1, nprobe=1, by_bound=0, walk=walk)
        return base.with_mode(False, posed, mode)

    better = 0
    for q, p in zip(queries, poses):
        pose = p if posed else None
        first = search_one(index, q, pose, walking(0))
        walked = search_one(index, q, pose, walking(6))
        f = first.frame
        near = np.arange(max(0, f - 6), min(db.fixed.valid.size, f + 7))
        near = near[db.fixed.valid[near]]
        phase, pose_term, freq, _, _ = cost_rows(q.window, q.frequency, False, pose,
                                              db.fixed.vectors[near], db.pose[near],
                                              db.frequency[near], MatchConfig())
        cost = phase + pose_term + freq
        best = near[np.lexsort((near, cost))[0]]
        assert walked.frame == best and walked.cost == pytest.approx(cost.min(), rel=1e-12)
        better += walked.cost < first.cost
    assert better > 0  # some first-round best had a cheaper neighbour


def test_fixed_mode_lists_are_cut_to_about_the_list_size(synth):
    """build_index cuts the fixed-length modes' k-means lists into lists of about
    fixed_list_size windows (22): every id in exactly one list, no list empty."""
    _, _, index = synth
    for name in ("fixed", "fixed_pose"):
        mi = index.modes[name]
        n = mi.frame.size
        sizes = np.bincount(mi.keys // n, minlength=mi.ivf.nlist)
        assert np.array_equal(np.sort(mi.keys % n), np.arange(n)), name
        assert (sizes > 0).all() and sizes.sum() == n, name
        assert 11 <= np.median(sizes) <= 33, (name, np.median(sizes))
        assert mi.ivf.nlist > 2 * index.modes["cycle"].ivf.nlist  # the scaled modes: not cut


def test_invalid_windows_and_far_frequencies_are_never_returned(synth):
    s, db, index = synth
    queries, poses = synthetic_queries(s.amplitude, s.frequency, s.pose, 200, fps=30.0, seed=7)
    for q, pose in zip(queries, poses):
        m = search_one(index, q, pose, EXACT)
        if m is None:
            continue
        assert db.cycle.valid[m.frame]
        ratio = max(q.frequency / db.frequency[m.frame], db.frequency[m.frame] / q.frequency)
        assert ratio <= MatchConfig().max_frequency_ratio + 1e-9
        # the window ends inside its clip
        c = np.searchsorted(db.clip_starts, m.frame, side="right") - 1
        assert m.frame + db.cycle.frames[m.frame] <= db.clip_starts[c] + db.clip_lengths[c] - 1


@pytest.fixture(scope="module")
def synth_speed(synth):
    """The same database with a speed coordinate (lambda_speed 4) on a speed that is not
    a function of the phase manifold: frames of equal windows differ in speed."""
    s = synth[0]
    speed = np.random.default_rng(2).uniform(0.0, 1.5, s.frequency.size).astype(np.float32)
    config = WindowConfig(speed_weight=4.0)
    db = build_database(s.manifold, s.frequency, s.pose, s.clip_starts, s.clip_lengths, s.fps,
                        config, speed=speed)
    return s, speed, db, build_index(db, MatchConfig())


@pytest.mark.parametrize("scaled", [True, False])
def test_the_speed_term_is_its_weighted_square_and_the_index_finds_its_optimum(
        synth, synth_speed, scaled):
    s, speed, db, index = synth_speed
    config = db.window_config
    assert db.windows(scaled).vectors.shape[1] == config.count(scaled) * 10 + 1
    queries, poses = synthetic_queries(s.amplitude, s.frequency, s.pose, 60, fps=30.0,
                                       config=config, scaled=scaled, seed=21, speed=speed)
    for q, pose in zip(queries, poses):
        want = oracle_search(db, q, pose)
        s_q = float(q.window[-1]) / 2.0  # sqrt(4) * s_i
        assert want.speed_cost == pytest.approx(4.0 * (s_q - speed[want.frame]) ** 2, rel=1e-5,
                                                abs=1e-6)
        assert want.cost == pytest.approx(want.phase_cost + want.pose_cost
                                          + want.frequency_cost + want.speed_cost)
    report = agreement(index, queries, poses)
    assert report["agreement"] >= 0.99 and report["worst_excess"] <= 0.01
    # with the term, the played speed follows the query's more closely than without it
    plain = synth[1]
    off = [type(q)(window=q.window[:-1], frequency=q.frequency, frames=q.frames,
                   scaled=q.scaled, extrapolated=q.extrapolated) for q in queries]
    s_q = np.array([float(q.window[-1]) / 2.0 for q in queries])
    err_on = np.abs(speed[[oracle_search(db, q, None).frame for q in queries]] - s_q)
    err_off = np.abs(speed[[oracle_search(plain, q, None).frame for q in off]] - s_q)
    assert err_on.mean() < 0.75 * err_off.mean()


@pytest.fixture(scope="module")
def synth_side(synth):
    """The synthetic database with a side term (lambda_side 20) on stride phases that are
    not a function of the manifold, a tenth of the frames outside any stride."""
    s = synth[0]
    rng = np.random.default_rng(4)
    phase = rng.uniform(0.0, 1.0, s.frequency.size)
    phase[rng.random(s.frequency.size) < 0.1] = np.nan
    db = build_database(s.manifold, s.frequency, s.pose, s.clip_starts, s.clip_lengths, s.fps)
    db.with_sides(phase, 20.0)
    return s, phase, db, build_index(db, MatchConfig(lambda_side=20.0))


def _circular(a, b):
    d = np.abs(np.asarray(a) - np.asarray(b)) % 1.0
    return np.minimum(d, 1.0 - d)


def test_the_side_term_is_its_weighted_circular_square_and_the_index_finds_its_optimum(
        synth, synth_side):
    s, phase, db, index = synth_side
    queries, poses = synthetic_queries(s.amplitude, s.frequency, s.pose, 60, fps=30.0, seed=23)
    sides = np.random.default_rng(5).uniform(0.0, 1.0, len(queries))
    sided = [replace(q, side=float(u)) for q, u in zip(queries, sides)]
    for q, pose in zip(sided, poses):
        m = oracle_search(db, q, pose)
        # a squared chord: 20 / pi^2 sin^2(pi d), about 20 d^2 for a small d; a window
        # outside a stride as a quarter off
        d = _circular(q.side, phase[m.frame]) if np.isfinite(phase[m.frame]) else 0.25
        want = 20.0 / np.pi ** 2 * np.sin(np.pi * d) ** 2
        assert m.side_cost == pytest.approx(want, rel=1e-9, abs=1e-12)
        costs = db.layout(True, index.config).breakdown(m)
        assert costs["side"] == m.side_cost and costs["total"] == pytest.approx(
            m.phase_cost + m.pose_cost + m.frequency_cost + m.side_cost)
    report = agreement(index, sided, poses)
    assert report["agreement"] >= 0.99 and report["worst_excess"] <= 0.01
    # the answers' counting foot is where the query's is, far more often than without it
    plain = synth[1]
    on = [phase[oracle_search(db, q, None).frame] for q in sided]
    off = [phase[oracle_search(plain, q, None).frame] for q in queries]
    assert np.nanmean(_circular(on, sides)) < 0.5 * np.nanmean(_circular(off, sides))
    # a query without a side pays nothing: the answer is the plain database's
    for q, pose in zip(queries[:10], poses[:10]):
        a, b = oracle_search(db, q, pose), oracle_search(plain, q, pose)
        assert (a.frame, a.side_cost) == (b.frame, 0.0) and a.cost == pytest.approx(b.cost)
    # the side is three coordinates of the index's vectors: the server's path (no oracle)
    # answers the oracle's optimum without reading more of the index than a plain query
    fast = replace(index.policy, oracle_fallback=False)
    for queries_of in (sided, queries):
        traces = [{} for _ in queries_of]
        found = search(index, queries_of, poses, fast, traces=traces)
        want = [oracle_search(db, q, p) for q, p in zip(queries_of, poses)]
        assert all(g.frame == w.frame or g.cost <= w.cost * (1 + 1e-9) for g, w in zip(found, want))
        assert np.mean([t["rounds"] == 1 for t in traces]) >= 0.9


def test_a_sided_index_keeps_its_side_phases_and_an_older_one_still_finds_the_optimum(
        synth_side, tmp_path):
    """A saved index with side coordinates loads with the phases they were made from; an
    index from before them (no side coordinates) searches with the side term in the rows'
    cost only, and its answers are still the oracle's."""
    s, phase, _db, index = synth_side
    index_save(index, tmp_path / "sided")
    loaded = index_load(tmp_path / "sided")
    assert all(mi.side_axis for mi in loaded.modes.values())
    np.testing.assert_array_equal(loaded.database.side_phase, phase)
    queries, poses = synthetic_queries(s.amplitude, s.frequency, s.pose, 30, fps=30.0, seed=29)
    sided = [replace(q, side=float(u))
             for q, u in zip(queries, np.random.default_rng(6).uniform(0.0, 1.0, len(queries)))]
    assert [m.frame for m in search(loaded, sided, poses)] == [m.frame for m in search(
        index, sided, poses)]
    older = build_database(s.manifold, s.frequency, s.pose, s.clip_starts, s.clip_lengths, s.fps)
    old_index = build_index(older, MatchConfig(lambda_side=2000.0))  # (no sides yet)
    assert not any(mi.side_axis for mi in old_index.modes.values())
    older.with_sides(phase, 2000.0)
    for got, q, pose in zip(search(old_index, sided, poses), sided, poses):
        want = oracle_search(older, q, pose, old_index.config)
        assert got.frame == want.frame or got.cost <= want.cost * (1 + 1e-9)
    # a query without a side pays the same constant on every window (here 51, far above the
    # phase term's): its bounds know it, so it settles in one round, as without the term
    traces = [{} for _ in queries]
    fast = replace(old_index.policy, oracle_fallback=False)
    for got, q, pose in zip(search(old_index, queries, poses, fast, traces=traces), queries, poses):
        assert got.frame == oracle_search(older, q, pose, old_index.config).frame
        assert got.side_cost == 0.0
    assert np.mean([t["rounds"] == 1 for t in traces]) >= 0.9


def test_side_phases_must_cover_the_database(synth):
    db = build_database(*(getattr(synth[0], k) for k in ("manifold", "frequency", "pose",
                                                          "clip_starts", "clip_lengths", "fps")))
    with pytest.raises(ValueError, match="side phases cover 3 frames"):
        db.with_sides(np.zeros(3), 1.0)
    with pytest.raises(ValueError, match="lambda_side"):
        MatchConfig(lambda_side=-1.0)


def test_windows_with_a_speed_coordinate_refuse_a_query_without_a_speed(synth):
    with pytest.raises(ValueError, match="needs its speed"):
        query_from_embedding(0.1, 1.0, synth[0].amplitude[0], 30.0, WindowConfig(speed_weight=1.0))
    with pytest.raises(ValueError, match="speed_weight"):
        WindowConfig(speed_weight=-1.0)


def test_cost_terms_add_up_and_follow_the_weights(synth):
    s, db, _index = synth
    q, poses = synthetic_queries(s.amplitude, s.frequency, s.pose, 1, fps=30.0, seed=9)
    base = oracle_search(db, q[0], poses[0])
    heavy = oracle_search(db, q[0], poses[0], MatchConfig(lambda_pose=50.0))
    assert base.cost == pytest.approx(base.phase_cost + base.pose_cost + base.frequency_cost)
    assert 1.0 <= base.frequency_cost <= 1.5
    # a heavier pose weight never matches a worse pose
    assert heavy.pose_cost / 50.0 <= base.pose_cost / 0.5 + 1e-9
    no_pose = oracle_search(db, q[0], None)
    assert no_pose.pose_cost == 0.0 and no_pose.cost <= base.cost


def test_cycle_length_is_one_over_frequency_for_a_constant_gait():
    fps, f, n = 60.0, 2.0, 600
    phase = (np.arange(n) * f / fps) % 1.0
    amplitude = np.tile(np.random.default_rng(0).normal(size=(1, 10, 2)), (n, 1, 1))
    manifold = (amplitude[..., 0] * np.cos(2 * np.pi * phase)[:, None]
                + amplitude[..., 1] * np.sin(2 * np.pi * phase)[:, None])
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
        a, b = search_one(index, q, pose, EXACT), search_one(loaded, q, pose, EXACT)
        assert a.frame == b.frame and a.cost == b.cost
    assert WindowConfig().samples * 10 == db.cycle.vectors.shape[1]


# ----------------------------------------------------------------------------- more


def test_index_and_oracle_give_one_frame_the_same_cost_to_the_bit(synth):
    s, db, index = synth
    queries, poses = synthetic_queries(s.amplitude, s.frequency, s.pose, 40, fps=30.0, seed=17)
    for q, pose in zip(queries, poses):
        got, want = search_one(index, q, pose), oracle_search(db, q, pose)
        if got.frame == want.frame:
            assert got.cost == want.cost
            assert (got.phase_cost, got.pose_cost, got.frequency_cost) == (
                want.phase_cost, want.pose_cost, want.frequency_cost)


@pytest.mark.parametrize("counts", [[5, 5, 5], [3, 0, 7, 1], [0, 0, 4]])
def test_grouped_costs_equal_each_querys_own_to_the_bit(synth, counts):
    """The server scores a round's candidates in one cost_rows call (rows grouped by
    query, equal groups or not): every row's terms must be those of cost_terms alone."""
    s, db, index = synth
    queries, poses = synthetic_queries(s.amplitude, s.frequency, s.pose, len(counts), fps=30.0,
                                       seed=23)
    rng = np.random.default_rng(5)
    frames = [rng.choice(db.frequency.size, size=c, replace=False) for c in counts]
    rows = np.concatenate(frames)
    grouped = cost_rows(np.stack([q.window for q in queries]),
                        np.array([q.frequency for q in queries]), True, np.stack(poses),
                        db.cycle.vectors[rows], db.pose[rows], db.frequency[rows],
                        index.config, counts=np.array(counts))
    start = 0
    for q, pose, f in zip(queries, poses, frames):
        alone = cost_terms(q, pose, db.cycle.vectors[f], db.pose[f], db.frequency[f],
                           index.config)
        for got, want in zip(grouped, alone):
            assert np.array_equal(got[start : start + f.size], want)
        start += f.size
    assert grouped[0].shape == (rows.size,) and (grouped[1] > 0).all()


@pytest.mark.parametrize("scaled", [True, False])
def test_the_screened_oracle_equals_plain_brute_force(synth, scaled):
    s, db, _index = synth
    queries, poses = synthetic_queries(s.amplitude, s.frequency, s.pose, 25, fps=30.0,
                                       scaled=scaled, seed=19)
    for q, pose in zip(queries, poses):
        for p in (pose, None):
            a = oracle_search(db, q, p)
            b = oracle_search(db, q, p, screen=False, chunk=1000)
            assert a.frame == b.frame and a.cost == b.cost


def test_ties_go_to_the_lowest_frame():
    # two identical clips: every window has a twin, the oracle and the index pick the first
    fps, n = 60.0, 400
    rng = np.random.default_rng(0)
    phase = np.tile((np.arange(n) * 1.5 / fps) % 1.0, 2)
    amplitude = np.tile(rng.normal(size=(1, 10, 2)), (2 * n, 1, 1))
    pose = np.tile(rng.normal(size=(n, 6)), (2, 1)).astype(np.float32)
    db = build_database(manifold_point(phase, amplitude), np.full(2 * n, 1.5), pose,
                        np.array([0, n]), np.array([n, n]), fps)
    index = build_index(db)
    q = query_from_embedding(0.3, 1.5, amplitude[0], 30.0)
    for p in (None, pose[50]):
        want = oracle_search(db, q, p)
        assert want.frame < n
        assert search_one(index, q, p, EXACT).frame == want.frame
        assert search_one(index, q, p).frame == want.frame


@pytest.mark.parametrize("posed", [False, True])
def test_nothing_within_the_ratio_answers_the_least_cost_window_of_all_flagged(synth, posed):
    """The matcher never comes back empty: a query whose frequency is out of every window's
    ratio gets the least-cost valid window without the filter, from the oracle and the index
    alike, flagged with the ratio it needed."""
    s, db, index = synth
    q = query_from_embedding(0.0, 0.01, s.codebook[0], 30.0, WindowConfig(min_hz=0.01))
    pose = s.pose[123] if posed else None
    assert oracle_search(db, q, pose, widen=False) is None  # the filter leaves nothing
    phase, pose_c, freq, _, eligible = cost_terms(q, pose, db.cycle.vectors, db.pose,
                                                  db.frequency, MatchConfig())
    assert not eligible.any()
    total = np.where(db.cycle.valid, phase + pose_c + freq, np.inf)
    want = int(np.argmin(total))
    for m in (oracle_search(db, q, pose), oracle_search(db, q, pose, screen=False),
              search_one(index, q, pose, EXACT), search_one(index, q, pose),
              search(index, [q], None if pose is None else [pose])[0]):
        assert m.frame == want and m.cost == pytest.approx(total[want])
        assert m.widened and m.widened_ratio == pytest.approx(db.frequency[want] / 0.01)
        assert m.widened_ratio > MatchConfig().max_frequency_ratio
    normal = synthetic_queries(s.amplitude, s.frequency, s.pose, 1, fps=30.0, seed=2)[0][0]
    assert not oracle_search(db, normal, pose).widened  # answers within the ratio: no flag
    report = agreement(index, [q, normal], None if pose is None else [pose, pose], EXACT)
    assert report["agreement"] == 1.0 and report["no_eligible"] == 1


def test_fixed_windows_span_t0_and_stop_at_the_clip_end(synth):
    s, db, _index = synth
    config = WindowConfig()
    assert db.fixed.vectors.shape[1] == config.fixed_samples * 10
    np.testing.assert_allclose(db.fixed.frames, config.fixed_seconds * s.fps)
    ends = s.clip_starts + s.clip_lengths - 1
    for end in ends:
        frames = np.arange(end - 80, end + 1)
        np.testing.assert_array_equal(db.fixed.valid[frames], frames + s.fps <= end)
    q = query_from_embedding(0.2, 2.0, s.codebook[3], 30.0, scaled=False)
    assert q.frames == pytest.approx(30.0) and q.window.shape == (config.fixed_samples * 10,)


@given(f=st.floats(0.3, 6.0), fps=st.sampled_from([30.0, 60.0, 120.0]))
@settings(max_examples=30, deadline=None)
def test_cycle_frames_are_fps_over_f_for_any_constant_gait(f, fps):
    n = int(3 * fps / f) + 10
    manifold = np.zeros((n, 2))
    cycle, _fixed = build_windows(manifold, np.full(n, f), [0], [n], fps)
    np.testing.assert_allclose(cycle.frames, fps / f, rtol=1e-9)
    assert cycle.valid[0] and not cycle.valid[-1]
    end = np.arange(n) + fps / f
    clear = np.abs(end - (n - 1)) > 1e-6  # away from the boundary, where rounding decides
    np.testing.assert_array_equal(cycle.valid[clear], (end <= n - 1)[clear])


def test_a_near_zero_frequency_cannot_make_an_endless_window():
    fps, n = 60.0, 2000
    freq = np.full(n, 1e-6)
    cycle, _ = build_windows(np.zeros((n, 3)), freq, [0], [n], fps)
    config = WindowConfig()
    np.testing.assert_allclose(cycle.frames, fps / config.min_hz)
    # within a cycle, frequency is held within the start frame's ratio cap
    freq = np.full(n, 2.0)
    freq[10:] = 0.01
    cycle, _ = build_windows(np.zeros((n, 3)), freq, [0], [n], fps)
    assert cycle.frames[0] <= fps / (2.0 / config.cycle_ratio_cap) + 1e-9


def test_offline_control_falls_back_to_extrapolation_at_the_clip_end():
    fps, f, n = 60.0, 2.0, 200
    phase = (np.arange(n) * f / fps) % 1.0
    amplitude = np.tile(np.random.default_rng(3).normal(size=(1, 10, 2)), (n, 1, 1))
    q = query_from_sequence(phase, np.full(n, f), amplitude, fps, n - 5)
    assert q.extrapolated and q.frames == pytest.approx(fps / f)
    assert not query_from_sequence(phase, np.full(n, f), amplitude, fps, 10).extrapolated


def test_a_clip_table_that_does_not_cover_the_frames_is_refused():
    with pytest.raises(ValueError):
        build_windows(np.zeros((10, 2)), np.ones(10), [0, 5], [5, 4], 60.0)
    with pytest.raises(ValueError):
        build_windows(np.zeros((10, 2)), np.ones(10), [0, 6], [5, 5], 60.0)


def test_query_shapes_are_checked(synth):
    s, db, index = synth
    q = query_from_embedding(0.0, 1.0, s.codebook[0], 30.0)
    with pytest.raises(ValueError):
        search_one(index, q, np.zeros(5))
    with pytest.raises(ValueError):
        oracle_search(db, query_from_embedding(0.0, 1.0, s.codebook[0][:4], 30.0))


def test_saved_files_load_without_pickle(synth, tmp_path):
    s, _db, index = synth
    files = index_save(index, tmp_path / "idx")
    assert {f.rsplit(".", 1)[1] for f in files} <= {"npy", "faiss", "json"}
    for f in files:
        if f.endswith(".npy"):
            assert np.load(tmp_path / "idx" / f, allow_pickle=False).dtype != object
    loaded = index_load(tmp_path / "idx", mmap=True)
    q, poses = synthetic_queries(s.amplitude, s.frequency, s.pose, 5, fps=30.0, scaled=False,
                                 seed=23)
    for query, pose in zip(q, poses):
        a = search_one(index, query, pose)
        b = search_one(loaded, query, pose)
        assert a.frame == b.frame and a.cost == b.cost


def test_an_index_of_another_format_is_refused_with_a_reindex_hint(synth, tmp_path):
    import json

    _, _, index = synth
    index_save(index, tmp_path)
    meta = json.loads((tmp_path / "matching.json").read_text())
    meta["format_version"] -= 1  # the float32 index of earlier bundles
    (tmp_path / "matching.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"format \d+, this phasematch reads \d+.*reindex"):
        index_load(tmp_path)


def test_the_index_codes_differ_from_y_by_at_most_the_code_error(synth):
    """The IVF holds y as fp16 codes: each index distance's bound takes off code_error,
    which must cover every window's rounding (the exact search's proof rests on it). The
    codes are y padded with zeros to a multiple of 8 coordinates (faiss's 8-lane scan)."""
    import faiss

    _, _, index = synth
    for name, mi in index.modes.items():
        members = _list_members(index, mi)
        width = mi.centroids.shape[1]
        assert mi.ivf.d % 8 == 0 and width <= mi.ivf.d < width + 8, name
        inv, most = mi.ivf.invlists, 0.0
        for lst, rows in enumerate(members):
            size = inv.list_size(lst)
            assert size == len(rows)
            if size:
                codes = np.array(faiss.rev_swig_ptr(inv.get_codes(lst), size * inv.code_size))
                decoded = mi.ivf.sq.decode(codes.reshape(size, inv.code_size))
                assert not decoded[:, width:].any(), name  # the padding: zeros, exactly
                most = max(most, float(np.sqrt(np.square(decoded[:, :width] - rows).sum(1).max())))
        assert 0 < most <= mi.code_error * (1 + 1e-3) + 1e-9, name
        assert mi.code_error < 1e-3 * mi.norm_max, name  # fp16: about 2^-11 of |y|


def test_a_mode_index_refuses_an_ivf_of_another_width(synth):
    """An IVF whose vectors are not the lists' coordinates padded to a multiple of 8 (a
    bundle's .faiss file from another index) is refused where it is loaded."""
    import dataclasses

    import faiss

    _, _, index = synth
    mi = index.modes["cycle"]
    wide = mi.ivf.d + 8
    other = faiss.IndexIVFScalarQuantizer(faiss.IndexFlatL2(wide), wide, mi.ivf.nlist,
                                          faiss.ScalarQuantizer.QT_fp16)
    with pytest.raises(ValueError, match=f"IVF has {wide} dimensions"):
        dataclasses.replace(mi, ivf=other)
    assert dataclasses.replace(mi, ivf=mi.ivf).ivf is mi.ivf  # its own is accepted


def test_every_inverted_list_holds_its_ids_ascending(synth, tmp_path):
    """The frequency range selector bisects each list (IDSelectorRange assume_sorted)."""
    import faiss

    _, _, index = synth
    index_save(index, tmp_path)
    for built in (index, index_load(tmp_path, mmap=True)):
        for mi in built.modes.values():
            inv = mi.ivf.invlists
            for lst in range(mi.ivf.nlist):
                n = inv.list_size(lst)
                if n > 1:
                    ids = faiss.rev_swig_ptr(inv.get_ids(lst), n)
                    assert np.all(np.diff(ids) > 0), f"list {lst} of a {mi.scaled} index"


@pytest.fixture(scope="module")
def synth_bounded(synth):
    """The synthetic database's index with a bounded pose term: 4.0 is below the pose cost
    of most random start poses (about 2 * 63 * lambda1), so the bound often decides."""
    s, db, _ = synth
    return s, db, build_index(db, MatchConfig(max_pose_cost=4.0))


@pytest.mark.parametrize("exact", [True, False], ids=["exact", "server"])
def test_a_bounded_pose_term_keeps_the_index_equal_to_the_oracle(synth, synth_bounded, exact):
    s, db, index = synth_bounded
    queries, poses = synthetic_queries(s.amplitude, s.frequency, s.pose, 80, fps=30.0, seed=31)
    config = MatchConfig(max_pose_cost=4.0)
    moved = 0
    for q, pose in zip(queries, poses):
        want = oracle_search(db, q, pose, config)
        plain = oracle_search(db, q, pose, config, screen=False)
        assert plain.frame == want.frame and plain.cost == pytest.approx(want.cost)
        assert want.pose_cost <= 4.0
        got = search_one(index, q, pose, EXACT if exact else None)
        assert got.frame == want.frame and got.cost == pytest.approx(want.cost, rel=1e-9)
        moved += want.frame != oracle_search(db, q, pose).frame
    assert moved >= 10  # the bound changes answers: the test can tell
    many = search(index, queries[:20], poses[:20])
    assert [m.frame for m in many] == [oracle_search(db, q, p, config).frame
                                       for q, p in zip(queries[:20], poses[:20])]


def test_a_bounded_pose_term_costs_each_window_at_most_the_bound(synth):
    s, db, _ = synth
    q, poses = synthetic_queries(s.amplitude, s.frequency, s.pose, 1, fps=30.0, seed=9)
    free = cost_terms(q[0], poses[0], db.cycle.vectors[:500], db.pose[:500], db.frequency[:500],
                      MatchConfig())[1]
    cap = float(np.median(free))
    bounded = cost_terms(q[0], poses[0], db.cycle.vectors[:500], db.pose[:500],
                         db.frequency[:500], MatchConfig(max_pose_cost=cap))[1]
    np.testing.assert_array_equal(bounded, np.minimum(free, cap))
    assert (free > cap).any() and (free < cap).any()
    with pytest.raises(ValueError, match="max_pose_cost"):
        MatchConfig(max_pose_cost=-1.0)


def _idle_and_walk_database(fps: float = 30.0):
    """A lying clip (near-zero amplitude, one pose far from every walking pose) and walking
    clips (one code at 1 Hz, poses that follow the phase), as the real dog database has."""
    rng = np.random.default_rng(4)
    walk_amp = rng.normal(size=(10, 2)) / np.sqrt(2)
    n, clips = 400, 4
    phase = np.concatenate([np.zeros(n)] + [(rng.uniform() + np.arange(n) / fps) % 1.0
                                           for _ in range(clips)])
    amplitude = np.concatenate([np.full((n, 10, 2), 0.02)] + [np.broadcast_to(walk_amp, (n, 10, 2))
                                                             for _ in range(clips)])
    # the lying clip reads a frequency within the walk's ratio, as the real lying dog's does
    frequency = np.concatenate([np.full(n, 1.2)] + [np.full(n, 1.0)] * clips)
    pose_axes = rng.normal(size=(4, 63))
    a = 2 * np.pi * phase[n:]
    walking = np.stack([np.cos(a), np.sin(a), np.cos(2 * a), np.sin(2 * a)], 1) @ pose_axes
    lying = np.full((n, 63), 6.0) + 0.05 * rng.normal(size=(n, 63))
    pose = np.concatenate([lying, walking]).astype(np.float32)
    starts = np.arange(clips + 1) * n
    db = build_database(manifold_point(phase, amplitude), frequency, pose, starts,
                        np.full(clips + 1, n), fps)
    return db, walk_amp


def _stream(index, db, walk_amp, fps: float = 30.0, idle_s: float = 2.0, walk_s: float = 4.0):
    """The replay loop on the matching layer: a source idle for idle_s then walking at 1 Hz;
    each query at the frame where the last segment ended, with the start pose of the
    database frame after it (the first without one). (source frame, clip) per segment."""
    n_idle, n = int(idle_s * fps), int((idle_s + walk_s) * fps)
    walk = np.arange(n) >= n_idle
    phase = np.where(walk, (np.arange(n) - n_idle) / fps, 0.0) % 1.0
    amplitude = np.where(walk[:, None, None], walk_amp[None], 0.02)
    frequency = np.full(n, 1.0)
    out, frame, pose = [], 0, None
    while frame < n:
        q = query_from_sequence(phase, frequency, amplitude, fps, frame)
        m = search_one(index, q, pose, EXACT)
        out.append((frame, int(np.searchsorted(db.clip_starts, m.frame, side="right") - 1)))
        nxt = min(round(m.frame + len(m.frames) * m.rate), len(db.pose) - 1)
        pose, frame = db.pose[nxt], frame + len(m.frames)
    return out, n_idle


def test_a_stream_that_starts_idle_reaches_a_walking_clip_within_one_cycle_of_the_walk():
    """The start-pose trap: with the paper's unbounded pose term the lying clip's pose keeps
    the stream in it after the source walks; with the bound it leaves within one cycle."""
    db, walk_amp = _idle_and_walk_database()
    trapped, n_idle = _stream(build_index(db, MatchConfig()), db, walk_amp)
    assert trapped[0][1] == 0  # idle source: the lying clip
    assert all(clip == 0 for _, clip in trapped)  # the paper's cost never leaves it
    freed, n_idle = _stream(build_index(db, MatchConfig(max_pose_cost=2.0)), db, walk_amp)
    assert freed[0][1] == 0
    first_walk = min(f for f, clip in freed if clip > 0)
    assert n_idle <= first_walk <= n_idle + 30  # one cycle at 1 Hz, 30 fps
    assert all(clip > 0 for f, clip in freed if f >= first_walk)  # and it stays walking


# ----------------------------------------------------------------------------- the policy


def _weak_policy():
    """A policy that reads an eighth of the lists, k 2 and no walk: it misses often."""
    weak = DEFAULT_POLICY
    for scaled, posed in MODES.values():
        m = DEFAULT_POLICY.mode(scaled, posed)
        weak = weak.with_mode(scaled, posed, replace(
            m, near=m.near // 8, nprobe=max(1, m.nprobe // 8), max_probe=m.max_probe // 8,
            by_bound=m.by_bound // 8, k=2, walk=0))
    return weak


def _sources(s):
    other = synthetic_database(3000, fps=30.0, seed=4)
    return {"same": QuerySource(s.phase, s.frequency, s.amplitude, np.zeros(s.phase.size),
                                s.fps),
            "other": QuerySource(other.phase, other.frequency, other.amplitude,
                                 np.zeros(other.phase.size), other.fps)}


def _calibrates(index, samples):
    weak = _weak_policy()
    before = [agreement(index, q, p, replace(weak, oracle_fallback=False), filters=f)
              for q, p, f in samples.values()]
    assert min(b["agreement"] for b in before) < 0.99  # calibration has work to do
    policy, report = calibrate(index, samples, start=weak)
    for name, (queries, poses, filters) in samples.items():
        r = report["modes"][name]
        assert r["met"] and r["steps"] > 0, (name, r)
        again = agreement(index, queries, poses, replace(policy, oracle_fallback=False),
                          filters=filters)
        assert again["agreement"] >= 0.99 and again["worst_excess"] <= 0.01, name
        assert policy.mode(*MODES[name]).nprobe > 1
    assert policy.oracle_fallback and not policy.exact  # how callers search is theirs
    return report


def test_calibration_reads_more_of_the_index_until_it_agrees_with_the_oracle(synth):
    """From a policy that misses often, calibrate grows each mode's numbers until at least
    99% of the server path's answers are the oracle's and none costs 1% more, on queries of
    two sources (the database's own character and another at another frame rate)."""
    s, _db, index = synth
    samples = sample_queries(index, _sources(s), 60, seed=3)
    assert {name: len(q) for name, (q, _, _) in samples.items()} == dict.fromkeys(MODES, 120)
    assert all(f is None for _, _, filters in samples.values() for f in filters)  # no tags
    report = _calibrates(index, samples)
    assert all(r["filtered"] == 0 for r in report["modes"].values())


def test_calibration_on_a_tagged_database_checks_filtered_queries_too(synth_controls):
    """With tags, every other calibration query carries a filter (a tag required or
    excluded), and the calibrated policy agrees with the filtered oracle as well."""
    s, db, index = synth_controls
    assert calibration_filters(db) == [WALK, NOT_WALK, TagFilter(frozenset({"left"})),
                                       TagFilter(excluded=frozenset({"left"}))]
    samples = sample_queries(index, _sources(s), 60, seed=5)
    for _, _, filters in samples.values():
        assert all(f is None for f in filters[::2]) and all(filters[1::2])
        assert set(filters[1::2]) <= set(calibration_filters(db))
    report = _calibrates(index, samples)
    assert all(r["filtered"] == 60 for r in report["modes"].values())


def test_calibration_queries_carry_their_frames_side_and_agree_with_the_sided_oracle(
        synth_side):
    """With the side term on, a calibration query carries its source frame's side (none
    where the frame has none), and the calibrated policy agrees with the oracle on them."""
    s, phase, _db, index = synth_side
    sources = _sources(s)
    sources["same"] = replace(sources["same"], side=phase)
    samples = sample_queries(index, sources, 60, seed=3)
    for queries, _, _ in samples.values():
        sides = np.array([np.nan if q.side is None else q.side for q in queries])
        own, other = sides[:60], sides[60:]
        assert np.isnan(other).all()  # that source has no sides
        assert 0.7 < np.isfinite(own).mean() < 1.0 and np.isin(own[np.isfinite(own)], phase).all()
    _calibrates(index, samples)


def test_the_calibrated_policy_is_saved_and_an_index_without_one_loads_the_defaults(
        synth, tmp_path):
    import json

    s, _db, index = synth
    grown = replace(DEFAULT_POLICY, cycle=DEFAULT_POLICY.cycle.grown(index.modes["cycle"].ivf.nlist))
    calibrated = replace(index, policy=grown, calibration={"modes": {"cycle": {"met": True}}})
    index_save(calibrated, tmp_path / "new")
    loaded = index_load(tmp_path / "new")
    assert loaded.policy == grown and loaded.calibration == calibrated.calibration
    meta_path = tmp_path / "new" / "matching.json"
    meta = json.loads(meta_path.read_text())
    del meta["policy"], meta["calibration"]  # as an index from before calibration
    meta_path.write_text(json.dumps(meta))
    old = index_load(tmp_path / "new")
    assert old.policy == DEFAULT_POLICY and old.calibration is None
    q, poses = synthetic_queries(s.amplitude, s.frequency, s.pose, 5, fps=30.0, seed=29)
    assert [m.frame for m in search(old, q, poses)] == [m.frame for m in search(index, q, poses)]
    meta["policy"] = {"cycle": {"near": 1}}
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="matching.json: search policy"):
        index_load(tmp_path / "new")


def test_a_policy_refuses_numbers_it_cannot_search_with():
    with pytest.raises(ValueError, match="nprobe"):
        ModePolicy(near=4, nprobe=0, max_probe=4, k=4, by_bound=0, walk=0)
    with pytest.raises(ValueError, match="walk"):
        ModePolicy(near=4, nprobe=1, max_probe=4, k=4, by_bound=0, walk=-1)
    assert SearchPolicy.from_dict(DEFAULT_POLICY.to_dict()) == DEFAULT_POLICY


def test_the_cost_layout_covers_every_coordinate_and_its_breakdown_adds_up(synth, synth_speed):
    """The table of terms sizes the windows and the index's vectors, and an answer's cost
    breakdown is its terms with their sum as the total (a wrong total is refused)."""
    s, speed, db, index = synth_speed
    for scaled in (True, False):
        layout = db.layout(scaled, index.config)
        assert [t.name for t in layout.terms] == ["phase", "speed", "pose", "frequency", "bias",
                                                  "side"]
        assert layout.window_size == db.windows(scaled).vectors.shape[1]
        assert layout.term("speed").size == 1 and layout.term("speed").weight == 4.0
        name = ("cycle" if scaled else "fixed") + "_pose"
        assert index.modes[name].mean.size == layout.window_size + layout.term("pose").size
    plain = synth[1].layout(True)
    assert plain.term("speed").size == 0 and plain.window_part("speed") == slice(160, 160)
    q, poses = synthetic_queries(s.amplitude, s.frequency, s.pose, 3, fps=30.0,
                                 config=db.window_config, seed=8, speed=speed)
    m = oracle_search(db, q[0], poses[0])
    costs = db.layout(True).breakdown(m)
    assert costs["speed"] > 0 and costs["total"] == m.cost
    assert "bias" not in costs and "side" not in costs  # (reported where a database has them)
    m.speed_cost += 1.0
    with pytest.raises(ValueError, match="do not add up"):
        db.layout(True).breakdown(m)


# ----------------------------------------------------------------------------- controls
# A database's controls (controls.py): tags, biases, blocked and excluded frames, a
# continuing bias; a request's tag filter.  Frames 1000-1599 are blocked, 3000-3299
# excluded; tag bit 0 ("walk") is on about half the frames, bit 1 ("left") on a third.

BLOCKED, EXCLUDED = slice(1000, 1600), slice(3000, 3300)
WALK, NOT_WALK = TagFilter(frozenset({"walk"})), TagFilter(excluded=frozenset({"walk"}))
BOTH = TagFilter(frozenset({"walk", "left"}))


def _controls(n: int, seed: int = 0, *, bias: bool = True, ranges: bool = True,
              continuing_bias: float = 0.3) -> FrameControls:
    rng = np.random.default_rng(seed)
    tags = np.where(rng.random(n) < 0.5, 1, 0).astype(np.uint64)
    tags |= np.where(rng.random(n) < 0.3, 2, 0).astype(np.uint64)
    b = np.where(rng.random(n) < 0.2, rng.normal(0.0, 0.5, n), 0.0) if bias else np.zeros(n)
    blocked, excluded = np.zeros(n, bool), np.zeros(n, bool)
    if ranges:
        blocked[BLOCKED] = True
        excluded[EXCLUDED] = True
    return FrameControls(("walk", "left"), tags, b, blocked, excluded,
                         continuing_bias=continuing_bias)


@pytest.fixture(scope="module")
def synth_controls(synth):
    s = synth[0]
    db = build_database(s.manifold, s.frequency, s.pose, s.clip_starts, s.clip_lengths, s.fps,
                        controls=_controls(s.phase.size))
    return s, db, build_index(db)


def _own_query(db, frame: int, scaled: bool = True) -> Query:
    """The database's own window at frame as a query: that window costs only lambda2."""
    w = db.windows(scaled)
    return Query(window=w.vectors[frame].copy(), frequency=float(db.frequency[frame]),
                 frames=float(w.frames[frame]), scaled=scaled)


def _touched(m) -> np.ndarray:
    """The frames a match's playback interpolates, and the one after it."""
    f = np.asarray(m.frames)
    return np.unique(np.concatenate([np.floor(f), np.ceil(f), [np.ceil(f[-1] + m.rate)]]))


def test_a_database_without_controls_answers_as_before_to_the_bit(synth):
    """Controls that change nothing (tags, but no bias, range or filter) leave the index's
    codes and every answer bit-identical to a database built without controls."""
    import faiss

    s, _, index = synth
    ctl = _controls(s.phase.size, bias=False, ranges=False, continuing_bias=0.0)
    tagged = build_database(s.manifold, s.frequency, s.pose, s.clip_starts, s.clip_lengths,
                            s.fps, controls=ctl)
    other = build_index(tagged)
    for name, mi in index.modes.items():
        mj = other.modes[name]
        assert not mj.bias_axis and mj.mean.size == mi.mean.size
        for lst in range(0, mi.ivf.nlist, 7):
            n = mi.ivf.invlists.list_size(lst)
            assert n == mj.ivf.invlists.list_size(lst)
            codes = [faiss.rev_swig_ptr(m.ivf.invlists.get_codes(lst), n * m.ivf.code_size)
                     for m in (mi, mj)]
            assert np.array_equal(*codes), (name, lst)
    for scaled in (True, False):
        queries, poses = synthetic_queries(s.amplitude, s.frequency, s.pose, 40, fps=30.0,
                                           scaled=scaled, seed=51)
        for pp in (poses, None):
            for policy in (EXACT, None):
                a, b = search(index, queries, pp, policy), search(other, queries, pp, policy)
                assert [(m.frame, m.cost, m.phase_cost, m.pose_cost) for m in a] == [
                    (m.frame, m.cost, m.phase_cost, m.pose_cost) for m in b]
                assert all(m.bias_cost == 0.0 and not m.continued for m in b)


def test_blocked_frames_never_start_a_segment_but_are_played_through(synth_controls):
    _, db, index = synth_controls
    blocked = np.arange(BLOCKED.start, BLOCKED.stop)
    inside = _own_query(db, 1300)  # a blocked window: without the block, its own answer
    for m in (oracle_search(db, inside), search_one(index, inside, None, EXACT),
              search_one(index, inside)):
        assert m.frame not in blocked
    before = next(k for k in range(BLOCKED.start - 1, 0, -1)
                  if db.cycle.valid[k] and db.controls.bias[k] == 0
                  and k + db.cycle.frames[k] > BLOCKED.start + 2)
    q = _own_query(db, before)
    for m in (oracle_search(db, q), search_one(index, q, None, EXACT), search_one(index, q)):
        assert m.frame == before and np.isin(_touched(m), blocked).any()  # played through
    assert index.modes["cycle"].ivf.ntotal == int(db.starts(True).sum())
    assert not db.starts(True)[blocked].any() and db.cycle.valid[blocked].any()


def test_excluded_frames_are_never_started_nor_played(synth_controls):
    s, db, index = synth_controls
    excluded = np.arange(EXCLUDED.start, EXCLUDED.stop)
    for scaled in (True, False):
        w = db.windows(scaled)
        k = np.arange(w.valid.size)
        covers = (k <= EXCLUDED.stop - 1) & (np.ceil(k + w.frames) >= EXCLUDED.start)
        assert not w.valid[covers].any()
        queries = synthetic_queries(s.amplitude, s.frequency, s.pose, 60, fps=30.0,
                                    scaled=scaled, seed=53)[0]
        queries += [_own_query(db, f, scaled) for f in (2990, 3100, 3299)]
        for m in search(index, queries, None, EXACT) + search(index, queries):
            assert not np.isin(_touched(m), excluded).any(), m.frame


def test_a_negative_bias_wins_a_near_tie(synth):
    """A query's best window and the best of another stretch of motion (over a second
    away), a near tie: a bias on the runner-up below minus the gap makes it the answer of
    the oracle and the index alike; above, it does not."""
    s, db, _ = synth
    q = synthetic_queries(s.amplitude, s.frequency, s.pose, 10, fps=30.0, seed=57)[0][2:3]
    ranked = top_k(db, q[0], None, 40)
    first = ranked[0]
    second = next(m for m in ranked if abs(m.frame - first.frame) > 60)
    gap = second.cost - first.cost
    assert 0 < gap < 0.02 * first.cost  # a near tie
    for factor, winner in ((-1.5, second.frame), (-0.5, first.frame)):
        bias = np.zeros(s.phase.size)
        bias[second.frame] = factor * gap
        none = FrameControls.none(s.phase.size)
        biased = build_database(s.manifold, s.frequency, s.pose, s.clip_starts,
                                s.clip_lengths, s.fps, controls=FrameControls(
                                    (), none.tags, bias, none.blocked, none.excluded))
        answers = [oracle_search(biased, q[0]), oracle_search(biased, q[0], screen=False),
                   top_k(biased, q[0], None, 1)[0]]
        if winner == second.frame:  # (one index: the build is the test's time)
            index = build_index(biased)
            assert index.modes["cycle"].bias_axis and index.modes["cycle"].bias_min < 0
            answers += [search_one(index, q[0], None, EXACT), search_one(index, q[0])]
        for m in answers:
            assert m.frame == winner
            assert m.bias_cost == (factor * gap if winner == second.frame else 0.0)
            assert m.cost == pytest.approx(m.phase_cost + m.speed_cost + m.pose_cost
                                           + m.frequency_cost + m.bias_cost, rel=1e-12)


def test_required_and_excluded_tags_are_respected(synth_controls):
    s, db, index = synth_controls
    tags = db.controls.tags
    queries, poses = synthetic_queries(s.amplitude, s.frequency, s.pose, 60, fps=30.0, seed=59)
    plain = search(index, queries, poses)
    for tag_filter, passes in ((WALK, lambda t: t & 1), (NOT_WALK, lambda t: not t & 1),
                               (BOTH, lambda t: t & 3 == 3)):
        filters = [tag_filter] * len(queries)
        for policy in (EXACT, None):
            got = search(index, queries, poses, policy, filters=filters)
            assert all(passes(int(tags[m.frame])) for m in got)
        assert sum(a.frame != b.frame for a, b in zip(plain, got)) >= 10  # the filter matters
        assert all(passes(int(tags[m.frame])) for m in top_k(db, queries[0], poses[0], 10,
                                                            tag_filter=tag_filter))
    assert search(index, queries[:5], poses[:5], filters=[TagFilter()] * 5)[0].frame == \
        plain[0].frame  # an empty filter is no filter


def test_a_filter_that_leaves_nothing_raises_no_candidate_naming_it(synth_controls):
    s, db, index = synth_controls
    q, poses = synthetic_queries(s.amplitude, s.frequency, s.pose, 1, fps=30.0, seed=61)
    never = TagFilter(frozenset({"walk"}), frozenset({"walk"}))
    for call in (lambda: search(index, q, poses, filters=[never]),
                 lambda: search(index, q, poses, EXACT, filters=[never]),
                 lambda: oracle_search(db, q[0], poses[0], tag_filter=never),
                 lambda: top_k(db, q[0], poses[0], 3, tag_filter=never)):
        with pytest.raises(NoCandidate, match=r"tag filter \(required walk; excluded walk\)"):
            call()
    assert issubclass(NoCandidate, ValueError)
    with pytest.raises(ValueError, match="unknown tag 'run'.*walk, left"):
        search(index, q, poses, filters=[TagFilter(frozenset({"run"}))])
    with pytest.raises(ValueError, match="1 queries but 2 filters"):
        search(index, q, poses, filters=[None, None])


def test_the_continuing_bias_keeps_a_stream_on_its_segment_within_c(synth_controls):
    """Every answer but the continuing frame's pays c = 0.3: a continuing frame within c of
    the best is kept (even when blocked), one beyond c is not, and the best then pays c."""
    s, db, index = synth_controls
    c = db.controls.continuing_bias
    q = synthetic_queries(s.amplitude, s.frequency, s.pose, 1, fps=30.0, seed=71)[0][0]
    ranked = top_k(db, q, None, db.frequency.size)
    best = ranked[0]
    near = next(m for m in ranked[1:] if 0.2 * c < m.cost - best.cost < 0.8 * c)
    far = next(m for m in ranked[1:] if m.cost - best.cost > 1.2 * c)
    blocked = next(f for f in range(BLOCKED.start, BLOCKED.stop) if db.cycle.valid[f])
    on_blocked = _own_query(db, blocked)  # the blocked window's own: it is the optimum
    for query, frame in ((q, near.frame), (q, far.frame), (q, blocked),
                         (q, EXCLUDED.start + 10), (on_blocked, blocked)):
        own = oracle_search(db, query, continuing=frame, screen=False)
        answers = [oracle_search(db, query, continuing=frame),
                   top_k(db, query, None, 1, continuing=frame)[0]]
        for policy in (EXACT, None):
            answers += search(index, [query], None, policy, continuing=[frame])
        for m in answers:
            assert (m.frame, m.cost, m.continued) == (own.frame, own.cost, own.continued)
    kept = oracle_search(db, q, continuing=near.frame)
    assert kept.frame == near.frame and kept.continued and kept.cost == near.cost
    left = oracle_search(db, q, continuing=far.frame)
    assert left.frame == best.frame and not left.continued
    assert left.cost == best.cost + c and left.bias_cost == best.bias_cost + c
    assert db.layout(True).breakdown(left)["bias"] == left.bias_cost
    assert oracle_search(db, on_blocked).frame != blocked  # a blocked frame never starts...
    assert oracle_search(db, on_blocked, continuing=blocked).continued  # ...but continues
    assert oracle_search(db, q, continuing=EXCLUDED.start + 10).frame == best.frame
    assert oracle_search(db, q, continuing=best.frame).continued  # the best continues anyway
    with pytest.raises(ValueError, match="continuing frame"):
        search(index, [q], continuing=[db.frequency.size])


@pytest.mark.parametrize("scaled", [True, False])
@pytest.mark.parametrize("posed", [True, False])
@pytest.mark.parametrize(("exact", "seed"), [(True, 63), (False, 67)], ids=["exact", "server"])
def test_with_controls_the_index_answers_the_oracles_optimum(synth_controls, scaled, posed,
                                                             exact, seed):
    """Biases, blocked and excluded frames, tag filters and continuing frames: the exact
    policy always answers the oracle's optimum, the server's on >= 99% of queries."""
    s, db, index = synth_controls
    queries, poses = synthetic_queries(s.amplitude, s.frequency, s.pose, 120, fps=30.0,
                                       scaled=scaled, seed=seed)
    rng = np.random.default_rng(seed)
    filters = [(None, WALK, NOT_WALK, BOTH)[i % 4] for i in range(len(queries))]
    continuing = [int(rng.integers(db.frequency.size)) if i % 3 == 0 else None
                  for i in range(len(queries))]
    pp = list(poses) if posed else None
    report = agreement(index, queries, pp, EXACT if exact else None, filters=filters,
                       continuing=continuing)
    assert report["agreement"] == 1.0 if exact else report["agreement"] >= 0.99
    assert report["worst_excess"] <= (1e-9 if exact else 0.01)
    if exact:
        got = search(index, queries, pp, EXACT, filters=filters, continuing=continuing)
        for q, p, f, c, m in zip(queries, pp or [None] * len(queries), filters, continuing, got):
            want = oracle_search(db, q, p, tag_filter=f, continuing=c)
            assert (m.frame, m.cost, m.continued) == (want.frame, want.cost, want.continued)


def test_a_filters_lists_count_only_its_ids(synth_controls):
    """The first round's counts: a filter's subset counts, per list, its ids below any id
    as a count over the keys of its members does."""
    _, db, index = synth_controls
    rng = np.random.default_rng(7)
    for name in ("cycle", "fixed_pose"):
        mi = index.modes[name]
        ids = mi.subset(WALK, db.controls)
        n, lists = mi.frame.size, np.arange(mi.ivf.nlist)
        member = (db.controls.tags[mi.frame] & 1).astype(bool)
        keys = mi.keys[member[mi.keys % n]]
        assert ids.total == member.sum() and ids.total < n
        assert np.array_equal(ids.sizes, np.bincount(keys // n, minlength=mi.ivf.nlist))
        assert mi.subset(WALK, db.controls) is ids  # cached
        if mi.scaled:
            for x in [0, 1, n - 1, n, ids.cell, ids.cell + 1, *rng.integers(0, n, 20)]:
                want = keys.searchsorted(lists * n + x) - keys.searchsorted(lists * n)
                assert np.array_equal(ids.count_below(int(x), lists), want), (name, x)
                assert ids.in_range(0, int(x)) == member[:x].sum()


def test_controls_are_saved_and_an_index_without_them_loads_with_none(synth, synth_controls,
                                                                       tmp_path):
    s, db, index = synth_controls
    files = index_save(index, tmp_path / "ctl")
    assert "controls_bias.npy" in files
    loaded = index_load(tmp_path / "ctl", mmap=True)
    ctl = loaded.database.controls
    assert ctl.tag_names == ("walk", "left") and ctl.continuing_bias == 0.3
    assert np.array_equal(ctl.bias, db.controls.bias)
    assert np.array_equal(ctl.excluded, db.controls.excluded)
    queries, poses = synthetic_queries(s.amplitude, s.frequency, s.pose, 20, fps=30.0, seed=69)
    filters, cont = [WALK, None] * 10, [None, 400] * 10
    for policy in (EXACT, None):
        a = search(index, queries, poses, policy, filters=filters, continuing=cont)
        b = search(loaded, queries, poses, policy, filters=filters, continuing=cont)
        assert [(m.frame, m.cost) for m in a] == [(m.frame, m.cost) for m in b]
    plain = index_save(synth[2], tmp_path / "plain")
    assert not any(f.startswith("controls") for f in plain)
    assert index_load(tmp_path / "plain").database.controls.is_none()


@pytest.mark.parametrize("posed", [True, False])
def test_a_far_query_reads_the_lists_whose_bound_is_below_its_best(synth, posed):
    """Fixed-length windows far from the data (three times a database window): the first
    round of a policy that reads the two nearest lists and the one of least bound misses
    the optimum, and the lists beyond them whose bound is below the best found are read in
    later rounds, so the server's path (no oracle) answers the optimum."""
    s, _db, index = synth
    queries, poses = synthetic_queries(s.amplitude, s.frequency, s.pose, 40, fps=30.0,
                                       scaled=False, seed=71)
    far = [replace(q, window=(3.0 * q.window).astype(np.float32)) for q in queries]
    nlist = index.modes["fixed_pose" if posed else "fixed"].ivf.nlist
    narrow = ModePolicy(near=2, nprobe=1, max_probe=nlist, k=4, by_bound=1, walk=0)
    policy = replace(DEFAULT_POLICY, fixed=narrow, fixed_pose=narrow, oracle_fallback=False)
    starts = poses if posed else None
    report = agreement(index, far, starts, policy)
    assert report["agreement"] == 1.0 and report["fallbacks"] == 0, report
