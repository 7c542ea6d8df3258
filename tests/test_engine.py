"""The engine: a loaded bundle that embeds posted windows and answers what to play."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from phasematch.bundle import BundleError, read_manifest, write_manifest
from phasematch.engine import Engine, MatchRequest, MatchRequestError, resample_positions
from phasematch.matching import DEFAULT_POLICY


def test_a_window_posted_at_another_fps_is_resampled_to_the_characters(engine, biped):
    """The same motion at 60 fps (each 30 fps frame and the midpoints between them) gives
    the answer of the 30 fps window: resampling ends on the last frame and takes every
    second frame back."""
    window = biped[20:53]
    twice = np.empty((2 * len(window) - 1, *window.shape[1:]))
    twice[0::2], twice[1::2] = window, (window[:-1] + window[1:]) / 2
    native = engine.match("biped", "quad", window, 30.0)
    posted = engine.match("biped", "quad", twice, 60.0)
    assert native.results[0].clip == posted.results[0].clip
    assert native.results[0].frame == posted.results[0].frame
    assert native.results[0].cost["total"] == pytest.approx(posted.results[0].cost["total"],
                                                            rel=1e-6)
    # at a rate that is not a multiple: a linear motion stays exactly linear
    line = np.linspace(0, 1, 50)[:, None, None] * np.ones((1, 3, 3))
    out = resample_positions(line, 50.0, 30.0)
    np.testing.assert_allclose(out[-1], line[-1])
    np.testing.assert_allclose(np.diff(out[:, 0, 0]), 1 / 49 * 50 / 30, rtol=1e-9)


def test_answering_many_requests_at_once_answers_each_as_alone(engine, biped):
    """The server's round: mixed databases, k and starts, one call; every answer is the
    request's own."""
    requests = []
    for i, end in enumerate(range(40, 100, 6)):
        tail = engine.window_tail("biped", biped[end - 32:end + 1], 30.0)
        database = "quad" if i % 3 else "biped"
        start = (1, 5.0) if i % 2 else None
        requests.append(MatchRequest("biped", database, tail, start, k=3 if i % 4 == 0 else 1))
    together = engine.answer_many(requests)
    assert len({r.database for r in requests}) == 2 and not any(
        isinstance(a, Exception) for a in together)
    for request, answer in zip(requests, together):
        alone = engine.answer_many([request])[0]
        # (the encoder's float arithmetic on a batch may differ from one window's in the
        # last bits: the same windows, costs equal to 1e-6)
        assert [(r.clip, r.frame) for r in answer.results] == [
            (r.clip, r.frame) for r in alone.results]
        for a, b in zip(answer.results, alone.results):
            assert a.cost["total"] == pytest.approx(b.cost["total"], rel=1e-6)
        assert answer.pose_used == (request.start is not None)
        assert answer.timings["batch"] == sum(r.character == "biped" for r in requests)


def test_k_results_are_best_first_and_the_first_is_the_single_answer(engine, biped):
    one = engine.match("biped", "quad", biped[40:73], 30.0)
    three = engine.match("biped", "quad", biped[40:73], 30.0, k=3)
    costs = [r.cost["total"] for r in three.results]
    assert len(costs) == 3 and costs == sorted(costs)
    assert (three.results[0].clip, three.results[0].frame) == (one.results[0].clip,
                                                               one.results[0].frame)
    for r in three.results:
        assert r.cost["total"] == pytest.approx(r.cost["phase"] + r.cost["speed"]
                                                + r.cost["pose"] + r.cost["frequency"])


@pytest.mark.parametrize(("change", "code", "detail"), [
    (lambda w: w[:0], "too_few_frames", "need at least one frame, got 0"),
    (lambda w: w[:, :3], "bad_shape", ("positions must be frames x {J} joints x 3 for 'biped', "
                                       "got 33x3x3")),
    (lambda w: np.where(np.arange(len(w))[:, None, None] == 4, np.nan, w), "not_finite",
     "positions contain NaN or infinity"),
])
def test_a_window_the_engine_cannot_use_is_refused_with_what_is_wrong(engine, biped, change,
                                                                       code, detail):
    joints = engine.character("biped").skeleton.n_joints
    with pytest.raises(MatchRequestError) as refused:
        engine.match("biped", "quad", change(biped[40:73]), 30.0)
    assert refused.value.code == code and refused.value.detail == detail.format(J=joints)


