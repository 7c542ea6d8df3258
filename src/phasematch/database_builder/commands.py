"""Subcommands of the database builder: train, build, verify, reindex.

The handlers import what they run: `phasematch --help` loads no numpy, faiss or torch.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from pathlib import Path

from phasematch.errors import UsageError, error_message, positive


def character_arg(text: str) -> tuple[str, str]:
    """NAME=DIR, as in --character dog=../shared/data/dog."""
    name, sep, folder = text.partition("=")
    if not sep or not name or not folder:
        raise argparse.ArgumentTypeError(f"expected NAME=DIR, got {text!r}")
    return name, folder


def annotations_arg(text: str) -> tuple[str, str]:
    """NAME=FILE, as in --annotations dog=dog.toml (FILE none: no file)."""
    name, sep, path = text.partition("=")
    if not sep or not name or not path:
        raise argparse.ArgumentTypeError(f"expected NAME=FILE (or NAME=none), got {text!r}")
    return name, path


def add_annotations_arg(p: argparse.ArgumentParser, fallback: str) -> None:
    p.add_argument("--annotations", action="append", type=annotations_arg, default=[],
                   metavar="NAME=FILE",
                   help="a database's annotation file: tags, blocked and excluded ranges, cost "
                   "biases (docs/annotations.md); none: no file. Without it: the character "
                   f"folder's phasematch.toml{fallback} (repeat per character)")


def _annotations(args: argparse.Namespace, characters: dict[str, str],
                 source_bundle: str | None = None) -> dict:
    """--annotations read and checked now (a typo found before hours of training), each
    pattern against the clip folder's file names."""
    from pathlib import Path

    from phasematch.database_builder import annotations as notes

    given: dict[str, str] = {}
    for name, path in args.annotations:
        if name in given:
            raise UsageError(f"--annotations {name}: given twice")
        given[name] = path
    out = notes.database_annotations(characters, given, source_bundle)
    for name, folder in characters.items():
        stems = [p.stem for p in Path(folder).glob("*") if p.suffix.lower() == ".bvh"]
        if stems:  # the folder's own errors come from the loader
            notes.check_clip_names(out[name], stems, name)
    return out


def _characters(pairs: list[tuple[str, str]]) -> dict[str, str]:
    out: dict[str, str] = {}
    for name, folder in pairs:
        if name in out:
            raise UsageError(f"--character {name}: given twice")
        out[name] = folder
    return out


def add_training_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--character", action="append", type=character_arg, required=True,
                   metavar="NAME=DIR", help="a character and its folder of BVH clips (repeat)")
    p.add_argument("--epochs", type=positive(int), default=10, help="epochs (default 10)")
    p.add_argument("--steps-per-epoch", type=positive(int), default=None,
                   help="steps per epoch (default: one pass over the largest character)")
    p.add_argument("--time-budget", type=positive(float), default=None, metavar="MIN",
                   help="stop after this many minutes, with a checkpoint")
    p.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=positive(int), default=None,
                   help="training and embedding threads (default: all cores)")
    p.add_argument("--no-mirror", action="store_true", help="do not add mirrored clips")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override a model/training hyperparameter (phasematch.model.VQPAEConfig; "
                        "defaults are the paper's but the anchors: stride_weight=1 and "
                        "still_weight=1 (the stride anchor, 0 the paper's loss), speed_weight=0.3, "
                        "share_weight=0.1), e.g. --set learning_rate=3e-4 (repeat)")


COST_FIELDS = ("lambda_pose", "lambda_frequency", "max_frequency_ratio", "lambda_side")
# The product's cost where build is not told otherwise (reindex keeps its source bundle's):
# the gait-aware speed term and the wider frequency cap it needs to reach the runs' speeds,
# the bounded start-pose term, which keeps a stream from being trapped in the clip it
# started in, and the side term, which keeps one foot striking at the source's rate across
# segments, chosen together on a development split of the human clips with two trainings
# (docs/benchmarks.md has the evidence).  --lambda-speed 0 --max-frequency-ratio 1.5
# --max-pose-cost none --lambda-side 0 is the paper's cost exactly.
DEFAULT_LAMBDA_SPEED = 180.0
DEFAULT_MAX_FREQUENCY_RATIO = 1.8
DEFAULT_MAX_POSE_COST = 2.0
DEFAULT_LAMBDA_SIDE = 300.0


