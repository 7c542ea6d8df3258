"""Footfalls from the motion (evaluation.footfalls) on synthetic gaits with known cadence."""

from __future__ import annotations

import numpy as np
import pytest

from phasematch.evaluation.footfalls import (
    cadence_hit,
    clip_footfalls,
    footfall_offsets,
    stepping_feet,
)
from phasematch.motion import compute_features, detect
from phasematch.motion.skeleton import leg_length
from phasematch.motion.synthetic import generate_clip


def footfalls(character: str, gait: str, *, seed: int = 3, cadence: dict | None = None,
              frames: slice = slice(None)):
    motion, truth = generate_clip(character, [gait], seed=seed, segment_seconds=8,
                                  cadence=cadence)
    info = detect(motion)
    positions = motion.global_positions()[frames]
    feats = compute_features(positions, info, motion.skeleton.parents, motion.fps)
    found = clip_footfalls(feats, info, leg_length(motion.skeleton, info))
    return found, float(np.median(truth["frequency"])), motion, info, feats


@pytest.mark.parametrize(("character", "gait"), [("biped", "walk"), ("biped", "run"),
                                                  ("quadruped", "walk"), ("quadruped", "trot")])
def test_the_strike_rate_is_the_stride_frequency(character, gait):
    found, frequency, *_ = footfalls(character, gait)
    assert found["rate"] == pytest.approx(frequency, rel=0.02)
    # two feet: one footfall per step, two per stride
    assert len(found["footfalls"]) / 8.0 == pytest.approx(2 * frequency, rel=0.25)


def test_a_quadruped_counts_its_hind_feet():
    *_, motion, info, feats = footfalls("quadruped", "walk")
    one, pair = stepping_feet(feats.local_positions, info)
    assert [motion.skeleton.names[info.feet[f]] for f in pair] == ["LeftFoot", "RightFoot"]
    assert pair[0] == one


def test_a_target_stepping_in_time_is_in_time_and_one_at_1_5_times_the_rate_is_not():
    source, *_ = footfalls("biped", "walk")
    same, *_ = footfalls("biped", "walk")
    assert cadence_hit(source["rate"], same["rate"])
    assert np.median(footfall_offsets(source["footfalls"], same["footfalls"])) < 0.02
    fast, *_ = footfalls("biped", "walk", cadence={"walk": 1.5 * 0.9})
    assert fast["rate"] == pytest.approx(1.5 * source["rate"], rel=0.03)
    assert cadence_hit(source["rate"], fast["rate"]) is False
    assert np.median(footfall_offsets(source["footfalls"], fast["footfalls"])) > 0.1


def test_a_dog_walking_at_the_humans_stride_rate_is_a_cadence_hit():
    human, *_ = footfalls("biped", "walk")
    dog, *_ = footfalls("quadruped", "walk", cadence={"walk": 0.9})  # same seed: same factor
    assert cadence_hit(human["rate"], dog["rate"])


@pytest.mark.parametrize(("shift_steps", "want"), [(0.25, 0.25), (0.5, 0.5)])
def test_the_offset_is_the_time_shift_in_steps(shift_steps, want):
    """The same walk played late by a fraction of a step is off by that fraction."""
    _, f, motion, *_ = footfalls("biped", "walk")
    shift = round(shift_steps * motion.fps / (2 * f))  # frames
    late, *_ = footfalls("biped", "walk", frames=slice(None, -shift))
    early_source, *_ = footfalls("biped", "walk", frames=slice(shift, None))
    offsets = footfall_offsets(early_source["footfalls"], late["footfalls"])
    assert np.median(offsets) == pytest.approx(want, abs=0.06)


def test_a_target_that_does_not_step_is_a_miss_at_half_a_step():
    source, *_ = footfalls("biped", "walk")
    idle, *_ = footfalls("quadruped", "idle")
    assert idle["rate"] is None and len(idle["footfalls"]) == 0
    assert cadence_hit(source["rate"], idle["rate"]) is False
    assert np.all(footfall_offsets(source["footfalls"], idle["footfalls"]) == 0.5)
    assert cadence_hit(None, source["rate"]) is None  # a source that does not step: not counted


