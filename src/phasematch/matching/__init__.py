"""Matching on the phase manifold: control windows, the cost, its oracle, the exact index.

Used by the server, replay and evaluation (numpy + faiss only).  The modules, in the
order they build on each other:

- windows: control windows and queries;  layout: the cost's terms, declared once;
- controls: what a database's builders let the search pick (tags, biases, blocked and
  excluded frames, a continuing bias) and a request's tag filter;
- cost: the cost, computed in one place (``cost_rows``);
- oracle: the brute-force optimum, the spec;
- bounds: the index's vectors and the bounds they give;  mode_index: the index's types;
- build: building an index;  probe: one query's rounds;  search: ``search``, the entry;
- policy: how hard a search looks;  calibrate: the policy that agrees with the oracle;
- storage: an index on disk.
"""

from .build import build_index
from .calibrate import QuerySource, agreement, calibrate, calibration_filters, sample_queries
from .controls import MAX_TAGS, FrameControls, NoCandidate, TagFilter, UnknownTag
from .cost import (
    Match,
    MatchConfig,
    MatchDatabase,
    build_database,
    cost_terms,
    match_playback,
)
from .layout import CostLayout, CostTerm
from .mode_index import MODES, MatchIndex, ModeIndex
from .oracle import continue_or, oracle_search, top_k, widened_search
from .policy import DEFAULT_POLICY, ModePolicy, SearchPolicy
from .search import search
from .storage import index_load, index_save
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
    "DEFAULT_POLICY",
    "MAX_TAGS",
    "MODES",
    "CostLayout",
    "CostTerm",
    "FrameControls",
    "Match",
    "MatchConfig",
    "MatchDatabase",
    "MatchIndex",
    "ModeIndex",
    "ModePolicy",
    "NoCandidate",
    "Query",
    "QuerySource",
    "SearchPolicy",
    "TagFilter",
    "UnknownTag",
    "WindowConfig",
    "Windows",
    "agreement",
    "build_database",
    "build_index",
    "build_windows",
    "calibrate",
    "calibration_filters",
    "continue_or",
    "cost_terms",
    "frequency_clamp",
    "index_load",
    "index_save",
    "manifold_point",
    "match_playback",
    "oracle_search",
    "query_from_embedding",
    "query_from_sequence",
    "sample_queries",
    "search",
    "top_k",
    "widened_search",
]
