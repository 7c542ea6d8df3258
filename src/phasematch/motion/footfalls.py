"""Footfalls from the motion itself: when a foot strikes the ground, and which feet count.

A strike is a foot's height coming down into the lowest fifth of its range (within a second
either side, from a low percentile to the highest: a paw lying lower than its stance for a
moment would otherwise lower the range and hide a second of steps); the foot must rise
above the middle of that range again before its next strike counts, so a foot resting on
the ground is one strike, not many.  Used by the training's stride targets
(database_builder.data), the playback's footfall sync (engine.footfall_sync) and the
evaluation's cadence and timing (evaluation.footfalls).
"""

from __future__ import annotations

import numpy as np

from phasematch.motion.features import horizontal_axes

__all__ = ["MAX_STEP_SECONDS", "OFFSET_SPEED_STEP", "counted_pair", "database_sides",
           "footfall_times", "offsets_by_speed", "side_offset", "stepping_feet", "stride_phase",
           "strike_times"]

STRIKE_FRACTION = 0.2  # "coming down into its lowest fifth"
SPEED_FRACTION = 0.35  # of the local top speed (cadence.foot_contacts' fraction)
REARM_FRACTION = 0.5  # the foot must rise above the middle of its range between strikes
RANGE_SECONDS = 1.0  # either side: holds a full stride down to 0.5 Hz
# The range's bottom: this quantile, so up to 0.13 s below the stance (8 frames at 60 fps)
# leaves it at the stance.  Not higher: a narrow dip at the strike must still reach below
# the lowest fifth.  Its top stays the highest value: a shuffling foot lifts for a few
# frames only, and an upper percentile would read it as not stepping.
RANGE_LOW_QUANTILE = 0.07
MIN_LIFT = 0.04  # leg lengths: a foot whose height range is smaller does not step
MAX_STEP_SECONDS = 1.5  # longer gaps between footfalls are pauses, not steps


def strike_times(height: np.ndarray, speed: np.ndarray, fps: float, *,
                 size: float | None = None) -> np.ndarray:
    """Times (s) of one foot's strikes from its height and speed per frame.  The range is
    local (within RANGE_SECONDS either side), so a clip that stands most of the time still
    shows the steps it takes, and its bottom is a low quantile (RANGE_LOW_QUANTILE), so a
    moment far below the stance does not hide them; no strike where the local height range
    is under MIN_LIFT leg lengths (`size` the leg length): a foot that hardly lifts.  The
    foot must also be slow (SPEED_FRACTION of its local top speed): a running foot swings
    forward low, in the lowest fifth of its height, well before it lands."""
    h = np.asarray(height, dtype=np.float64)
    v = np.asarray(speed, dtype=np.float64)
    if len(h) < 3:
        return np.zeros(0)
    half = max(1, round(RANGE_SECONDS * fps))
    lo, hi = _running_quantiles(h, half, (RANGE_LOW_QUANTILE, 1.0))
    slow = v <= SPEED_FRACTION * _running_quantiles(v, half, (1.0,))[0]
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


def stride_phase(strikes: np.ndarray, clip_starts: np.ndarray, n_frames: int, fps: float
                 ) -> np.ndarray:
    """(n_frames,) one foot's stride phase per frame: 0 at its strike, rising linearly to 1
    at its next one; NaN where the frame lies outside a stride (before the clip's first
    strike, after its last, or in a gap longer than MAX_STEP_SECONDS: a pause).  strikes:
    the foot's strike frames over a database of clips starting at clip_starts; a stride
    never spans two clips."""
    t = np.sort(np.asarray(strikes, dtype=np.float64))
    phase = np.full(n_frames, np.nan)
    if len(t) < 2:
        return phase
    frames = np.arange(n_frames)
    starts = np.asarray(clip_starts, dtype=np.int64)
    clip = starts.searchsorted(frames, "right") - 1
    strike_clip = starts.searchsorted(np.floor(t), "right") - 1
    after = t.searchsorted(frames, "right")  # the index of the next strike
    nxt = np.clip(after, 1, len(t) - 1)
    prev_t, next_t = t[nxt - 1], t[nxt]
    inside = ((after > 0) & (after < len(t)) & (strike_clip[nxt - 1] == clip)
              & (strike_clip[nxt] == clip) & (next_t > prev_t)
              & (next_t - prev_t <= MAX_STEP_SECONDS * fps))
    phase[inside] = ((frames - prev_t) / np.maximum(next_t - prev_t, 1e-9))[inside]
    return phase


