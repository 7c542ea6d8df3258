"""The Engine: a loaded bundle that embeds pose windows and answers what to play."""

from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from phasematch.bundle import BundleError, load_array, read_manifest, verify_files
from phasematch.engine.footfall_sync import SourceSteps, recent_steps, synced_frames
from phasematch.engine.history import HistoryCompleter
from phasematch.engine.types import (
    Character,
    Clip,
    Database,
    Embedding,
    MatchAnswer,
    MatchRequest,
    MatchRequestError,
    Result,
    frames_needed,
    resample_positions,
)
from phasematch.matching import (
    Match,
    MatchConfig,
    NoCandidate,
    Query,
    TagFilter,
    UnknownTag,
    index_load,
    query_from_embedding,
    query_from_sequence,
    search,
    top_k,
)
from phasematch.motion import Normalizer, Skeleton, SkeletonInfo, compute_features
from phasematch.motion.features import body_speed, root_speed
from phasematch.motion.footfalls import OFFSET_SPEED_STEP, counted_pair, database_sides, offsets_by_speed
from phasematch.motion.skeleton import leg_length
from phasematch.runtime import ENCODER_OUTPUTS as EMBEDDING_KEYS
from phasematch.runtime.loaded import LoadedExport

# A segment plays at most this long before the next query, however slow the query's cycle:
# a source standing still reads a cycle of 2 s or more, and a stream that starts idle must
# not keep playing a still target for that long after the source starts to move.
MAX_SEGMENT_SECONDS = 1.0
# While the source stands still or changes speed (starts, stops, speeds up), a segment plays
# at most REACT_SECONDS, and its query's speed is the mean over the last REACT_SECONDS: the
# one-second window lags such a change, and re-asking soon with the speed of now lets the
# answer follow it within a fraction of a cycle (the server's path: the offline replay's
# centred windows see the coming frames and do not lag).  The source stands still below
# STILL_LEG_SPEED leg lengths/s over its window; its speed changes where the last
# REACT_SECONDS' mean and the window's differ by more than SPEED_CHANGE in log(1 + leg
# lengths/s) (steady walks and runs stay under 0.13 on the real data's 99th percentile).
REACT_SECONDS = 0.25
STILL_LEG_SPEED = 0.3
SPEED_CHANGE = 0.2


