"""A loaded bundle that embeds pose windows and matches them: the runtime core.

Used by the server, the in-process replay and evaluation; numpy, onnxruntime and faiss
only (never torch).  The server wraps `Engine.answer_many` in HTTP; nothing here knows
about HTTP.  core: the Engine; types: what it holds, is asked and answers.
"""

from phasematch.engine.core import Engine
from phasematch.engine.types import (
    Character,
    Clip,
    Database,
    Embedding,
    MatchAnswer,
    MatchRequest,
    MatchRequestError,
    Result,
    frames_needed,
    resample_positions,
)

__all__ = ["Character", "Clip", "Database", "Embedding", "Engine", "MatchAnswer", "MatchRequest",
           "MatchRequestError", "Result", "frames_needed", "resample_positions"]
