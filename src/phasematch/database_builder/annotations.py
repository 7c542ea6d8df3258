"""A character's annotation file (``phasematch.toml`` in its clip folder): tags, blocked and
excluded ranges and cost biases, read, checked and turned into the per-frame
``FrameControls`` of matching/controls.py.  docs/annotations.md is the reference.

    continuing_pose_bias = 0.5          # database-wide, >= 0
    name_tags = ["content", "style"]    # file-name labels that become tags (the default)
    [[clips]]
    match = "D1_0*"                     # fnmatch on the clip's file name (mirrors follow)
    tags = ["locomotion"]
    cost_bias = 0.2
    [[clips.ranges]]
    frames = [120, 300]                 # [start, end) in the clip's own frames, or seconds
    blocked = true

Rules (one place, docs/annotations.md repeats them):
  * a pattern is matched against the source clip's name, the BVH file's stem; a mirrored
    copy (``NAME_mirror``) follows its source. ``mirrored = true`` / ``false`` keeps a rule
    to the mirrored copies / the originals;
  * a pattern that matches no clip is an error (a typo would otherwise do nothing);
  * every rule covering a frame contributes: tags are unioned, cost biases add, blocked and
    excluded are or-ed (overlaps are allowed, on purpose);
  * a clip named ``dataset-N_{content}_{style}_{take}`` is tagged with its content and style
    (``name_tags`` chooses which labels; ``[]`` turns it off), with or without a file.

Torch-free (``phasematch tag`` and ``inspect`` use it).
"""

from __future__ import annotations

import fnmatch
import math
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path

from phasematch.errors import UsageError
from phasematch.matching.controls import MAX_TAGS

__all__ = [
    "ANNOTATION_FILE",
    "BUNDLE_FILE",
    "AnnotationError",
    "Annotations",
    "check_clip_names",
    "database_annotations",
    "find_annotations",
    "parse_annotations",
    "read_annotations",
    "resolve_annotations",
]

ANNOTATION_FILE = "phasematch.toml"  # in a character's clip folder: used when none is given
BUNDLE_FILE = "annotations.toml"  # databases/<name>/annotations.toml: the file a build used
NAME_LABELS = ("dataset", "content", "style")  # labels of motion.parse_labels that may be tags
DEFAULT_NAME_TAGS = ("content", "style")
TAG_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.:+-]*\Z")
MIRROR_SUFFIX = "_mirror"  # motion.transform.Mirror names a mirrored copy NAME_mirror

TOP_KEYS = ("continuing_pose_bias", "name_tags", "clips")
CLIP_KEYS = ("match", "mirrored", "tags", "cost_bias", "blocked", "excluded", "ranges")
RANGE_KEYS = ("frames", "seconds", "tags", "cost_bias", "blocked", "excluded")


class AnnotationError(UsageError):
    """A mistake in an annotation file: the message names the file, the line where it can
    tell, the key (``clips[2].ranges[0].frames``) and what is wrong, on one line."""

    def __init__(self, source: str, line: int | None, message: str):
        self.source, self.line, self.reason = source, line, message
        where = f"{source}, line {line}" if line is not None else source
        super().__init__(f"{where}: {message}")


# ---------------------------------------------------------------- the parsed file


@dataclass(frozen=True)
class Rule:
    """What one table ([[clips]] or [[clips.ranges]]) gives the frames it covers."""

    where: str  # "clips[2]" or "clips[2].ranges[0]": how messages name it
    line: int | None  # the table's header line, where the file has one
    tags: tuple[str, ...] = ()
    cost_bias: float = 0.0
    blocked: bool = False
    excluded: bool = False
    frames: tuple[int, int] | None = None  # [start, end) clip frames ...
    seconds: tuple[float, float] | None = None  # ... or seconds; neither: the whole clip
    span_line: int | None = None  # the line of its frames/seconds key


