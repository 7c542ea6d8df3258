"""Every command answers a user's mistake with one line naming the file, field or name,
and exit code 2: never a traceback."""

from __future__ import annotations

import subprocess
import sys

import pytest


def _cli(*args: str, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "phasematch.cli", *args], capture_output=True,
                          text=True, check=False, timeout=300, cwd=cwd)


@pytest.fixture(scope="module")
def files(tmp_path_factory, synth_dirs):
    root = tmp_path_factory.mktemp("mistakes")
    (root / "empty").mkdir()
    (root / "garbage.pt").write_text("not a checkpoint")
    (root / "truncated.bvh").write_text(
        "HIERARCHY\nROOT Hips\n{\n OFFSET 0 0 0\n CHANNELS 3 Zrotation Xrotation Yrotation\n")
    (root / "a-file").write_text("x")
    quad = min(synth_dirs["quadruped"].glob("*.bvh"))
    biped = min(synth_dirs["biped"].glob("*.bvh"))
    return {"root": root, "quad": quad, "biped": biped}


# (command line with {placeholders}, words the one line must hold)
MISTAKES = [
    ("inspect {root}/truncated.bvh", ["truncated.bvh", "line"]),
    ("synth {root}/a-file --clips 2", ["a-file"]),
    ("synth {root}/s --clips 0", ["--clips"]),
    ("train --character biped={root}/empty --out {root}/m.pt", ["empty", ".bvh"]),
    ("train --character biped={biped_dir} --set nosuch=1 --out {root}/m.pt", ["nosuch"]),
    ("train --character biped={biped_dir} --time-budget -1", ["--time-budget"]),
    ("train --character biped={biped_dir} --keep-every 0", ["--keep-every"]),
    ("build --character biped={biped_dir} --model {root}/garbage.pt --out {root}/b",
     ["garbage.pt", "checkpoint"]),
    ("verify {root}/empty", ["empty"]),
    ("reindex {bundle} --character biped={biped_dir} --out {root}/b2", ["quad"]),
    ("export {root}/garbage.pt --out {root}/e", ["garbage.pt"]),
    ("serve {root}/empty", ["empty"]),
    ("serve {bundle} --port 99999", ["port"]),
    ("replay {root}/truncated.bvh --target quad --bundle {bundle} --out {root}/o.bvh",
     ["truncated.bvh"]),
    ("replay {biped} --target cat --bundle {bundle} --out {root}/o.bvh", ["cat"]),
    ("replay {biped} --target quad --source-character cat --bundle {bundle} --out {root}/o.bvh",
     ["cat"]),
    ("replay {quad} --target quad --source-character biped --bundle {bundle} --out {root}/o.bvh",
     ["biped", "joints", "Tail"]),
    ("replay {biped} --target quad --bundle {bundle} --out {root}/no/such/dir/o.bvh",
     ["no/such/dir"]),
    ("loadtest --url http://127.0.0.1:9 --source {biped} --requests 5", ["127.0.0.1:9"]),
    ("evaluate {bundle} --queries {root}/empty", ["empty"]),
    ("plot {root}/empty --out {root}/p", ["empty"]),
    ("demo --out {root}/a-file --no-serve", ["a-file"]),
]


@pytest.mark.parametrize("line, words", MISTAKES, ids=[m[0].split()[0] + "-" + str(i)
                                                       for i, m in enumerate(MISTAKES)])
def test_a_users_mistake_is_one_line_and_exit_code_2(line, words, files, synth_dirs, tiny_bundle,
                                                      tmp_path):
    values = {**files, "bundle": tiny_bundle, "biped_dir": synth_dirs["biped"]}
    result = _cli(*line.format(**values).split(), cwd=tmp_path)
    command = line.split()[0]
    assert result.returncode == 2, result.stdout + result.stderr
    assert "Traceback" not in result.stderr, result.stderr
    errors = [row for row in result.stderr.splitlines() if f"phasematch {command}:" in row
              or row.startswith(f"usage: phasematch {command}")]
    last = result.stderr.strip().splitlines()[-1]
    assert errors and last.startswith(f"phasematch {command}: "), result.stderr
    assert all(word in last for word in words), last


def test_build_defaults_to_the_products_cost_and_reindex_keeps_its_source_bundles():
    """build, not told otherwise: speed 180, ratio cap 1.8, pose bound 2, side 300 (chosen
    on the development split); the paper's cost stays one set of flags away; reindex keeps
    what its source bundle has unless a flag says otherwise."""
    import argparse

    from phasematch.database_builder.commands import match_config, window_config

    def args(**given):
        names = ("lambda_pose", "lambda_frequency", "max_frequency_ratio", "lambda_side",
                 "lambda_speed", "max_pose_cost")
        return argparse.Namespace(**{n: given.get(n) for n in names})

    built = match_config(args())
    assert (built.max_frequency_ratio, built.max_pose_cost, built.lambda_side) == (1.8, 2.0, 300.0)
    assert window_config(args()).speed_weight == 180.0
    paper = match_config(args(max_frequency_ratio=1.5, max_pose_cost=float("inf"), lambda_side=0.0))
    assert (paper.max_frequency_ratio, paper.max_pose_cost, paper.lambda_side) == (1.5, None, 0.0)
    assert window_config(args(lambda_speed=0.0)).speed_weight == 0.0
    source = {"lambda_pose": 0.5, "lambda_frequency": 1.0, "max_frequency_ratio": 1.5,
              "max_pose_cost": None, "lambda_side": 0.0}
    kept = match_config(args(), base=source)
    assert (kept.max_frequency_ratio, kept.max_pose_cost, kept.lambda_side) == (1.5, None, 0.0)
    assert window_config(args(), base={"speed_weight": 0.0}).speed_weight == 0.0
    assert match_config(args(lambda_side=40.0), base=source).lambda_side == 40.0
