"""How hard an indexed search looks before it answers: the latency policy.

The index's answer is exact when its bounds prove it (``SearchPolicy.exact``, verify's
path) and otherwise the best window found; these numbers set how much of the index the
search reads before it stops.  More reads cost time and make a mismatch with the exact
optimum rarer.  Each bundle stores the policy calibrated against the brute-force oracle
on its own databases (calibrate.py); ``DEFAULT_POLICY`` is what a bundle without one
uses, and where calibration starts.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace

__all__ = ["DEFAULT_POLICY", "ModePolicy", "SearchPolicy"]


@dataclass(frozen=True)
class ModePolicy:
    """The search of one mode (frequency scaling x start pose)."""

    near: int  # lists nearest the query considered at all: more, fewer misses far from the data
    nprobe: int  # lists' worth of eligible windows the first round reads: more, fewer rounds
    max_probe: int  # cap on the lists probed, all rounds: bounds a far query's time, and its misses
    k: int  # windows costed exactly per round: more, a tighter stopping bound, more arithmetic
    by_bound: int  # lists of least bound in the first round: finds outlying optima, at a scan
    walk: int  # frames either side of the first round's best, costed too (they lie in other lists)

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                raise ValueError(f"search policy: {f.name} must be an integer >= 0, got {value!r}")
        if self.nprobe < 1 or self.k < 1:
            raise ValueError("search policy: nprobe and k must be at least 1")

    def grown(self, nlist: int) -> ModePolicy:
        """One calibration step: twice the lists read (at most nlist), the first round's
        included, and twice k up to 32 (beyond that a larger k changed no answer on the
        real data).  walk stays, and a mode without lists by bound keeps none."""
        return replace(self, near=min(nlist, 2 * self.near),
                       nprobe=min(nlist, 2 * self.nprobe),
                       max_probe=min(nlist, 2 * self.max_probe), k=max(self.k, min(32, 2 * self.k)),
                       by_bound=min(nlist, 2 * self.by_bound) if self.by_bound else 0)


@dataclass(frozen=True)
class SearchPolicy:
    cycle_pose: ModePolicy
    cycle: ModePolicy
    fixed_pose: ModePolicy
    fixed: ModePolicy
    k_max: int = 1024  # k's cap when later rounds widen it: bounds one round's arithmetic
    max_rounds: int = 8  # rounds before the search gives up proving: bounds a far query's time
    exact: bool = False  # True: the oracle's optimum (proven, else asked): verify's path
    oracle_fallback: bool = True  # unproven after max_rounds: ask the oracle (a scan of tens of ms)

    def mode(self, scaled: bool, posed: bool) -> ModePolicy:
        return getattr(self, ("cycle" if scaled else "fixed") + ("_pose" if posed else ""))

    def with_mode(self, scaled: bool, posed: bool, policy: ModePolicy) -> SearchPolicy:
        return replace(self, **{("cycle" if scaled else "fixed") + ("_pose" if posed else ""):
                                policy})

    def to_dict(self) -> dict:
        """The calibrated numbers (matching.json): the four modes, k_max and max_rounds; how a
        caller searches (exact, oracle_fallback) is not stored."""
        out = asdict(self)
        del out["exact"], out["oracle_fallback"]
        return out

    @classmethod
    def from_dict(cls, data: dict) -> SearchPolicy:
        """The inverse of to_dict; raises ValueError naming a missing or unusable field."""
        try:
            modes = {name: ModePolicy(**data[name])
                     for name in ("cycle_pose", "cycle", "fixed_pose", "fixed")}
            return cls(**modes, k_max=int(data["k_max"]), max_rounds=int(data["max_rounds"]))
        except (KeyError, TypeError) as exc:
            raise ValueError(f"search policy: missing or unknown field ({exc})") from None


# Today's values, measured on bench_build's real queries (human -> dog and dog -> dog; the
# history is in docs/benchmarks.md).  One-cycle windows without a pose cluster tightly; with
# a pose the list bounds are loose, so more lists and the least bounds; fixed-length windows
# span several cycles and human queries lie far from the dog's, so many more lists, the
# least two-block bounds of all lists, and a walk.
DEFAULT_POLICY = SearchPolicy(
    cycle_pose=ModePolicy(near=96, nprobe=20, max_probe=64, k=32, by_bound=24, walk=0),
    cycle=ModePolicy(near=64, nprobe=12, max_probe=48, k=32, by_bound=0, walk=0),
    fixed_pose=ModePolicy(near=256, nprobe=80, max_probe=768, k=16, by_bound=512, walk=8),
    fixed=ModePolicy(near=256, nprobe=64, max_probe=640, k=16, by_bound=384, walk=8),
)
