"""Multi-character VQ-PAE training: one flat loop (setup, batch, eval, checkpoint).

All characters train together: each step draws one batch per character, averages
their losses and takes one optimiser step, so they share the codebook.
"""

from __future__ import annotations

import json
import math
import signal
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from phasematch.checkpoint import CHECKPOINT_FORMAT, load_checkpoint, save_checkpoint
from phasematch.database_builder.data import (
    CharacterArrays,
    character_arrays,
    load_character,
    split_clips,
)
from phasematch.database_builder.distributed import Ranks
from phasematch.model import VQPAE, CharacterSpec, VQPAEConfig, usage_divergence
from phasematch.progress import progress_bar


class TrainingError(RuntimeError):
    """Training cannot go on (NaN loss, bad data); the last good checkpoint is kept."""


@dataclass
class TrainConfig:
    characters: dict[str, str]  # name -> folder of BVH clips
    out: str = "runs/model.pt"
    epochs: int = 10
    steps_per_epoch: int | None = None  # default: one pass over the largest character
    time_budget_min: float | None = None
    device: str = "cpu"
    seed: int = 0
    val_fraction: float = 0.1
    mirror: bool = True
    threads: int | None = None
    eval_windows: int = 2048  # windows per character for the epoch metrics
    resume: bool = False
    keep_every: int = 0  # also keep a copy of every k-th epoch's checkpoint (0: none)
    progress: bool = True
    model: VQPAEConfig = field(default_factory=VQPAEConfig)


@dataclass
class Prepared:
    arrays: dict[str, CharacterArrays]
    train_pivots: dict[str, np.ndarray]
    val_pivots: dict[str, np.ndarray]
    train_clips: dict[str, list[str]]
    val_clips: dict[str, list[str]]


def prepare(cfg: TrainConfig, *, log=print) -> Prepared:
    arrays, train_p, val_p, train_c, val_c = {}, {}, {}, {}, {}
    for name, folder in cfg.characters.items():
        data = load_character(name, folder, mirror=cfg.mirror, window_seconds=cfg.model.window_seconds)
        for err in data.errors:
            log(f"skipped {err}")
        tr, va = split_clips([c.name for c in data.clips], np.array([c.mirrored for c in data.clips]),
                             cfg.val_fraction, cfg.seed)
        arr = character_arrays(data, window_seconds=cfg.model.window_seconds, fit_clips=tr)
        arrays[name] = arr
        train_p[name] = arr.interior_pivots(tr)
        val_p[name] = arr.interior_pivots(va)
        if len(train_p[name]) == 0:
            raise TrainingError(f"{name}: no training window of {arr.window} frames in {folder}")
        train_c[name] = [arr.clip_names[i] for i in tr]
        val_c[name] = [arr.clip_names[i] for i in va]
        log(f"{name}: {len(data.clips)} clips ({'with' if cfg.mirror else 'without'} mirrors), "
            f"{arr.n_frames} frames at {arr.fps:g} fps, window {arr.window} frames, "
            f"{arr.n_channels} channels; {len(train_p[name])} train / {len(val_p[name])} val windows")
    return Prepared(arrays, train_p, val_p, train_c, val_c)


def character_specs(arrays: dict[str, CharacterArrays]) -> list[CharacterSpec]:
    return [CharacterSpec(a.name, a.n_channels, a.fps, a.pose_size) for a in arrays.values()]


def _batch(arr: CharacterArrays, pivots: np.ndarray, frame_clip: np.ndarray,
           device: torch.device, speed: np.ndarray | None = None):
    """(B, C, T) windows, (B, D) poses, (B,) speed anchors (None without `speed`)."""
    x = torch.from_numpy(arr.windows(pivots, frame_clip=frame_clip)).to(device)  # (B, C, T)
    pose = torch.from_numpy(arr.poses[pivots]).to(device)  # (B, D)
    s = torch.from_numpy(speed[pivots]).to(device) if speed is not None else None  # (B,)
    return x, pose, s