@dataclass(frozen=True)
class ClipRule:
    where: str
    line: int | None
    match: tuple[str, ...]  # fnmatch patterns on source clip names (any may match)
    match_line: int | None
    mirrored: bool | None  # None: originals and mirrored copies alike
    whole: Rule  # the clip table's own tags, bias and flags: every frame of the clip
    ranges: tuple[Rule, ...]


@dataclass(frozen=True)
class Annotations:
    """A parsed, checked annotation file (``none()``: no file, file-name tags only)."""

    source: str | None  # the path messages name; None: no file
    text: str | None  # the file as written: copied into the bundle
    continuing_pose_bias: float = 0.0
    name_tags: tuple[str, ...] = DEFAULT_NAME_TAGS
    clips: tuple[ClipRule, ...] = ()

    @classmethod
    def none(cls) -> Annotations:
        return cls(None, None)

    @property
    def declared_tags(self) -> list[str]:
        """The file's tags in the order they first appear."""
        out: dict[str, None] = {}
        for c in self.clips:
            for rule in (c.whole, *c.ranges):
                out.update(dict.fromkeys(rule.tags))
        return list(out)


class _Lines:
    """Best-effort line numbers of the file's tables and keys: tomllib keeps none, so the
    ``[[clips]]`` and ``[[clips.ranges]]`` headers are counted.  Trusted only where the
    counts agree with what tomllib parsed (inline tables give no lines)."""

    HEADER = re.compile(r"\s*\[\[\s*clips\s*(\.\s*ranges\s*)?\]\]")
    OTHER = re.compile(r"\s*\[")
    KEY = re.compile(r"\s*\"?([A-Za-z0-9_-]+)\"?\s*=")

    def __init__(self, text: str, doc: dict):
        self.top: dict[str, int] = {}
        self.tables: dict[tuple[int, int | None], int] = {}  # (clip, range|None) -> line
        self.keys: dict[tuple[int, int | None, str], int] = {}
        clip, rng, where = -1, None, "top"
        counts: dict[int, int] = {}
        for number, line in enumerate(text.splitlines(), start=1):
            m = self.HEADER.match(line)
            if m:
                if m.group(1):
                    counts[clip] = counts.get(clip, -1) + 1
                    rng = counts[clip]
                else:
                    clip, rng = clip + 1, None
                self.tables[(clip, rng)] = number
                where = "table"
                continue
            if self.OTHER.match(line):
                where = "other"
                continue
            k = self.KEY.match(line)
            if k and where == "top":
                self.top.setdefault(k.group(1), number)
            elif k and where == "table":
                self.keys.setdefault((clip, rng, k.group(1)), number)
        clips = doc.get("clips")
        self.trusted = isinstance(clips, list) and len(clips) == clip + 1 and all(
            isinstance(c, dict) and isinstance(c.get("ranges", []), list)
            and counts.get(i, -1) + 1 == len(c.get("ranges", [])) for i, c in enumerate(clips))

    def of(self, clip: int | None = None, rng: int | None = None, key: str | None = None
           ) -> int | None:
        if clip is None:
            return self.top.get(key) if key else None
        if not self.trusted:
            return None
        if key and (clip, rng, key) in self.keys:
            return self.keys[(clip, rng, key)]
        return self.tables.get((clip, rng))


def read_annotations(path: str | Path) -> Annotations:
    """Read and check an annotation file (OSError where it cannot be read)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise AnnotationError(str(path), None, f"not UTF-8 text (byte {exc.start}): an "
                              "annotation file is TOML") from None
    return parse_annotations(text, str(path))


def find_annotations(folder: str | Path) -> Path | None:
    """The folder's ``phasematch.toml``, or None."""
    path = Path(folder) / ANNOTATION_FILE
    return path if path.is_file() else None


NO_FILE = "none"  # --annotations NAME=none: no file, file-name tags only


