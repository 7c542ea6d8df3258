"""Evaluation subcommands: evaluate (metrics, gates) and plot (PNG pictures)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from phasematch.errors import positive

EXIT_THRESHOLD = 3


def _evaluate(args: argparse.Namespace) -> int:
    from phasematch.evaluation.evaluate import evaluate
    from phasematch.evaluation.goals import goal_checks, goals_markdown
    from phasematch.evaluation.report import check_thresholds, markdown

    report = evaluate(args.bundle, args.queries, source_character=args.source_character,
                      max_clips=args.max_clips, database_truth=args.database_truth,
                      halflife=args.halflife, compare_unscaled=not args.no_unscaled,
                      online=args.online or args.online_only, offline=not args.online_only,
                      tables=not args.no_tables, progress=not args.no_progress,
                      footfall_sync=not args.no_footfall_sync)
    checks = check_thresholds(report, min_label_accuracy=args.min_label_accuracy,
                              min_speed_spearman=args.min_speed_spearman,
                              max_cadence_error=args.max_cadence_error,
                              max_clip_share=args.max_clip_share)
    report["thresholds"] = checks
    report["passed"] = all(c["ok"] for c in checks)
    report["goals"] = goal_checks(report)
    print(markdown(report))
    if report["goals"]:
        print("\nThe product's goals:\n")
        print(goals_markdown(report["goals"]))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(report, indent=1))
    failed = [c for c in checks if not c["ok"]]
    for c in checks:
        print(f"{'ok  ' if c['ok'] else 'FAIL'} {c['message']}",
              file=sys.stderr if not c["ok"] else sys.stdout)
    if failed:
        print(f"phasematch evaluate: threshold failed: {'; '.join(c['message'] for c in failed)}",
              file=sys.stderr)
        return EXIT_THRESHOLD
    return 0


def _plot(args: argparse.Namespace) -> int:
    from phasematch.evaluation.plots import plot_bundle

    paths = plot_bundle(args.bundle, args.out, clips=args.clips, truth_dirs=args.database_truth)
    for p in paths:
        print(p)
    return 0


def register(sub) -> None:
    p = sub.add_parser(
        "evaluate", help="replay held-out clips against a bundle and report quality metrics",
        description="Runs every clip of --queries through the in-process replay (offline, "
        "Algorithm 1, with frequency scaling and without) against each database of BUNDLE and "
        "reports label retrieval (same character; on walks and runs whose speed agrees, by content "
        "and by gait), cadence ratio, speed ordering, gait semantics, strike rate and footfall "
        "timing, how soon the target moves after the source starts, ground-truth phase error "
        "(synthetic clips), transition smoothness and the paper's two tables as a Markdown table "
        "(and --json). Exits 3 when a threshold flag fails, so a pipeline can gate a rebuild.")
    p.add_argument("bundle", metavar="BUNDLE")
    p.add_argument("--queries", required=True, metavar="DIR",
                   help="held-out BVH clips of one character (not in the bundle's databases)")
    p.add_argument("--json", metavar="OUT", help="write the full report as JSON")
    p.add_argument("--source-character", help="the queries' character (default: by skeleton)")
    p.add_argument("--max-clips", type=positive(int), metavar="N",
                   help="evaluate N clips spread evenly over the folder's sorted file list")
    p.add_argument("--database-truth", action="append", metavar="DIR",
                   help="folder with the .truth.json files of a synthetic database's clips "
                   "(repeatable): enables the phase-truth metric")
    p.add_argument("--halflife", type=float, default=0.1, metavar="S",
                   help="inertialization half-life of the replay (default 0.1 s)")
    p.add_argument("--no-unscaled", action="store_true",
                   help="skip the comparison replays without frequency scaling (halves the time)")
    p.add_argument("--online", action="store_true",
                   help="also replay through the server's path (each query the last second of "
                        "source frames, as a client posts it; at the clip's start the frames so "
                        "far, the second before them completed): the \"online\" column")
    p.add_argument("--online-only", action="store_true",
                   help="only the server's path (no offline replays)")
    p.add_argument("--no-footfall-sync", action="store_true",
                   help="match the manifold phase as it is and replay each segment at one "
                        "uniform rate (default, as the server: matched and warped into step "
                        "with the source's footfalls)")
    p.add_argument("--no-tables", action="store_true",
                   help="skip the paper's Table 1 (average-pose error) and Table 2 (overlap)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--min-label-accuracy", type=float, metavar="X",
                   help="fail (exit 3) when label retrieval on the source's own database is below X")
    p.add_argument("--min-speed-spearman", type=float, metavar="X",
                   help="fail when the speed Spearman on a cross-character database is below X")
    p.add_argument("--max-cadence-error", type=float, metavar="X",
                   help="fail when |median cadence ratio - 1| on a cross-character database exceeds X")
    p.add_argument("--max-clip-share", type=float, metavar="X",
                   help="fail when one source clip of a cross-character database plays more than "
                   "this share of all frames")
    p.set_defaults(func=_evaluate)

    p = sub.add_parser(
        "plot", help="PNG pictures of a bundle: manifold, phase/frequency, codebook, costs",
        description="Writes manifold.png (PCA of every character's phase manifold coloured by "
        "codebook entry), phase_frequency.png, codebook_usage.png and match_costs.png to --out.")
    p.add_argument("bundle", metavar="BUNDLE")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--clips", type=positive(int), default=4, metavar="N",
                   help="clips in the phase/frequency figure (default 4)")
    p.add_argument("--database-truth", action="append", metavar="DIR",
                   help="folder of .truth.json files of synthetic database clips: shade their gaits")
    p.set_defaults(func=_plot)