def _advance_batch(arr: CharacterArrays, pivots: np.ndarray, frame_clip: np.ndarray,
                   frame_last: np.ndarray, advance_seconds: float, device: torch.device):
    """The windows advance_seconds later (B, C, T), kept in each pivot's clip, and the true
    time between the pairs (B,) s: the phase-advance loss's second half."""
    shift = max(1, round(arr.fps * advance_seconds))
    later = np.minimum(pivots + shift, frame_last[pivots])  # (B,)
    x2 = torch.from_numpy(arr.windows(later, frame_clip=frame_clip)).to(device)  # (B, C, T)
    dt = torch.from_numpy((later - pivots) / arr.fps).float().to(device)  # (B,) s
    return x2, dt


def _advance_term(model: VQPAE, name: str, x2: torch.Tensor, dt: torch.Tensor, out) -> torch.Tensor:
    """Mean 1 - cos(2 pi (phi(t + dt) - phi(t) - f(t) dt)) / (2 pi^2) (about the squared
    circular error in cycles), dt = advance_seconds: f must agree with the phase's own advance."""
    phase2 = model.encoders[name](x2)["phase"]  # (B,)
    d = phase2 - out.phase - out.frequency * dt  # (B,) cycles
    return (1 - torch.cos(2 * math.pi * d)).mean() / (2 * math.pi ** 2)


def _stride_loss(out, stride: np.ndarray, still_weight: float) -> torch.Tensor:
    """The stride anchor: the mean squared log ratio of f to the feet's stride rate over the
    windows that have one, plus still_weight times the mean squared amplitude |A|^2 (before
    quantisation, mean over the latent channels) of the windows where the body stands still
    (stride 0): a body that stands still has no cycle, so no amplitude.  Squared, its pull
    fades as |A| nears 0.  0 when no window has a target."""
    frequency = out.frequency
    stepping, still = np.isfinite(stride) & (stride > 0), stride == 0
    loss = frequency.sum() * 0.0
    if stepping.any():
        target = torch.from_numpy(stride[stepping]).float().to(frequency.device)
        idx = torch.from_numpy(np.flatnonzero(stepping)).to(frequency.device)
        loss = loss + torch.square(torch.log(frequency[idx] / target)).mean()
    if still_weight and still.any():
        squared = torch.square(out.raw_amplitude).reshape(len(stride), -1, 2).sum(-1).mean(1)
        idx = torch.from_numpy(np.flatnonzero(still)).to(frequency.device)
        loss = loss + still_weight * squared[idx].mean()
    return loss


def _advance_loss(model: VQPAE, name: str, arr: CharacterArrays, pivots: np.ndarray,
                  frame_clip: np.ndarray, frame_last: np.ndarray, out, device) -> torch.Tensor:
    """_advance_term of the given pivots' windows (the pair built here)."""
    x2, dt = _advance_batch(arr, pivots, frame_clip, frame_last, model.config.advance_seconds,
                            torch.device(device))
    return _advance_term(model, name, x2, dt, out)


class StepLoss(torch.nn.Module):
    """One step's loss over every character's batch in ONE forward: DistributedDataParallel
    expects one forward per backward, each using every parameter (a forward per character
    would touch only that character's encoder and decoder)."""

    def __init__(self, model: VQPAE, share_weight: float):
        super().__init__()
        self.model = model
        self.share_weight = share_weight

    def forward(self, batches: dict) -> tuple[torch.Tensor, dict, torch.Tensor | None]:
        """batches: name -> (x, pose, speed, advance pair or None, stride targets or None).
        Returns the step's loss, each character's model output, and the usage divergence
        (None when off)."""
        model, cfg = self.model, self.model.config
        losses, usages, outs = [], [], {}
        for n, (x, pose, speed, advance, stride) in batches.items():
            out_n = model(x, n, pose, speed)
            outs[n] = out_n
            loss_n = out_n.loss
            if advance is not None:
                loss_n = loss_n + cfg.advance_weight * _advance_term(model, n, *advance, out_n)
            if stride is not None:
                loss_n = loss_n + cfg.stride_weight * _stride_loss(out_n, stride,
                                                                    cfg.still_weight)
            losses.append(loss_n)
            if self.share_weight:
                usages.append(model.quantizer.soft_usage(out_n.raw_amplitude, cfg.share_sharpness))
        loss = torch.stack(losses).mean()
        divergence = None
        if self.share_weight:
            # a statistic of the batch: with several ranks each rank's B windows, not B x N
            divergence = usage_divergence(usages)
            loss = loss + self.share_weight * divergence
        return loss, outs, divergence


