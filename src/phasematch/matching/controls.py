"""What the people who build a database let the search pick: tags, blocked and excluded
frames, cost biases (the annotation file, database_builder/annotations.py, makes these), and
what one request asks for (``TagFilter``).

Where each lives (cost.py, oracle.py, search.py):
- excluded: not in the database.  A window that covers an excluded frame (k .. ceil(k + L_k))
  is invalid (``covers_excluded``; build_database folds it into the windows' ``valid``), so no
  segment starts at one or plays through one.
- blocked: never starts a segment (not in the index; ``MatchDatabase.starts``), but windows
  may cover it, and a stream continuing through it may keep it (the continuing frame).
- bias: b_k, a term of the cost (``cost_rows``' bias) of every window starting at k; the
  index carries it as one more L2 coordinate of its vectors, sqrt(b_k - b_min).
- tags, per request (``TagFilter``): only frames whose tags pass may start the segment.
- continuing_bias c: added to every answer but the one continuing the playing segment: the
  answer is min(best + c, the continuing frame's cost) (``cost.continue_or``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["MAX_TAGS", "FrameControls", "NoCandidate", "TagFilter", "UnknownTag"]

MAX_TAGS = 64  # tags are bits of one uint64 per frame


@dataclass(eq=False)
class FrameControls:
    """Per database frame (parallel arrays over its F frames)."""

    tag_names: tuple[str, ...]  # bit i of ``tags`` is tag_names[i]
    tags: np.ndarray  # (F,) uint64 bitmask
    bias: np.ndarray  # (F,) float64: added to the cost of every segment starting at the frame
    blocked: np.ndarray  # (F,) bool: never starts a segment (may be played through)
    excluded: np.ndarray  # (F,) bool: not in the database: no segment starts at or plays it
    continuing_bias: float = 0.0  # >= 0: added to every answer but the one continuing the
    # segment that is playing (a start or continuation given)
    # what the searches ask of the biases every query (the arrays are not to change after)
    _bias_floor: float = field(init=False, repr=False, default=0.0)
    _bias_varies: bool = field(init=False, repr=False, default=False)
    _biased: bool = field(init=False, repr=False, default=False)

    def __post_init__(self) -> None:
        self.tag_names = tuple(str(name) for name in self.tag_names)
        n = self.tags.shape[0]
        if len(self.tag_names) > MAX_TAGS or len(set(self.tag_names)) != len(self.tag_names):
            raise ValueError(f"at most {MAX_TAGS} distinct tags, got {len(self.tag_names)}")
        for name, want in (("tags", np.uint64), ("bias", np.float64), ("blocked", np.bool_),
                           ("excluded", np.bool_)):
            a = getattr(self, name)
            if a.shape != (n,) or a.dtype != want:
                raise ValueError(f"controls: {name} must be ({n},) {np.dtype(want)}, got "
                                 f"{a.shape} {a.dtype}")
        if not np.isfinite(self.bias).all():
            raise ValueError("controls: every bias must be a finite number")
        if not (np.isfinite(self.continuing_bias) and self.continuing_bias >= 0):
            raise ValueError(f"controls: continuing_bias must be a finite number >= 0, got "
                             f"{self.continuing_bias!r}")
        self.continuing_bias = float(self.continuing_bias)
        if n:
            self._bias_floor = float(self.bias.min())
            self._bias_varies = bool((self.bias != self.bias[0]).any())
            self._biased = bool(self.bias.any())

    @classmethod
    def none(cls, n_frames: int) -> FrameControls:
        """No tags, biases or ranges: every frame may start a segment (the paper's database)."""
        return cls((), np.zeros(n_frames, np.uint64), np.zeros(n_frames), np.zeros(n_frames, bool),
                   np.zeros(n_frames, bool))

    @property
    def frames(self) -> int:
        return int(self.tags.shape[0])

    def is_none(self) -> bool:
        """True when these controls change nothing (FrameControls.none's)."""
        return (not self.tag_names and self.continuing_bias == 0 and not self._biased
                and not self.blocked.any() and not self.excluded.any())

    def bias_floor(self) -> float:
        """b_min, the least bias (0 without frames)."""
        return self._bias_floor

    def bias_varies(self) -> bool:
        """Whether the biases differ between frames (then the index's vectors carry
        sqrt(b_k - b_min); a constant bias is only b_min, added to every bound)."""
        return self._bias_varies

    def biased(self) -> bool:
        """Whether any bias is not 0."""
        return self._biased

    def mask(self, names) -> np.uint64:
        """The bits of tag names (UnknownTag naming one the database does not have)."""
        bits = 0
        for name in names:
            if name not in self.tag_names:
                known = ", ".join(self.tag_names) or "none"
                raise UnknownTag(f"unknown tag {name!r} (this database's tags: {known})")
            bits |= 1 << self.tag_names.index(name)
        return np.uint64(bits)

    def covers_excluded(self, frames: np.ndarray) -> np.ndarray:
        """(F,) bool: whether the window starting at k, frames[k] long, covers an excluded
        frame, any of k .. ceil(k + frames[k]) (the frames its playback interpolates, and the
        one after it; cut at the last frame), by a prefix sum of the excluded frames."""
        n = self.frames
        if not self.excluded.any():
            return np.zeros(n, dtype=bool)
        prefix = np.concatenate([[0], np.cumsum(self.excluded, dtype=np.int64)])
        start = np.arange(n)
        stop = np.minimum(np.ceil(start + np.asarray(frames, dtype=np.float64)), n - 1)
        return prefix[stop.astype(np.int64) + 1] - prefix[start] > 0


@dataclass(frozen=True)
class TagFilter:
    """One request's tag filter: frames carrying all of ``required`` and none of
    ``excluded`` may start its segment.  Hashable: searches cache what they derive from
    each distinct filter (a game uses few)."""

    required: frozenset[str] = field(default_factory=frozenset)
    excluded: frozenset[str] = field(default_factory=frozenset)

    def __post_init__(self) -> None:
        for name in ("required", "excluded"):
            value = getattr(self, name)
            if isinstance(value, str):
                raise TypeError(f"TagFilter.{name} takes tag names, not one string {value!r}")
            object.__setattr__(self, name, frozenset(str(v) for v in value))

    def is_empty(self) -> bool:
        """A filter that lets every frame through (searched as no filter)."""
        return not self.required and not self.excluded

    def describe(self) -> str:
        parts = [f"{label} {', '.join(sorted(names))}" for label, names in
                 (("required", self.required), ("excluded", self.excluded)) if names]
        return "; ".join(parts) or "no tags"

    def eligible(self, controls: FrameControls) -> np.ndarray:
        """(F,) bool: the frames this filter lets start a segment (tags only)."""
        need, avoid = controls.mask(sorted(self.required)), controls.mask(sorted(self.excluded))
        tags = controls.tags
        return ((tags & need) == need) & ((tags & avoid) == 0)


class UnknownTag(ValueError):
    """A request names a tag its database does not have."""


class NoCandidate(ValueError):
    """A request's tag filter leaves no frame that may start a segment (in its mode: the
    frequency-scaled or fixed-length windows).  ``filter`` is the TagFilter."""

    def __init__(self, tag_filter: TagFilter, mode: str = ""):
        self.filter = tag_filter
        where = f" in the {mode} windows" if mode else ""
        super().__init__(f"the tag filter ({tag_filter.describe()}) leaves no frame that may "
                         f"start a segment{where}")
