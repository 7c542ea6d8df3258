"""VQ-PAE training benchmarks: throughput, synthetic ground truth, real-data quality.

    python benchmarks/bench_train.py throughput [--steps 200]
    python benchmarks/bench_train.py synthetic [--minutes 3]
    python benchmarks/bench_train.py real [--minutes 30] [--out runs/real.pt] [--human DIR]
    python benchmarks/bench_train.py dog2000

throughput: windows per second (paper configuration, CPU) for the dog alone and dog + human.
synthetic:  trains on `phasematch synth` data of both characters and checks frequency
            (within 10% on steady gait), phase advance (f / fps per frame) and codes per gait.
real:       trains on ../shared/data dog + human and prints the per-character table
            (validation reconstruction vs the per-window-mean baseline, codes, perplexity,
            shared codes, dog frequency on moving frames). --human DIR trains on those human
            clips instead of all of them (a folder that holds the evaluation splits out).
dog2000:    2,000 steps on the dog alone; training reconstruction error at the end.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from phasematch.database_builder.embed import embed_frames
from phasematch.database_builder.train import TrainConfig, evaluate, prepare, train
from phasematch.model import VQPAE, VQPAEConfig

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


def throughput(steps: int) -> None:
    for chars in ({"dog": SHARED / "dog"}, {"dog": SHARED / "dog", "human": SHARED / "human"}):
        cfg = TrainConfig(characters={k: str(v) for k, v in chars.items()}, out="/tmp/bench_tp.pt",
                          epochs=1, steps_per_epoch=steps, progress=False, eval_windows=64)
        prep = prepare(cfg, log=lambda m: None)
        warm = TrainConfig(**{**cfg.__dict__, "steps_per_epoch": 20})
        train(warm, prepared=prep, log=lambda m: None)
        start = time.perf_counter()
        train(cfg, prepared=prep, log=lambda m: None)
        elapsed = time.perf_counter() - start
        windows = steps * cfg.model.batch_size * len(chars)
        print(f"{' + '.join(chars):>11}: {windows / elapsed:7.0f} windows/s "
              f"({steps} steps, batch {cfg.model.batch_size} per character, "
              f"{torch.get_num_threads()} threads, incl. epoch evaluation)")


def synthetic(minutes: float, model_config: VQPAEConfig, out: str) -> None:
    from phasematch.motion.synthetic import read_truth, write_dataset

    root = Path("/tmp/bench_synth")
    for ch in ("biped", "quadruped"):
        if not (root / ch).exists():
            write_dataset(root / ch, ch, clips=8, seed=3)
    cfg = TrainConfig(characters={"biped": str(root / "biped"), "quad": str(root / "quadruped")},
                      out=out, epochs=1000, steps_per_epoch=500, progress=False,
                      time_budget_min=minutes, val_fraction=0.0, model=model_config)
    ckpt = train(cfg, log=lambda m: None)
    model = VQPAE.from_checkpoint_dict(ckpt)
    prep = prepare(cfg, log=lambda m: None)
    print(f"trained {ckpt['step']} steps in {minutes} min; model config {model_config}")
    codes_by_gait: dict[str, dict[str, np.ndarray]] = {}
    freq_by_gait: dict[tuple[str, str], list[np.ndarray]] = {}  # (true, predicted) Hz per frame
    for name, folder in (("biped", "biped"), ("quad", "quadruped")):
        arr = prep.arrays[name]
        emb = embed_frames(model, arr)
        f_err, adv_err = [], []
        for c, (s, n) in enumerate(zip(arr.clip_starts, arr.clip_lengths)):
            truth = read_truth(root / folder / f"{arr.clip_names[c].removesuffix('_mirror')}.bvh")
            gait = np.array(truth["gait"])
            f_true = np.array(truth["frequency"])
            half = arr.window // 2
            steady = (gait != "transition") & (gait != "idle")
            steady[:half] = steady[n - half:] = False
            f_pred, phase = emb["frequency"][s:s + n], emb["phase"][s:s + n]
            f_err.append(np.abs(f_pred[steady] / f_true[steady] - 1))
            adv = np.diff(phase)
            err = np.abs((adv - f_true[:-1] / arr.fps + 0.5) % 1 - 0.5)
            adv_err.append(err[steady[:-1] & steady[1:]])
            for g in set(gait[steady]):
                pick = steady & (gait == g)
                codes_by_gait.setdefault(name, {}).setdefault(g, [])
                codes_by_gait[name][g].extend(emb["code"][s:s + n][pick].tolist())
                freq_by_gait.setdefault((name, g), []).append(np.stack([f_true[pick], f_pred[pick]], 1))
        f_err, adv_err = np.concatenate(f_err), np.concatenate(adv_err)
        print(f"{name:>6}: frequency within 10% on {np.mean(f_err < 0.1):.1%} of steady frames; "
              f"phase advance error <= 0.02 cycles on {np.mean(adv_err <= 0.02):.1%}")
        for g, codes in sorted(codes_by_gait[name].items()):
            counts = np.bincount(codes, minlength=32)
            top = np.argsort(-counts)[:3]
            f = np.concatenate(freq_by_gait[name, g])  # (frames, 2): true, predicted
            within = np.mean(abs(f[:, 1] / f[:, 0] - 1) < 0.1)
            shares = ", ".join(f"{counts[t] / counts.sum():.0%}" for t in top)
            print(f"        {g:>7}: f true {np.median(f[:, 0]):.2f} Hz, predicted "
                  f"{np.median(f[:, 1]):.2f} (within 10% on {within:.0%}); "
                  f"top codes {top.tolist()} ({shares})")


def real(minutes: float, out: str, model_config: VQPAEConfig, seed: int = 0,
         keep_every: int = 0, human: Path = SHARED / "human") -> None:
    cfg = TrainConfig(characters={"dog": str(SHARED / "dog"), "human": str(human)},
                      out=out, epochs=1000, steps_per_epoch=1000, time_budget_min=minutes,
                      progress=False, model=model_config, seed=seed, keep_every=keep_every)
    ckpt = train(cfg)
    model = VQPAE.from_checkpoint_dict(ckpt)
    prep = prepare(cfg, log=lambda m: None)
    device = torch.device("cpu")
    used = {}
    print(f"\n{ckpt['step']} steps in {minutes} min\n")
    print("| character | val recon | mean baseline | ratio | codes used | perplexity |")
    print("|---|---|---|---|---|---|")
    for name, arr in prep.arrays.items():
        m = evaluate(model, arr, prep.val_pivots[name][:: max(1, len(prep.val_pivots[name]) // 4096)], device)
        used[name] = set(m["codes"])
        print(f"| {name} | {m['recon']:.3f} | {m['mean_baseline']:.3f} | "
              f"{m['recon'] / m['mean_baseline']:.2f} | {m['codes_used']} | {m['perplexity']:.1f} |")
    print(f"\ncodes used by both: {len(used['dog'] & used['human'])}")
    dog = prep.arrays["dog"]
    emb = embed_frames(model, dog)
    moving = dog.root_speed > 60
    print(f"dog frames moving > 60 cm/s: {moving.mean():.1%}; predicted f > 0.5 Hz on "
          f"{np.mean(emb['frequency'][moving] > 0.5):.1%} of them; "
          f"median f {np.median(emb['frequency'][moving]):.2f} Hz")


def dog2000() -> None:
    cfg = TrainConfig(characters={"dog": str(SHARED / "dog")}, out="/tmp/bench_dog2000.pt", epochs=1,
                      steps_per_epoch=2000, progress=False)
    start = time.perf_counter()
    ckpt = train(cfg, log=lambda m: None)
    m = ckpt["metrics"][-1]["characters"]["dog"]["train"]
    print(f"dog, 2000 steps in {time.perf_counter() - start:.0f} s: training recon {m['recon']:.3f} "
          f"(per-channel normalised MSE; per-window-mean baseline {m['mean_baseline']:.3f})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mode", choices=["throughput", "synthetic", "real", "dog2000"])
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--minutes", type=float, default=3.0)
    parser.add_argument("--lr", type=float, default=1e-4)
    parser.add_argument("--out", default=None,
                        help="checkpoint (default runs/real.pt; synthetic: /tmp/bench_synth/model.pt)")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help="override a VQPAEConfig field, e.g. --set share_weight=0")
    parser.add_argument("--threads", type=int, default=None, help="torch threads")
    parser.add_argument("--seed", type=int, default=0, help="real: training seed (init, batches, split)")
    parser.add_argument("--human", type=Path, default=SHARED / "human", metavar="DIR",
                        help="real: the human clips to train on (default: all of ../shared/data/human)")
    parser.add_argument("--keep-every", type=int, default=0, metavar="K",
                        help="real: also keep every K-th epoch's checkpoint (OUT_STEM.epochNNN.pt)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        model_config = VQPAEConfig(learning_rate=args.lr).with_overrides(args.set)
    except ValueError as exc:
        parser.error(str(exc))
    if args.mode == "throughput":
        throughput(args.steps)
    elif args.mode == "synthetic":
        synthetic(args.minutes, model_config, args.out or "/tmp/bench_synth/model.pt")
    elif args.mode == "real":
        real(args.minutes, args.out or "runs/real.pt", model_config, args.seed, args.keep_every,
             args.human)
    else:
        dog2000()


if __name__ == "__main__":
    main()
