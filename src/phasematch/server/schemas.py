"""Request and response schemas: `...Request` comes in, `...Public` goes out."""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field

MAX_K = 100  # hard cap; PHASEMATCH_MAX_K (default 10) sets the served limit
MAX_FRAMES = 4096
MAX_JOINTS = 512

Positions = Annotated[
    list[Annotated[list[Annotated[list[float], Field(min_length=3, max_length=3)]],
                   Field(min_length=1, max_length=MAX_JOINTS)]],
    Field(min_length=1, max_length=MAX_FRAMES,
          description="frames x joints x 3 global joint positions (the character's units), "
                      "oldest first, the last frame is now; at least one second")]


class StartRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    clip: Annotated[int, Field(ge=0)] | Annotated[str, Field(min_length=1, max_length=256)] = Field(
        description="target clip playing now: its name or index in the database")
    frame: float = Field(ge=0, le=1e9, description="frame within that clip (fractional allowed)")


class MatchOptions(BaseModel):
    """Everything of a match request but the positions (the header of the binary body)."""

    model_config = ConfigDict(extra="forbid")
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
    k: int = Field(1, ge=1, le=MAX_K, description="number of results, best first (at most the server's PHASEMATCH_MAX_K, default 10)")


class MatchRequest(MatchOptions):
    positions: Positions


class BinaryHeader(MatchOptions):
    frames: int = Field(ge=1, le=MAX_FRAMES)
    joint_count: int = Field(ge=1, le=MAX_JOINTS)


class CostPublic(BaseModel):
    total: float
    phase: float
    pose: float
    frequency: float
    speed: float = Field(0.0, description="lambda_speed (s_query - s_target)^2, body speeds in "
                         "log(1 + leg lengths per second); 0 unless the bundle's windows carry "
                         "a speed coordinate")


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


class QueryPublic(BaseModel):
    phase: float
    frequency: float
    code: int
    cycle_frames: float


class MatchPublic(BaseModel):
    results: list[ResultPublic]
    query: QueryPublic
    continuation: str | None = Field(description="pass it with the next window of this stream")
    bundle: str


class EmbedRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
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


class DatabasesPublic(BaseModel):
    characters: dict[str, CharacterPublic]
    databases: dict[str, DatabasePublic]
    format: str
    bundle: str
    phasematch_version: str | None = None


class SessionRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    character: str = Field(min_length=1, max_length=128, description="source character")
    database: str = Field(min_length=1, max_length=128, description="target database")


class SessionPublic(BaseModel):
    session: str = Field(description="pass it as `session` with each window of this stream")
    character: str
    database: str
    ttl_s: float = Field(description="the session expires this long after its last use")


class ReloadRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    bundle: str | None = Field(None, max_length=4096, description="bundle directory (default: re-read the current one)")


class ReloadPublic(BaseModel):
    bundle: str
    previous: str | None
    path: str