def test_a_start_outside_its_clip_is_refused_naming_the_clip(engine, biped):
    clip = engine.database("quad").clips[0]
    with pytest.raises(MatchRequestError) as refused:
        engine.match("biped", "quad", biped[40:73], 30.0, start=(0, clip.frames + 3.0))
    assert refused.value.code == "bad_frame"
    assert refused.value.detail == (f"frame {clip.frames + 3.0} is outside clip {clip.name!r} "
                                    f"(0..{clip.frames - 1})")


def test_a_bundle_from_before_calibration_loads_with_the_default_policy(engine, tiny_bundle,
                                                                         tmp_path, biped):
    """An index whose matching.json has no policy (built before calibration existed) loads
    and answers with DEFAULT_POLICY; the calibrated bundle has its own."""
    old = tmp_path / "old"
    shutil.copytree(tiny_bundle, old)
    for name in ("biped", "quad"):
        path = old / "databases" / name / "matching" / "matching.json"
        meta = json.loads(path.read_text())
        del meta["policy"], meta["calibration"]
        path.write_text(json.dumps(meta))
    manifest = read_manifest(old)
    write_manifest(old, {k: v for k, v in manifest.items() if k not in ("files", "bundle_hash")})
    loaded = Engine(old)
    assert loaded.database("quad").index.policy == DEFAULT_POLICY
    assert loaded.database("quad").index.calibration is None
    assert engine.database("quad").index.calibration is not None
    answer = loaded.match("biped", "quad", biped[40:73], 30.0)
    assert answer.results and answer.results[0].cost["total"] > 0


def _rewritten(tiny_bundle, root, change) -> Path:
    shutil.copytree(tiny_bundle, root)
    change(root)
    manifest = read_manifest(root)
    write_manifest(root, {k: v for k, v in manifest.items() if k not in ("files", "bundle_hash")})
    return root


def test_a_bundle_without_footfalls_plays_at_one_rate_and_bad_footfalls_are_refused(
        engine, tiny_bundle, tmp_path, biped):
    def drop(root):
        for name in ("biped", "quad"):
            (root / "databases" / name / "motion" / "footfalls.npy").unlink()

    old = Engine(_rewritten(tiny_bundle, tmp_path / "old", drop))
    assert old.database("quad").footfalls is None and engine.database("quad").footfalls is not None
    synced = warped = 0
    for end in range(60, len(biped), 20):
        window = biped[end - 33:end]
        r = old.match("biped", "quad", window, 30.0).results[0]
        new = engine.match("biped", "quad", window, 30.0).results[0]
        plain = engine.match("biped", "quad", window, 30.0, footfall_sync=False).results[0]
        assert r.footfalls_synced == 0
        np.testing.assert_allclose(np.diff(r.frames), r.playback_rate, rtol=1e-9)
        # unsynced, the footfalls change nothing of the match (synced, the phase shifts:
        # Engine.phase_shift)
        assert (r.clip, r.frame) == (plain.clip, plain.frame)
        synced += new.footfalls_synced
        warped += not np.allclose(np.diff(new.frames), new.playback_rate, rtol=1e-9)
    assert synced > 0 and warped > 0

    def unsort(root):
        path = root / "databases" / "quad" / "motion" / "footfalls.npy"
        steps = np.load(path)
        np.save(path, steps[::-1].copy())

    with pytest.raises(BundleError, match=r"footfalls\.npy: footfalls must be sorted"):
        Engine(_rewritten(tiny_bundle, tmp_path / "bad", unsort))


# ------------------------------------------------------------------ database controls


@pytest.fixture(scope="module")
def annotated(annotated_bundle) -> Engine:
    return Engine(annotated_bundle)


def test_a_required_tag_is_respected_and_an_excluded_one_kept_out(annotated, biped):
    window = biped[40:73]
    walking = annotated.match("biped", "quad", window, 30.0, k=5, tags=["starts_walking"])
    assert walking.results and all("starts_walking" in r.tags for r in walking.results)
    assert all(r.clip.startswith("synth-quadruped_walk-") for r in walking.results)
    others = annotated.match("biped", "quad", window, 30.0, k=5,
                             exclude_tags=["starts_walking", "starts_idle"])
    assert all(not {"starts_walking", "starts_idle"} & set(r.tags) for r in others.results)
    free = annotated.match("biped", "quad", window, 30.0)
    assert free.results[0].cost["total"] <= walking.results[0].cost["total"] + 1e-9


def test_a_tag_the_database_lacks_or_a_filter_with_no_candidate_is_refused(annotated, biped):
    with pytest.raises(MatchRequestError) as refused:
        annotated.match("biped", "quad", biped[40:73], 30.0, tags=["sit"])
    assert refused.value.code == "unknown_tag"
    assert "'sit'" in refused.value.detail and "starts_walking" in refused.value.detail
    with pytest.raises(MatchRequestError) as refused:
        annotated.match("biped", "quad", biped[40:73], 30.0, tags=["starts_walking", "starts_idle"])
    assert refused.value.code == "no_candidate"
    assert refused.value.detail.startswith("database 'quad': the tag filter (required "
                                           "starts_idle, starts_walking) leaves no frame")


