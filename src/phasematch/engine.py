"""A loaded bundle that embeds pose windows and matches them: the runtime core.

Used by the server, the in-process replay and evaluation; numpy, onnxruntime and
faiss only (never torch). The server wraps `Engine.match` in HTTP; nothing here
knows about HTTP.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from phasematch.bundle import BundleError, load_array, read_manifest, verify_files
from phasematch.matching import (
    Match,
    MatchConfig,
    MatchIndex,
    Query,
    index_load,
    query_from_embedding,
    query_from_sequence,
    search,
    top_k,
)
from phasematch.motion import Normalizer, Skeleton, SkeletonInfo, compute_features
from phasematch.motion.features import WindowVelocities, body_speed
from phasematch.motion.skeleton import leg_length
from phasematch.runtime import ENCODER_OUTPUTS as EMBEDDING_KEYS
from phasematch.runtime.loaded import LoadedExport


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


def _grouped(items: list, key) -> dict:
    """Indices of items (None: skipped) by key(item), in order."""
    groups: dict = {}
    for i, item in enumerate(items):
        if item is not None:
            groups.setdefault(key(item), []).append(i)
    return groups


class Engine:
    def __init__(self, path: str | Path, *, threads: int = 1, verify_hashes: bool = True):
        self.path = Path(path)
        self.manifest = read_manifest(self.path)
        verify_files(self.path, self.manifest, hashes=verify_hashes)
        self.version = self.manifest["bundle_hash"]
        try:
            export = LoadedExport(self.path / "model", threads=threads)
        except Exception as exc:  # noqa: BLE001 (a model folder that will not load is a bad bundle)
            raise BundleError(f"{self.path / 'model'}: {exc}") from None
        self.match_config = MatchConfig(**self.manifest["match_config"])
        self.characters: dict[str, Character] = {}
        for name, meta in self.manifest["characters"].items():
            try:
                encoder, avgpose = export.encoder(name), export.avgpose(name)
            except Exception as exc:  # noqa: BLE001 (ONNX files that will not load: a bad bundle)
                raise BundleError(f"{self.path}: cannot load the ONNX files of {name!r} ({exc})") from None
            skeleton = Skeleton.from_dict(meta["skeleton"])
            info = SkeletonInfo.from_dict(meta["skeleton_info"])
            self.characters[name] = Character(
                name=name, fps=float(meta["fps"]), window=int(meta["window"]), skeleton=skeleton,
                info=info, encoder=encoder, avgpose=avgpose,
                pose_norm=Normalizer.from_dict(meta["pose_norm"]), leg=leg_length(skeleton, info))
        self.databases: dict[str, Database] = {}
        for name in self.manifest["databases"]:
            self.databases[name] = self._load_database(name)

    def _load_database(self, name: str) -> Database:
        root = self.path / "databases" / name
        try:
            index = index_load(root / "matching", mmap=True)  # after verify_files: hashes checked
        except (OSError, ValueError, RuntimeError, KeyError) as exc:
            raise BundleError(f"{root / 'matching'}: cannot load the index ({exc})") from None
        n = index.database.frequency.shape[0]
        try:
            clips_raw = json.loads((root / "clips.json").read_text())
            clips = [Clip(c["name"], int(c["start"]), int(c["frames"]), float(c["fps"]),
                          bool(c["mirrored"]), dict(c["labels"])) for c in clips_raw]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise BundleError(f"{root / 'clips.json'}: unreadable clip table ({exc})") from None
        if sum(c.frames for c in clips) != n:
            raise BundleError(f"{root}: clip table covers {sum(c.frames for c in clips)} frames, "
                              f"the index {n}")
        L = self.manifest["training"]["model_config"]["latent_channels"]
        shapes = {"phase": (n,), "frequency": (n,), "amplitude": (n, L, 2), "code": (n,),
                  "manifold": (n, L)}
        embedding = {k: load_array(root / "embedding" / f"{k}.npy", shape=shapes[k]) for k in EMBEDDING_KEYS}
        J = self.characters[name].skeleton.n_joints
        rotations = load_array(root / "motion" / "rotations.npy", dtype=np.float32,
                               shape=(n, J, 4), mmap=True)
        translations = load_array(root / "motion" / "translations.npy", dtype=np.float32,
                                  shape=(n, J, 3), mmap=True)
        root_speed = load_array(root / "motion" / "root_speed.npy", shape=(n,))
        for key, rows in (("cycle", index.database.cycle.vectors), ("fixed", index.database.fixed.vectors)):
            if rows.shape[0] != n:
                raise BundleError(f"{root}: {key} windows have {rows.shape[0]} rows, frames {n}")
        for mode, mi in index.modes.items():
            valid = index.database.starts(mi.scaled)  # (valid windows, not blocked frames')
            if mi.ivf.ntotal != int(valid.sum()):
                raise BundleError(f"{root}: index {mode} has {mi.ivf.ntotal} rows, "
                                  f"{int(valid.sum())} candidate windows")
        starts = np.array([c.start for c in clips])
        ch = self.characters[name]
        speeds = body_speed(root_speed, ch.leg, ch.window, starts, [c.frames for c in clips])
        return Database(name, index, clips, starts, embedding, rotations, translations,
                        root_speed, speeds)

    # ------------------------------------------------------------ embedding

    def character(self, name: str) -> Character:
        try:
            return self.characters[name]
        except KeyError:
            raise MatchRequestError("unknown_character", f"unknown character {name!r}; "
                                    f"known: {', '.join(self.characters)}") from None

    def database(self, name: str) -> Database:
        try:
            return self.databases[name]
        except KeyError:
            raise MatchRequestError("unknown_database", f"unknown database {name!r}; "
                                    f"known: {', '.join(self.databases)}") from None

    def window_tail(self, character: str, positions: np.ndarray, fps: float) -> np.ndarray:
        """Checked global positions (F, J, 3) -> the last frames at the character's fps: the
        window and up to two more, which make its edge velocities central differences.
        Raises MatchRequestError naming what is wrong with the window."""
        ch = self.character(character)
        positions = np.asarray(positions, dtype=np.float64)
        J = ch.skeleton.n_joints
        if positions.ndim != 3 or positions.shape[1:] != (J, 3):
            raise MatchRequestError("bad_shape", f"positions must be frames x {J} joints x 3 for "
                                    f"{character!r}, got {'x'.join(map(str, positions.shape))}")
        if not np.isfinite(positions).all():
            raise MatchRequestError("not_finite", "positions contain NaN or infinity")
        if not (np.isfinite(fps) and 0.5 * ch.fps <= fps <= 4 * ch.fps):
            raise MatchRequestError("bad_fps", f"fps {fps:g} is unusable for {character!r}; send "
                                    f"{ch.fps:g} fps (accepted {0.5 * ch.fps:g} to {4 * ch.fps:g})")
        need = frames_needed(ch.window, ch.fps, fps)
        if positions.shape[0] < need:
            raise MatchRequestError("too_few_frames", f"need at least {need} frames (one second "
                                    f"at {fps:g} fps), got {positions.shape[0]}")
        if abs(fps - ch.fps) > 1e-6:
            positions = resample_positions(positions, fps, ch.fps)
        return positions[-min(len(positions), ch.window + 2):]

    def embed(self, character: str, positions: np.ndarray, fps: float) -> Embedding:
        return self.embed_tails(character, [self.window_tail(character, positions, fps)])[0]

    def embed_tails(self, character: str, tails: list[np.ndarray]) -> list[Embedding]:
        """Windows checked by `window_tail` -> their embeddings: the features of the tails of
        one length at once (frames first, the batch second), one encoder call (the server
        embeds the requests waiting together; a batch costs about what two single calls do)."""
        ch = self.character(character)
        if len(tails) == 1:  # as it is: the bookkeeping below costs a lone window 10%
            velocities = ch.window_velocities(len(tails[0]))
            windows, speed = velocities.network_input(tails[0], ch.info.root)
            windows, speeds = windows[None], [np.log1p(speed / ch.leg)]
        else:
            by_length: dict[int, list[int]] = {}
            for i, tail in enumerate(tails):
                by_length.setdefault(len(tail), []).append(i)
            windows = np.empty((len(tails), ch.skeleton.n_joints * 3, ch.window), np.float32)
            speeds = np.empty(len(tails))
            for members in by_length.values():
                stacked = np.stack([tails[i] for i in members], axis=1)  # (F, B, J, 3)
                windows[members], speed = ch.window_velocities(len(stacked)).network_input(
                    stacked, ch.info.root)
                speeds[members] = np.log1p(speed / ch.leg)
        out = ch.encoder.encode(windows)
        half = ch.window // 2
        found = []
        for i in range(len(tails)):
            phase, freq = float(out["phase"][i]), float(out["frequency"][i])
            found.append(Embedding(phase=phase, frequency=freq, amplitude=out["amplitude"][i],
                                   code=int(out["code"][i]), manifold=out["manifold"][i],
                                   phase_now=float((phase + freq * half / ch.fps) % 1.0),
                                   speed=float(speeds[i])))
        return found

    # ------------------------------------------------------------ matching

    def start_pose(self, db: Database, start: tuple[int, float] | None) -> np.ndarray | None:
        """J of the target frame the client is playing (or will play next)."""
        if start is None:
            return None
        g = db.global_frame(int(start[0]), float(start[1]))
        return np.asarray(db.index.database.pose[round(min(g, db.clip_starts[start[0]]
                                                       + db.clips[start[0]].frames - 1))])

    def match_many(self, db: Database, queries: list[Query], starts: list, ks: list[int], *,
                   fallback: bool = True) -> list[list[Result]]:
        """The one match path (the server's rounds, replay, evaluation): each query with the
        start it continues from (None: a new stream) and how many results it wants.  k == 1
        through the index with the bundle's calibrated policy, all together (search);
        fallback=False, the server's latency bound, never asks the brute-force oracle (its
        answer may then be a near-optimum: calibration measured how often, in
        matching.json).  k > 1 by brute force (top_k, for inspection)."""
        poses = [self.start_pose(db, s) for s in starts]
        out: list[list[Result]] = [[] for _ in queries]
        single = [i for i, k in enumerate(ks) if k == 1]
        if single:
            policy = db.index.policy if fallback else replace(db.index.policy,
                                                              oracle_fallback=False)
            found = search(db.index, [queries[i] for i in single], [poses[i] for i in single],
                           policy)
            for i, m in zip(single, found):
                out[i] = [self._result(db, m)] if m is not None else []
        for i, k in enumerate(ks):
            if k != 1:
                out[i] = [self._result(db, m) for m in top_k(db.index.database, queries[i],
                                                              poses[i], k, db.index.config)]
        return out

    def _result(self, db: Database, m: Match) -> Result:
        clip, local = db.locate(m.frame)
        start = db.clip_starts[clip]
        return Result(
            clip=db.clips[clip].name, clip_index=clip, frame=local,
            frames=np.asarray(m.frames) - start, playback_rate=float(m.rate),
            cost=db.index.database.layout(True, db.index.config).breakdown(m),
            next_frame=float(m.frame + len(m.frames) * m.rate - start),
            widened=bool(m.widened),
            widened_ratio=None if m.widened_ratio is None else float(m.widened_ratio))

    def match(self, character: str, database: str, positions: np.ndarray, fps: float, *,
              start: tuple[int, float] | None = None, frequency_scaling: bool = True,
              k: int = 1, fallback: bool = True) -> MatchAnswer:
        """A window of the source character (last frame = now) -> what the target plays next."""
        self.database(database)
        request = MatchRequest(character, database, self.window_tail(character, positions, fps),
                               start, k, frequency_scaling)
        answer = self.answer_many([request], fallback=fallback)[0]
        if isinstance(answer, MatchRequestError):
            raise answer
        return answer

    def query(self, request: MatchRequest, emb: Embedding) -> Query:
        """The control of a request's embedded window, extrapolated from its last frame."""
        if not (np.isfinite(emb.phase_now) and np.isfinite(emb.frequency)):
            raise MatchRequestError("unusable_window", "the window has no usable phase "
                                    "(non-finite embedding)")
        return query_from_embedding(
            emb.phase_now, emb.frequency, emb.amplitude, self.characters[request.character].fps,
            self.databases[request.database].index.database.window_config,
            scaled=request.frequency_scaling, speed=emb.speed)

    def answer_many(self, requests: list[MatchRequest], *, fallback: bool = True
                    ) -> list[MatchAnswer | MatchRequestError]:
        """Requests (windows checked by window_tail) -> their answers, or the error each
        raised, in order: one encoder call per character, one search per database
        (match_many; fallback as there).  Each answer's timings hold its share of the
        embedding and search time and the size of the batch it was embedded in."""
        out: list = [None] * len(requests)
        embedded: dict[int, Embedding] = {}
        timings: list[dict] = [{} for _ in requests]
        for character, members in _grouped(requests, lambda r: r.character).items():
            t0 = time.perf_counter()
            found = self.embed_tails(character, [requests[i].tail for i in members])
            share = (time.perf_counter() - t0) / len(members)
            for i, emb in zip(members, found):
                embedded[i] = emb
                timings[i].update(embed=share, batch=len(members))
        queries: dict[int, Query] = {}
        for i, emb in embedded.items():
            try:
                queries[i] = self.query(requests[i], emb)
            except MatchRequestError as exc:
                out[i] = exc
        for database, members in _grouped([requests[i] if i in queries else None
                                           for i in range(len(requests))],
                                          lambda r: r.database).items():
            db = self.databases[database]
            t1 = time.perf_counter()
            found = self.match_many(db, [queries[i] for i in members],
                                    [requests[i].start for i in members],
                                    [requests[i].k for i in members], fallback=fallback)
            share = (time.perf_counter() - t1) / len(members)
            for i, results in zip(members, found):
                r, emb, query = requests[i], embedded[i], queries[i]
                timings[i]["search"] = share
                if not results:
                    # (no window within the frequency ratio is answered widened: empty only
                    # when the database has no window that ends inside its clip)
                    out[i] = MatchRequestError("no_match", f"the database {database!r} has no "
                                               "window to play in this mode (every clip is "
                                               "shorter than one)")
                    continue
                out[i] = MatchAnswer(results=results, scaled=r.frequency_scaling,
                                     pose_used=r.start is not None, timings=timings[i],
                                     query={"phase": emb.phase_now, "frequency": query.frequency,
                                            "code": emb.code, "cycle_frames": query.frames})
        return out

    def embed_clip_frames(self, character: str, positions: np.ndarray, batch: int = 1024) -> dict:
        """Centred-window embedding of every frame of a whole clip (offline, Algorithm 1),
        with each frame's body speed ("speed")."""
        ch = self.character(character)
        feats = compute_features(positions, ch.info, ch.skeleton.parents, ch.fps)
        vel = feats.velocities.reshape(len(positions), -1).astype(np.float32)  # (F, C)
        half = ch.window // 2
        idx = np.clip(np.arange(len(vel))[:, None] + np.arange(-half, half + 1)[None], 0, len(vel) - 1)
        parts = []
        for s in range(0, len(vel), batch):
            parts.append(ch.encoder.encode(np.ascontiguousarray(vel[idx[s:s + batch]].transpose(0, 2, 1))))
        out = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        out["speed"] = body_speed(feats.root_speed, ch.leg, ch.window)
        return out

    def offline_query(self, character: str, database: str, emb: dict, frame: int,
                      scaled: bool = True) -> Query:
        ch = self.character(character)
        return query_from_sequence(emb["phase"], emb["frequency"], emb["amplitude"], ch.fps, frame,
                                   self.database(database).index.database.window_config,
                                   scaled=scaled, speed=float(emb["speed"][frame]))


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
