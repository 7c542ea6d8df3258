"""What the app holds between requests: the loaded bundle (swappable), the token signer,
the metrics. Heavy objects are created in the lifespan (see app.py), never at import."""

from __future__ import annotations

import gc
import logging
import os
import secrets
import threading
import time
import weakref
from dataclasses import dataclass, field, replace
from pathlib import Path

import faiss
import numpy as np
from threadpoolctl import threadpool_limits

from phasematch.bundle import BundleError, read_manifest
from phasematch.engine import Engine
from phasematch.matching import query_from_embedding, search
from phasematch.server.metrics import Metrics
from phasematch.server.sessions import SessionStore
from phasematch.server.settings import Settings
from phasematch.server.tokens import TokenSigner

log = logging.getLogger("phasematch.server")


@dataclass
class Loaded:
    """One bundle and what the routes need beside it; replaced whole on reload."""

    engine: Engine
    path: Path
    clip_ids: dict[str, dict[str, int]]  # database -> clip name -> index
    probes: dict[str, object]  # database -> self-test Query
    loaded_at: float = field(default_factory=time.time)
    manifest_stat: tuple | None = None  # what manifest.json was on disk when loaded

    @property
    def version(self) -> str:
        return self.engine.version


def load(path: str | Path, threads: int = 1) -> Loaded:
    """Load and check a bundle (Engine verifies the checksums), then one self-test search
    per database, in this thread with `threads` faiss threads. Raises BundleError."""
    search_threads(threads)
    engine = Engine(path, threads=threads)
    clip_ids, probes = {}, {}
    for name, db in engine.databases.items():
        ids: dict[str, int] = {}
        for i, clip in enumerate(db.clips):
            ids.setdefault(clip.name, i)
        clip_ids[name] = ids
        emb = db.embedding
        f = len(emb["phase"]) // 2
        probes[name] = query_from_embedding(float(emb["phase"][f]), float(emb["frequency"][f]),
                                            np.asarray(emb["amplitude"][f]), db.fps,
                                            db.index.database.window_config, scaled=True,
                                            speed=float(db.body_speed[f]))
    loaded = Loaded(engine=engine, path=Path(path), clip_ids=clip_ids, probes=probes,
                    manifest_stat=_stat(Path(path) / "manifest.json"))
    problem = self_test(loaded)
    if problem:
        raise BundleError(f"{path}: self-test failed: {problem}")
    return loaded


def _stat(path: Path) -> tuple | None:
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns


def disk_state(loaded: Loaded) -> tuple[str, str | None]:
    """("as loaded" | "replaced" | "removed", a sentence or None): whether the served bundle's
    directory still holds the bundle this process loaded. The server answers from what it
    loaded either way (its files stay open or mapped), so this is news for the operator, not
    a reason to be unready: publishing a new bundle at the served path replaces it."""
    now = _stat(loaded.path / "manifest.json")
    if now is None:
        return "removed", (f"the bundle directory {loaded.path} is gone from disk: serving "
                           f"bundle {loaded.version[:12]} from memory; a reload of that path "
                           "would be refused")
    if now == loaded.manifest_stat:
        return "as loaded", None
    try:
        on_disk = read_manifest(loaded.path).get("bundle_hash")
    except BundleError:
        on_disk = None
    if on_disk == loaded.version:
        return "as loaded", None
    what = f"bundle {on_disk[:12]}" if on_disk else "no readable bundle"
    return "replaced", (f"{loaded.path} now holds {what}: serving bundle {loaded.version[:12]} "
                        "as loaded; reload (SIGHUP or POST /v1/admin/reload) to switch")


def search_threads(threads: int) -> None:
    """faiss's thread count for the calling thread, and numpy's BLAS threads (one count for
    the process). OpenMP keeps its count per thread: a thread that never set it searched
    with one worker per core, which spun between searches (70% of one of the benchmark
    machine's two cores). OpenBLAS split a round's velocity products over every core the
    same way, its worker spinning on 20-70% of the other core."""
    faiss.omp_set_num_threads(threads)
    threadpool_limits(threads, user_api="blas")