def resolve_annotations(folder: str | Path, given: str | Path | None = None,
                        stored: str | Path | None = None) -> Annotations:
    """A database's annotations: the file ``given`` (``none``: no file), else the clip
    folder's phasematch.toml, else ``stored`` (a source bundle's annotations.toml, for a
    reindex), else none (file-name tags only)."""
    if given is not None:
        return Annotations.none() if str(given) == NO_FILE else read_annotations(given)
    for path in (find_annotations(folder), stored):
        if path is not None and Path(path).is_file():
            return read_annotations(path)
    return Annotations.none()


def database_annotations(characters: dict[str, str], given: dict | None = None,
                         source_bundle: str | Path | None = None) -> dict[str, Annotations]:
    """Per character (name -> clip folder), its annotations: ``given[name]`` (Annotations,
    a path or ``none``), else resolve_annotations' order (the folder's file, the source
    bundle's stored file)."""
    given = given or {}
    unknown = sorted(set(given) - set(characters))
    if unknown:
        raise UsageError(f"--annotations {unknown[0]}=FILE: no --character {unknown[0]}=DIR")
    out = {}
    for name, folder in characters.items():
        value = given.get(name)
        if isinstance(value, Annotations):
            out[name] = value
            continue
        stored = (Path(source_bundle) / "databases" / name / BUNDLE_FILE
                  if source_bundle is not None else None)
        out[name] = resolve_annotations(folder, value, stored)
    return out


def check_clip_names(annotations: Annotations, names: list[str], database: str) -> None:
    """Before a long training: every pattern matches one of the clip names (file stems)."""
    for rule in annotations.clips:
        if not any(fnmatch.fnmatchcase(n, p) for n in names for p in rule.match):
            raise AnnotationError(annotations.source or "annotations", rule.match_line,
                                  f"{rule.where}.match: {' '.join(map(repr, rule.match))} "
                                  f"matches no clip of {database} ({len(names)} clips)")


