"""`phasematch tag`: gait tags proposed per range of each clip of a bundle's database, written
as an annotation file (database_builder/annotations.py) a person edits and builds with.

The gait of a frame comes from its body speed: the root's ground speed in leg lengths per
second, averaged over the frame's 1 s window (motion.features.body_speed, the speed the
matching cost and the training compare).  Dividing by the leg length is what lets one table
of thresholds serve bodies of any size: on the real data a dog's walk (median 0.8-1.5 leg
lengths/s) and a human's (median 1.2) fall in one band, where their speeds in cm/s differ by
half.  The thresholds are read off the speed histograms of ../shared/data (docs/annotations.md
has the numbers): a human's walk ends below 1.6 and its run begins above 1.4 (1.7 splits
them); the dog's speeds dip at 2.0 (walk | trot) and at 4.25 (trot | gallop); both stand
below 0.3.

Each clip's frames get the gait whose band holds their speed; a run of frames shorter than
``min_seconds`` then joins the neighbouring range whose mean predicted frequency (the
model's, embedding/frequency.npy) is nearest its own, so a blip across a threshold follows
the cadence it shares with one side.  Each range's mean speed and frequency are written as a
comment above it.  Torch-free.
"""

from __future__ import annotations

import itertools
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from phasematch import __version__
from phasematch.bundle import BundleError, load_array, read_manifest
from phasematch.database_builder.annotations import MIRROR_SUFFIX
from phasematch.motion.bvh import Skeleton
from phasematch.motion.features import body_speed
from phasematch.motion.skeleton import SkeletonInfo, leg_length

__all__ = ["GAITS", "GaitRange", "propose_gaits", "tag_bundle"]

# Per body, (gait, upper bound of its speed in leg lengths per second), slowest first.
GAITS: dict[str, tuple[tuple[str, float], ...]] = {
    "biped": (("idle", 0.3), ("walk", 1.7), ("run", math.inf)),
    "quadruped": (("idle", 0.3), ("walk", 2.0), ("trot", 4.2), ("gallop", math.inf)),
}
MIN_SECONDS = 0.5


@dataclass(frozen=True)
class GaitRange:
    gait: str
    start: int  # [start, end) in the clip's frames
    end: int
    speed: float  # mean body speed, leg lengths per second
    frequency: float  # mean predicted frequency, Hz


def body_kind(info: SkeletonInfo) -> str:
    return "quadruped" if len(info.feet) >= 4 else "biped"


def with_thresholds(gaits: tuple[tuple[str, float], ...], changes: dict[str, float]
                    ) -> tuple[tuple[str, float], ...]:
    """The table with some gaits' upper bounds changed (ValueError naming a gait it lacks
    or bounds that do not increase)."""
    names = [g for g, _ in gaits]
    for g in changes:
        if g not in names[:-1]:
            raise ValueError(f"--threshold {g}: not a gait with an upper bound here (the gaits: "
                             f"{', '.join(names[:-1])}; the fastest, {names[-1]}, has none)")
    out = tuple((g, changes.get(g, bound)) for g, bound in gaits)
    bounds = [b for _, b in out]
    if any(not b > a for a, b in itertools.pairwise(bounds)) or bounds[0] <= 0:
        raise ValueError("--threshold: the speed bounds must increase from the slowest gait: "
                         + ", ".join(f"{g} < {b:g}" for g, b in out[:-1]))
    return out


def propose_gaits(speed: np.ndarray, frequency: np.ndarray, fps: float,
                  gaits: tuple[tuple[str, float], ...], min_seconds: float = MIN_SECONDS
                  ) -> list[GaitRange]:
    """One clip's ranges: speed (F,) in leg lengths/s and frequency (F,) Hz per frame."""
    n = len(speed)
    if n == 0:
        return []
    bounds = np.array([b for _, b in gaits])
    label = np.searchsorted(bounds, speed, side="right").clip(0, len(gaits) - 1)
    cuts = np.flatnonzero(np.diff(label)) + 1
    runs = [[int(label[a]), int(a), int(b)] for a, b in zip(np.r_[0, cuts], np.r_[cuts, n])]
    min_frames = max(1, math.ceil(min_seconds * fps - 1e-9))

    def mean_freq(r) -> float:
        f = frequency[r[1]:r[2]]
        return float(np.nanmean(f)) if np.isfinite(f).any() else 0.0

    while len(runs) > 1:
        short = [i for i, r in enumerate(runs) if r[2] - r[1] < min_frames]
        if not short:
            break
        i = min(short, key=lambda k: (runs[k][2] - runs[k][1], k))
        here = mean_freq(runs[i])
        sides = [k for k in (i - 1, i + 1) if 0 <= k < len(runs)]
        k = min(sides, key=lambda s: (abs(mean_freq(runs[s]) - here),
                                      -(runs[s][2] - runs[s][1])))
        lo, hi = min(i, k), max(i, k)
        runs[lo:hi + 1] = [[runs[k][0], runs[lo][1], runs[hi][2]]]
        # neighbours of one gait become one range
        j = 0
        while j + 1 < len(runs):
            if runs[j][0] == runs[j + 1][0]:
                runs[j:j + 2] = [[runs[j][0], runs[j][1], runs[j + 1][2]]]
            else:
                j += 1
    return [GaitRange(gaits[g][0], a, b, float(np.mean(speed[a:b])), mean_freq([g, a, b]))
            for g, a, b in runs]


