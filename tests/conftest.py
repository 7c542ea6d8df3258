"""Shared fixtures: paths to the real data beside the repo, synthetic datasets per session."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# Tiny models gain nothing from threads, and a test run shares its cores with the server
# and build subprocesses it starts: one thread each avoids oversubscription.
os.environ.setdefault("OMP_NUM_THREADS", "1")

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


def shared_dir(name: str) -> Path:
    """A folder of ../shared/data, or skip the test where it is absent (a user's clone)."""
    path = SHARED_DATA / name
    if not path.is_dir():
        pytest.skip(f"{path} is absent: real motion capture lives beside the repo only in CI")
    return path


@pytest.fixture(scope="session")
def dog_dir() -> Path:
    return shared_dir("dog")


@pytest.fixture(scope="session")
def human_dir() -> Path:
    return shared_dir("human")


@pytest.fixture(scope="session")
def synth_dirs(tmp_path_factory) -> dict[str, Path]:
    """Synthetic biped and quadruped clips with ground truth, written once per session."""
    from phasematch.motion.synthetic import write_dataset

    root = tmp_path_factory.mktemp("synth")
    dirs = {}
    for character in ("biped", "quadruped"):
        dirs[character] = root / character
        write_dataset(dirs[character], character, clips=6, seed=7)
    return dirs


@pytest.fixture(scope="session")
def tiny_model(synth_dirs, tmp_path_factory) -> Path:
    """A VQ-PAE trained for a few steps on the synthetic biped and quadruped."""
    from phasematch.database_builder.train import TrainConfig, train

    out = tmp_path_factory.mktemp("model") / "model.pt"
    train(TrainConfig(characters={"biped": str(synth_dirs["biped"]), "quad": str(synth_dirs["quadruped"])},
                      out=str(out), epochs=1, steps_per_epoch=60, progress=False), log=lambda m: None)
    return out


@pytest.fixture(scope="session")
def tiny_bundle(synth_dirs, tiny_model, tmp_path_factory) -> Path:
    """A published bundle of both synthetic characters."""
    from phasematch.database_builder.build import assemble_bundle

    out = tmp_path_factory.mktemp("bundles") / "bundle"
    assemble_bundle(out, {"biped": str(synth_dirs["biped"]), "quad": str(synth_dirs["quadruped"])},
                    checkpoint=tiny_model, log=lambda m: None)
    return out


QUAD_ANNOTATIONS = """
continuing_pose_bias = 0.5

[[clips]]
match = "synth-quadruped_walk-*"
tags = ["starts_walking"]

[[clips]]
match = "synth-quadruped_idle-*"
tags = ["starts_idle"]
"""


@pytest.fixture(scope="session")
def annotated_bundle(tiny_bundle, synth_dirs, tmp_path_factory) -> Path:
    """The tiny bundle reindexed with an annotation file on the quadruped's clips."""
    from phasematch.database_builder.annotations import read_annotations
    from phasematch.database_builder.build import assemble_bundle

    root = tmp_path_factory.mktemp("annotated")
    (root / "quad.toml").write_text(QUAD_ANNOTATIONS)

    out = root / "bundle"
    assemble_bundle(out, {"biped": str(synth_dirs["biped"]), "quad": str(synth_dirs["quadruped"])},
                    source_bundle=tiny_bundle, log=lambda m: None, calibration_queries=20,
                    annotations={"quad": read_annotations(root / "quad.toml")})
    return out


@pytest.fixture(scope="module")
def engine(tiny_bundle):
    """The tiny bundle loaded (one per test module)."""
    from phasematch.engine import Engine

    return Engine(tiny_bundle)


@pytest.fixture(scope="module")
def biped(synth_dirs):
    """The first biped clip's global positions at its own 30 fps (in the tiny bundle's
    database too): stands (frames 0-93), speeds up into a run (93-123), runs from 123."""
    from phasematch.motion import read_bvh

    files = sorted(f for f in synth_dirs["biped"].glob("*.bvh") if "mirror" not in f.name)
    return read_bvh(files[0]).global_positions()
