"""The `phasematch` command line: one subcommand per job.

Each part of the product registers its own subcommands through a
`register(subparsers)` function; heavy imports happen inside the handlers so
`phasematch --help` stays fast and the server never imports torch.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from pathlib import Path

from phasematch.errors import UsageError, error_message, positive

# Modules that contribute subcommands, in the order they appear in --help.
COMMAND_MODULES = [
    "phasematch.database_builder.commands",
    "phasematch.exporter.commands",
    "phasematch.server.commands",
    "phasematch.clients.commands",
    "phasematch.evaluation.commands",
    "phasematch.demo",
]


def _inspect_bundle(path: Path, as_json: bool) -> int:
    """A bundle's databases and their annotations: tags with frame counts, blocked and
    excluded frames, cost biases (docs/annotations.md)."""
    from phasematch.database_builder.frame_controls import bundle_annotations

    report = bundle_annotations(path)
    if as_json:
        print(json.dumps({"path": str(path), "databases": report}, indent=2))
        return 0
    print(f"{path}: bundle of {len(report)} database(s)")
    for name, db in report.items():
        source = db["file"] or "no annotation file (tags from labelled file names only)"
        print(f"database {name}: {db['frames']} frames, {db['clips']} clips; annotations: "
              f"{source}")
        tags = ", ".join(f"{t} {n}" for t, n in db["tags"].items()) or "none"
        print(f"  tags ({len(db['tags'])}, frames each): {tags}")
        print(f"  blocked frames {db['blocked_frames']}, excluded frames {db['excluded_frames']}")
        bias = (f"{db['biased_frames']} frames ({db['bias_min']:g} to {db['bias_max']:g})"
                if db["biased_frames"] else "none")
        print(f"  cost bias: {bias}; continuing pose bias {db['continuing_pose_bias']:g}")
    return 0


def _inspect(args: argparse.Namespace) -> int:
    from phasematch.motion import CharacterData, read_bvh  # lazy: --help loads no numpy

    path = Path(args.path)
    if (path / "manifest.json").is_file():
        return _inspect_bundle(path, args.json)
    if path.is_dir():
        data = CharacterData.load(path.name, path, on_error="skip")
    else:
        motion = read_bvh(path)
        data = CharacterData.from_motions(path.stem, [motion])
    skel, info = data.skeleton, data.info
    report = {
        "path": str(path),
        "clips": [{"name": c.name, "frames": c.motion.n_frames, "fps": c.motion.fps,
                   "duration_s": round(c.motion.duration, 3)} for c in data.clips],
        "total_frames": sum(c.motion.n_frames for c in data.clips),
        "fps": data.fps,
        "joints": [{"name": n, "parent": skel.names[p] if p >= 0 else None,
                    "channels": list(skel.channels[j])}
                   for j, (n, p) in enumerate(zip(skel.names, skel.parents))],
        "units": data.units(),
        "bvh_root": skel.names[0],
        "root": skel.names[info.root],
        "pairs": [[skel.names[a], skel.names[b]] for a, b in info.pairs],
        "feet": [skel.names[f] for f in info.feet],
        "errors": [str(e) for e in data.errors],
    }
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print(f"{path}: {len(report['clips'])} clip(s), {report['total_frames']} frames at {data.fps:g} fps, "
          f"units: {report['units']}")
    for c in report["clips"]:
        print(f"  {c['name']:<48} {c['frames']:>7} frames  {c['duration_s']:>8.2f} s")
    print(f"joints ({skel.n_joints}):")
    for j in report["joints"]:
        print(f"  {j['name']:<20} parent {j['parent']!s:<20} {' '.join(j['channels'])}")
    print(f"root (character frame): {report['root']} (file ROOT: {report['bvh_root']})")
    print("left/right pairs: " + ", ".join(f"{a}/{b}" for a, b in report["pairs"]))
    print("feet: " + ", ".join(report["feet"]))
    for e in report["errors"]:
        print(f"skipped: {e}", file=sys.stderr)
    return 0


def _synth(args: argparse.Namespace) -> int:
    from phasematch.motion.synthetic import write_dataset  # lazy: --help loads no numpy

    files = write_dataset(args.out_dir, args.character, clips=args.clips, seed=args.seed)
    print(f"wrote {len(files)} {args.character} clip(s) with ground truth to {args.out_dir}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="phasematch",
        description="Cross-morphology motion matching on a learned phase manifold (WalkTheDog).")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser("inspect", help="describe a BVH file, a folder of them or a bundle",
                       description="A BVH file or folder: clips, frames, fps, joints, channels, "
                       "units, and the detected root, left/right pairs and feet. A bundle: each "
                       "database's annotations (tags with frame counts, blocked and excluded "
                       "frames, cost biases; docs/annotations.md).")
    p.add_argument("path", help="a .bvh file, a folder of .bvh files or a bundle")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.set_defaults(func=_inspect)

    p = sub.add_parser("synth", help="write synthetic biped/quadruped gait clips with ground truth",
                       description="Procedural gaits (biped idle/walk/run, quadruped "
                       "idle/walk/trot/gallop) as BVH, each with a .truth.json of per-frame "
                       "gait label, frequency (Hz) and phase (cycles).")
    p.add_argument("out_dir")
    p.add_argument("--character", choices=["biped", "quadruped"], default="biped")
    p.add_argument("--clips", type=positive(int), default=6, help="number of clips (default 6)")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_synth)

    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name is None or not name.startswith(exc.name):
                raise  # a missing dependency inside an existing module
            continue
        module.register(sub)
    return parser


def user_errors() -> tuple[type[BaseException], ...]:
    """The exceptions that mean the user's input or environment is wrong (a file, a field,
    a name): one line and exit code 2, never a traceback."""
    # lazy: --help loads no numpy (bundle, motion)
    from phasematch.bundle import BundleError
    from phasematch.checkpoint import CheckpointError
    from phasematch.clients import PhasematchError  # light: its module only, no httpx
    from phasematch.motion import BVHError, SkeletonError

    errors: list[type[BaseException]] = [UsageError, BVHError, SkeletonError, BundleError,
                                         CheckpointError, PhasematchError, OSError]
    for module, name in [("phasematch.engine", "MatchRequestError"),  # the server extra
                         ("phasematch.database_builder.train", "TrainingError"),  # build extra
                         ("phasematch.exporter", "ExportError")]:
        try:
            errors.append(getattr(importlib.import_module(module), name))
        except ModuleNotFoundError:  # an extra that is not installed raises none of them
            pass
    return tuple(errors)


def main(argv: list[str] | None = None) -> int:
    # Whole lines reach a pipe, a file or a container log as they are printed.
    sys.stdout.reconfigure(line_buffering=True)
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except user_errors() as exc:
        print(f"phasematch {args.command}: error: {error_message(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
