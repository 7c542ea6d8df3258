"""Footfalls from the motion itself: strike times, strike rate, footfall timing offset.

Strikes (motion.footfalls): a foot's height coming down into the lowest fifth of its range.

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

from phasematch.motion.footfalls import MAX_STEP_SECONDS, footfall_times, stepping_feet, strike_times

__all__ = ["cadence_hit", "clip_footfalls", "footfall_offsets", "stepping_feet", "strike_rate",
           "strike_times"]

CADENCE_TOLERANCE = 0.10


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


def clip_footfalls(features, info, size: float) -> dict:
    """{"rate": strike rate of the counting foot or None, "footfalls": sorted strike times
    of the pair} of one clip's motion (features: motion.compute_features of it)."""
    one, _ = stepping_feet(features.local_positions, info)
    times = footfall_times(features, info, size)
    return {"rate": strike_rate(times[one]), "footfalls": np.sort(np.concatenate(list(times.values())))}
