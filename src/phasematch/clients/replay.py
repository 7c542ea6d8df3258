"""Replay: stream a source clip through the matcher and write the target's motion as BVH.

A game loop in miniature: the source plays frame by frame; whenever the current
target segment runs out, the matcher is asked what to play next; the returned
fractional database frames are sampled (slerp) from the target's database, placed
where the previous segment ended, and blended in with inertialization.

Two matchers:
- offline (`--bundle`, default): the whole source clip is embedded with centred
  windows and each query is a window of those embeddings (exactly Algorithm 1);
- online (the server's path, `--server URL` or `--bundle ... --online`): each
  query is the last second of source frames, embedded at its centre and
  extrapolated over one cycle.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from phasematch.motion import Motion, Skeleton, SkeletonError, SkeletonInfo, read_bvh, resample
from phasematch.motion.features import facing_directions
from phasematch.motion.rotations import (
    quat_conj,
    quat_from_axis_angle,
    quat_mul,
    quat_normalize,
    quat_rotate,
    quat_slerp,
)
from phasematch.motion.transform import sample_frames


@dataclass
class Segment:
    source_frame: int  # the source frame at which the segment starts playing
    clip: str
    clip_index: int
    frames: list[float]  # fractional frames of the target clip, one per output frame
    playback_rate: float
    cost: dict[str, float]
    next_frame: float
    continuation: str | None = None
    widened: bool = False  # no target window within the frequency ratio (the least-cost one of all)
    widened_ratio: float | None = None


class Matcher(Protocol):
    def next_segment(self, frame: int) -> Segment: ...


@dataclass
class TargetDatabase:
    """What the player needs of the target: skeleton, fps, clip table, per-frame motion."""

    skeleton: Skeleton
    info: SkeletonInfo
    fps: float
    clip_starts: np.ndarray
    rotations: np.ndarray  # (F, J, 4)
    translations: np.ndarray  # (F, J, 3)

    def sample(self, clip_index: int, frames: np.ndarray, clip_frames: int) -> Motion:
        start = int(self.clip_starts[clip_index])
        clip = Motion(self.skeleton, self.fps,
                      np.asarray(self.rotations[start:start + clip_frames], dtype=np.float64),
                      np.asarray(self.translations[start:start + clip_frames], dtype=np.float64))
        return sample_frames(clip, frames)


class EngineMatcher:
    """In-process matching against a bundle (offline Algorithm 1, or the server's online path).

    embedding (offline only): the clip's `engine.embed_clip_frames(source, positions)`,
    when the caller already has it (one clip replayed against several databases).
    """

    def __init__(self, engine, source: str, target: str, positions: np.ndarray, fps: float, *,
                 online: bool = False, frequency_scaling: bool = True, embedding: dict | None = None,
                 tags=(), exclude_tags=(), footfall_sync: bool = True):
        if online and embedding is not None:
            raise ValueError("the online matcher embeds each query: no clip embedding")
        self.engine, self.source, self.target = engine, source, target
        self.positions, self.fps = positions, fps
        self.online, self.scaled = online, frequency_scaling
        self.tags, self.exclude_tags = tuple(tags), tuple(exclude_tags)
        self.footfall_sync = footfall_sync
        self.db = engine.database(target)
        self.start: tuple[int, float] | None = None
        if not online and embedding is None:
            embedding = engine.embed_clip_frames(source, positions)
        self.embedding = embedding

    def next_segment(self, frame: int) -> Segment:
        window = online_window(self.positions, frame, self.engine.character(self.source).window)
        if self.online:
            answer = self.engine.match(self.source, self.target, window, self.fps, start=self.start,
                                       frequency_scaling=self.scaled, tags=self.tags,
                                       exclude_tags=self.exclude_tags,
                                       footfall_sync=self.footfall_sync)
            results = answer.results
        else:
            # (the posted frames' own footfalls: the offline query is the clip's, not a
            # completed history's)
            steps = self.engine.source_steps(self.source, window)
            query = self.engine.offline_query(self.source, self.target, self.embedding, frame,
                                              scaled=self.scaled, steps=steps,
                                              footfall_sync=self.footfall_sync)
            results = self.engine.match_many(
                self.db, [query], [self.start], [1],
                filters=[self.engine.tag_filter(self.tags, self.exclude_tags)],
                source_steps=[steps if self.footfall_sync else None])[0]
        r = results[0]  # never empty: with none within the ratio, the widened answer
        self.start = (r.clip_index, min(r.next_frame, self.db.clips[r.clip_index].frames - 1))
        return Segment(frame, r.clip, r.clip_index, [float(x) for x in r.frames], r.playback_rate,
                       r.cost, r.next_frame, widened=r.widened, widened_ratio=r.widened_ratio)


def online_window(positions: np.ndarray, frame: int, window: int) -> np.ndarray:
    """The source frames up to `frame` (now): the window and two more, or as many as the
    clip has from its start (the engine completes a stream's first second)."""
    return positions[max(0, frame - window - 1):frame + 1]


@dataclass
class Player:
    """Plays segments on the target skeleton with root alignment and inertialization."""

    target: TargetDatabase
    clip_frames: dict[int, int]
    halflife: float = 0.1  # seconds
    output_fps: float = 30.0
    rotations: list[np.ndarray] = field(default_factory=list)
    translations: list[np.ndarray] = field(default_factory=list)

    @property
    def _root_chain(self) -> list[int]:
        chain, j = [], self.target.info.root
        while j >= 0:
            chain.append(j)
            j = int(self.target.skeleton.parents[j])
        return chain

    def play(self, segment: Segment, count: int) -> None:
        frames = np.asarray(segment.frames[:count])
        motion = self.target.sample(segment.clip_index, frames, self.clip_frames[segment.clip_index])
        rot, trans = motion.rotations.copy(), motion.translations.copy()
        if self.rotations:
            rot, trans = self._align(rot, trans)
            rot, trans = self._inertialize(rot, trans)
        self.rotations.append(rot)
        self.translations.append(trans)

    def _ground(self, rot0: np.ndarray, trans: np.ndarray) -> tuple[np.ndarray, float]:
        """Ground position and heading (yaw, radians) of the character root at frame 0."""
        sk, info = self.target.skeleton, self.target.info
        gpos = Motion(sk, self.output_fps, rot0[:1], trans[:1]).global_positions()
        pos = gpos[0, info.root].copy()
        pos[info.up_axis] = 0.0
        fwd = facing_directions(gpos, info, sk.parents, fps=self.output_fps, smooth_seconds=0)[0]
        h0, h1 = (a for a in range(3) if a != info.up_axis)
        return pos, float(np.arctan2(fwd[h0], fwd[h1]))

    def _align(self, rot: np.ndarray, trans: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rotate (about up) and move the segment so it starts where the last one ended."""
        up = self.target.info.up_axis
        prev_rot, prev_trans = self.rotations[-1], self.translations[-1]
        p_prev, yaw_prev = self._ground(prev_rot[-1:], prev_trans[-1:])
        if len(prev_trans) >= 2:  # carry the last frame's root velocity one frame on
            p_before, _ = self._ground(prev_rot[-2:-1], prev_trans[-2:-1])
            p_prev = p_prev + (p_prev - p_before)
        p_new, yaw_new = self._ground(rot[:1], trans[:1])
        yaw = quat_from_axis_angle(up, yaw_prev - yaw_new)
        rot[:, 0] = quat_mul(yaw[None], rot[:, 0])
        root = trans[:, 0] - p_new  # relative to the segment's ground start
        trans[:, 0] = quat_rotate(np.broadcast_to(yaw, root.shape[:-1] + (4,)), root) + p_prev
        return rot, trans

    def _inertialize(self, rot: np.ndarray, trans: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Decaying offsets from the previous last pose to the new first pose."""
        if self.halflife <= 0:
            return rot, trans
        prev_rot, prev_trans = self.rotations[-1][-1], self.translations[-1][-1]
        offset = quat_normalize(quat_mul(prev_rot, quat_conj(rot[0])))  # (J, 4)
        # Joints above the character root (the human data's static joint_Root) carry each
        # segment's alignment; rotating them would swing the body about a far pivot. Their
        # difference goes into the character root's offset instead, expressed in its parent.
        root, above = self._root_chain[0], self._root_chain[1:]
        if above:
            def parent_rotation(local: np.ndarray) -> np.ndarray:
                q = np.array([1.0, 0.0, 0.0, 0.0])
                for j in reversed(above):
                    q = quat_mul(q, local[j])
                return q

            p_prev, p_new = parent_rotation(prev_rot), parent_rotation(rot[0])
            offset[root] = quat_normalize(quat_mul(quat_mul(quat_conj(p_new), p_prev), offset[root]))
            offset[above] = [1.0, 0.0, 0.0, 0.0]
        offset = np.where(offset[:, :1] < 0, -offset, offset)
        t = np.arange(len(rot)) / self.output_fps
        decay = 0.5 ** (t / self.halflife)  # 1 at the transition, halving every half-life
        identity = np.zeros_like(offset)
        identity[:, 0] = 1.0
        for i, w in enumerate(decay):
            blend = quat_slerp(identity, offset, np.full(len(offset), w))
            rot[i] = quat_mul(blend, rot[i])
        # Translation channels below the character root only differ by small amounts
        # between clips; blend them the same way. The chain from the file's ROOT to the
        # character root (the human data's joint_Root -> Hips) carries the clip's world
        # position, which the alignment already placed: blending it would slide the body.
        pos_offset = prev_trans - trans[0]
        pos_offset[self._root_chain] = 0.0
        trans += decay[:, None, None] * pos_offset[None]
        # The root's height is each clip's own (the alignment moves it on the ground only):
        # a lying dog's hips at 15 cm and a running dog's at 44 would pop the whole body up
        # in one frame, legs still folded.  It decays from the last height like the rest.
        up = self.target.info.up_axis
        lift = self._root_height(prev_rot, prev_trans) - self._root_height(rot[0], trans[0])
        trans[:, 0, up] += decay * lift
        return rot, trans

    def _root_height(self, rot: np.ndarray, trans: np.ndarray) -> float:
        """The character root's height in one pose ((J, 4) rotations, (J, 3) translations)."""
        g = Motion(self.target.skeleton, self.output_fps, rot[None], trans[None]).global_positions()
        return float(g[0, self.target.info.root, self.target.info.up_axis])

    def motion(self, name: str) -> Motion:
        return Motion(self.target.skeleton, self.output_fps, np.concatenate(self.rotations),
                      np.concatenate(self.translations), name)


def run_replay(matcher: Matcher, target: TargetDatabase, clip_frames: dict[int, int], n_frames: int,
               fps: float, *, halflife: float = 0.1, realtime: bool = False) -> tuple[Motion, list[Segment]]:
    """The game loop: one output frame per source frame, a new segment when one runs out."""
    player = Player(target, clip_frames, halflife=halflife, output_fps=fps)
    segments: list[Segment] = []
    frame = 0
    started = time.monotonic()
    while frame < n_frames:
        if realtime:  # wait until this source frame is "now"
            delay = frame / fps - (time.monotonic() - started)
            if delay > 0:
                time.sleep(delay)
        seg = matcher.next_segment(frame)
        count = min(len(seg.frames), n_frames - frame)
        player.play(seg, count)
        segments.append(seg)
        frame += count
    return player.motion("replay"), segments


def target_from_engine(engine, target: str) -> tuple[TargetDatabase, dict[int, int]]:
    db = engine.database(target)
    ch = engine.character(target)
    return (TargetDatabase(ch.skeleton, ch.info, db.fps, db.clip_starts, db.rotations, db.translations),
            {i: c.frames for i, c in enumerate(db.clips)})


def guess_source(engine, motion: Motion) -> str:
    """The bundle character whose skeleton has the clip's joint names."""
    for name, ch in engine.characters.items():
        if ch.skeleton.names == motion.skeleton.names:
            return name
    raise SkeletonError(f"{motion.name}: no character of the bundle has this skeleton "
                        f"({', '.join(engine.characters)}); pass --source-character")


def check_joints(path: str | Path, joints: list[str], character: str, expected: list[str]) -> None:
    """Refuse a source clip whose joint names are not the character's skeleton's: the
    encoder reads joints by position, so another skeleton would play garbage silently."""
    joints, expected = list(joints), list(expected)
    if joints == expected:
        return

    def listed(names: list[str]) -> str:
        return ", ".join(names[:8]) + (f" and {len(names) - 8} more" if len(names) > 8 else "")

    extra = [n for n in joints if n not in expected]
    missing = [n for n in expected if n not in joints]
    if not extra and not missing:
        detail = "the same names in another order"
    else:
        detail = "; ".join(part for part in (
            f"not in {character}: {listed(extra)}" if extra else "",
            f"missing: {listed(missing)}" if missing else "") if part)
    raise SkeletonError(f"{path}: its {len(joints)} joints are not the skeleton of character "
                        f"{character!r} ({len(expected)} joints; {detail})")


def load_source(path: str | Path, fps: float) -> Motion:
    motion = read_bvh(path)
    return resample(motion, fps) if abs(motion.fps - fps) > 1e-6 else motion


def segments_log(segments: list[Segment]) -> list[dict]:
    return [{"source_frame": s.source_frame, "clip": s.clip, "clip_index": s.clip_index,
             "first_frame": s.frames[0], "frames": s.frames, "playback_rate": s.playback_rate,
             "cost": s.cost, "widened": s.widened, "widened_ratio": s.widened_ratio}
            for s in segments]


def write_log(path: str | Path, segments: list[Segment], meta: dict) -> None:
    Path(path).write_text(json.dumps({**meta, "segments": segments_log(segments)}, indent=1))
