"""Request and response schemas: `...Request` comes in, `...Public` goes out."""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field

# strict: a number is not a string and 0 is not false; lax pydantic took "1" for k and 0 for
# frequency_scaling, so the schema's types were not what the server enforced
STRICT = True


def _integral(value):
    """8.0 is an integer to JSON Schema (and so to generated clients): take it as 8."""
    if type(value) is float and value.is_integer():
        return int(value)
    return value


JsonInt = Annotated[int, BeforeValidator(_integral)]
MAX_K = 100  # hard cap; PHASEMATCH_MAX_K (default 10) sets the served limit
MAX_FRAMES = 4096
MAX_JOINTS = 512
MAX_TAGS = 64  # a database holds at most 64 tags (matching.controls)
TagName = Annotated[str, Field(min_length=1, max_length=64)]

Positions = Annotated[
    list[Annotated[list[Annotated[list[float], Field(min_length=3, max_length=3)]],
                   Field(min_length=1, max_length=MAX_JOINTS)]],
    Field(min_length=1, max_length=MAX_FRAMES,
          description="frames x joints x 3 global joint positions (the character's units), "
                      "oldest first, the last frame is now; at least one second")]


class StartRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=STRICT)
    clip: Annotated[JsonInt, Field(ge=0)] | Annotated[str, Field(min_length=1, max_length=256)] = Field(
        description="target clip playing now: its name or index in the database")
    frame: float = Field(ge=0, le=1e9, description="frame within that clip (fractional allowed)")


class MatchOptions(BaseModel):
    """Everything of a match request but the positions (the header of the binary body)."""

    model_config = ConfigDict(extra="forbid", strict=STRICT)
    character: str = Field(min_length=1, max_length=128, description="source character")
    database: str = Field(min_length=1, max_length=128, description="target database")
    fps: float = Field(gt=0, le=1000, description="frame rate of `positions`")
    joints: list[Annotated[str, Field(max_length=256)]] | None = Field(
        None, max_length=MAX_JOINTS,
        description="joint names in the order of `positions`; must equal the skeleton's")
    continuation: str | None = Field(None, max_length=1024,
                                     description="token from the previous answer of this stream")
    start: StartRequest | None = Field(None, description="target frame playing now (instead of a token)")
    session: str | None = Field(None, max_length=64,
                                description="server-side stream from POST /v1/sessions (instead "
                                            "of a token or start)")
    frequency_scaling: bool = True
    tags: list[TagName] = Field(default_factory=list, max_length=MAX_TAGS,
                                description="the segment must start on a frame carrying all "
                                            "of these tags (docs/annotations.md)")
    exclude_tags: list[TagName] = Field(default_factory=list, max_length=MAX_TAGS,
                                        description="and on none of these")
    databases: list[Annotated[str, Field(min_length=1, max_length=128)]] = Field(
        default_factory=list, max_length=16,
        description="more target databases searched beside `database`: the best answer of "
                    "all; a start or continuation stays in `database` (an answer elsewhere "
                    "pays the bounded pose term's most)")
    footfall_sync: bool = Field(True, description="search another character's database at "
                                "the phase where its feet strike with the source's, and warp "
                                "each segment's frames so that the target's footfalls land on "
                                "the source's predicted ones (from the window's last "
                                "footfall); false: the manifold phase as it is, one uniform "
                                "rate")
    k: JsonInt = Field(1, ge=1, le=MAX_K,
                       description="number of results, best first (at most the server's "
                                   "PHASEMATCH_MAX_K, default 10)")


class MatchRequest(MatchOptions):
    positions: Positions


class BinaryHeader(MatchOptions):
    frames: JsonInt = Field(ge=1, le=MAX_FRAMES)
    joint_count: JsonInt = Field(ge=1, le=MAX_JOINTS)


class CostPublic(BaseModel):
    total: float
    phase: float
    pose: float
    frequency: float
    bias: float = Field(0.0, description="the database's cost bias of the segment's first frame, "
                        "plus the continuing bias when it applied; present where the database "
                        "has biases (docs/annotations.md)")
    speed: float = Field(0.0, description="lambda_speed (s_query - s_target)^2, body speeds in "
                         "log(1 + leg lengths per second); 0 unless the bundle's windows carry "
                         "a speed coordinate")
    side: float = Field(0.0, description="(lambda_side / pi^2) sin^2(pi (sigma_query - "
                        "sigma_target)), about lambda_side d^2 for a small d, sigma the counting "
                        "foot's stride phase (0 at its strike, 1 at the next); 0 unless the "
                        "bundle's cost has a side term")


