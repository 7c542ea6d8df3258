"""The engine's types: what a loaded bundle holds, what a request asks, what it answers."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from phasematch.matching import MatchIndex
from phasematch.motion import Normalizer, Skeleton, SkeletonInfo
from phasematch.motion.features import WindowVelocities


def frames_needed(window: int, character_fps: float, fps: float) -> int:
    """The fewest frames at ``fps`` that span a character's window of ``window`` frames at
    its own rate (one second)."""
    return int(np.ceil((window - 1) * fps / character_fps)) + 1


class MatchRequestError(ValueError):
    """A request the engine cannot answer; `code` is a short machine-readable reason."""

    def __init__(self, code: str, detail: str):
        super().__init__(detail)
        self.code = code
        self.detail = detail


@dataclass
class Embedding:
    phase: float  # cycles at the window's pivot (centre) frame
    frequency: float  # Hz
    amplitude: np.ndarray  # (L, 2)
    code: int
    manifold: np.ndarray  # (L,) P at the pivot
    phase_now: float  # advanced to the window's last frame
    speed: float = 0.0  # log(1 + mean root speed over the window in leg lengths per second)


@dataclass
class Character:
    name: str
    fps: float
    window: int  # T frames
    skeleton: Skeleton
    info: SkeletonInfo
    encoder: object  # runtime.sessions.OnnxEncoder
    avgpose: object
    pose_norm: Normalizer
    leg: float = 1.0  # leg length (units): the body size speeds are measured in
    # motion.features.WindowVelocities by tail length (a window and up to two more frames)
    velocities: dict[int, WindowVelocities] = field(default_factory=dict, repr=False)

    def window_velocities(self, n_frames: int) -> WindowVelocities:
        found = self.velocities.get(n_frames)
        if found is None:
            found = self.velocities[n_frames] = WindowVelocities(
                self.info, self.skeleton.parents, self.skeleton.n_joints, self.fps, n_frames,
                self.window)
        return found


@dataclass
class Clip:
    name: str
    start: int
    frames: int
    fps: float
    mirrored: bool
    labels: dict
    tags: tuple[str, ...] = ()  # the clip's tags (annotations and file-name labels)


@dataclass
class Database:
    name: str
    index: MatchIndex
    clips: list[Clip]
    clip_starts: np.ndarray
    embedding: dict[str, np.ndarray]
    rotations: np.ndarray  # (F, J, 4) float32, memory-mapped
    translations: np.ndarray  # (F, J, 3) float32, memory-mapped
    root_speed: np.ndarray  # (F,)
    body_speed: np.ndarray  # (F,) motion.features.body_speed of every frame
    # the database frames (sorted, fractional) of the footfalls of its stepping feet, and
    # the two feet with the most of them (joint indices; the character's own footfalls when
    # it is the source): None and () in bundles built before footfalls were stored
    footfalls: np.ndarray | None = None
    footfall_joints: tuple[int, ...] = ()
    # the counting foot's stride phase less the manifold phase, circular mean over the frames
    # in a stride: where each character's foot strikes on the shared cycle (a trained
    # manifold may put the dog's left hind strike half a cycle from the human's left foot);
    # the database's side phases are its stride phases less it (Engine.phase_shift)
    side_offset: float = 0.0
    # side_offset at each body speed (motion.footfalls.offsets_by_speed's grid): where the
    # counting foot strikes as the gait changes; None without footfalls
    speed_offsets: np.ndarray | None = None

    @property
    def fps(self) -> float:
        return self.index.database.fps

    def locate(self, frame: float) -> tuple[int, float]:
        """Global database frame -> (clip index, frame within the clip)."""
        c = int(self.clip_starts.searchsorted(math.floor(frame), side="right")) - 1
        return c, float(frame - self.clip_starts[c])

    def global_frame(self, clip: int, frame: float) -> float:
        if not 0 <= clip < len(self.clips):
            raise MatchRequestError("unknown_clip", f"clip index {clip} is outside 0..{len(self.clips) - 1}")
        if not 0 <= frame < self.clips[clip].frames:
            raise MatchRequestError("bad_frame", f"frame {frame} is outside clip "
                                    f"{self.clips[clip].name!r} (0..{self.clips[clip].frames - 1})")
        return self.clip_starts[clip] + frame


@dataclass
class Result:
    clip: str
    clip_index: int
    frame: float  # first database frame, within the clip
    frames: np.ndarray  # fractional frames within the clip, one per output frame
    playback_rate: float
    cost: dict[str, float]
    next_frame: float  # within the clip: where the following segment continues
    # no window was within the frequency-ratio cap: the least-cost window of all, whose
    # max(f_query / f_target, f_target / f_query) is widened_ratio (matching.widened_search)
    widened: bool = False
    widened_ratio: float | None = None
    database: str = ""  # the target database it comes from (a request may search several)
    tags: tuple[str, ...] = ()  # the clip's tags
    mirrored: bool = False  # the clip is a mirrored copy of a source clip
    continued: bool = False  # it continues the segment playing (continuing_pose_bias spared)
    footfalls_synced: int = 0  # target footfalls warped onto the source's (footfall_sync.py)


@dataclass
class MatchAnswer:
    results: list[Result]
    query: dict
    scaled: bool
    pose_used: bool
    timings: dict = field(default_factory=dict)


@dataclass
class MatchRequest:
    """One window to answer (Engine.answer_many)."""

    character: str
    database: str
    tail: np.ndarray  # Engine.window_tail of its positions
    start: tuple[int, float] | None  # (clip, frame) the stream continues from; None: new
    k: int = 1
    frequency_scaling: bool = True
    tags: tuple[str, ...] = ()  # the segment must start on a frame carrying all of them
    exclude_tags: tuple[str, ...] = ()  # and none of them
    databases: tuple[str, ...] = ()  # more target databases to search beside ``database``
    footfall_sync: bool = True  # warp each segment so the footfalls fall in step (footfall_sync.py)
    completed: int = 0  # leading tail frames completed (Engine.posted_tail: a stream's first second)


def resample_positions(positions: np.ndarray, fps: float, target: float) -> np.ndarray:
    """Linear resampling of positions (F, J, 3) to another rate, ending on the last frame."""
    duration = (len(positions) - 1) / fps
    n = int(np.floor(duration * target + 1e-9)) + 1
    t = duration - np.arange(n)[::-1] / target  # aligned so the last sample is "now"
    u = t * fps
    lo = np.clip(np.floor(u).astype(int), 0, len(positions) - 1)
    hi = np.minimum(lo + 1, len(positions) - 1)
    w = (u - lo)[:, None, None]
    return positions[lo] * (1 - w) + positions[hi] * w