def test_the_continuing_bias_keeps_a_stream_on_its_segment(annotated, biped):
    """From a start, every answer but the segment's continuation pays 0.5: the answer
    continues unless another window is more than 0.5 cheaper, and says which."""
    window = biped[40:73]
    first = annotated.match("biped", "quad", window, 30.0).results[0]
    start = (first.clip_index, first.next_frame)
    nxt = annotated.match("biped", "quad", biped[70:103], 30.0, start=start, k=3)
    best = nxt.results[0]
    if best.continued:
        assert best.cost["bias"] == 0.0
    for r in nxt.results:
        assert r.cost["bias"] == pytest.approx(0.0 if r.continued else 0.5)
    assert sum(r.continued for r in nxt.results) <= 1


def test_several_databases_answer_the_best_of_them(engine, biped):
    window = biped[40:73]
    quad = engine.match("biped", "quad", window, 30.0).results[0]
    own = engine.match("biped", "biped", window, 30.0).results[0]
    both = engine.match("biped", "quad", window, 30.0, databases=["biped"], k=2)
    assert {r.database for r in both.results} <= {"quad", "biped"}
    best = min((quad, own), key=lambda r: r.cost["total"])
    assert (both.results[0].database, both.results[0].clip, both.results[0].frame) == (
        best.database, best.clip, best.frame)
    with pytest.raises(MatchRequestError) as refused:
        engine.match("biped", "quad", window, 30.0, databases=["cat"])
    assert refused.value.code == "unknown_database"


# ------------------------------------------------------------------ reacting to the source


def test_a_source_that_stands_or_changes_speed_is_asked_again_within_a_quarter_second(
        engine, biped):
    """The biped clip stands (frames 0-93), speeds up into a run (93-123) and runs (123-223).
    Standing and speeding up are answered with at most REACT_SECONDS of frames and the
    speed of the last quarter second; the steady run with up to its cycle."""
    from phasematch.engine.core import REACT_SECONDS

    standing, starting, running = biped[20:53], biped[95:128], biped[160:193]
    assert engine.reacting("biped", running) is None
    assert engine.reacting("biped", standing) == pytest.approx(0.0, abs=0.05)
    now = engine.reacting("biped", starting)
    assert now is not None and now > engine.embed("biped", starting, 30.0).speed + 0.2
    cap = round(REACT_SECONDS * 30)
    for window in (standing, starting):
        result = engine.match("biped", "quad", window, 30.0, footfall_sync=False).results[0]
        assert 1 <= len(result.frames) <= cap
    steady = engine.match("biped", "quad", running, 30.0, footfall_sync=False).results[0]
    assert len(steady.frames) > cap


def test_a_synced_match_searches_the_target_where_its_foot_strikes_with_the_sources(
        tiny_bundle, biped):
    # Each character's counting foot strikes at its own place on the shared cycle
    # (Database.speed_offsets); a quadruped whose foot is a quarter stride further on than
    # the biped's at every manifold phase must be matched a quarter cycle earlier, for its
    # footfalls to land on the biped's, and its side term compares the feet as they are.
    synced_engine = Engine(tiny_bundle)
    own, quad = synced_engine.database("biped"), synced_engine.database("quad")
    synced_engine.databases["quad"] = replace(quad, speed_offsets=own.speed_offsets + 0.25,
                                              side_offset=own.side_offset + 0.25)
    assert synced_engine.phase_shift("biped", "quad", 0.7) == pytest.approx((-0.25, 0.75))
    assert synced_engine.phase_shift("biped", "biped", 0.7) == (0.0, 0.0)
    turns = []
    for end in range(130, len(biped), 6):  # the running part: a clear phase
        window = biped[end - 33:end]
        synced = synced_engine.match("biped", "quad", window, 30.0).results[0]
        plain = synced_engine.match("biped", "quad", window, 30.0, footfall_sync=False).results[0]
        at = [quad.clip_starts[r.clip_index] + int(r.frame) for r in (synced, plain)]
        turns.append(np.exp(2j * np.pi * (quad.embedding["phase"][at[0]]
                                          - quad.embedding["phase"][at[1]])))
    moved = np.angle(np.mean(turns)) / (2 * np.pi)
    assert moved == pytest.approx(-0.25, abs=0.08)
