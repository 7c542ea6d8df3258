"""Footfalls in time: a segment's frames warped so the target's footfalls land on the source's.

Phase matching starts a segment at the target frame whose phase is the source's, but the
shared manifold's phase does not say where within a cycle each character's feet strike
(the paper's own stated limitation: segment starts, left and right).  The search shifts
the query's phase by where each character's foot strikes on the cycle (Engine.phase_shift),
so a segment starts near the source's footfalls; the playback closes the rest: it
predicts the source's coming footfalls from the posted window (the last footfall of either
foot, then one a step later, and so on: the step is the median interval between the
window's footfalls, half the query cycle where it holds fewer than two) and time-warps
the segment, piecewise linearly, so that each target footfall of the segment (the
database's, found at build from its motion) lands on the nearest predicted source
footfall.  The segment's first frame stays (the match); no stretch plays faster or slower
than MAX_WARP times the segment's rate, so a footfall half a step off moves part of the
way in one segment and the rest in the next, as a phase-locked loop would.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from phasematch.motion.features import time_derivative
from phasematch.motion.footfalls import MAX_STEP_SECONDS, strike_times

MAX_WARP = 1.6  # a stretch between two anchors plays at most this much faster or slower
PAIR_REACH = 0.5  # a target footfall pairs with a source footfall at most half a step away
STILL_STEPS = 1.5  # a source whose last footfall is longer ago (in steps) is not stepping


@dataclass(frozen=True)
class SourceSteps:
    """The source's recent footfalls, in output frames: `age` from the last one to now,
    `step` between footfalls (None: the window held fewer than two); `side`: the stride
    phase now (0 at a strike, to 1 at the next) of the counting foot, the first of the
    feet (None: it did not strike in the window, or not within MAX_STEP_SECONDS), which
    the cost's side term (MatchConfig.lambda_side) matches to the target's."""

    age: float
    step: float | None = None
    side: float | None = None

    def scaled(self, factor: float) -> SourceSteps:
        return SourceSteps(self.age * factor, None if self.step is None else self.step * factor,
                           self.side)


def recent_steps(tail: np.ndarray, fps: float, feet: list[int], up_axis: int,
                 size: float) -> SourceSteps | None:
    """The footfalls of any of `feet` (joint indices, the counting foot first) in a window
    (tail: global positions (F, J, 3) at fps, its last frame now), in seconds; None where
    none struck in it."""
    tail = np.asarray(tail, dtype=np.float64)
    if len(tail) < 3 or not feet:
        return None
    foot = tail[:, feet]
    speed = np.linalg.norm(time_derivative(foot, fps), axis=-1)
    each = [strike_times(foot[:, f, up_axis], speed[:, f], fps, size=size) for f in range(len(feet))]
    times = np.sort(np.concatenate(each))
    if len(times) == 0:
        return None
    gaps = np.diff(times)
    gaps = gaps[gaps > 2.0 / fps]  # (two feet landing together are one footfall)
    step = float(np.median(gaps)) if len(gaps) else None
    return SourceSteps(float((len(tail) - 1) / fps - times[-1]), step,
                       _stride_phase_now(each[0], (len(tail) - 1) / fps, step))


def _stride_phase_now(strikes: np.ndarray, now: float, step: float | None) -> float | None:
    """The counting foot's stride phase at `now` (s) from its strikes in the window: the
    time since its last one over its stride (the median between its strikes, else twice
    the step between either foot's footfalls)."""
    if len(strikes) == 0 or now - strikes[-1] > MAX_STEP_SECONDS:
        return None
    strides = np.diff(strikes)
    stride = float(np.median(strides)) if len(strides) else (None if step is None else 2 * step)
    if not stride:  # (strikes are sorted: a stride is positive where there is one)
        return None
    return float((now - strikes[-1]) / stride % 1.0)


def synced_frames(frames: np.ndarray, rate: float, query_frames: float,
                  target_footfalls: np.ndarray, steps: SourceSteps, limit: float
                  ) -> tuple[np.ndarray, float, int]:
    """(the segment's frames warped, the frame the next segment continues from, how many
    target footfalls were moved towards the source's).

    frames: the segment's database frames k + j * rate, j = 0 .. count - 1 (one per output
    frame); query_frames: L_i, the source's cycle in output frames; target_footfalls:
    sorted database frames of the target's footfalls; steps: the source's, in output
    frames; limit: the last database frame the segment may reach (its clip's end, or the
    frame before an excluded one).  Each target footfall of the segment moves to the
    nearest predicted source footfall, or as far towards it as MAX_WARP allows; after the
    last one the segment plays on at its rate (the next segment continues from there, so
    what one segment could not correct the next one goes on correcting)."""
    frames = np.asarray(frames, dtype=np.float64)
    count = len(frames)
    k = float(frames[0]) if count else 0.0
    uniform_end = k + rate * count
    step = 0.5 * float(query_frames) if steps.step is None else float(steps.step)
    if count < 2 or step <= 0 or rate <= 0 or steps.age > STILL_STEPS * step:
        return frames, uniform_end, 0
    lo, hi = np.searchsorted(target_footfalls, [k, uniform_end])
    ahead = np.asarray(target_footfalls[lo:hi], dtype=np.float64)
    first = step - steps.age  # the next source footfall, in output frames from now
    source = first + step * np.arange(int(np.ceil((count - first) / step)) + 2)
    anchors_j, anchors_x = [0.0], [k]
    for x in ahead:
        span = (x - anchors_x[-1]) / rate  # output frames to x at the segment's rate
        if span <= 0:
            continue
        u = anchors_j[-1] + span
        s = source[np.argmin(np.abs(source - u))]
        if abs(s - u) > PAIR_REACH * step:
            continue
        s = float(np.clip(s, anchors_j[-1] + span / MAX_WARP, anchors_j[-1] + span * MAX_WARP))
        if s >= count:  # past the segment's end: the next segment moves it
            break
        anchors_j.append(s)
        anchors_x.append(float(x))
    while len(anchors_j) > 1 and anchors_x[-1] + (count - anchors_j[-1]) * rate > limit:
        anchors_j.pop()  # (a segment warped past its clip's end or into excluded frames)
        anchors_x.pop()
    if len(anchors_j) == 1:
        return frames, uniform_end, 0
    anchors_j.append(float(count))
    anchors_x.append(anchors_x[-1] + (count - anchors_j[-2]) * rate)
    warped = np.interp(np.arange(count, dtype=np.float64), anchors_j, anchors_x)
    return warped, anchors_x[-1], len(anchors_j) - 2