def _cost_value(field: str, owner: str = "MatchConfig"):
    """An argparse type for one MatchConfig (or WindowConfig) field, checked by that class
    itself (one rule)."""
    def parse(text: str) -> float:
        from phasematch import matching  # lazy: faiss, when the flag is given

        try:
            value = float(text)
            getattr(matching, owner)(**{field: value})
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
        return value

    return parse


def _pose_bound(text: str) -> float:
    """--max-pose-cost: a number >= 0, or none (inf: unbounded, the paper's term)."""
    if text.strip().lower() in ("none", "inf"):
        return math.inf
    return _cost_value("max_pose_cost")(text)


def add_cost_args(p: argparse.ArgumentParser, default: str) -> None:
    g = p.add_argument_group("matching cost (docs/configuration.md)",
                             f"Each defaults to {default}. The pose and speed weights are baked "
                             "into the indices: changing them needs a reindex, not a retraining.")
    g.add_argument("--lambda-pose", type=_cost_value("lambda_pose"), metavar="W",
                   help="weight of the start-pose term lambda1 (paper: 0.5)")
    g.add_argument("--lambda-frequency", type=_cost_value("lambda_frequency"), metavar="W",
                   help="weight of the frequency-ratio term lambda2 (paper: 1)")
    g.add_argument("--max-frequency-ratio", type=_cost_value("max_frequency_ratio"), metavar="R",
                   help="windows whose frequency differs by more than this factor (> 1) are "
                        f"never candidates (paper: 1.5; build's default {DEFAULT_MAX_FREQUENCY_RATIO:g})")
    g.add_argument("--lambda-speed", type=_cost_value("speed_weight", "WindowConfig"),
                   metavar="W", help="weight of the body-speed term lambda_speed (s_i - s_k)^2, "
                   "s = log(1 + root speed in leg lengths per second); not in the paper: 0, off "
                   f"(build's default {DEFAULT_LAMBDA_SPEED:g})")
    g.add_argument("--lambda-side", type=_cost_value("lambda_side"), metavar="W",
                   help="weight of the side term, about lambda_side (sigma_i - sigma_k)^2, sigma the "
                   "counting foot's stride phase (0 at its strike, 1 at the next), so one foot "
                   "strikes at the source's rate across segments; not in the paper: 0, off "
                   f"(build's default {DEFAULT_LAMBDA_SIDE:g})")
    g.add_argument("--max-pose-cost", type=_pose_bound, metavar="C|none",
                   help="bound of the start-pose term, min(lambda1 |J_start - J_k|^2, C): a "
                   "start pose far from every other clip's cannot trap a stream in its clip; "
                   f"not in the paper: none, unbounded (build's default {DEFAULT_MAX_POSE_COST:g})")


def _config(cls, base: dict | None, changes: dict):
    """cls from base (a bundle's, or the defaults) with the flags given (not None)."""
    config = cls(**base) if base else cls()
    return dataclasses.replace(config, **{k: v for k, v in changes.items() if v is not None})


def match_config(args: argparse.Namespace, base: dict | None = None):
    """MatchConfig from base (a bundle's, or the paper's with build's pose bound) and the cost
    flags given."""
    from phasematch.matching import MatchConfig  # lazy: faiss (see the module's docstring)

    changes = {k: getattr(args, k, None) for k in COST_FIELDS}
    if not base:
        for name, default in (("lambda_side", DEFAULT_LAMBDA_SIDE),
                              ("max_frequency_ratio", DEFAULT_MAX_FREQUENCY_RATIO)):
            if changes[name] is None:
                changes[name] = default
    config = _config(MatchConfig, base, changes)
    bound = getattr(args, "max_pose_cost", None)
    if bound is None:
        bound = config.max_pose_cost if base else DEFAULT_MAX_POSE_COST
    return dataclasses.replace(config, max_pose_cost=None if math.isinf(bound or 0) else bound)


