"""Matching on the phase manifold: control windows, the cost, its oracle, the exact index.

Used by the server, replay and evaluation (numpy + faiss only).
"""

from .cost import (
    Match,
    MatchConfig,
    MatchDatabase,
    build_database,
    cost_terms,
    match_playback,
    oracle_search,
)
from .index import (
    MatchIndex,
    ModeIndex,
    build_index,
    index_load,
    index_save,
    index_search,
    index_search_many,
    index_verify,
)
from .windows import (
    Query,
    WindowConfig,
    Windows,
    build_windows,
    frequency_clamp,
    manifold_point,
    query_from_embedding,
    query_from_sequence,
)

__all__ = [
    "Match",
    "MatchConfig",
    "MatchDatabase",
    "MatchIndex",
    "ModeIndex",
    "Query",
    "WindowConfig",
    "Windows",
    "build_database",
    "build_index",
    "build_windows",
    "cost_terms",
    "frequency_clamp",
    "index_load",
    "index_save",
    "index_search",
    "index_search_many",
    "index_verify",
    "manifold_point",
    "match_playback",
    "oracle_search",
    "query_from_embedding",
    "query_from_sequence",
]
