"""The playback's footfall sync (engine.footfall_sync): a segment's frames warped so that
the target's footfalls land on the source's predicted ones; and, end to end on synthetic
gaits, the played quadruped's footfalls nearer the biped's than without it."""

from __future__ import annotations

import numpy as np
import pytest

from phasematch.clients.replay import EngineMatcher, load_source, run_replay, target_from_engine
from phasematch.engine import Engine
from phasematch.engine.footfall_sync import MAX_WARP, SourceSteps, recent_steps, synced_frames
from phasematch.evaluation.footfalls import clip_footfalls, footfall_offsets
from phasematch.motion import compute_features, detect
from phasematch.motion.footfalls import footfall_times, stride_phase
from phasematch.motion.skeleton import leg_length
from phasematch.motion.synthetic import generate_clip


def test_a_target_footfall_moves_onto_the_predicted_source_footfall():
    # a 30-frame segment, source steps every 15 frames, the last footfall 5 frames ago:
    # the next ones at 10 and 25; the target's footfalls at uniform positions 14 and 29
    rate, k = 1.0, 100.0
    frames = k + np.arange(30) * rate
    out, end, synced = synced_frames(frames, rate, 30.0, np.array([50.0, 114.0, 129.0, 200.0]),
                                     SourceSteps(5.0, 15.0), limit=1000.0)
    assert synced == 2 and out[0] == k
    played = np.interp([10.0, 25.0], np.arange(30), out)
    np.testing.assert_allclose(played, [114.0, 129.0])
    assert end == pytest.approx(129.0 + 5 * rate)  # after the last footfall: at the rate
    steps = np.diff(out)
    assert (steps >= rate / MAX_WARP - 1e-9).all() and (steps <= rate * MAX_WARP + 1e-9).all()


def test_a_footfall_too_far_off_moves_as_far_as_the_warp_allows():
    # the target's footfall at 3, the source's at 10: at most MAX_WARP slower
    out, _, synced = synced_frames(100 + np.arange(30.0), 1.0, 30.0, np.array([103.0]),
                                   SourceSteps(5.0, 15.0), limit=1000.0)
    assert synced == 1  # 103 is played at output frame 3 * MAX_WARP, then on at the rate
    assert out[4] == pytest.approx(100 + 4 * 3 / (3 * MAX_WARP))
    assert out[10] == pytest.approx(103 + 10 - 3 * MAX_WARP)


def test_nothing_is_warped_for_a_source_that_does_not_step_a_target_without_footfalls_or_no_room():
    frames = 10 + np.arange(30) * 1.2
    for footfalls, steps, limit in ((np.array([20.0, 31.0]), SourceSteps(30.0), 1000.0),
                                    (np.array([0.0, 200.0]), SourceSteps(3.0), 1000.0),
                                    (np.array([20.0]), SourceSteps(12.0, 15.0), 46.0)):
        out, end, synced = synced_frames(frames, 1.2, 30.0, footfalls, steps, limit)
        assert synced == 0 and np.array_equal(out, frames) and end == pytest.approx(10 + 36.0)


def test_the_source_steps_are_read_from_the_window():
    motion, _ = generate_clip("biped", ["walk"], seed=2, segment_seconds=4)
    info = detect(motion)
    positions = motion.global_positions()
    feats = compute_features(positions, info, motion.skeleton.parents, motion.fps)
    size = leg_length(motion.skeleton, info)
    strikes = clip_footfalls(feats, info, size)["footfalls"]
    now = 2.0
    window = positions[int(now * motion.fps) - 31:int(now * motion.fps) + 1]
    steps = recent_steps(window, motion.fps, [info.feet[0], info.feet[1]], info.up_axis, size)
    before = strikes[strikes <= now + 1e-9]
    assert steps.age == pytest.approx(now - before.max(), abs=1.5 / motion.fps)
    assert steps.step == pytest.approx(np.median(np.diff(before[-4:])), rel=0.1)
    # the side: the counting foot's (the first's) stride phase now, from its own strikes
    # (a 2 s window holds two of them)
    window = positions[int(now * motion.fps) - 2 * int(motion.fps):int(now * motion.fps) + 1]
    steps = recent_steps(window, motion.fps, [info.feet[0], info.feet[1]], info.up_axis, size)
    times = footfall_times(feats, info, size)[0]
    last = times[times <= now + 1e-9]
    stride = np.median(np.diff(last[-3:]))
    assert steps.side == pytest.approx((now - last[-1]) / stride, abs=0.04)
    other = recent_steps(window, motion.fps, [info.feet[1], info.feet[0]], info.up_axis, size)
    gap = abs(other.side - steps.side)
    assert min(gap, 1 - gap) == pytest.approx(0.5, abs=0.08)  # the other foot: half a stride off


def test_a_foot_that_has_not_struck_for_long_has_no_side():
    motion, _ = generate_clip("biped", ["walk"], seed=2, segment_seconds=4)
    info = detect(motion)
    positions = motion.global_positions()
    window = positions[:61].copy()
    window[:, info.feet[0], info.up_axis] = window[0, info.feet[0], info.up_axis]  # held still
    steps = recent_steps(window, motion.fps, [info.feet[0], info.feet[1]], info.up_axis,
                         leg_length(motion.skeleton, info))
    assert steps is not None and steps.side is None


def test_the_stride_phase_runs_from_strike_to_strike_within_a_clip():
    # clips of 100 and 200 frames at 60 fps; strikes of one foot at 10, 40, 70 and 110,
    # 130, 250 (250 - 130 frames is 2 s: a pause)
    phase = stride_phase(np.array([10.0, 40.0, 70.0, 110.0, 130.0, 250.0]), np.array([0, 100]),
                         300, 60.0)
    assert np.isnan(phase[:10]).all() and phase[10] == 0 and phase[25] == pytest.approx(0.5)
    assert phase[69] == pytest.approx(29 / 30) and np.isnan(phase[70:110]).all()
    assert phase[120] == pytest.approx(0.5) and np.isnan(phase[130:]).all()
    assert np.isnan(stride_phase(np.array([5.0]), np.array([0]), 20, 60.0)).all()


def _offsets(engine, path, sync: bool) -> float:
    motion = load_source(path, engine.character("biped").fps)
    positions = motion.global_positions()
    matcher = EngineMatcher(engine, "biped", "quad", positions, motion.fps, online=True,
                            footfall_sync=sync)
    target, clip_frames = target_from_engine(engine, "quad")
    played, _ = run_replay(matcher, target, clip_frames, motion.n_frames, motion.fps, halflife=0.1)
    q = engine.character("quad")
    b = engine.character("biped")
    src = clip_footfalls(compute_features(positions, b.info, b.skeleton.parents, motion.fps),
                         b.info, b.leg)["footfalls"]
    out = clip_footfalls(compute_features(played.global_positions(), q.info, q.skeleton.parents,
                                          motion.fps), q.info, q.leg)["footfalls"]
    return float(np.median(footfall_offsets(src, out)))


def test_the_sync_puts_the_played_footfalls_nearer_the_sources(tiny_bundle, synth_dirs):
    engine = Engine(tiny_bundle)
    assert engine.database("quad").footfalls is not None and engine.database("quad").footfall_joints
    paths = sorted(synth_dirs["biped"].glob("*.bvh"))
    plain = [_offsets(engine, p, False) for p in paths]
    synced = [_offsets(engine, p, True) for p in paths]
    assert np.median(synced) < np.median(plain)
