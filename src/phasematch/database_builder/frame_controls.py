"""Annotations as per-frame arrays: the FrameControls a database is built with, each clip's
tags, and what `phasematch inspect` shows of a bundle's annotations."""

from __future__ import annotations

import fnmatch
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from phasematch.bundle import BundleError, read_manifest
from phasematch.database_builder.annotations import (
    BUNDLE_FILE,
    MIRROR_SUFFIX,
    TAG_NAME,
    AnnotationError,
    Annotations,
    ClipRule,
    Rule,
    read_annotations,
)
from phasematch.matching.controls import MAX_TAGS, FrameControls

__all__ = ["ClipTable", "annotation_summary", "bundle_annotations", "clip_tags", "controls_for",
           "frame_controls"]

@dataclass(frozen=True)
class ClipTable:
    """A database's clips as the annotations see them (build's arrays or clips.json)."""

    names: list[str]
    starts: np.ndarray  # (n_clips,) first database frame
    lengths: np.ndarray  # (n_clips,) frames
    mirrored: np.ndarray  # (n_clips,) bool
    labels: list[dict[str, str]]
    fps: float
    database: str = "the database"

    @property
    def n_frames(self) -> int:
        return int(np.sum(self.lengths))

    def source_name(self, c: int) -> str:
        """The BVH file's stem: a mirrored copy's name without its suffix."""
        name = self.names[c]
        return name.removesuffix(MIRROR_SUFFIX) if self.mirrored[c] else name

    @classmethod
    def of(cls, arr) -> ClipTable:
        """From database_builder.data.CharacterArrays or motion.CharacterData."""
        if hasattr(arr, "clip_names"):
            return cls(list(arr.clip_names), np.asarray(arr.clip_starts),
                       np.asarray(arr.clip_lengths), np.asarray(arr.mirrored, bool),
                       list(arr.labels), float(arr.fps), arr.name)
        lengths = np.array([c.features.n_frames for c in arr.clips], np.int64)
        return cls([c.name for c in arr.clips], np.concatenate([[0], np.cumsum(lengths)[:-1]]),
                   lengths, np.array([c.mirrored for c in arr.clips], bool),
                   [c.labels for c in arr.clips], float(arr.fps), arr.name)

    @classmethod
    def from_clips_json(cls, clips: list[dict], database: str = "the database") -> ClipTable:
        """From a bundle's databases/<name>/clips.json."""
        return cls([c["name"] for c in clips], np.array([c["start"] for c in clips], np.int64),
                   np.array([c["frames"] for c in clips], np.int64),
                   np.array([bool(c["mirrored"]) for c in clips], bool),
                   [dict(c.get("labels", {})) for c in clips],
                   float(clips[0]["fps"]) if clips else 0.0, database)


def name_tags(labels: dict[str, str], keys) -> list[str]:
    """The tags a clip's file name gives: its labels ``keys`` where the name is of the
    labelled form ``dataset-N_{content}_{style}_{take}`` (motion.parse_labels gives it a
    style), and none otherwise (an unlabelled name's only label is the whole stem)."""
    if "style" not in labels:
        return []
    return [labels[k] for k in keys if labels.get(k) and TAG_NAME.match(labels[k])]


def _span(rule: Rule, n: int, fps: float, clip: str, source: str) -> tuple[int, int]:
    """A range's [start, end) in the clip's frames, checked against its n frames."""
    if rule.frames is not None:
        start, end = rule.frames
        if end > n:
            raise AnnotationError(source, rule.span_line,
                                  f"{rule.where}.frames: end {end} is past clip {clip}'s {n} "
                                  "frames")
        return start, end
    a, b = rule.seconds
    # frame f lies at f / fps seconds; [a, b) holds the frames with a <= f / fps < b
    start, end = math.ceil(a * fps - 1e-6), math.ceil(b * fps - 1e-6)
    if end > n:
        raise AnnotationError(source, rule.span_line,
                              f"{rule.where}.seconds: end {b:g} s is past clip {clip}'s "
                              f"{n / fps:.3f} s ({n} frames at {fps:g} fps)")
    if end <= start:
        raise AnnotationError(source, rule.span_line,
                              f"{rule.where}.seconds: [{a:g}, {b:g}) holds no frame at "
                              f"{fps:g} fps")
    return start, end


def _matches(rule: ClipRule, table: ClipTable) -> list[int]:
    return [c for c in range(len(table.names))
            if (rule.mirrored is None or bool(table.mirrored[c]) == rule.mirrored)
            and any(fnmatch.fnmatchcase(table.source_name(c), p) for p in rule.match)]


