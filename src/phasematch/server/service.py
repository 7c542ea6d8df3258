"""The match and embed logic behind both request bodies (JSON and binary): requests in,
plain dicts out (serialised once, by the route)."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from phasematch.engine import MatchAnswer, MatchRequest, MatchRequestError
from phasematch.server.errors import ApiError
from phasematch.server.schemas import MatchOptions
from phasematch.server.sessions import Session
from phasematch.server.state import Loaded, ServerState
from phasematch.server.tokens import Continuation

MAX_ABS_POSITION = 1e6  # larger coordinates are not motion capture (and overflow velocities)


def check_positions(loaded: Loaded, character: str, positions: np.ndarray,
                    joints: list[str] | None) -> None:
    ch = loaded.engine.character(character)
    if joints is not None and list(joints) != ch.skeleton.names:
        raise MatchRequestError("bad_joints", f"joint names do not match the skeleton of "
                                f"{character!r} ({ch.skeleton.n_joints} joints: "
                                f"{', '.join(ch.skeleton.names[:4])}, ...)")
    # one pass: NaN or infinity gives a largest magnitude that is not finite, which
    # Engine.window_tail refuses as not_finite
    largest = float(np.abs(positions).max()) if positions.size else 0.0
    if MAX_ABS_POSITION < largest < np.inf:
        raise MatchRequestError("out_of_range", f"positions exceed {MAX_ABS_POSITION:g} in magnitude")


def resolve_start(state: ServerState, loaded: Loaded, opts: MatchOptions
                  ) -> tuple[tuple[int, float] | None, Session | None]:
    """The target frame to continue from (None: a new stream), and the request's session."""
    engine = loaded.engine
    db = engine.database(opts.database)
    engine.character(opts.character)
    given = [n for n in ("continuation", "start", "session") if getattr(opts, n) is not None]
    if len(given) > 1:
        raise ApiError(422, "invalid_request", f"give one of continuation, start and session, "
                       f"not {' and '.join(given)}")
    if opts.session is not None:
        session = state.sessions.get(opts.session, character=opts.character, database=opts.database)
        if session.clip is None or session.bundle != loaded.version:
            return None, session  # a new stream, or one whose bundle was swapped: start afresh
        frame = min(max(session.frame, 0.0), db.clips[session.clip].frames - 1)
        return (session.clip, frame), session
    if opts.continuation is not None:
        c = state.signer.verify(opts.continuation, bundle=loaded.version, database=opts.database,
                                character=opts.character)
        if not 0 <= c.clip < len(db.clips):
            raise ApiError(400, "bad_token", "the continuation token names a clip outside the database")
        clip = c.clip
        frame = min(max(c.frame, 0.0), db.clips[clip].frames - 1)  # the stream may end on the last frame
        return (clip, frame), None
    if opts.start is None:
        return None, None
    clip = opts.start.clip
    if isinstance(clip, str):
        try:
            clip = loaded.clip_ids[opts.database][clip]
        except KeyError:
            raise MatchRequestError("unknown_clip", f"no clip {opts.start.clip!r} in database "
                                    f"{opts.database!r}") from None
    return (clip, float(opts.start.frame)), None


@dataclass
class Pending:
    """A checked match request waiting for its answer."""

    loaded: Loaded
    opts: MatchOptions
    request: MatchRequest
    session: Session | None


def match_prepare(state: ServerState, opts: MatchOptions, positions: np.ndarray) -> Pending:
    """Every check that needs no embedding; raises ApiError / MatchRequestError."""
    loaded = state.current
    if opts.k > state.settings.max_k:
        raise ApiError(422, "k_too_large", f"k = {opts.k} is above this server's limit of "
                       f"{state.settings.max_k} results (PHASEMATCH_MAX_K)")
    start, session = resolve_start(state, loaded, opts)
    loaded.engine.start_pose(loaded.engine.databases[opts.database], start)  # a frame outside its clip
    check_positions(loaded, opts.character, positions, opts.joints)
    tail, completed = loaded.engine.posted_tail(opts.character, positions, opts.fps)
    if opts.databases and session is not None:
        raise ApiError(422, "invalid_request", "a session streams in one database: give "
                       "several databases with a continuation token instead of a session")
    return Pending(loaded, opts, MatchRequest(
        opts.character, opts.database, tail, start, opts.k, opts.frequency_scaling,
        tags=tuple(opts.tags), exclude_tags=tuple(opts.exclude_tags),
        databases=tuple(opts.databases), footfall_sync=opts.footfall_sync, completed=completed),
        session)


