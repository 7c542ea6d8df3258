"""Replaying a query clip against one database, as `phasematch evaluate` measures it.

The in-process replay of `clients.replay` (offline Algorithm 1 over the clip's centred
embeddings, or with online=True the server's own path), and what the metrics read of
the output: the played database (clip, frame) per output frame, the output's cadence
and footfalls, and the joint-position jumps at segment transitions with and without
inertialization.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from phasematch.clients.replay import EngineMatcher, Player, run_replay, target_from_engine
from phasematch.evaluation.cadence import cadence_track
from phasematch.evaluation.footfalls import clip_footfalls
from phasematch.evaluation.queries import QueryClip
from phasematch.motion import compute_features
from phasematch.motion.skeleton import leg_length


@dataclass
class Played:
    segments: list
    clip: np.ndarray  # (F,) database clip index per output frame
    frame: np.ndarray  # (F,) fractional frame within that clip
    global_frame: np.ndarray  # (F,) int, database frame (rounded)
    positions: np.ndarray  # (F, J, 3) output global positions
    cadence: list = field(default_factory=list)
    smooth: dict | None = None
    steps: dict | None = None  # footfalls.clip_footfalls of the output motion


def transition_jumps(positions: np.ndarray, transitions) -> dict:
    """Sums and counts of the mean joint displacement at transition frames and elsewhere."""
    step = np.linalg.norm(np.diff(np.asarray(positions, dtype=np.float64), axis=0), axis=-1).mean(axis=1)
    at = np.zeros(len(step), dtype=bool)  # step[t - 1] is the move into frame t
    for t in transitions:
        if 1 <= t <= len(step):
            at[t - 1] = True
    return {"jump_sum": float(step[at].sum()), "jumps": int(at.sum()),
            "other_sum": float(step[~at].sum()), "others": int((~at).sum())}


def play_segments(target_db, clip_frames: dict, segments: list, n_frames: int, fps: float,
                  halflife: float):
    """The output motion of given segments (the replay's player, another half-life)."""
    player = Player(target_db, clip_frames, halflife=halflife, output_fps=fps)
    frame = 0
    for seg in segments:
        count = min(len(seg.frames), n_frames - frame)
        player.play(seg, count)
        frame += count
    return player.motion("replay")


def replay(engine, query: QueryClip, target: str, embedding: dict, *, scaled: bool,
           halflife: float, smoothness: bool, online: bool = False,
           footfall_sync: bool = True) -> Played:
    """online: the server's path (the last second of source frames per query) instead of
    the offline Algorithm 1 over the clip's centred embeddings (`embedding`, the clip's
    `engine.embed_clip_frames`, shared by every database)."""
    db = engine.database(target)
    tdb, clip_frames = target_from_engine(engine, target)
    matcher = EngineMatcher(engine, query.character, target, query.positions, query.fps,
                            online=online, frequency_scaling=scaled, footfall_sync=footfall_sync,
                            embedding=None if online else embedding)
    motion, segments = run_replay(matcher, tdb, clip_frames, query.n_frames, query.fps, halflife=halflife)
    clips, frames = [], []
    for seg in segments:
        count = min(len(seg.frames), query.n_frames - len(frames))
        clips += [seg.clip_index] * count
        frames += seg.frames[:count]
    clips_a, frames_a = np.array(clips, dtype=int), np.array(frames, dtype=np.float64)
    lengths = np.array([c.frames for c in db.clips])
    local = np.clip(np.round(frames_a).astype(int), 0, lengths[clips_a] - 1)
    played = Played(segments, clips_a, frames_a, db.clip_starts[clips_a] + local, motion.global_positions())
    ch = engine.character(target)
    feats = compute_features(played.positions, ch.info, ch.skeleton.parents, query.fps)
    played.cadence = cadence_track(feats.foot_heights, feats.foot_speeds, query.fps,
                                   size=leg_length(ch.skeleton, ch.info))
    played.steps = clip_footfalls(feats, ch.info, leg_length(ch.skeleton, ch.info))
    if smoothness:
        transitions = [s.source_frame for s in segments[1:]]
        hard = play_segments(tdb, clip_frames, segments, query.n_frames, query.fps, 0.0)
        played.smooth = {"inertialized": transition_jumps(played.positions, transitions),
                         "hard": transition_jumps(hard.global_positions(), transitions)}
    return played