def frame_controls(annotations: Annotations, table: ClipTable) -> FrameControls:
    """The database's per-frame tags, biases, blocked and excluded frames (AnnotationError
    for a pattern that matches no clip or a range outside its clip)."""
    source = annotations.source or "annotations"
    n = table.n_frames
    by_clip: list[list[str]] = [name_tags(lab, annotations.name_tags) for lab in table.labels]
    order = list(dict.fromkeys(annotations.declared_tags
                               + sorted({t for tags in by_clip for t in tags})))
    if len(order) > MAX_TAGS:
        extra = len(order) - len(annotations.declared_tags)
        raise AnnotationError(source, None, f"{len(order)} distinct tags ({extra} from file "
                              f"names, name_tags = [] drops those): a database holds at most "
                              f"{MAX_TAGS}")
    bit = {name: np.uint64(1) << np.uint64(i) for i, name in enumerate(order)}
    tags = np.zeros(n, np.uint64)
    bias = np.zeros(n, np.float64)
    blocked = np.zeros(n, bool)
    excluded = np.zeros(n, bool)

    def apply(rule: Rule, lo: int, hi: int) -> None:
        for t in rule.tags:
            tags[lo:hi] |= bit[t]
        bias[lo:hi] += rule.cost_bias
        blocked[lo:hi] |= rule.blocked
        excluded[lo:hi] |= rule.excluded

    for c, clip_tags_ in enumerate(by_clip):
        s = int(table.starts[c])
        for t in clip_tags_:
            tags[s:s + int(table.lengths[c])] |= bit[t]
    for rule in annotations.clips:
        hits = _matches(rule, table)
        if not hits:
            side = {True: " mirrored", False: " original", None: ""}[rule.mirrored]
            example = table.source_name(0) if table.names else "none"
            hint = (f"; patterns match file names without {MIRROR_SUFFIX}, mirrored = true "
                    "picks the mirrored copies" if any(p.endswith(MIRROR_SUFFIX) for p in
                                                       rule.match) else "")
            raise AnnotationError(source, rule.match_line,
                                  f"{rule.where}.match: {' '.join(map(repr, rule.match))} "
                                  f"matches no{side} clip of {table.database} "
                                  f"({len(table.names)} clips, e.g. {example}){hint}")
        for c in hits:
            s, length = int(table.starts[c]), int(table.lengths[c])
            apply(rule.whole, s, s + length)
            for r in rule.ranges:
                lo, hi = _span(r, length, table.fps, table.names[c], source)
                apply(r, s + lo, s + hi)
    return FrameControls(tuple(order), tags, bias, blocked, excluded,
                         continuing_bias=annotations.continuing_pose_bias)


def controls_for(arr, annotations: Annotations | None) -> FrameControls:
    """build's hook: a database's FrameControls from its arrays (data.CharacterArrays, or
    the motion.CharacterData they are made of) and its annotation file (None: file-name tags
    only)."""
    return frame_controls(annotations or Annotations.none(), ClipTable.of(arr))


def clip_tags(controls: FrameControls, table: ClipTable) -> list[list[str]]:
    """Per clip, the tags any of its frames carries (clips.json's ``tags``), in bit order."""
    out = []
    for s, n in zip(table.starts, table.lengths):
        bits = int(np.bitwise_or.reduce(controls.tags[int(s):int(s + n)], initial=np.uint64(0)))
        out.append([name for i, name in enumerate(controls.tag_names) if bits >> i & 1])
    return out


def annotation_summary(controls: FrameControls) -> dict:
    """What inspect shows: frames per tag, blocked and excluded frames, the biases."""
    n = int(controls.tags.shape[0])
    per_tag = {name: int(((controls.tags >> np.uint64(i)) & np.uint64(1)).sum())
               for i, name in enumerate(controls.tag_names)}
    biased = controls.bias != 0
    return {"frames": n, "tags": per_tag, "blocked_frames": int(controls.blocked.sum()),
            "excluded_frames": int(controls.excluded.sum()),
            "biased_frames": int(biased.sum()),
            "bias_min": float(controls.bias.min()) if n else 0.0,
            "bias_max": float(controls.bias.max()) if n else 0.0,
            "continuing_pose_bias": float(controls.continuing_bias)}



def bundle_annotations(bundle: str | Path) -> dict[str, dict]:
    """Per database of a bundle: its stored annotation file (or None), its clips and
    annotation_summary of the controls that file and the clip table give (inspect)."""
    bundle = Path(bundle)
    manifest = read_manifest(bundle)
    out = {}
    for name in manifest["databases"]:
        root = bundle / "databases" / name
        try:
            clips = json.loads((root / "clips.json").read_text())
        except (OSError, ValueError) as exc:
            raise BundleError(f"{root / 'clips.json'}: unreadable clip table ({exc})") from None
        stored = root / BUNDLE_FILE
        annotations = read_annotations(stored) if stored.is_file() else Annotations.none()
        controls = frame_controls(annotations, ClipTable.from_clips_json(clips, name))
        out[name] = {"file": stored.relative_to(bundle).as_posix() if stored.is_file() else None,
                     "clips": len(clips), **annotation_summary(controls)}
    return out
