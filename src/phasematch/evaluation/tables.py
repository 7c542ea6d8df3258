"""The paper's two quantitative tables, measured on a bundle's databases.

- Table 1: the average-pose network's per-frame mean joint position error (cm, the data's
  units): for every database frame, the network's local joint positions from the frame's
  manifold point P against the frame's own local joint positions (root-relative, in the
  character frame: what the network is trained on), averaged over joints, then frames.
- Table 2: manifold overlapping percentage: per character, the share of its frames whose
  codebook entry the other character also uses (on any of its frames).
"""

from __future__ import annotations

import numpy as np

from phasematch.motion import Motion, compute_features


def avgpose_error(engine, name: str, *, batch: int = 4096) -> dict:
    """Table 1 for one database: mean, median and 95th percentile of the per-frame mean
    joint position error, over every frame of the database's clips; and, for scale, the
    mean error of the database's mean local pose (a network that learned nothing)."""
    db, ch = engine.database(name), engine.character(name)
    errors, truths = [], []
    for clip, start in zip(db.clips, db.clip_starts):
        start, n = int(start), clip.frames
        motion = Motion(ch.skeleton, clip.fps,
                        np.asarray(db.rotations[start:start + n], dtype=np.float64),
                        np.asarray(db.translations[start:start + n], dtype=np.float64))
        if n < 2:
            continue
        feats = compute_features(motion.global_positions(), ch.info, ch.skeleton.parents, clip.fps)
        truth = feats.local_positions.astype(np.float64)  # (n, J, 3)
        manifold = np.asarray(db.embedding["manifold"][start:start + n], dtype=np.float32)
        pred = np.concatenate([ch.avgpose.predict(manifold[s:s + batch])
                               for s in range(0, n, batch)]).reshape(truth.shape)
        errors.append(np.linalg.norm(pred - truth, axis=-1).mean(axis=1))
        truths.append(truth.astype(np.float32))
    e = np.concatenate(errors)
    truth = np.concatenate(truths)
    mean_pose = np.linalg.norm(truth - truth.mean(axis=0), axis=-1).mean(axis=1)
    return {"mean_cm": round(float(e.mean()), 3), "median_cm": round(float(np.median(e)), 3),
            "p95_cm": round(float(np.percentile(e, 95)), 3), "frames": int(e.size),
            "mean_pose_cm": round(float(mean_pose.mean()), 3)}


def manifold_overlap(engine) -> dict:
    """Table 2: per database, the share of its frames whose code another database uses,
    and the codes each uses; with more than two databases, "others" is their union."""
    codes = {n: np.asarray(db.embedding["code"]).astype(np.int64)
             for n, db in engine.databases.items()}
    used = {n: set(np.unique(c).tolist()) for n, c in codes.items()}
    out = {}
    for n, c in codes.items():
        others = set().union(*(u for m, u in used.items() if m != n))
        shared = np.isin(c, sorted(others)) if others else np.zeros(len(c), bool)
        out[n] = {"overlap": round(float(shared.mean()), 4), "codes_used": len(used[n]),
                  "codes_shared": len(used[n] & others), "frames": len(c)}
    return out
