"""Typed answers of the API: thin frozen dataclasses, each built by `from_json` from the
server's JSON (a missing or mistyped field raises `ProtocolError`)."""

from __future__ import annotations

from dataclasses import dataclass

from phasematch.clients._exceptions import ProtocolError

__all__ = [
    "CharacterInfo",
    "Cost",
    "DatabaseInfo",
    "Databases",
    "Embedding",
    "Health",
    "MatchResult",
    "MatchSegment",
    "Query",
]


def _parse(cls, data, build):
    try:
        return build(data)
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise ProtocolError(f"the server's answer is not a {cls.__name__}: {exc!r}") from exc


@dataclass(frozen=True)
class Cost:
    total: float
    phase: float
    pose: float
    frequency: float
    bias: float = 0.0  # the database's cost bias (and continuing bias), where it has biases

    @classmethod
    def from_json(cls, d: dict) -> Cost:
        return _parse(cls, d, lambda d: cls(float(d["total"]), float(d["phase"]), float(d["pose"]),
                                            float(d["frequency"]), float(d.get("bias", 0.0))))


@dataclass(frozen=True)
class MatchSegment:
    """What the target plays next: `frames` are fractional frames of clip `clip`, one per
    output frame; the following segment continues at `next_frame`."""

    clip: str
    clip_index: int
    frame: float  # first frame of the segment, within the clip
    frames: tuple[float, ...]
    next_frame: float
    playback_rate: float
    cost: Cost
    widened: bool = False  # no window within the frequency ratio: the least-cost one of all
    widened_ratio: float | None = None  # its frequency ratio, when widened
    database: str = ""  # the target database it comes from
    tags: tuple[str, ...] = ()  # its clip's tags
    mirrored: bool = False  # its clip is a mirrored copy
    continued: bool = False  # it continues the segment playing
    footfalls_synced: int = 0  # target footfalls `frames` was warped to put in step

    @classmethod
    def from_json(cls, d: dict) -> MatchSegment:
        def build(d):
            ratio = d.get("widened_ratio")  # (servers before the fallback send neither field)
            return cls(
                clip=str(d["clip"]), clip_index=int(d["clip_index"]), frame=float(d["frame"]),
                frames=tuple(float(x) for x in d["frames"]), next_frame=float(d["next_frame"]),
                playback_rate=float(d["playback_rate"]), cost=Cost.from_json(d["cost"]),
                widened=bool(d.get("widened", False)),
                widened_ratio=None if ratio is None else float(ratio),
                database=str(d.get("database", "")),  # (older servers send none of these)
                tags=tuple(str(x) for x in d.get("tags", ())),
                mirrored=bool(d.get("mirrored", False)), continued=bool(d.get("continued", False)),
                footfalls_synced=int(d.get("footfalls_synced", 0)))
        return _parse(cls, d, build)


@dataclass(frozen=True)
class Query:
    phase: float
    frequency: float
    code: int
    cycle_frames: float
    completed_frames: int = 0  # frames the server put before a window shorter than a second

    @classmethod
    def from_json(cls, d: dict) -> Query:
        return _parse(cls, d, lambda d: cls(float(d["phase"]), float(d["frequency"]), int(d["code"]),
                                            float(d["cycle_frames"]),
                                            int(d.get("completed_frames", 0))))


@dataclass(frozen=True)
class MatchResult:
    results: tuple[MatchSegment, ...]  # best first
    query: Query
    continuation: str | None  # pass it with the next window of this stream
    bundle: str

    @property
    def best(self) -> MatchSegment:
        return self.results[0]

    @classmethod
    def from_json(cls, d: dict) -> MatchResult:
        def build(d):
            results = tuple(MatchSegment.from_json(r) for r in d["results"])
            if not results:
                raise ValueError("no results")
            token = d["continuation"]
            return cls(results, Query.from_json(d["query"]), None if token is None else str(token),
                       str(d["bundle"]))
        return _parse(cls, d, build)


@dataclass(frozen=True)
class Embedding:
    phase: float  # cycles at the window's pivot (centre) frame
    phase_now: float  # advanced to the window's last frame
    frequency: float  # Hz
    code: int
    amplitude: tuple[tuple[float, ...], ...]  # (L, 2)
    manifold: tuple[float, ...]
    bundle: str

    @classmethod
    def from_json(cls, d: dict) -> Embedding:
        return _parse(cls, d, lambda d: cls(
            phase=float(d["phase"]), phase_now=float(d["phase_now"]), frequency=float(d["frequency"]),
            code=int(d["code"]), amplitude=tuple(tuple(float(x) for x in row) for row in d["amplitude"]),
            manifold=tuple(float(x) for x in d["manifold"]), bundle=str(d["bundle"])))


@dataclass(frozen=True)
class CharacterInfo:
    fps: float
    window: int  # frames of one embedding window (about one second)
    joints: tuple[str, ...]

    @classmethod
    def from_json(cls, d: dict) -> CharacterInfo:
        return _parse(cls, d, lambda d: cls(float(d["fps"]), int(d["window"]),
                                            tuple(str(j) for j in d["joints"])))


@dataclass(frozen=True)
class DatabaseInfo:
    clips: int
    frames: int
    fps: float
    clip_names: tuple[str, ...]
    tags: tuple[str, ...] = ()  # what match(tags=..., exclude_tags=...) may name

    @classmethod
    def from_json(cls, d: dict) -> DatabaseInfo:
        return _parse(cls, d, lambda d: cls(int(d["clips"]), int(d["frames"]), float(d["fps"]),
                                            tuple(str(n) for n in d["clip_names"]),
                                            tuple(str(t) for t in d.get("tags", ()))))


@dataclass(frozen=True)
class Databases:
    characters: dict[str, CharacterInfo]
    databases: dict[str, DatabaseInfo]
    format: str
    bundle: str
    phasematch_version: str | None = None

    def character_for(self, joints) -> str | None:
        """The character whose skeleton has these joint names (in this order), if any."""
        joints = tuple(joints)
        return next((n for n, c in self.characters.items() if c.joints == joints), None)

    @classmethod
    def from_json(cls, d: dict) -> Databases:
        return _parse(cls, d, lambda d: cls(
            characters={str(k): CharacterInfo.from_json(v) for k, v in d["characters"].items()},
            databases={str(k): DatabaseInfo.from_json(v) for k, v in d["databases"].items()},
            format=str(d["format"]), bundle=str(d["bundle"]),
            phasematch_version=d.get("phasematch_version")))


@dataclass(frozen=True)
class Health:
    """GET /readyz: `ready` with the bundle being served, or not ready with the reason."""

    ready: bool
    bundle: str | None = None
    detail: str | None = None
