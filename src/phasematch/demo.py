"""`phasematch demo`: synthetic biped + quadruped -> bundle -> server, in one command.

The embedded default a new user runs first (scripts/demo.sh installs, then calls this).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def run_demo(out: Path, *, minutes: float, max_steps: int, clips: int, serve: bool,
             port: int, quiet: bool) -> int:
    from phasematch.database_builder.build import assemble_bundle
    from phasematch.database_builder.train import TrainConfig, train
    from phasematch.motion.synthetic import write_dataset

    data = {"biped": out / "data" / "biped", "quadruped": out / "data" / "quadruped"}
    for character, folder in data.items():
        if not any(folder.glob("*.bvh")):
            write_dataset(folder, character, clips=clips, seed=0)
            print(f"wrote {clips} synthetic {character} clips to {folder}")
    characters = {name: str(folder) for name, folder in data.items()}
    checkpoint = out / "model.pt"
    steps_per_epoch = min(max_steps, 500)
    train(TrainConfig(characters=characters, out=str(checkpoint), epochs=max(1, max_steps // steps_per_epoch),
                      steps_per_epoch=steps_per_epoch, time_budget_min=minutes, progress=not quiet,
                      model=_demo_model_config()))
    bundle = out / "bundle"
    assemble_bundle(bundle, characters, checkpoint=checkpoint, progress=not quiet)
    source = sorted(data["biped"].glob("*.bvh"))[0]
    print(f"""
ready. Bundle: {bundle}
  curl -s http://127.0.0.1:{port}/v1/databases | python3 -m json.tool
  python3 -c "import json; from phasematch.motion import read_bvh; p=read_bvh('{source}').global_positions()[-32:]; print(json.dumps({{'character':'biped','database':'quadruped','fps':30,'positions':p.tolist()}}))" > /tmp/phasematch-window.json
  curl -s -X POST http://127.0.0.1:{port}/v1/match -H 'content-type: application/json' -d @/tmp/phasematch-window.json
  API docs: http://127.0.0.1:{port}/docs
  phasematch replay {source} --target quadruped --bundle {bundle} --out /tmp/quadruped.bvh --log /tmp/quadruped.json

Viewer (the quadruped playing beside the biped, live through /v1/match):
  http://127.0.0.1:{port}/viewer/?source=biped&target=quadruped
""")
    if not serve:
        return 0
    from phasematch.cli import main as cli_main

    return cli_main(["serve", str(bundle), "--host", "127.0.0.1", "--port", str(port)])


def _demo_model_config():
    from phasematch.model import VQPAEConfig

    # A faster learning rate than the paper's 1e-4: the demo trains for minutes, not an hour.
    return VQPAEConfig(learning_rate=1e-3)


def _demo(args: argparse.Namespace) -> int:
    return run_demo(Path(args.out), minutes=args.minutes, max_steps=args.steps, clips=args.clips,
                    serve=not args.no_serve, port=args.port, quiet=args.quiet)


def register(sub) -> None:
    p = sub.add_parser(
        "demo", help="synthetic data -> trained bundle -> server on 127.0.0.1:8000",
        description="Generates synthetic biped and quadruped clips, trains a small VQ-PAE "
        "(a few minutes on 2 cores), builds and verifies a bundle, then serves it.")
    p.add_argument("--out", default="demo", help="working folder (default ./demo)")
    p.add_argument("--minutes", type=float, default=3.0, help="training time budget (default 3)")
    p.add_argument("--steps", type=int, default=3000, help="at most this many training steps")
    p.add_argument("--clips", type=int, default=8, help="synthetic clips per character")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--no-serve", action="store_true", help="stop once the bundle is published")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_demo)


if __name__ == "__main__":
    sys.exit(run_demo(Path("demo"), minutes=3, max_steps=3000, clips=8, serve=True, port=8000, quiet=False))