def window_config(args: argparse.Namespace, base: dict | None = None):
    """WindowConfig from base (a bundle's, or the defaults with build's speed weight) and
    --lambda-speed."""
    from phasematch.matching import WindowConfig  # lazy: faiss

    speed = getattr(args, "lambda_speed", None)
    if speed is None and not base:
        speed = DEFAULT_LAMBDA_SPEED
    return _config(WindowConfig, base, {"speed_weight": speed})


def training_config(args: argparse.Namespace, out: str):
    # lazy: torch (see the module's docstring)
    from phasematch.database_builder.train import TrainConfig
    from phasematch.model import VQPAEConfig

    try:
        model = VQPAEConfig().with_overrides(getattr(args, "set", []))
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    return TrainConfig(model=model,
        characters=_characters(args.character), out=out, epochs=args.epochs,
        steps_per_epoch=args.steps_per_epoch, time_budget_min=args.time_budget,
        device=args.device, seed=args.seed, threads=args.threads, mirror=not args.no_mirror,
        resume=getattr(args, "resume", False), keep_every=getattr(args, "keep_every", 0),
        progress=not args.quiet)


def _train(args: argparse.Namespace) -> int:
    from phasematch.database_builder.train import train  # lazy: torch

    train(training_config(args, args.out))
    return 0


def register(sub) -> None:
    p = sub.add_parser(
        "train", help="train the VQ-PAE on several characters together",
        description="Train one VQ-PAE for all characters (one batch of each per step, one shared "
        "codebook). Writes a checkpoint every epoch and a JSON log beside it (CKPT.log.json). "
        "Ctrl-C stops cleanly with a usable checkpoint.")
    add_training_args(p)
    p.add_argument("--out", default="runs/model.pt", metavar="CKPT", help="checkpoint path")
    p.add_argument("--resume", action="store_true", help="continue from --out")
    p.add_argument("--keep-every", type=positive(int), default=0, metavar="K",
                   help="also keep every K-th epoch's checkpoint as CKPT_STEM.epochNNN.pt, to "
                        "build and evaluate each and choose (default: only the last)")
    p.set_defaults(func=_train)
    register_bundle_commands(sub)


def _build(args: argparse.Namespace) -> int:
    # lazy: numpy, faiss, torch (see the module's docstring)
    from phasematch.bundle import BundleError
    from phasematch.checkpoint import CheckpointError
    from phasematch.database_builder.build import assemble_bundle
    from phasematch.database_builder.train import TrainingError, train

    characters = _characters(args.character)
    out = Path(args.out)
    costs = match_config(args)
    annotations = _annotations(args, characters)
    try:
        if args.model:
            checkpoint = args.model
        else:
            checkpoint = str(out.parent / f"{out.name}.model.pt")
            print(f"training the VQ-PAE into {checkpoint}")
            train(training_config(args, checkpoint))
        assemble_bundle(out, characters, checkpoint=checkpoint, progress=not args.quiet,
                        threads=args.threads,
                        on_error="skip" if args.skip_bad_files else "raise", match_config=costs,
                        window_config=window_config(args),
                        calibration_queries=args.calibration_queries, annotations=annotations,
                        shared_codes=args.shared_codes)
    except (TrainingError, CheckpointError, BundleError, ValueError) as exc:
        print(f"phasematch build: error: {error_message(exc)}", file=sys.stderr)
        return 2
    return 0


def _verify(args: argparse.Namespace) -> int:
    # lazy: numpy, onnxruntime, faiss
    from phasematch.bundle import BundleError
    from phasematch.database_builder.verify import verify_bundle

    try:
        report = verify_bundle(args.bundle, sample=args.sample)
    except BundleError as exc:
        print(f"phasematch verify: FAILED: {error_message(exc)}", file=sys.stderr)
        return 2
    print(f"{args.bundle}: OK (bundle {report['bundle_hash'][:12]}; {report['summary']})")
    for name, db in report["databases"].items():
        print(f"  {name}: {policy_summary(db['policy'], db['calibration'])}")
    return 0