def match_batch(state: ServerState, requests: list[Pending]) -> list[dict | Exception]:
    """Answers (or the exception each raised), in order: Engine.answer_many per bundle (two
    during a reload), never a brute-force fallback (the latency path; calibration measured
    how often that differs from the exact optimum).  The metrics get each stage's time
    shared among the round's requests."""
    answers: list[dict | Exception | None] = [None] * len(requests)
    m = state.metrics
    by_bundle: dict[int, list[int]] = {}
    for i, r in enumerate(requests):
        by_bundle.setdefault(id(r.loaded), []).append(i)
    for members in by_bundle.values():
        engine = requests[members[0]].loaded.engine
        found = engine.answer_many([requests[i].request for i in members], fallback=False)
        batches = set()
        for i, answer in zip(members, found):
            pending, t = requests[i], getattr(answer, "timings", {})
            if "embed" in t:
                m.labelled(m.engine, pending.opts.database, "embed").observe(t["embed"])
                if (pending.opts.character, t["batch"]) not in batches:  # one per encoder call
                    batches.add((pending.opts.character, t["batch"]))
                    m.batch.observe(t["batch"])
            if "search" in t:
                m.labelled(m.engine, pending.opts.database, "search").observe(t["search"])
            if isinstance(answer, Exception):
                answers[i] = answer
                continue
            try:
                answers[i] = answer_body(state, pending, answer)
            except Exception as exc:  # noqa: BLE001 (one request's failure is its own answer)
                answers[i] = exc
    return answers


def answer_body(state: ServerState, pending: Pending, answer: MatchAnswer) -> dict:
    """The JSON answer of one request (the route serialises it), its token and session."""
    loaded, opts, results = pending.loaded, pending.opts, answer.results
    state.metrics.labelled(state.metrics.cost, opts.database).observe(results[0].cost["total"])
    best = results[0]
    session = pending.session
    if session is not None:
        session.bundle, session.clip, session.frame = loaded.version, best.clip_index, best.next_frame
    # the token continues in the database the answer came from (a request may search
    # several): the next request names it as its `database`
    token = state.signer.issue(Continuation(
        bundle=loaded.version, database=best.database, character=opts.character,
        clip=best.clip_index, frame=best.next_frame, issued=time.time()))
    q = answer.query
    return {
        "results": [{"clip": r.clip, "clip_index": r.clip_index, "frame": float(r.frame),
                     "frames": np.asarray(r.frames, dtype=np.float64).round(4).tolist(),
                     "next_frame": float(r.next_frame), "playback_rate": float(r.playback_rate),
                     "cost": {k: float(v) for k, v in r.cost.items()},
                     "widened": bool(r.widened), "widened_ratio": r.widened_ratio,
                     "database": r.database, "tags": list(r.tags), "mirrored": bool(r.mirrored),
                     "continued": bool(r.continued), "footfalls_synced": int(r.footfalls_synced)}
                    for r in results],
        "query": {"phase": float(q["phase"]), "frequency": float(q["frequency"]),
                  "code": int(q["code"]), "cycle_frames": float(q["cycle_frames"]),
                  "completed_frames": int(q["completed_frames"])},
        "continuation": token,
        "bundle": loaded.version,
    }


def embed(state: ServerState, character: str, positions: np.ndarray, fps: float,
          joints: list[str] | None) -> dict:
    loaded = state.current
    check_positions(loaded, character, positions, joints)
    t0 = time.perf_counter()
    emb = loaded.engine.embed(character, positions, fps)
    state.metrics.labelled(state.metrics.engine, "-", "embed").observe(time.perf_counter() - t0)
    values = [emb.phase, emb.phase_now, emb.frequency]
    if not (np.isfinite(values).all() and np.isfinite(emb.amplitude).all()
            and np.isfinite(emb.manifold).all()):
        raise MatchRequestError("unusable_window", "the window has no usable phase (non-finite "
                                "embedding)")
    return {"phase": float(emb.phase), "phase_now": float(emb.phase_now),
            "frequency": float(emb.frequency), "code": int(emb.code),
            "amplitude": np.asarray(emb.amplitude, dtype=np.float64).tolist(),
            "manifold": np.asarray(emb.manifold, dtype=np.float64).tolist(),
            "bundle": loaded.version}