def _pattern(name: str) -> str:
    """A clip name as an fnmatch pattern that matches it alone."""
    return "".join(f"[{ch}]" if ch in "*?[" else ch for ch in name)


def _toml_string(text: str) -> str:
    return json.dumps(text)  # a TOML basic string: JSON's escapes are TOML's


def tag_bundle(bundle: str | Path, database: str | None = None, *,
               thresholds: dict[str, float] | None = None, min_seconds: float = MIN_SECONDS
               ) -> tuple[str, dict]:
    """The annotation file proposed for a bundle's database, and a summary (frames per
    gait, ranges, clips)."""
    bundle = Path(bundle)
    manifest = read_manifest(bundle)
    names = list(manifest["databases"])
    if database is None:
        if len(names) != 1:
            raise BundleError(f"{bundle}: holds {len(names)} databases ({', '.join(names)}): "
                              "name one with --database")
        database = names[0]
    if database not in manifest["databases"] or database not in manifest["characters"]:
        raise BundleError(f"{bundle}: no database {database!r} (it has {', '.join(names)})")
    meta = manifest["characters"][database]
    skeleton = Skeleton.from_dict(meta["skeleton"])
    info = SkeletonInfo.from_dict(meta["skeleton_info"])
    leg = leg_length(skeleton, info)
    kind = body_kind(info)
    gaits = with_thresholds(GAITS[kind], thresholds or {})
    root = bundle / "databases" / database
    try:
        clips = json.loads((root / "clips.json").read_text())
    except (OSError, ValueError) as exc:
        raise BundleError(f"{root / 'clips.json'}: unreadable clip table ({exc})") from None
    n = sum(int(c["frames"]) for c in clips)
    root_speed = load_array(root / "motion" / "root_speed.npy", shape=(n,)).astype(np.float64)
    frequency = load_array(root / "embedding" / "frequency.npy", shape=(n,)).astype(np.float64)
    starts = [int(c["start"]) for c in clips]
    lengths = [int(c["frames"]) for c in clips]
    speed = np.expm1(body_speed(root_speed, leg, int(meta["window"]), starts, lengths)
                     .astype(np.float64))
    originals = {c["name"] for c in clips if not c["mirrored"]}
    proposed = []
    for c, s, length in zip(clips, starts, lengths):
        source = c["name"].removesuffix(MIRROR_SUFFIX) if c["mirrored"] else c["name"]
        if c["mirrored"] and source in originals:
            continue  # the source's rule covers its mirrored copy
        ranges = propose_gaits(speed[s:s + length], frequency[s:s + length], float(c["fps"]),
                               gaits, min_seconds)
        proposed.append((source, bool(c["mirrored"]), float(c["fps"]), ranges))
    fps = float(meta["fps"])
    per_gait = {g: 0 for g, _ in gaits}
    for _, _, _, ranges in proposed:
        for r in ranges:
            per_gait[r.gait] += r.end - r.start
    header = [
        (f"# Gait tags proposed by `phasematch tag` (phasematch {__version__}, "
        f"{time.strftime('%Y-%m-%d')}) for database {database!r} of {bundle}"),
        (f"# ({kind}, leg length {leg:.4g} units, {fps:g} fps). A frame's gait comes from its "
        "root speed in leg lengths per"),
        "# second over its 1 s window: "
        + " <= ".join(f"{g} < {b:g}" for g, b in gaits[:-1]) + f" <= {gaits[-1][0]};",
        (f"# ranges shorter than {min_seconds:g} s joined the neighbour nearest in predicted "
        "frequency."),
        ("# Edit freely (docs/annotations.md): blocked, excluded, cost_bias, more tags. A rule "
        "also covers the"),
        "# clip's mirrored copy (NAME_mirror); mirrored = true or false keeps it to one side.",
        "",
        "# continuing_pose_bias = 0.0",
    ]
    body = []
    for source, mirrored, clip_fps, ranges in proposed:
        body += ["", "[[clips]]", f"match = {_toml_string(_pattern(source))}"]
        if mirrored:
            body.append("mirrored = true")
        for r in ranges:
            body += ["", "[[clips.ranges]]",
                     (f"# {r.start / clip_fps:.2f}-{r.end / clip_fps:.2f} s: speed {r.speed:.2f} "
                     f"leg lengths/s, frequency {r.frequency:.2f} Hz"),
                     f"frames = [{r.start}, {r.end}]", f"tags = [{_toml_string(r.gait)}]"]
    summary = {"database": database, "kind": kind, "clips": len(proposed),
               "ranges": sum(len(r) for *_, r in proposed), "frames": per_gait,
               "thresholds": {g: b for g, b in gaits[:-1]}}
    return "\n".join(header + body) + "\n", summary