def parse_annotations(text: str, source: str = "<string>") -> Annotations:
    """Check the file's syntax and schema (AnnotationError on the first mistake); what
    depends on the clips (patterns, ranges inside them) is checked by frame_controls."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        m = re.search(r"at line (\d+)", str(exc))
        raise AnnotationError(source, int(m.group(1)) if m else None,
                              f"not valid TOML: {exc}") from None
    lines = _Lines(text, doc)

    def fail(message: str, clip=None, rng=None, key=None):
        raise AnnotationError(source, lines.of(clip, rng, key), message)

    for key in doc:
        if key not in TOP_KEYS:
            fail(f"{key}: unknown key (known: {', '.join(TOP_KEYS)})", key=key)
    bias = doc.get("continuing_pose_bias", 0.0)
    if not _is_number(bias) or not math.isfinite(bias) or bias < 0:
        fail(f"continuing_pose_bias: must be a finite number >= 0, got {bias!r}",
             key="continuing_pose_bias")
    name_tags = doc.get("name_tags", list(DEFAULT_NAME_TAGS))
    if not isinstance(name_tags, list) or any(n not in NAME_LABELS for n in name_tags):
        fail(f"name_tags: must be a list of {', '.join(NAME_LABELS)} (or []), got {name_tags!r}",
             key="name_tags")
    raw_clips = doc.get("clips", [])
    if not isinstance(raw_clips, list) or not all(isinstance(c, dict) for c in raw_clips):
        fail("clips: must be an array of tables ([[clips]])", key="clips")

    clips = []
    for i, c in enumerate(raw_clips):
        where = f"clips[{i}]"
        for key in c:
            if key not in CLIP_KEYS:
                fail(f"{where}.{key}: unknown key (known: {', '.join(CLIP_KEYS)})", i, None, key)
        match = c.get("match")
        patterns = [match] if isinstance(match, str) else match
        if (not isinstance(patterns, list) or not patterns
                or not all(isinstance(p, str) and p for p in patterns)):
            fail(f"{where}.match: required: a clip-name pattern or a list of them (fnmatch: "
                 f"* ? [abc]), got {match!r}", i, None, "match" if "match" in c else None)
        mirrored = c.get("mirrored")
        if mirrored is not None and not isinstance(mirrored, bool):
            fail(f"{where}.mirrored: must be true or false, got {mirrored!r}", i, None, "mirrored")
        whole = _rule(c, where, fail, i, None, lines, span=False)
        raw_ranges = c.get("ranges", [])
        if not isinstance(raw_ranges, list) or not all(isinstance(r, dict) for r in raw_ranges):
            fail(f"{where}.ranges: must be an array of tables ([[clips.ranges]])", i, None,
                 "ranges")
        ranges = []
        for j, r in enumerate(raw_ranges):
            for key in r:
                if key not in RANGE_KEYS:
                    fail(f"{where}.ranges[{j}].{key}: unknown key (known: "
                         f"{', '.join(RANGE_KEYS)})", i, j, key)
            ranges.append(_rule(r, f"{where}.ranges[{j}]", fail, i, j, lines, span=True))
        clips.append(ClipRule(where, lines.of(i), tuple(patterns), lines.of(i, None, "match"),
                              mirrored, whole, tuple(ranges)))
    out = Annotations(source, text, float(bias), tuple(name_tags), tuple(clips))
    if len(out.declared_tags) > MAX_TAGS:
        fail(f"{len(out.declared_tags)} distinct tags: a database holds at most {MAX_TAGS}")
    return out


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _rule(t: dict, where: str, fail, i: int, j: int | None, lines: _Lines, *, span: bool) -> Rule:
    tags = t.get("tags", [])
    if isinstance(tags, str):
        tags = [tags]
    if not isinstance(tags, list) or not all(isinstance(x, str) for x in tags):
        fail(f"{where}.tags: must be a list of strings, got {tags!r}", i, j, "tags")
    for tag in tags:
        if not TAG_NAME.match(tag):
            fail(f"{where}.tags: {tag!r} is not a tag name (letters, digits and _ . : + -, "
                 "starting with a letter or digit)", i, j, "tags")
    bias = t.get("cost_bias", 0.0)
    if not _is_number(bias) or not math.isfinite(bias):
        fail(f"{where}.cost_bias: must be a finite number, got {bias!r}", i, j, "cost_bias")
    flags = {}
    for key in ("blocked", "excluded"):
        flags[key] = t.get(key, False)
        if not isinstance(flags[key], bool):
            fail(f"{where}.{key}: must be true or false, got {flags[key]!r}", i, j, key)
    frames = seconds = None
    if span:
        given = [k for k in ("frames", "seconds") if k in t]
        if len(given) != 1:
            fail(f"{where}: give exactly one of frames = [start, end] and seconds = [start, end]"
                 + (" (both given)" if given else ""), i, j, given[-1] if given else None)
        key = given[0]
        value = t[key]
        ok = (isinstance(value, list) and len(value) == 2
              and all((isinstance(v, int) and not isinstance(v, bool)) if key == "frames"
                      else _is_number(v) for v in value))
        if not ok:
            kind = "whole frame numbers" if key == "frames" else "numbers of seconds"
            fail(f"{where}.{key}: must be [start, end], two {kind}, got {value!r}", i, j, key)
        start, end = value
        if not (math.isfinite(start) and math.isfinite(end)):
            fail(f"{where}.{key}: must be finite, got {value!r}", i, j, key)
        if start < 0:
            fail(f"{where}.{key}: start {start} is before the clip's first frame (0)", i, j, key)
        if end <= start:
            fail(f"{where}.{key}: end {end} must be after start {start} ([start, end) "
                 "holds start, not end)", i, j, key)
        if key == "frames":
            frames = (int(start), int(end))
        else:
            seconds = (float(start), float(end))
    return Rule(where, lines.of(i, j), tuple(dict.fromkeys(tags)), float(bias), flags["blocked"],
                flags["excluded"], frames, seconds,
                lines.of(i, j, "frames" if frames else "seconds") if span else None)
