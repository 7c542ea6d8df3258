"""`phasematch verify`: a bundle's files, shapes and ONNX sessions, and its searches
against the oracle."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from phasematch.bundle import BundleError
from phasematch.engine import Engine
from phasematch.matching import oracle_search, query_from_embedding, search


def verify_bundle(path: str | Path, *, sample: int = 50, seed: int = 0) -> dict:
    """Full check: checksums, shapes, counts, ONNX files, and searches against the oracle
    (with the side term where the bundle has one)."""
    engine = Engine(path, verify_hashes=True)
    rng = np.random.default_rng(seed)
    report = {"databases": {}}
    for name, db in engine.databases.items():
        exact = replace(db.index.policy, exact=True)
        emb = db.embedding
        fps = db.fps
        frames = rng.choice(len(emb["phase"]), min(sample, len(emb["phase"])), replace=False)
        agree, total, sided = 0, 0, 0
        side = db.index.database.side_phase  # a frame's own side, as its queries carry it
        for i, f in enumerate(frames):
            scaled = bool(i % 2 == 0)
            query = query_from_embedding(float(emb["phase"][f]), float(emb["frequency"][f]),
                                         emb["amplitude"][f], fps, db.index.database.window_config,
                                         scaled=scaled, speed=float(db.body_speed[f]))
            if side is not None and np.isfinite(side[f]):
                query = replace(query, side=float(side[f]))
                sided += 1
            pose = db.index.database.pose[rng.integers(len(emb["phase"]))] if i % 4 < 2 else None
            got = search(db.index, [query], [pose], exact)[0]
            want = oracle_search(db.index.database, query, pose, db.index.config)
            total += 1
            if (got is None) == (want is None) and (got is None or got.frame == want.frame
                                                     or got.cost <= want.cost * (1 + 1e-6)):
                agree += 1
        report["databases"][name] = {"searches": total, "agree": agree, "sided": sided,
                                     "policy": db.index.policy.to_dict(),
                                     "calibration": db.index.calibration}
        if agree < total:
            raise BundleError(f"{path}: database {name!r}: index disagrees with the oracle on "
                              f"{total - agree} of {total} sample searches")
    report["summary"] = ", ".join(f"{n}: {r['agree']}/{r['searches']} searches match the oracle"
                                  for n, r in report["databases"].items())
    report["bundle_hash"] = engine.version
    return report