def _standing(motion, start: int, stop: int):
    """The motion with frames start..stop frozen at frame start: the body stands still."""
    from phasematch.motion import Motion

    rotations, translations = motion.rotations.copy(), motion.translations.copy()
    rotations[start:stop] = rotations[start]
    translations[start:stop] = translations[start]
    return Motion(motion.skeleton, motion.fps, rotations, translations, motion.name)


@pytest.mark.parametrize(("character", "gait"), [("biped", "run"), ("quadruped", "trot")])
def test_the_training_stride_target_is_the_gait_frequency_and_zero_standing_still(
        character, gait):
    from phasematch.database_builder.data import stride_targets

    _, frequency, motion, info, feats = footfalls(character, gait)
    window = round(motion.fps) + 1
    target = stride_targets(feats, info, motion.skeleton, window)
    assert np.isfinite(target).mean() > 0.7  # all but before the first and after the last strike
    assert np.nanmedian(target) == pytest.approx(frequency, rel=0.03)
    assert not (target == 0).any()  # a gait never stands still
    # a standing stretch of 4 s in the middle: 0 on the windows inside it, strides outside
    n, fps = motion.n_frames, motion.fps
    a, b = n // 2 - round(2 * fps), n // 2 + round(2 * fps)
    standing = _standing(motion, a, b)
    feats = compute_features(standing.global_positions(), info, motion.skeleton.parents, fps)
    target = stride_targets(feats, info, motion.skeleton, window)
    inside = np.arange(a + window, b - window)
    assert (target[inside] == 0).all()
    assert not (target[:a - window // 2 - 1] == 0).any()
    assert not (target[b + window // 2 + 1:] == 0).any()
    assert np.nanmedian(target[target > 0]) == pytest.approx(frequency, rel=0.03)


def test_a_wagging_tail_is_not_standing_still():
    """A dog standing still but wagging its tail (30 degrees at 2 Hz) moves periodically:
    no stride and no stillness, so neither half of the anchor pulls its windows."""
    from phasematch.database_builder.data import stride_targets
    from phasematch.motion import Motion
    from phasematch.motion.rotations import quat_from_euler

    _, _, motion, info, _ = footfalls("quadruped", "trot")
    n, fps = motion.n_frames, motion.fps
    a, b = n // 2 - round(2 * fps), n // 2 + round(2 * fps)
    standing = _standing(motion, a, b)
    rotations = standing.rotations.copy()
    wag = np.zeros((b - a, 3))  # (Z, X, Y) degrees: side to side is about Y
    wag[:, 2] = 30 * np.sin(2 * np.pi * 2.0 * np.arange(b - a) / fps)
    rotations[a:b, motion.skeleton.index("Tail")] = quat_from_euler(wag, "ZXY")
    wagging = Motion(motion.skeleton, fps, rotations, standing.translations, motion.name)
    window = round(fps) + 1
    for moved, still in ((standing, True), (wagging, False)):
        feats = compute_features(moved.global_positions(), info, motion.skeleton.parents, fps)
        target = stride_targets(feats, info, motion.skeleton, window)
        inside = target[a + window:b - window]
        assert (inside == 0).all() if still else np.isnan(inside).all()


def test_the_stride_loss_pulls_the_frequency_to_the_stride_and_a_still_amplitude_to_zero():
    from types import SimpleNamespace

    import torch

    from phasematch.database_builder.train import _stride_loss

    f = torch.tensor([2.0, 1.0, 3.0, 1.0], requires_grad=True)
    amp = torch.tensor([[3.0, 4.0], [0.0, 5.0], [1.0, 0.0], [6.0, 8.0]])  # |A| 5, 5, 1, 10
    amp = amp.repeat(1, 2).requires_grad_(True)  # two channels alike: (B, 2L), L = 2
    out = SimpleNamespace(frequency=f, raw_amplitude=amp)
    stride = np.array([1.0, np.nan, 3.0, 0.0])  # the last window stands still
    loss = _stride_loss(out, stride, 0.5)
    assert loss.item() == pytest.approx(np.log(2.0) ** 2 / 2 + 0.5 * 100, rel=1e-6)
    loss.backward()
    assert f.grad[0] > 0 and f.grad[1] == 0 and f.grad[2] == 0 and f.grad[3] == 0
    assert (amp.grad[3] > 0).all() and (amp.grad[:3] == 0).all()  # only the still window's
    assert _stride_loss(out, np.full(4, np.nan), 0.5).item() == 0.0
    assert _stride_loss(out, stride, 0.0).item() == pytest.approx(np.log(2.0) ** 2 / 2)


@pytest.mark.parametrize(("n", "half"), [(1, 1), (5, 30), (33, 30), (1000, 60), (20000, 60)])
def test_the_running_quantiles_are_numpys_nearest_percentiles_of_each_window(n, half):
    """motion.footfalls runs without scipy or a Python loop per frame (the server's
    footfall sync runs it on every posted window): its running quantiles are numpy's
    "nearest" percentiles of each window, cut at the clip's ends, short windows and long
    clips (taken in chunks) alike."""
    from phasematch.motion.footfalls import _running_quantiles

    x = np.random.default_rng(n).normal(size=n)
    quantiles = (0.0, 0.1, 0.9, 1.0)
    got = _running_quantiles(x, half, quantiles)
    rows = np.unique(np.r_[0:min(n, 3 * half), max(0, n - 3 * half):n, 0:n:97])
    for i in rows:
        window = x[max(0, i - half):i + half + 1]
        want = np.percentile(window, [100 * q for q in quantiles], method="nearest")
        assert [g[i] for g in got] == list(want)


@pytest.mark.parametrize("character", ["quadruped", "biped"])
def test_a_paw_lying_below_its_stance_for_a_moment_hides_no_steps(character):
    """A short stretch far below the stance (a paw lying on the floor, 0.1 s) must not
    lower the strike detector's range: the steps either side of it are all still found,
    within a frame of where they were."""
    from phasematch.motion.footfalls import strike_times

    *_, motion, info, feats = footfalls(character, "walk" if character == "biped" else "trot")
    fps, foot = motion.fps, stepping_feet(feats.local_positions, info)[0]
    height, speed = feats.foot_heights[:, foot].copy(), feats.foot_speeds[:, foot].copy()
    clean = strike_times(height, speed, fps)
    a, lying = len(height) // 2, round(0.1 * fps)
    height[a:a + lying] = height.min() - 0.5 * (height.max() - height.min())
    speed[a:a + lying] = 0.0
    found = strike_times(height, speed, fps)
    outside = np.abs(clean - (a + lying / 2) / fps) > 0.25  # the strikes away from the stretch
    assert outside.sum() >= 5
    assert all(np.min(np.abs(found - t)) < 1 / fps for t in clean[outside])


def test_the_offset_by_speed_follows_a_gait_change_and_falls_back_where_frames_are_few():
    from phasematch.motion.footfalls import OFFSET_SPEED_STEP, offsets_by_speed, side_offset

    rng = np.random.default_rng(0)
    phase = rng.uniform(0, 1, 4000)
    # a walk (body speed near 0.6) strikes 0.1 cycles after the phase, a gallop (near 2.0)
    # 0.4: the counting foot moves on the cycle as the gait changes
    gallop = np.arange(4000) >= 3000
    speed = np.where(gallop, 2.0, 0.6) + rng.normal(0, 0.03, 4000)
    side = (phase + np.where(gallop, 0.4, 0.1) + rng.normal(0, 0.03, 4000)) % 1.0
    side[::7] = np.nan  # frames outside a stride do not count
    offsets = offsets_by_speed(side, phase, speed)

    def at(s):
        return offsets[round(s / OFFSET_SPEED_STEP)]

    assert at(0.6) == pytest.approx(0.1, abs=0.02)
    assert at(2.0) == pytest.approx(0.4, abs=0.02)
    overall = side_offset(side, phase)
    assert 0.15 < overall < 0.25  # (between the two, nearer the walk's)
    for s in (1.3, 3.0):  # no frames near: the character's overall offset
        assert at(s) == pytest.approx(overall)