def self_test(loaded: Loaded) -> str | None:
    """None when every database answers its probe query, else what went wrong."""
    try:
        for name, query in loaded.probes.items():
            # the server's own search path (a proof could fall back to the brute-force
            # oracle, whose first call also computes the database's norms: 0.3 s)
            index = loaded.engine.databases[name].index
            if search(index, [query], None, replace(index.policy, oracle_fallback=False))[0] is None:
                return f"database {name!r} found no window for its probe query"
    except Exception as exc:  # noqa: BLE001 (readiness reports, never raises)
        return f"{type(exc).__name__}: {exc}"
    return None


class ServerState:
    def __init__(self, settings: Settings, metrics: Metrics):
        self.settings = settings
        self.metrics = metrics
        if settings.secret is not None:
            key = settings.secret.get_secret_value().encode()
        else:
            key = secrets.token_bytes(32)
            log.warning("PHASEMATCH_SECRET is not set: continuation tokens are signed with a "
                        "random per-process key and work only on this process; set one shared "
                        "secret for several workers or replicas")
        self.signer = TokenSigner(key, settings.token_ttl_s)
        self.sessions = SessionStore(settings.session_ttl_s, settings.max_sessions)
        self.current: Loaded | None = None
        self._reload_lock = threading.Lock()
        # the match thread (server.matcher.MatchQueue), started by the first /v1/match
        # (routes.match.matcher)
        self.matcher = None
        self._replaced: list[weakref.ref] = []  # bundles swapped out by the last reload

    def close(self) -> None:
        if self.matcher is not None:
            self.matcher.close()

    def start(self) -> None:
        if self.settings.bundle is None:
            raise BundleError("no bundle: pass BUNDLE to `phasematch serve` or set PHASEMATCH_BUNDLE")
        self.install(load(self.settings.bundle, self.settings.threads))

    def install(self, loaded: Loaded) -> None:
        self.current = loaded  # one reference assignment: requests in flight keep the old one
        self.metrics.bundle(loaded.engine.manifest, loaded.version)
        # What the process holds now (libraries, the bundle) leaves the collector's
        # generations: the full collections that JSON bodies' lists trigger now and then no
        # longer walk it (one-connection JSON p99 was 21 ms for a 2 ms p50). Collected
        # first: loading leaves some 500 objects of cyclic garbage, which frozen would stay.
        # Only what is not frozen yet is collected (on a reload, the new bundle: 0.2 ms). A
        # full collection, unfreezing everything first, took 30-80 ms on 2 cores in one C
        # call that holds the GIL: no request was answered meanwhile. A replaced bundle needs
        # none: reference counting frees it once its last request is done, as it holds no
        # reference cycle (tests/test_faults.py checks). One that a cycle still keeps alive
        # at the next reload gets the full collection then, rather than leaking.
        t0 = time.perf_counter()
        if alive := sum(ref() is not None for ref in self._replaced):
            log.warning("%d replaced bundle(s) still in memory: a full collection", alive)
            gc.unfreeze()
        self._replaced = []
        gc.collect()
        gc.freeze()
        log.debug("collector: %d objects frozen in %.1f ms", gc.get_freeze_count(),
                  (time.perf_counter() - t0) * 1e3)

    def reload(self, path: str | Path | None = None) -> tuple[Loaded, Loaded | None]:
        """Load `path` (default: the bundle now served, re-read) and swap it in. Blocking;
        call from a worker thread. Raises BundleError and keeps the old bundle."""
        with self._reload_lock:
            old = self.current
            target = Path(path) if path is not None else (old.path if old else self.settings.bundle)
            try:
                new = load(target, self.settings.threads)
            except BundleError:
                self.metrics.reloads.labels(outcome="refused").inc()
                raise
            except Exception as exc:  # noqa: BLE001 (an unreadable path is a refused bundle too)
                self.metrics.reloads.labels(outcome="refused").inc()
                raise BundleError(f"{target}: {type(exc).__name__}: {exc}") from None
            self.install(new)
            if old is not None:  # checked by the next install (see there)
                self._replaced.append(weakref.ref(old))
            self.metrics.reloads.labels(outcome="ok").inc()
            log.info("serving bundle %s from %s", new.version, target)
            return new, old
