"""Rank trainings by the product's goals on a development split.

Trainings of the same recipe differ by seed more than by any change measured so far
(docs/benchmarks.md), so one training is one draw, and one training's epochs differ as
much.  Train several (with `phasematch train --keep-every K` each keeps every K-th epoch's
checkpoint too), build a bundle of each checkpoint, evaluate each on the development
split, and keep the one this ranks first; then report that one on the clips held out
from the choice.

    phasematch evaluate runs/b-S --queries runs/splits/dev --no-unscaled --online \\
        --no-tables --json runs/dev-S.json          # for every training S
    python benchmarks/select_training.py runs/dev-*.json

Order: most goal checks met (both paths; the checks every report has), then the
smallest sum of the relative shortfalls of the rest (evaluation.goals.rank_reports).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from phasematch.evaluation.goals import rank_reports


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog=__doc__.split("\n\n", 1)[1])
    parser.add_argument("reports", nargs="+", metavar="REPORT.json",
                        help="phasematch evaluate --json reports, one per training, all of one split")
    args = parser.parse_args(argv)
    reports = {}
    for path in args.reports:
        try:
            reports[path] = json.loads(Path(path).read_text())
        except (OSError, ValueError) as exc:
            print(f"select_training: {path}: not a readable evaluate report ({exc})", file=sys.stderr)
            return 2
    queries = {r.get("queries") for r in reports.values()}
    if len(queries) > 1:
        folders = ", ".join(map(str, queries))
        print(f"select_training: the reports evaluate different query folders ({folders}); "
              "rank trainings on one split", file=sys.stderr)
        return 2
    ranked = rank_reports(reports)
    print("| rank | report | goal checks met | shortfall of the rest |")
    print("|---|---|---|---|")
    for i, r in enumerate(ranked, 1):
        print(f"| {i} | {r['name']} | {r['met']} of {r['checks']} | {r['shortfall']:.2f} |")
    print(f"\nfirst: {ranked[0]['name']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