def counted_pair(steps: np.ndarray) -> list[int]:
    """The two feet (indices into info.feet, in that order) with the most footfalls of a
    database's (S, 2) footfalls (database_builder.data.database_footfalls: a clip may count
    another pair, the most counted is the character's); the first is the counting foot."""
    feet, counts = np.unique(np.asarray(steps)[:, 1].astype(int), return_counts=True)
    return sorted(int(f) for f in feet[np.argsort(-counts, kind="stable")[:2]])


def side_offset(side: np.ndarray, phase: np.ndarray) -> float:
    """The circular mean of side - phase (0..1) over the frames where side is defined."""
    inside = np.isfinite(side)
    if not inside.any():
        return 0.0
    turn = np.exp(2j * np.pi * (side[inside] - np.asarray(phase, dtype=np.float64)[inside])).mean()
    return float(np.angle(turn) / (2 * np.pi) % 1.0)


# offsets_by_speed's grid: body speeds (log(1 + leg lengths/s)) 0, 0.05, ... up to 3 (the
# fastest dog gallops near 2.4), each the frames within OFFSET_SPEED_REACH of it; fewer than
# OFFSET_MIN_FRAMES there (about 5 s of motion) take the character's overall offset.
OFFSET_SPEED_STEP = 0.05
OFFSET_SPEED_REACH = 0.15
OFFSET_MIN_FRAMES = 300


def offsets_by_speed(side: np.ndarray, phase: np.ndarray, speed: np.ndarray) -> np.ndarray:
    """side_offset at each body speed of the grid (OFFSET_SPEED_STEP apart, from 0): a
    quadruped's counting foot strikes at another place of the cycle as its gait changes
    (the real dog's left hind moves by up to half a cycle from its walk to its gallop),
    a biped's hardly (side, phase, speed: per frame; side NaN outside a stride)."""
    side, speed = np.asarray(side, dtype=np.float64), np.asarray(speed, dtype=np.float64)
    inside = np.isfinite(side) & np.isfinite(speed)
    overall = side_offset(side, phase)
    turn = np.exp(2j * np.pi * (side[inside] - np.asarray(phase, dtype=np.float64)[inside]))
    speed = speed[inside]
    grid = np.arange(0.0, 3.0 + OFFSET_SPEED_STEP / 2, OFFSET_SPEED_STEP)
    out = np.full(len(grid), overall)
    for g, centre in enumerate(grid):
        near = np.abs(speed - centre) <= OFFSET_SPEED_REACH
        if near.sum() >= OFFSET_MIN_FRAMES:
            out[g] = np.angle(turn[near].mean()) / (2 * np.pi) % 1.0
    return out


def database_sides(steps: np.ndarray, clip_starts: np.ndarray, n_frames: int, fps: float,
                   phase: np.ndarray) -> tuple[np.ndarray, float]:
    """The side term's phase of every database frame (matching.cost): its counting foot's
    stride phase (counted_pair's first) less the character's offset from the manifold phase
    (side_offset; phase: the frames' embedded phase), NaN outside a stride; and that offset,
    which a query of the character subtracts from its own stride phase."""
    steps = np.asarray(steps, dtype=np.float64)
    if not len(steps):
        return np.full(n_frames, np.nan), 0.0
    side = stride_phase(steps[steps[:, 1] == counted_pair(steps)[0], 0], clip_starts, n_frames, fps)
    offset = side_offset(side, phase)
    return (side - offset) % 1.0, offset


def _running_quantiles(x: np.ndarray, half: int, quantiles) -> list[np.ndarray]:
    """Per quantile q, the value at rank round(q * (m - 1)) of the m values within `half`
    either side of each one (fewer at the ends: repeating the end values would weigh them
    in the quantile).  Numpy only: the server's footfall sync runs this on every posted
    window, and the serving install has no scipy."""
    n = len(x)
    out = [np.empty(n) for _ in quantiles]
    offsets = np.arange(-half, half + 1)
    for start in range(0, n, 8192):  # bounded memory on long clips: 8192 rows at a time
        rows = np.arange(start, min(n, start + 8192))
        idx = rows[:, None] + offsets
        inside = (idx >= 0) & (idx < n)
        windows = np.where(inside, x[np.clip(idx, 0, n - 1)], np.nan)
        windows.sort(axis=1)  # the NaNs (outside the clip) last
        last = inside.sum(axis=1) - 1
        for values, q in zip(out, quantiles):
            values[rows] = windows[np.arange(len(rows)), np.rint(q * last).astype(int)]
    return out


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


def footfall_times(features, info, size: float) -> dict[int, np.ndarray]:
    """{foot (index into info.feet): its strike times (s)} for the pair whose footfalls
    count (stepping_feet) of one clip's features."""
    _, pair = stepping_feet(features.local_positions, info)
    return {f: strike_times(features.foot_heights[:, f], features.foot_speeds[:, f],
                            features.fps, size=size) for f in pair}