@torch.no_grad()
def evaluate(model: VQPAE, arr: CharacterArrays, pivots: np.ndarray, device: torch.device,
             batch: int = 512) -> dict[str, float]:
    """Reconstruction error, VQ loss, codebook use and perplexity over the given windows."""
    model.eval()
    frame_clip = arr.frame_clip()
    recon, vq, mean_base, n = 0.0, 0.0, 0.0, 0
    codes, freqs = [], []
    for i in range(0, len(pivots), batch):
        x, pose, _ = _batch(arr, pivots[i:i + batch], frame_clip, device)
        out = model(x, arr.name, pose)
        b = x.shape[0]
        recon += float(out.recon_loss) * b
        vq += float(out.vq_loss) * b
        # Baseline: predict every window by its own per-channel mean over time.
        mean_base += float(((x - x.mean(dim=2, keepdim=True)) ** 2).mean()) * b
        n += b
        codes.append(out.code.cpu().numpy())
        freqs.append(out.frequency.cpu().numpy())
    model.train()
    if n == 0:
        return {}
    codes = np.concatenate(codes)
    counts = np.bincount(codes, minlength=model.config.codebook_size)
    p = counts[counts > 0] / counts.sum()
    return {
        "recon": recon / n,
        "vq": vq / n,
        "mean_baseline": mean_base / n,
        "codes_used": int((counts > 0).sum()),
        "perplexity": float(np.exp(-(p * np.log(p)).sum())),
        "frequency_median": float(np.median(np.concatenate(freqs))),
        "codes": sorted(int(c) for c in np.flatnonzero(counts)),
    }


def _checkpoint_payload(model, optimizer, cfg, prep, step, epoch, history, rng) -> dict:
    return {
        "format": CHECKPOINT_FORMAT,
        **model.checkpoint_dict(),
        "optimizer": optimizer.state_dict(),
        "train_config": {k: v for k, v in asdict(cfg).items() if k != "model"},
        "step": step,
        "epoch": epoch,
        "metrics": history,
        "rng": rng.bit_generator.state,
        "character_data": {
            name: {
                "fps": a.fps,
                "window": a.window,
                "skeleton": a.skeleton.to_dict(),
                "skeleton_info": a.info.to_dict(a.skeleton),
                "velocity_norm": a.velocity_norm.to_dict(),
                "pose_norm": a.pose_norm.to_dict(),
                "train_clips": prep.train_clips[name],
                "val_clips": prep.val_clips[name],
            }
            for name, a in prep.arrays.items()
        },
    }


def kept_path(out: Path, epoch: int) -> Path:
    """Where --keep-every puts epoch `epoch`'s copy of the checkpoint `out`."""
    return out.with_name(f"{out.stem}.epoch{epoch:03d}{out.suffix}")


def train(cfg: TrainConfig, *, log=print, prepared: Prepared | None = None) -> dict:
    """Train and return the final checkpoint dict (also written to cfg.out every epoch)."""
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise TrainingError("--device cuda asked for, but torch sees no CUDA device")
    ranks = Ranks.from_env(cfg.device)  # torchrun: join the process group
    try:
        return _train(cfg, ranks, log=log if ranks.main else (lambda m: None), prepared=prepared)
    finally:
        ranks.close()


