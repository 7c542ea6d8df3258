"""Footfalls from the motion itself: strike times, strike rate, footfall timing offset.

A strike is a foot's height coming down into the lowest fifth of its range (the lowest to
the highest height within a second either side); the foot must rise above the middle of
that range again before its next strike counts, so a foot resting on the ground is one
strike, not many.

- Strike rate (issue 24's cadence): one foot's strikes per second, strike to strike (the
  stride rate); for a quadruped one hind foot, for a biped one foot.  A target that does
  not step has no rate: a miss.
- Footfall offset: for every footfall of the source (either foot), the time to the
  nearest footfall of the played target (its two hind feet, or a biped's two feet: one
  footfall per step on both sides), in source steps (half strides), capped at 0.5.  0 is
  in time; stepping at the same rate with a random phase gives about 0.25; a target that
  does not step counts 0.5.
"""

from __future__ import annotations

import numpy as np

from phasematch.motion.features import horizontal_axes

STRIKE_FRACTION = 0.2  # "coming down into its lowest fifth"
SPEED_FRACTION = 0.35  # of the local top speed (cadence.foot_contacts' fraction)
REARM_FRACTION = 0.5  # the foot must rise above the middle of its range between strikes
RANGE_SECONDS = 1.0  # either side: holds a full stride down to 0.5 Hz
MIN_LIFT = 0.04  # leg lengths: a foot whose height range is smaller does not step
MAX_STEP_SECONDS = 1.5  # longer gaps between footfalls are pauses, not steps
CADENCE_TOLERANCE = 0.10


def strike_times(height: np.ndarray, speed: np.ndarray, fps: float, *,
                 size: float | None = None) -> np.ndarray:
    """Times (s) of one foot's strikes from its height and speed per frame.  The range is
    local (the lowest and highest value within RANGE_SECONDS either side), so a clip that
    stands most of the time still shows the steps it takes; no strike where the local
    height range is under MIN_LIFT leg lengths (`size` the leg length): a foot that hardly
    lifts.  The foot must also be slow (SPEED_FRACTION of its local top speed): a running
    foot swings forward low, in the lowest fifth of its height, well before it lands."""
    from scipy.ndimage import maximum_filter1d, minimum_filter1d

    h = np.asarray(height, dtype=np.float64)
    v = np.asarray(speed, dtype=np.float64)
    if len(h) < 3:
        return np.zeros(0)
    width = 2 * max(1, round(RANGE_SECONDS * fps)) + 1
    lo, hi = minimum_filter1d(h, width, mode="nearest"), maximum_filter1d(h, width, mode="nearest")
    slow = v <= SPEED_FRACTION * maximum_filter1d(v, width, mode="nearest")
    lift = hi - lo
    steps = lift > (1e-9 if size is None else MIN_LIFT * size)
    low, rearm = lo + STRIKE_FRACTION * lift, lo + REARM_FRACTION * lift
    # The state machine (armed above the rearm line, a strike at the first slow frame in
    # the lowest fifth after it, disarmed where the foot does not step) walked from event to
    # event, not frame to frame: the training's stride targets run it over every frame.
    arms = np.flatnonzero(steps & (h > rearm))
    cands = np.flatnonzero(steps & (h <= low) & slow)
    cands = cands[cands >= 1]
    gaps = np.flatnonzero(~steps)
    times, pos = [], -1
    while True:
        k = arms.searchsorted(pos, "right")
        if k == len(arms):
            break
        a = arms[k]
        j = cands.searchsorted(a, "right")
        if j == len(cands):
            break
        i = cands[j]
        g = gaps.searchsorted(a, "right")
        if g < len(gaps) and gaps[g] < i:  # disarmed on the way down
            pos = gaps[g]
            continue
        # where the height crossed in this frame, linearly between the two frames
        # (sub-frame timing matters at 0.1 step); else the frame the foot slowed down
        frac = (h[i - 1] - low[i]) / (h[i - 1] - h[i]) if h[i - 1] > low[i] else 1.0
        times.append((i - 1 + frac) / fps)
        pos = i
    return np.asarray(times)


def strike_rate(times: np.ndarray) -> float | None:
    """Strikes per second, strike to strike (at least one interval; pauses count, as they
    do on both sides), else None."""
    t = np.sort(np.asarray(times, dtype=np.float64))
    if len(t) < 2 or t[-1] <= t[0]:
        return None
    return float((len(t) - 1) / (t[-1] - t[0]))


def cadence_hit(source_rate: float | None, target_rate: float | None,
                tolerance: float = CADENCE_TOLERANCE) -> bool | None:
    """Target strike rate within tolerance of the source's; None where the source does not
    step (nothing to follow); a target that does not step is a miss."""
    if source_rate is None:
        return None
    return target_rate is not None and abs(target_rate / source_rate - 1) <= tolerance


def footfall_offsets(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Per source footfall (times in s, either foot), the distance to the nearest target
    footfall in source steps (the median interval between the source's footfalls, pauses
    left out), capped at 0.5; all 0.5 where the target has none."""
    s = np.sort(np.asarray(source, dtype=np.float64))
    t = np.sort(np.asarray(target, dtype=np.float64))
    if len(s) < 2:
        return np.zeros(0)
    gaps = np.diff(s)
    gaps = gaps[gaps <= MAX_STEP_SECONDS]
    if len(gaps) == 0:
        return np.zeros(0)
    if len(t) == 0:
        return np.full(len(s), 0.5)
    step = float(np.median(gaps))
    j = np.clip(t.searchsorted(s), 1, len(t) - 1) if len(t) > 1 else np.zeros(len(s), int)
    near = np.abs(s - t[j])
    if len(t) > 1:
        near = np.minimum(near, np.abs(s - t[j - 1]))
    return np.minimum(near / step, 0.5)


def stepping_feet(local_positions: np.ndarray, info) -> tuple[int, list[int]]:
    """(the foot whose strike rate counts, the pair whose footfalls count) as indices into
    info.feet: a biped's left foot and both feet; a quadruped's left hind foot and both hind
    feet, the pair furthest back on the facing axis (local_positions: ClipFeatures'
    root-relative positions in the character frame, facing on the second horizontal axis)."""
    feet = list(range(len(info.feet)))
    if len(feet) <= 2:
        return 0, feet
    half = len(feet) // 2  # info.feet lists the left feet first, then their right partners
    forward = np.asarray(local_positions)[:, info.feet, horizontal_axes(info.up_axis)[1]]
    hind = int(np.argmin(forward.mean(axis=0)[:half]))
    return hind, [hind, hind + half]


def clip_footfalls(features, info, size: float) -> dict:
    """{"rate": strike rate of the counting foot or None, "footfalls": sorted strike times
    of the pair} of one clip's motion (features: motion.compute_features of it)."""
    one, pair = stepping_feet(features.local_positions, info)
    times = {f: strike_times(features.foot_heights[:, f], features.foot_speeds[:, f],
                             features.fps, size=size) for f in pair}
    return {"rate": strike_rate(times[one]),
            "footfalls": np.sort(np.concatenate([times[f] for f in pair]))}