class ResultPublic(BaseModel):
    clip: str
    clip_index: int
    frame: float = Field(description="first frame of the segment, within the clip")
    frames: list[float] = Field(description="fractional clip frames, one per output frame")
    next_frame: float = Field(description="where the following segment continues")
    playback_rate: float
    cost: CostPublic
    widened: bool = Field(False, description="true when no window was within the frequency "
                          "ratio cap (1.5): this is the least-cost window without that filter")
    widened_ratio: float | None = Field(None, description="when widened: max(f_query / f_target, "
                                        "f_target / f_query) of this window, the ratio it needed")
    database: str = Field(description="the target database the segment comes from")
    tags: list[str] = Field(description="the clip's tags")
    mirrored: bool = Field(description="the clip is a mirrored copy of a source clip")
    continued: bool = Field(False, description="the segment continues the one playing (the "
                            "database's continuing_pose_bias was not added)")
    footfalls_synced: int = Field(0, description="how many of the target's footfalls `frames` "
                                  "was time-warped to put on the source's predicted footfalls")


class QueryPublic(BaseModel):
    phase: float
    frequency: float
    code: int
    cycle_frames: float
    completed_frames: int = Field(0, description="frames completed before the posted window "
                                  "from the character's own database (a stream's first second; "
                                  "0 for a window of a second or more)")


class MatchPublic(BaseModel):
    results: list[ResultPublic]
    query: QueryPublic
    continuation: str | None = Field(description="pass it with the next window of this stream")
    bundle: str


class EmbedRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=STRICT)
    character: str = Field(min_length=1, max_length=128)
    fps: float = Field(gt=0, le=1000)
    positions: Positions
    joints: list[Annotated[str, Field(max_length=256)]] | None = Field(None, max_length=MAX_JOINTS)


class EmbedPublic(BaseModel):
    phase: float = Field(description="cycles at the window's pivot (centre) frame")
    phase_now: float = Field(description="phase advanced to the window's last frame")
    frequency: float
    code: int
    amplitude: list[list[float]]
    manifold: list[float]
    bundle: str


class CharacterPublic(BaseModel):
    fps: float
    window: int
    joints: list[str]


class DatabasePublic(BaseModel):
    clips: int
    frames: int
    fps: float
    clip_names: list[str]
    tags: list[str] = Field(description="the tags a match request's tags and exclude_tags "
                                        "may name (docs/annotations.md)")


class DatabasesPublic(BaseModel):
    characters: dict[str, CharacterPublic]
    databases: dict[str, DatabasePublic]
    format: str
    bundle: str
    phasematch_version: str | None = None


class SessionRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=STRICT)
    character: str = Field(min_length=1, max_length=128, description="source character")
    database: str = Field(min_length=1, max_length=128, description="target database")


class SessionPublic(BaseModel):
    session: str = Field(description="pass it as `session` with each window of this stream")
    character: str
    database: str
    ttl_s: float = Field(description="the session expires this long after its last use")


class ReloadRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=STRICT)
    bundle: str | None = Field(None, max_length=4096,
                               description="bundle directory (default: re-read the current one)")


class ReloadPublic(BaseModel):
    bundle: str
    previous: str | None
    path: str


class SkeletonPublic(BaseModel):
    names: list[str] = Field(description="joint names, in the order of every joint array")
    parents: list[int] = Field(description="parent index of each joint, -1 for the root")
    offsets: list[list[float]] = Field(description="rest offset of each joint from its parent")
    channels: list[list[str]] = Field(description="BVH channels of each joint, in file order")
    end_sites: dict[str, list[float]] = Field(description="joint index -> end-site offset")


class SkeletonInfoPublic(BaseModel):
    root: int = Field(description="the joint whose ground projection is the character's position")
    pairs: list[list[int]] = Field(description="(left, right) joint index pairs")
    feet: list[int] = Field(description="joints whose ground contacts are footfalls")
    up_axis: int = Field(description="0, 1 or 2: the vertical axis of the positions")


class ClipPublic(BaseModel):
    index: int = Field(description="`clip_index` of match answers")
    name: str
    frames: int
    fps: float
    mirrored: bool
    labels: dict[str, str | int | float] = Field(description="parsed from the clip's file name")


class ClipsPublic(BaseModel):
    database: str
    fps: float
    frames: int = Field(description="frames of all clips together")
    skeleton: SkeletonPublic
    skeleton_info: SkeletonInfoPublic
    clips: list[ClipPublic]
    bundle: str


class MotionPublic(BaseModel):
    """A clip's motion (the JSON form; the binary form carries the same arrays as float32)."""

    database: str
    clip: str
    clip_index: int
    frames: int
    fps: float
    joints: list[str]
    parents: list[int]
    positions: list[list[list[float]]] = Field(description="frames x joints x 3 global joint "
                                               "positions, the character's units")
    phase: list[float] = Field(description="per frame: phase (cycles) of its centred window")
    frequency: list[float] = Field(description="per frame: frequency (Hz)")
    amplitude: list[list[list[float]]] = Field(description="per frame: L x 2 amplitude (A0, A1)")
    rotations: list[list[list[float]]] | None = Field(
        None, description="with `local=true`: frames x joints x 4 local rotations (w, x, y, z)")
    translations: list[list[list[float]]] | None = Field(
        None, description="with `local=true`: frames x joints x 3 local translations")
    bundle: str
