"""`phasematch demo`: synthetic biped + quadruped -> bundle -> server, in one command.

The embedded default a new user runs first (scripts/demo.sh installs, then calls this).
"""

from __future__ import annotations

import argparse
import shlex
import sys
import tempfile
from pathlib import Path

from phasematch.cli import main as cli_main
from phasematch.errors import positive


def run_demo(out: Path, *, minutes: float, max_steps: int, clips: int, serve: bool,
             port: int, quiet: bool) -> int:
    # lazy: torch (train), and `phasematch --help` registers this command without numpy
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
    print(ready_message(bundle, min(data["biped"].glob("*.bvh")), port))
    if not serve:
        return 0
    return cli_main(["serve", str(bundle), "--host", "127.0.0.1", "--port", str(port)])


def ready_message(bundle: Path, source: Path, port: int) -> str:
    """What to try once the server is up: every command runs as printed from any folder and
    any shell (absolute paths; this environment's python and phasematch, no activation)."""
    python = Path(sys.executable)
    tool = python.with_name("phasematch")
    phasematch = shlex.quote(str(tool)) if tool.exists() else f"{shlex.quote(str(python))} -m phasematch"
    window = Path(tempfile.gettempdir()) / "phasematch-window.json"
    script = ('import json, sys; from phasematch.motion import read_bvh; '
              'p = read_bvh(sys.argv[1]).global_positions()[-32:]; '
              'print(json.dumps({"character": "biped", "database": "quadruped", "fps": 30, '
              '"positions": p.tolist()}))')
    url = f"http://127.0.0.1:{port}"
    q = shlex.quote
    replay = (f"{phasematch} replay {q(str(source))} --target quadruped --bundle {q(str(bundle))}"
              f" --out {q(str(window.with_name('quadruped.bvh')))}"
              f" --log {q(str(window.with_name('quadruped.json')))}")
    return f"""
ready. Bundle: {bundle}
  curl -s {url}/v1/databases | {q(str(python))} -m json.tool
  {q(str(python))} -c {q(script)} {q(str(source))} > {q(str(window))}
  curl -s -X POST {url}/v1/match -H 'content-type: application/json' -d @{q(str(window))}
  API docs: {url}/docs
  {replay}

Viewer (the quadruped playing beside the biped, live through /v1/match):
  {url}/viewer/?source=biped&target=quadruped
"""


def _demo_model_config():
    from phasematch.model import VQPAEConfig  # lazy: torch (see run_demo)

    # A faster learning rate than the paper's 1e-4: the demo trains for minutes, not an hour.
    return VQPAEConfig(learning_rate=1e-3)


def _demo(args: argparse.Namespace) -> int:
    return run_demo(Path(args.out).resolve(), minutes=args.minutes, max_steps=args.steps, clips=args.clips,
                    serve=not args.no_serve, port=args.port, quiet=args.quiet)


def register(sub) -> None:
    p = sub.add_parser(
        "demo", help="synthetic data -> trained bundle -> server on 127.0.0.1:8000",
        description="Generates synthetic biped and quadruped clips, trains a small VQ-PAE "
        "(a few minutes on 2 cores), builds and verifies a bundle, then serves it.")
    p.add_argument("--out", default="demo", help="working folder (default ./demo)")
    p.add_argument("--minutes", type=positive(float), default=3.0, help="training time budget (default 3)")
    p.add_argument("--steps", type=positive(int), default=3000, help="at most this many training steps")
    p.add_argument("--clips", type=positive(int), default=8, help="synthetic clips per character")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--no-serve", action="store_true", help="stop once the bundle is published")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_demo)


if __name__ == "__main__":
    sys.exit(run_demo(Path("demo"), minutes=3, max_steps=3000, clips=8, serve=True, port=8000, quiet=False))