def policy_summary(policy: dict, calibration: dict | None) -> str:
    """One line: the search policy per mode (lists near/first round/cap, k, by bound, walk)
    and how often its answers equalled the oracle's when it was calibrated."""
    modes = calibration["modes"] if calibration else {}
    parts = []
    for mode in ("cycle_pose", "cycle", "fixed_pose", "fixed"):
        p = policy[mode]
        text = (f"{mode} near {p['near']} nprobe {p['nprobe']} max_probe {p['max_probe']} "
                f"k {p['k']} by_bound {p['by_bound']} walk {p['walk']}")
        if mode in modes:
            r = modes[mode]
            text += (f" ({r['agreement']:.1%} of {r['queries']} optimal, worst "
                     f"+{r['worst_excess']:.2%}{'' if r['met'] else ', BELOW TARGET'})")
        parts.append(text)
    head = ("search policy calibrated against the oracle: " if calibration
            else "search policy: the defaults, not calibrated (`phasematch reindex` calibrates): ")
    return head + "; ".join(parts)


def _reindex(args: argparse.Namespace) -> int:
    # lazy: numpy, onnxruntime, faiss
    from phasematch.bundle import BundleError, read_manifest
    from phasematch.database_builder.build import assemble_bundle

    try:
        manifest = read_manifest(Path(args.bundle))
        characters = _characters(args.character)
        missing = [n for n in manifest["databases"] if n not in characters]
        if missing:
            raise BundleError(f"--character {missing[0]}=DIR is needed: reindex rebuilds every "
                              f"database of the bundle ({', '.join(manifest['databases'])})")
        annotations = _annotations(args, characters, args.bundle)
        assemble_bundle(args.out, characters, source_bundle=args.bundle, progress=not args.quiet,
                        match_config=match_config(args, manifest.get("match_config")),
                        window_config=window_config(args, manifest.get("window_config")),
                        calibration_queries=args.calibration_queries, annotations=annotations)
    except (BundleError, ValueError) as exc:
        print(f"phasematch reindex: error: {error_message(exc)}", file=sys.stderr)
        return 2
    return 0


def threshold_arg(text: str) -> tuple[str, float]:
    """GAIT=SPEED, as in --threshold walk=1.8."""
    name, sep, value = text.partition("=")
    try:
        speed = float(value)
    except ValueError:
        speed = math.nan
    if not sep or not name or not (math.isfinite(speed) and speed > 0):
        raise argparse.ArgumentTypeError(f"expected GAIT=SPEED (leg lengths per second, above "
                                         f"0), got {text!r}")
    return name, speed


def _tag(args: argparse.Namespace) -> int:
    from pathlib import Path

    from phasematch.database_builder.annotations import parse_annotations
    from phasematch.database_builder.gait_tags import tag_bundle

    out = Path(args.out) if args.out else None
    if out is not None and out.exists() and not args.force:
        raise UsageError(f"--out {out}: exists (an annotation file a person may have edited); "
                         "--force replaces it")
    try:
        text, summary = tag_bundle(args.bundle, args.database, thresholds=dict(args.threshold),
                                   min_seconds=args.min_seconds)
    except ValueError as exc:
        if str(exc).startswith("--"):
            raise UsageError(str(exc)) from None
        raise
    parse_annotations(text, str(out or "<stdout>"))  # what it proposes, the parser takes
    frames = summary["frames"]
    total = sum(frames.values()) or 1
    line = (f"database {summary['database']} ({summary['kind']}): {summary['ranges']} ranges "
            f"over {summary['clips']} clips; " + ", ".join(f"{g} {n / total:.0%}"
                                                          for g, n in frames.items()))
    if out is None:
        sys.stdout.write(text)
        print(line, file=sys.stderr)
    else:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text, encoding="utf-8")
        print(f"wrote {out}: {line}")
    return 0


def add_calibration_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--calibration-queries", type=positive(int, zero=True), default=100, metavar="N",
                   help="per database, mode and character: queries on which the search policy "
                   "is calibrated against the brute-force oracle (at least 99%% of answers "
                   "optimal, none 1%% dearer); 0 keeps the defaults (default 100)")