def _train(cfg: TrainConfig, ranks: Ranks, *, log, prepared: Prepared | None) -> dict:
    device = ranks.device(cfg.device)
    torch.manual_seed(cfg.seed)  # the same initial weights on every rank
    rng = np.random.default_rng(cfg.seed)  # the same global batches on every rank
    prep = prepared or prepare(cfg, log=log)
    out = Path(cfg.out)
    log_path = out.with_suffix(".log.json")
    model = VQPAE(cfg.model, character_specs(prep.arrays)).to(device)
    # foreach: one kernel per step for all parameters (the per-tensor loop costs on CPU)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.model.learning_rate, foreach=True)
    step, epoch, history = 0, 0, []
    if cfg.resume and out.exists():  # every rank loads it (a shared disk across machines)
        ckpt = load_checkpoint(out)
        model.load_weights(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        step, epoch, history = ckpt["step"], ckpt["epoch"], ckpt["metrics"]
        rng.bit_generator.state = ckpt["rng"]
        log(f"resumed from {out} at epoch {epoch}, step {step}")
    B = cfg.model.batch_size
    names = list(prep.arrays)
    frame_clips = {n: prep.arrays[n].frame_clip() for n in names}
    # each frame's clip's last frame: the later window of the phase-advance pair stays in it
    frame_last = {n: (prep.arrays[n].clip_starts + prep.arrays[n].clip_lengths - 1)[frame_clips[n]]
                  if cfg.model.advance_weight else None for n in names}
    speeds = {n: prep.arrays[n].body_speed() if cfg.model.speed_weight > 0 else None for n in names}
    strides = {n: prep.arrays[n].stride if cfg.model.stride_weight > 0 else None for n in names}
    share_weight = cfg.model.share_weight if len(names) > 1 else 0.0
    step_loss = StepLoss(model, share_weight)
    if ranks.enabled:
        # broadcast_buffers=False: the quantizer's usage counts and recent outputs are each
        # rank's own bookkeeping (Ranks.reinit_codes combines them), not rank 0's copy
        step_loss = torch.nn.parallel.DistributedDataParallel(
            step_loss, device_ids=[device.index] if device.type == "cuda" else None,
            broadcast_buffers=False)
        log(f"data-parallel: {ranks.world} ranks ({'nccl' if device.type == 'cuda' else 'gloo'}), "
            f"{B} windows per character per rank, {B * ranks.world} per step")
    steps_per_epoch = cfg.steps_per_epoch or max(
        math.ceil(len(p) / B) for p in prep.train_pivots.values())
    eval_sets = {n: {
        "train": rng.choice(prep.train_pivots[n], min(cfg.eval_windows, len(prep.train_pivots[n])),
                            replace=False),
        "val": rng.choice(prep.val_pivots[n], min(cfg.eval_windows, len(prep.val_pivots[n])),
                          replace=False)
        if len(prep.val_pivots[n]) else np.zeros(0, dtype=np.int64),
    } for n in names}
    started = time.monotonic()
    budget_s = cfg.time_budget_min * 60 if cfg.time_budget_min else None
    stop_reason = None

    # Ctrl-C finishes the current step, then writes a usable checkpoint.
    interrupted = {"flag": False}
    previous_handler = signal.getsignal(signal.SIGINT)

    def on_sigint(signum, frame):
        if interrupted["flag"]:
            raise KeyboardInterrupt
        interrupted["flag"] = True

    signal.signal(signal.SIGINT, on_sigint)

    def checkpoint() -> dict:
        payload = _checkpoint_payload(model, optimizer, cfg, prep, step, epoch, history, rng)
        if ranks.main:  # rank 0 alone writes: the others hold the same weights
            save_checkpoint(out, payload)
            log_path.write_text(json.dumps(history, indent=1))
        return payload

    payload = None
    model.train()
    try:
        while epoch < cfg.epochs and stop_reason is None:
            bar = progress_bar(total=steps_per_epoch, desc=f"epoch {epoch + 1}/{cfg.epochs}",
                               unit="step", enabled=cfg.progress and ranks.main, leave=False)
            running = {n: 0.0 for n in names}
            for i in range(steps_per_epoch):
                batches, pivots = {}, {}
                for n in names:
                    # the global batch (the same draw on every rank), this rank's slice
                    pivots[n] = rng.choice(prep.train_pivots[n], B * ranks.world)[ranks.my_slice(B)]
                    x, pose, speed = _batch(prep.arrays[n], pivots[n], frame_clips[n], device,
                                            speeds[n])
                    advance = _advance_batch(prep.arrays[n], pivots[n], frame_clips[n],
                                             frame_last[n], cfg.model.advance_seconds, device
                                             ) if cfg.model.advance_weight else None
                    stride = strides[n][pivots[n]] if strides[n] is not None else None
                    batches[n] = (x, pose, speed, advance, stride)
                loss, outs, divergence = step_loss(batches)
                finite = {n: bool(torch.isfinite(o.loss)) for n, o in outs.items()}
                stop_now = interrupted["flag"] or bool(budget_s and time.monotonic() - started >= budget_s)
                # one all-reduce: a rank that stops, or saw a NaN, stops every rank
                bad, stop_now = ranks.any([not all(finite.values()), stop_now], device)
                if bad:
                    n = next((n for n, ok in finite.items() if not ok), names[0])
                    where = f"for {n}" if not all(finite.values()) else f"on another rank than {ranks.rank}"
                    raise TrainingError(
                        f"non-finite loss {where} at epoch {epoch + 1}, step {step}, batch of "
                        f"pivots {pivots[n][:8].tolist()}...; the last good checkpoint is {out}")
                for n, o in outs.items():
                    recon = o.recon_loss.item()
                    running[n] = 0.98 * running[n] + 0.02 * recon if i else recon
                if divergence is not None:
                    running["share"] = (0.98 * running["share"] + 0.02 * divergence.item()
                                        if i else divergence.item())
                optimizer.zero_grad(set_to_none=True)
                loss.backward()  # DDP: the gradients averaged over the ranks here
                optimizer.step()
                step += 1
                if step % cfg.model.reinit_every == 0:
                    ranks.reinit_codes(model)
                bar.update(1)
                if cfg.progress and ranks.main:
                    bar.set_postfix({(f"{n}_recon" if n in names else n): f"{v:.3f}"
                                     for n, v in running.items()})
                if stop_now:
                    stop_reason = "interrupted" if interrupted["flag"] else "time budget"
                    break
            bar.close()
            epoch += 1
            record = {"epoch": epoch, "step": step, "elapsed_s": round(time.monotonic() - started, 1),
                      "characters": {}}
            for n in names if ranks.main else ():  # the others go on to the next step
                tr = evaluate(model, prep.arrays[n], eval_sets[n]["train"], device)
                va = evaluate(model, prep.arrays[n], eval_sets[n]["val"], device)
                record["characters"][n] = {"train": tr, "val": va}
                log(f"epoch {epoch} {n:>10}: recon train {tr['recon']:.4f} val "
                    f"{va.get('recon', float('nan')):.4f} "
                    f"(mean baseline {va.get('mean_baseline', tr['mean_baseline']):.4f}) "
                    f"vq {tr['vq']:.4f} codes {tr['codes_used']} perplexity {tr['perplexity']:.2f} "
                    f"f median {tr['frequency_median']:.2f} Hz")
            shared = set.intersection(*(set(c["train"]["codes"])
                                        for c in record["characters"].values())) if ranks.main else set()
            record["shared_codes"] = len(shared)
            if len(names) > 1:
                log(f"epoch {epoch}: {len(shared)} codebook entries used by every character")
            history.append(record)
            payload = checkpoint()
            if cfg.keep_every and epoch % cfg.keep_every == 0 and ranks.main:
                # which goals a training meets moves along it: evaluate the kept ones and pick
                save_checkpoint(kept_path(out, epoch), payload)
    finally:
        signal.signal(signal.SIGINT, previous_handler)
    if stop_reason:
        log(f"stopped ({stop_reason}) after {step} steps; checkpoint {out}")
    return payload if payload is not None else checkpoint()