class Engine:
    def __init__(self, path: str | Path, *, threads: int = 1, verify_hashes: bool = True,
                 max_segment_seconds: float | None = MAX_SEGMENT_SECONDS):
        """max_segment_seconds: the longest segment an answer plays (None: one query cycle,
        the paper's)."""
        self.path = Path(path)
        self.max_segment_seconds = max_segment_seconds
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
        # a stream's first second is completed from the source character's own database
        self.histories = {name: HistoryCompleter(self.characters[name], db)
                          for name, db in self.databases.items()
                          if name in self.characters and abs(db.fps - self.characters[name].fps) < 1e-6}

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
                          bool(c["mirrored"]), dict(c["labels"]), tuple(c.get("tags", ())))
                     for c in clips_raw]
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
        footfalls, joints, offset, speed_offsets = None, (), 0.0, None
        if f"databases/{name}/motion/footfalls.npy" in self.manifest["files"]:
            steps = load_array(root / "motion" / "footfalls.npy", dtype=np.float64, shape=(None, 2))
            if len(steps) and not (np.isfinite(steps).all() and (steps[:, 0] >= 0).all()
                                   and (steps[:, 0] < n).all() and (np.diff(steps[:, 0]) >= 0).all()
                                   and np.isin(steps[:, 1], np.arange(len(ch.info.feet))).all()):
                raise BundleError(f"{root / 'motion' / 'footfalls.npy'}: footfalls must be sorted "
                                  f"database frames (0..{n - 1}) and feet (0..{len(ch.info.feet) - 1})")
            footfalls = np.ascontiguousarray(steps[:, 0])
            if len(steps):
                # the side term's counting foot, the first of the pair, as recent_steps' is
                joints = tuple(int(ch.info.feet[f]) for f in counted_pair(steps))
                side, offset = database_sides(steps, starts, n, ch.fps, embedding["phase"])
                speed_offsets = offsets_by_speed(side + offset, embedding["phase"], speeds)
                if index.database.side_phase is None:  # (an index with side coordinates
                    # stores its own phases: the ones its vectors were built from)
                    index.database.with_sides(side, index.config.lambda_side)
        return Database(name, index, clips, starts, embedding, rotations, translations,
                        root_speed, speeds, footfalls, joints, offset, speed_offsets)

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
        Raises MatchRequestError naming what is wrong with the window (too_few_frames for
        one shorter than a second: `posted_tail` completes those)."""
        return self._tail(character, positions, fps, complete=False)[0]

    def posted_tail(self, character: str, positions: np.ndarray, fps: float) -> tuple[np.ndarray, int]:
        """A posted window (at least one frame) -> (its window_tail, how many of the tail's
        leading frames were completed): a window shorter than one second (a stream's first
        second) gets the frames before it from the character's own database (history.py),
        or its oldest frame repeated where the bundle has none."""
        return self._tail(character, positions, fps, complete=True)

    def _tail(self, character: str, positions: np.ndarray, fps: float, complete: bool
              ) -> tuple[np.ndarray, int]:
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
        short = positions.shape[0] < need
        if short and not (complete and len(positions)):
            at_least = f"{need} frames (one second at {fps:g} fps)" if not complete else "one frame"
            raise MatchRequestError("too_few_frames", f"need at least {at_least}, got {positions.shape[0]}")
        if abs(fps - ch.fps) > 1e-6:
            positions = resample_positions(positions, fps, ch.fps)
        keep = ch.window + 2
        if not short:
            return positions[-min(len(positions), keep):], 0
        missing = keep - len(positions)
        history = self.histories.get(character)
        before = None if history is None else history.complete(positions, missing)
        if before is None:
            before = np.repeat(positions[:1], missing, axis=0)
        return np.concatenate([before, positions]), missing

    def embed(self, character: str, positions: np.ndarray, fps: float) -> Embedding:
        return self.embed_tails(character, [self.posted_tail(character, positions, fps)[0]])[0]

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
                   fallback: bool = True, filters: list[TagFilter | None] | None = None,
                   source_steps: list[SourceSteps | None] | None = None,
                   reacting: list[bool] | None = None) -> list[list[Result]]:
        """The one match path (the server's rounds, replay, evaluation): each query with the
        start it continues from (None: a new stream; the window starting there is the one
        that continues the segment, spared the continuing bias), how many results it wants
        and its tag filter.  k == 1 through the index with the bundle's calibrated policy,
        all together (search); fallback=False, the server's latency bound, never asks the
        brute-force oracle (its answer may then be a near-optimum: calibration measured how
        often, in matching.json).  k > 1 by brute force (top_k, for inspection).
        source_steps: per query, the source's recent footfalls (Engine.source_steps), its
        results' frames then warped into step (footfall_sync.py); None: played as matched.
        reacting: per query, Engine.reacting of its source (its segment then at most
        REACT_SECONDS); None: none is.
        Raises MatchRequestError for an unknown tag or a filter that leaves no candidate."""
        poses = [self.start_pose(db, s) for s in starts]
        continuing = [None if s is None else self.start_frame(db, s) for s in starts]
        filters = [None] * len(queries) if filters is None else filters
        steps = [None] * len(queries) if source_steps is None else source_steps
        reacting = [False] * len(queries) if reacting is None else reacting
        caps = [self._segment_frames(db, q, r) for q, r in zip(queries, reacting)]
        out: list[list[Result]] = [[] for _ in queries]
        single = [i for i, k in enumerate(ks) if k == 1]
        try:
            if single:
                policy = db.index.policy if fallback else replace(db.index.policy,
                                                                  oracle_fallback=False)
                found = search(db.index, [queries[i] for i in single],
                               [poses[i] for i in single], policy,
                               filters=[filters[i] for i in single],
                               continuing=[continuing[i] for i in single])
                for i, m in zip(single, found):
                    out[i] = [self._result(db, m, steps[i], caps[i])] if m is not None else []
            for i, k in enumerate(ks):
                if k != 1:
                    out[i] = [self._result(db, m, steps[i], caps[i]) for m in top_k(
                        db.index.database, queries[i], poses[i], k, db.index.config,
                        tag_filter=filters[i], continuing=continuing[i])]
        except NoCandidate as exc:
            raise MatchRequestError("no_candidate", f"database {db.name!r}: {exc}") from None
        except UnknownTag as exc:
            raise MatchRequestError("unknown_tag", f"database {db.name!r}: {exc}") from None
        return out

    @staticmethod
    def tag_filter(tags=(), exclude_tags=()) -> TagFilter | None:
        """The filter of a request's tags (None: none given)."""
        if not tags and not exclude_tags:
            return None
        return TagFilter(frozenset(tags), frozenset(exclude_tags))

    def start_frame(self, db: Database, start: tuple[int, float]) -> int:
        """The database frame whose window continues the segment playing at start."""
        g = db.global_frame(int(start[0]), float(start[1]))
        last = db.clip_starts[start[0]] + db.clips[start[0]].frames - 1
        return int(min(round(g), last))

    def targets(self, request: MatchRequest) -> tuple[str, ...]:
        """The databases a request searches: its own, then the others it names (checked).
        Across databases the costs compare as they are, but for the start pose: a start
        belongs to its own database, so an answer elsewhere pays the bounded pose term's
        most (max_pose_cost, leaving the pose) and the continuing bias; with the paper's
        unbounded pose term a start cannot be weighed against another database."""
        names = tuple(dict.fromkeys((request.database, *request.databases)))
        for name in names:
            self.database(name)
        if len(names) > 1 and request.start is not None and self.match_config.max_pose_cost is None:
            raise MatchRequestError("unbounded_pose", "several databases with a start need a "
                                    "bounded pose term (build --max-pose-cost): a start pose "
                                    "cannot be compared with another database's poses")
        return names

    def _elsewhere(self, result: Result, request: MatchRequest) -> Result:
        """An answer from another database than the start's: it leaves the start pose (the
        pose term's bound) and does not continue the segment (the continuing bias)."""
        own = self.databases[request.database].index.database.controls
        cost = dict(result.cost)
        extra_pose = float(self.match_config.max_pose_cost) - cost["pose"]
        cost["pose"] = float(self.match_config.max_pose_cost)
        cost["bias"] = cost.get("bias", 0.0) + float(own.continuing_bias)
        cost["total"] += extra_pose + float(own.continuing_bias)
        return replace(result, cost=cost)

    @staticmethod
    def _reach(db: Database, clip: int, frame: int) -> float:
        """The last database frame a segment starting at `frame` may play: its clip's last,
        or the one before the next excluded frame (the window's next frame, too, is read)."""
        end = int(db.clip_starts[clip] + db.clips[clip].frames - 1)
        excluded = np.flatnonzero(db.index.database.controls.excluded[frame:end + 1])
        return float(frame + excluded[0] - 2 if len(excluded) else end - 1)

    def _segment_frames(self, db: Database, query: Query, reacting: bool = False) -> int | None:
        """The most output frames a segment of this query plays (max_segment_seconds, or
        REACT_SECONDS while the source reacts, at the query's rate: L_i = fps / f scaled,
        fixed_seconds * fps fixed); None: no cap."""
        seconds = self.max_segment_seconds
        if reacting:
            seconds = REACT_SECONDS if seconds is None else min(seconds, REACT_SECONDS)
        if seconds is None:
            return None
        per_second = (query.frames * query.frequency if query.scaled
                      else query.frames / db.index.database.window_config.fixed_seconds)
        return max(1, round(seconds * per_second))

    def _result(self, db: Database, m: Match, steps: SourceSteps | None = None,
                max_frames: int | None = None) -> Result:
        clip, local = db.locate(m.frame)
        start = db.clip_starts[clip]
        frames, synced = np.asarray(m.frames)[:max_frames], 0
        next_frame = float(m.frame + len(frames) * m.rate)
        if steps is not None and db.footfalls is not None and len(frames):
            frames, next_frame, synced = synced_frames(frames, m.rate, m.query_frames, db.footfalls,
                                                       steps, self._reach(db, clip, m.frame))
        return Result(
            clip=db.clips[clip].name, clip_index=clip, frame=local,
            frames=frames - start, playback_rate=float(m.rate), footfalls_synced=synced,
            cost=db.index.database.layout(True, db.index.config).breakdown(m),
            next_frame=float(next_frame - start),
            widened=bool(m.widened),
            widened_ratio=None if m.widened_ratio is None else float(m.widened_ratio),
            database=db.name, tags=db.clips[clip].tags, mirrored=db.clips[clip].mirrored,
            continued=bool(m.continued))

    def match(self, character: str, database: str, positions: np.ndarray, fps: float, *,
              start: tuple[int, float] | None = None, frequency_scaling: bool = True,
              k: int = 1, fallback: bool = True, tags=(), exclude_tags=(),
              databases=(), footfall_sync: bool = True) -> MatchAnswer:
        """A window of the source character (last frame = now) -> what the target plays next
        (tags, exclude_tags, databases, footfall_sync: MatchRequest's)."""
        self.database(database)
        tail, completed = self.posted_tail(character, positions, fps)
        request = MatchRequest(character, database, tail, start, k, frequency_scaling,
                               tags=tuple(tags), exclude_tags=tuple(exclude_tags),
                               databases=tuple(databases), footfall_sync=footfall_sync,
                               completed=completed)
        answer = self.answer_many([request], fallback=fallback)[0]
        if isinstance(answer, MatchRequestError):
            raise answer
        return answer

    def query(self, request: MatchRequest, emb: Embedding, database: str | None = None,
              steps: SourceSteps | None = None) -> Query:
        """The control of a request's embedded window searching a database (default its
        own), extrapolated from its last frame; in the database's phase where the request
        syncs footfalls (phase_shift), with its source's side where steps hold one."""
        if not (np.isfinite(emb.phase_now) and np.isfinite(emb.frequency)):
            raise MatchRequestError("unusable_window", "the window has no usable phase "
                                    "(non-finite embedding)")
        name = request.database if database is None else database
        shift, side_shift = (self.phase_shift(request.character, name, emb.speed)
                             if request.footfall_sync else (0.0, 0.0))
        query = query_from_embedding(
            emb.phase_now + shift, emb.frequency, emb.amplitude,
            self.characters[request.character].fps,
            self.databases[name].index.database.window_config,
            scaled=request.frequency_scaling, speed=emb.speed)
        return self.with_side(query, steps, side_shift)

    def phase_shift(self, character: str, database: str, speed: float | None) -> tuple[float, float]:
        """(cycles added to a source character's manifold phase to search a database, and
        to its side): each character's counting foot strikes at its own place on the shared
        cycle (a trained manifold may put the dog's left hind strike half a cycle from the
        human's left foot, and a gallop's elsewhere than a walk's), so matching the phase
        as it is starts every segment out of step.  The phase shifts by the source's offset
        less the database's at the query's body speed (Database.speed_offsets; the speed
        term plays a target at about that speed), and the side by the overall offsets', so
        that the side term compares both feet's stride phases as they are.  (0, 0) for the
        character's own database, or where either has no footfalls."""
        own, target = self.databases.get(character), self.database(database)
        if (own is None or own is target or own.speed_offsets is None
                or target.speed_offsets is None):
            return 0.0, 0.0
        at = 0 if speed is None or not np.isfinite(speed) else round(float(speed) / OFFSET_SPEED_STEP)
        at = min(max(at, 0), len(target.speed_offsets) - 1)
        shift = own.speed_offsets[at] - target.speed_offsets[at]
        side_shift = own.side_offset - target.side_offset
        return float((shift + 0.5) % 1.0 - 0.5), float(side_shift % 1.0)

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
        reacting = {i: self.reacting(requests[i].character, requests[i].tail, requests[i].completed)
                    for i in embedded}
        steps = {i: self.source_steps(requests[i].character, requests[i].tail) for i in embedded}
        searched: dict[int, Embedding] = {}  # the embedding each query is built from
        for i, emb in embedded.items():
            if reacting[i] is not None:  # the window's mean speed lags the change
                emb = replace(emb, speed=reacting[i])
            searched[i] = emb
            try:  # (the query of the request's own database; another's is shifted)
                queries[i] = self.query(requests[i], emb, steps=steps[i])
            except MatchRequestError as exc:
                out[i] = exc
        jobs: dict[str, list[int]] = {}  # target database -> the requests searching it
        for i in list(queries):
            try:
                for name in self.targets(requests[i]):
                    jobs.setdefault(name, []).append(i)
            except MatchRequestError as exc:
                out[i] = exc
                del queries[i]
        footfalls = {i: steps[i] for i in queries if requests[i].footfall_sync}
        found: dict[int, list[Result]] = {i: [] for i in queries}
        errors: dict[int, MatchRequestError] = {}  # a database's refusal, kept for the request
        for name, members in jobs.items():
            db = self.databases[name]
            members = [i for i in members if i in queries]  # (not failed in another database)
            if not members:
                continue
            own = [requests[i].database == name for i in members]
            searching = {i: queries[i] if o else self.query(requests[i], searched[i], name, steps[i])
                         for i, o in zip(members, own)}
            t1 = time.perf_counter()
            try:
                results = self.match_many(
                    db, [searching[i] for i in members],
                    [requests[i].start if o else None for i, o in zip(members, own)],
                    [requests[i].k for i in members], fallback=fallback,
                    filters=[_tag_filter(requests[i]) for i in members],
                    source_steps=[footfalls.get(i) for i in members],
                    reacting=[reacting[i] is not None for i in members])
            except MatchRequestError:  # some of the round have no candidate here: one by one
                results = []
                for i, o in zip(members, own):
                    try:
                        results += self.match_many(db, [searching[i]],
                                                   [requests[i].start if o else None],
                                                   [requests[i].k], fallback=fallback,
                                                   filters=[_tag_filter(requests[i])],
                                                   source_steps=[footfalls.get(i)],
                                                   reacting=[reacting[i] is not None])
                    except MatchRequestError as exc:  # the request's others may answer
                        results.append([])
                        errors[i] = exc
            share = (time.perf_counter() - t1) / len(members)
            for i, o, got in zip(members, own, results):
                timings[i]["search"] = timings[i].get("search", 0.0) + share
                if not o and requests[i].start is not None:
                    got = [self._elsewhere(r, requests[i]) for r in got]
                found[i] += got
        for i, results in found.items():
            r, emb, query = requests[i], embedded[i], queries.get(i)
            if query is None or isinstance(out[i], Exception):
                continue
            if not results and i in errors:
                out[i] = errors[i]
                continue
            if not results:
                # (no window within the frequency ratio is answered widened: empty only
                # when the database has no window that ends inside its clip)
                out[i] = MatchRequestError("no_match", f"the database {r.database!r} has no "
                                           "window to play in this mode (every clip is "
                                           "shorter than one)")
                continue
            results = sorted(results, key=lambda x: x.cost["total"])[: r.k]
            out[i] = MatchAnswer(results=results, scaled=r.frequency_scaling,
                                 pose_used=r.start is not None, timings=timings[i],
                                 query={"phase": emb.phase_now, "frequency": query.frequency,
                                        "code": emb.code, "cycle_frames": query.frames,
                                        "completed_frames": r.completed})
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

    @staticmethod
    def with_side(query: Query, steps: SourceSteps | None, shift: float = 0.0) -> Query:
        """The query carrying its source's counting-foot stride phase (the cost's side
        term, shifted as its phase: phase_shift), where its window holds one (steps:
        source_steps')."""
        if steps is None or steps.side is None:
            return query
        return replace(query, side=(steps.side + shift) % 1.0)

    def source_steps(self, character: str, tail: np.ndarray) -> SourceSteps | None:
        """The footfalls of a window (window_tail's, or any positions at the character's
        fps ending now), in frames of the character's fps, its side less the character's
        side_offset; None where no foot struck in it, or the bundle has no footfalls of the
        character."""
        own = self.databases.get(character)
        if own is None or not own.footfall_joints:
            return None
        ch = self.character(character)
        steps = recent_steps(tail, ch.fps, list(own.footfall_joints), ch.info.up_axis, ch.leg)
        if steps is None:
            return None
        if steps.side is not None:  # (the side term's convention: less the character's offset)
            steps = replace(steps, side=(steps.side - own.side_offset) % 1.0)
        return steps.scaled(ch.fps)

    def reacting(self, character: str, tail: np.ndarray, completed: int = 0) -> float | None:
        """The source of a window (window_tail's, at the character's fps, ending now) stands
        still or changes speed: its speed now (log(1 + leg lengths/s) over the last
        REACT_SECONDS), its next segment then short; a tail completed at a stream's start
        (posted_tail) that moves steadily: its window's speed, its segment short too (the
        next query knows more of the source); None where it moves steadily."""
        ch = self.character(character)
        per_leg = root_speed(tail, ch.info, ch.fps) / ch.leg
        window = per_leg[-ch.window:].mean()
        recent = float(np.log1p(per_leg[-max(2, round(REACT_SECONDS * ch.fps)):].mean()))
        if window < STILL_LEG_SPEED or abs(recent - np.log1p(window)) > SPEED_CHANGE:
            return recent
        return float(np.log1p(window)) if completed else None

    def offline_query(self, character: str, database: str, emb: dict, frame: int,
                      scaled: bool = True, *, steps: SourceSteps | None = None,
                      footfall_sync: bool = True) -> Query:
        """The control at a frame of a clip embedded whole (embed_clip_frames), over its
        coming frames: query's, but from the clip's own phase sequence."""
        ch = self.character(character)
        speed = float(emb["speed"][frame])
        shift, side_shift = (self.phase_shift(character, database, speed)
                             if footfall_sync else (0.0, 0.0))
        query = query_from_sequence(emb["phase"] + shift, emb["frequency"], emb["amplitude"],
                                    ch.fps, frame, self.database(database).index.database.window_config,
                                    scaled=scaled, speed=speed)
        return self.with_side(query, steps, side_shift)


def _grouped(items: list, key) -> dict:
    """Indices of items (None: skipped) by key(item), in order."""
    groups: dict = {}
    for i, item in enumerate(items):
        if item is not None:
            groups.setdefault(key(item), []).append(i)
    return groups


def _tag_filter(request: MatchRequest) -> TagFilter | None:
    return Engine.tag_filter(request.tags, request.exclude_tags)