def register_bundle_commands(sub) -> None:
    p = sub.add_parser(
        "build", help="train, export, embed, index and publish a database bundle",
        description="The whole pipeline: train the VQ-PAE (or reuse --model), export it to ONNX, "
        "embed every frame of every character, build its matching database and FAISS index, "
        "write the bundle under a temporary name, verify it and publish it atomically.")
    add_training_args(p)
    p.add_argument("--out", required=True, metavar="BUNDLE_DIR")
    p.add_argument("--model", metavar="CKPT", help="reuse a trained checkpoint (no training)")
    p.add_argument("--skip-bad-files", action="store_true",
                   help="leave out BVH files that fail to load (each is reported) instead of stopping")
    add_cost_args(p, "the paper's value, but for --lambda-speed, --max-frequency-ratio, "
                  "--max-pose-cost and --lambda-side")
    add_calibration_arg(p)
    p.add_argument("--shared-codes", metavar="CHARACTER",
                   help="every other character quantises only to the codebook entries "
                   "CHARACTER's frames use, then every character to the entries all of them "
                   "use: each frame's entry is one the others play too (the paper's manifold "
                   "overlap, Table 2, at 100%%); exports and embeds up to twice more "
                   "(docs/configuration.md)")
    add_annotations_arg(p, ", else none (tags from labelled file names only)")
    p.set_defaults(func=_build)

    p = sub.add_parser("verify", help="check a bundle: checksums, shapes, ONNX, searches vs oracle")
    p.add_argument("bundle")
    p.add_argument("--sample", type=positive(int), default=50, help="searches checked against the oracle")
    p.set_defaults(func=_verify)

    p = sub.add_parser(
        "reindex", help="rebuild a bundle's databases from new clip folders, same model",
        description="Adds or removes clips, changes the matching cost or applies a changed "
        "annotation file: embeds the given folders with the bundle's model and rebuilds "
        "windows and indices, without training.")
    p.add_argument("bundle")
    p.add_argument("--character", action="append", type=character_arg, required=True,
                   metavar="NAME=DIR")
    p.add_argument("--out", required=True, metavar="NEW_BUNDLE")
    p.add_argument("--quiet", action="store_true")
    add_cost_args(p, "the source bundle's value")
    add_calibration_arg(p)
    add_annotations_arg(p, ", else the source bundle's stored one, else none")
    p.set_defaults(func=_reindex)

    p = sub.add_parser(
        "tag", help="propose gait tags per range of each clip, as an annotation file to edit",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Reads a bundle's database (its clip table, root speeds and the model's "
        "predicted frequencies; no torch)\nand writes an annotation file (docs/annotations.md) "
        "that tags every range of every clip with a gait.\n\n"
        "A frame's gait comes from its root speed in leg lengths per second over its 1 s "
        "window:\ndividing by the leg length makes one table serve bodies of any size.\n"
        "  biped:     idle < 0.3 <= walk < 1.7 <= run\n"
        "  quadruped: idle < 0.3 <= walk < 2.0 <= trot < 4.2 <= gallop\n"
        "(read off the speed histograms of the real human and dog capture). Ranges shorter "
        "than\n--min-seconds join the neighbour nearest in predicted frequency. Each range "
        "carries a comment\nwith its mean speed and frequency. Edit the file, then build or "
        "reindex with it:\n\n"
        "  phasematch tag runs/bundle --database dog --out dog.toml\n"
        "  phasematch reindex runs/bundle --character dog=DIR ... --annotations dog=dog.toml "
        "--out runs/tagged")
    p.add_argument("bundle", help="a published bundle")
    p.add_argument("--database", metavar="NAME",
                   help="the database to tag (required where the bundle holds several)")
    p.add_argument("--out", metavar="FILE", help="the annotation file to write (default: print "
                   "it); an existing file is kept unless --force")
    p.add_argument("--force", action="store_true", help="replace an existing --out file")
    p.add_argument("--threshold", action="append", type=threshold_arg, default=[],
                   metavar="GAIT=SPEED", help="change a gait's upper speed bound, in leg lengths "
                   "per second, e.g. --threshold walk=1.8 (repeat)")
    p.add_argument("--min-seconds", type=positive(float), default=0.5, metavar="S",
                   help="shortest range, in seconds (default 0.5)")
    p.set_defaults(func=_tag)
