"""What the people who build a database let the search pick: tags, blocked and excluded
frames, cost biases (the annotation file, database_builder/annotations.py, makes these), and
what one request asks for (``TagFilter``)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["MAX_TAGS", "FrameControls", "TagFilter"]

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

    def __post_init__(self) -> None:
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

    @classmethod
    def none(cls, n_frames: int) -> FrameControls:
        """No tags, biases or ranges: every frame may start a segment (the paper's database)."""
        return cls((), np.zeros(n_frames, np.uint64), np.zeros(n_frames), np.zeros(n_frames, bool),
                   np.zeros(n_frames, bool))

    def mask(self, names) -> np.uint64:
        """The bits of tag names (ValueError naming one the database does not have)."""
        bits = 0
        for name in names:
            if name not in self.tag_names:
                known = ", ".join(self.tag_names) or "none"
                raise ValueError(f"unknown tag {name!r} (this database's tags: {known})")
            bits |= 1 << self.tag_names.index(name)
        return np.uint64(bits)


@dataclass(frozen=True)
class TagFilter:
    """One request's tag filter: frames carrying all of ``required`` and none of
    ``excluded`` may start its segment."""

    required: frozenset[str] = field(default_factory=frozenset)
    excluded: frozenset[str] = field(default_factory=frozenset)

    def eligible(self, controls: FrameControls) -> np.ndarray:
        """(F,) bool: the frames this filter lets start a segment (tags only)."""
        need, avoid = controls.mask(self.required), controls.mask(self.excluded)
        tags = controls.tags
        return ((tags & need) == need) & ((tags & avoid) == 0)
