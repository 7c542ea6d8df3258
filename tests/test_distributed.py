"""Data-parallel training under torchrun: 2 CPU ranks (gloo) on loopback, synthetic data,
a few dozen steps. Every run is a real `torch.distributed.run` launch."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from server_fixtures import free_port

from phasematch.checkpoint import load_checkpoint
from phasematch.database_builder.train import TrainConfig, train
from phasematch.model import VQPAEConfig

WORKER = Path(__file__).with_name("ddp_worker.py")
RUN_TIMEOUT_S = 300  # two processes importing torch on a shared 2-core machine; never asserted


def torchrun(args: list[str], ranks: int, log: Path) -> str:
    """Run `python -m torch.distributed.run` on 127.0.0.1; its output, or fail with it."""
    env = dict(os.environ, OMP_NUM_THREADS="1", GLOO_SOCKET_IFNAME="lo")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", str(ranks),
           "--master-addr", "127.0.0.1", "--master-port", str(free_port()), *args]
    run = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=RUN_TIMEOUT_S,
                         check=False)
    log.write_text(run.stdout + run.stderr)
    assert run.returncode == 0, (run.stdout + run.stderr)[-4000:]
    return run.stdout + run.stderr


def characters(synth_dirs) -> dict[str, str]:
    return {"biped": str(synth_dirs["biped"]), "quad": str(synth_dirs["quadruped"])}


@pytest.fixture(scope="module")
def two_rank_run(synth_dirs, tmp_path_factory) -> Path:
    """30 steps on 2 ranks, batch 8 each, the codebook re-initialised every 10 steps."""
    out = tmp_path_factory.mktemp("ddp")
    pairs = [f"{k}={v}" for k, v in characters(synth_dirs).items()]
    torchrun([str(WORKER), str(out), "30", "8", "0.1", "10", *pairs], 2, out / "run.log")
    return out


def test_every_rank_ends_with_the_same_weights_and_codebook(two_rank_run):
    a = torch.load(two_rank_run / "rank0.pt", weights_only=True)
    b = torch.load(two_rank_run / "rank1.pt", weights_only=True)
    assert a["model"].keys() == b["model"].keys()
    different = [k for k in a["model"] if not torch.equal(a["model"][k], b["model"][k])]
    assert not different, different
    assert torch.equal(a["model"]["quantizer.codebook"], b["model"]["quantizer.codebook"])
    # the same Adam moments too: resuming on any rank continues the same run
    for pa, pb in zip(a["optimizer"]["state"].values(), b["optimizer"]["state"].values()):
        assert torch.equal(pa["exp_avg"], pb["exp_avg"])


def test_rank_zero_alone_writes_the_checkpoint_and_the_log(two_rank_run):
    ckpt = load_checkpoint(two_rank_run / "model.pt")
    assert ckpt["step"] == 30 and ckpt["epoch"] == 1
    rank0 = torch.load(two_rank_run / "rank0.pt", weights_only=True)
    assert all(torch.equal(ckpt["model"][k], v) for k, v in rank0["model"].items())
    assert (two_rank_run / "model.log.json").is_file()
    log = (two_rank_run / "run.log").read_text()
    assert log.count("data-parallel: 2 ranks (gloo)") == 1  # logged by rank 0 only
    assert log.count("epoch 1 ") == 2  # one line per character, rank 0 only


def test_the_command_line_resumes_a_two_rank_run(two_rank_run, synth_dirs, tmp_path):
    ckpt = tmp_path / "model.pt"
    ckpt.write_bytes((two_rank_run / "model.pt").read_bytes())
    args = ["-m", "phasematch", "train", "--out", str(ckpt), "--resume", "--epochs", "2",
            "--steps-per-epoch", "5", "--quiet", "--set", "batch_size=8", "--set", "reinit_every=10"]
    for name, folder in characters(synth_dirs).items():
        args += ["--character", f"{name}={folder}"]
    log = torchrun(args, 2, tmp_path / "run.log")
    assert "resumed from" in log and "at epoch 1, step 30" in log
    after = load_checkpoint(ckpt)
    assert (after["epoch"], after["step"]) == (2, 35)
    assert len(after["metrics"]) == 2


def test_two_ranks_of_batch_b_take_the_step_of_one_rank_of_batch_2b(synth_dirs, tmp_path):
    """One step: the ranks' averaged gradient is the gradient of the 2B batch (same windows:
    both draw the same global batch from one seed). The usage-divergence term and the stride
    anchor are off: each is a statistic of each rank's batch, not linear in the windows."""
    pairs = [f"{k}={v}" for k, v in characters(synth_dirs).items()]
    torchrun([str(WORKER), str(tmp_path), "1", "6", "0", "1000", *pairs], 2, tmp_path / "run.log")
    two = torch.load(tmp_path / "rank0.pt", weights_only=True)
    one = train(TrainConfig(characters=characters(synth_dirs), out=str(tmp_path / "one.pt"),
                            epochs=1, steps_per_epoch=1, eval_windows=32, progress=False,
                            model=VQPAEConfig(batch_size=12, share_weight=0.0, stride_weight=0.0,
                                              reinit_every=1000)),
                log=lambda m: None)
    # exp_avg after one Adam step is 0.1 x the gradient: the gradients themselves compared
    names = list(one["model"])
    for (i, s1), s2 in zip(one["optimizer"]["state"].items(), two["optimizer"]["state"].values()):
        torch.testing.assert_close(s2["exp_avg"], s1["exp_avg"], rtol=1e-4, atol=1e-9,
                                   msg=lambda m, i=i: f"parameter {i}: {m}")
    for k in names:
        torch.testing.assert_close(two["model"][k], one["model"][k], rtol=1e-5, atol=1e-7)
    # the gradients compared are not all zero
    assert sum(float(s["exp_avg"].abs().sum()) for s in one["optimizer"]["state"].values()) > 0
