"""A stream's first second: the frames before a short posted window, from the database."""

from __future__ import annotations

import numpy as np
import pytest

from phasematch.engine.core import REACT_SECONDS


def turned(positions: np.ndarray, up: int, angle: float, shift: np.ndarray) -> np.ndarray:
    """Positions turned about the up axis through the origin, then moved."""
    a, b = [k for k in range(3) if k != up]
    out = positions.copy()
    c, s = np.cos(angle), np.sin(angle)
    out[..., a] = c * positions[..., a] - s * positions[..., b]
    out[..., b] = s * positions[..., a] + c * positions[..., b]
    return out + shift


@pytest.mark.parametrize("posted", [1, 8, 20])
def test_a_short_window_gets_the_frames_the_database_motion_had_before_it(engine, biped, posted):
    """The run's frames 160.. posted elsewhere and facing elsewhere: the completed frames are
    the run's own frames before 160, turned and moved the same way (the database holds the
    clip, so its motion is the nearest)."""
    ch = engine.character("biped")
    up = ch.info.up_axis
    shift = np.zeros(3)
    shift[[k for k in range(3) if k != up]] = (310.0, -145.0)
    moved = turned(biped, up, 1.1, shift)
    tail, completed = engine.posted_tail("biped", moved[160:160 + posted], 30.0)
    assert completed == ch.window + 2 - posted and len(tail) == ch.window + 2
    np.testing.assert_array_equal(tail[completed:], moved[160:160 + posted])
    truth = moved[160 - completed:160]
    error = np.linalg.norm(tail[:completed] - truth, axis=-1).mean()
    assert error < 0.05 * ch.leg, f"completed frames {error:.3f} from the clip's own (leg {ch.leg:.2f})"


def test_the_completed_second_reads_the_gait_where_repeating_the_first_frame_reads_a_start(
        engine, biped):
    """The embedded speed of eight posted running frames, completed, is the full window's;
    with the oldest frame repeated (the bundle without the biped's database) it is a start's,
    much slower."""
    full = engine.embed("biped", biped[160:193], 30.0).speed
    short = biped[185:193]
    completed = engine.embed("biped", short, 30.0).speed
    histories = engine.histories
    try:
        engine.histories = {}
        tail, count = engine.posted_tail("biped", short, 30.0)
        repeated = engine.embed("biped", short, 30.0).speed
    finally:
        engine.histories = histories
    np.testing.assert_array_equal(tail[:count], np.repeat(short[:1], count, axis=0))
    assert abs(completed - full) < 0.1 < full - repeated, (full, completed, repeated)


def test_an_answer_to_a_completed_window_plays_a_quarter_second(engine, biped):
    """The next query knows more of the source, so it comes soon; a full window of the same
    run plays its cycle."""
    cap = round(REACT_SECONDS * 30)
    start = engine.match("biped", "quad", biped[185:193], 30.0, footfall_sync=False).results[0]
    steady = engine.match("biped", "quad", biped[160:193], 30.0, footfall_sync=False).results[0]
    assert 1 <= len(start.frames) <= cap < len(steady.frames)


def test_a_window_shorter_than_one_second_is_still_refused_where_a_full_one_is_needed(engine, biped):
    from phasematch.engine import MatchRequestError

    with pytest.raises(MatchRequestError, match="need at least 31 frames"):
        engine.window_tail("biped", biped[:5], 30.0)
