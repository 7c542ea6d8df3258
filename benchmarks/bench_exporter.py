"""Speed of the exported encoder: onnxruntime on one CPU thread, beside torch eager.

    python benchmarks/bench_exporter.py [--rounds 7] [--checkpoint CKPT --character dog]

The paper's dog configuration (C=63 channels, T=61 frames at 60 fps, L=10), randomly
initialised unless a checkpoint is given (speed does not depend on the weights).
onnxruntime: intra_op_num_threads=1, inter_op_num_threads=1, sequential execution,
CPU provider. torch: torch.set_num_threads(1), inference mode, `model.encode` on the
normalised window (the normalisation timed with it).

Prints, per variant, batch-1 latency (median, microseconds), microseconds per window
at batch 64 and windows/s at batch 256, against the goals (<= 120 us, >= 12,000/s).
Variants are measured in interleaved rounds (each round runs every variant once);
the number shown is the best round's median, with the median over rounds beside it
(min/median): the machine may be shared, and another process only ever slows a round.

Variants (see `phasematch.exporter.graphs` for the rewrites, each exact):
  plain            the model's encode as it is, normalisation as Sub/Div in the graph
  +fold            normalisation folded into the first conv (weights and per-frame bias)
  +dense           also the 1-channel phase conv as one matrix product
  export default   also both convs in polyphase (strided 2-D) form: what `export` writes
  default, BASIC / EXTENDED  graph optimisation levels below ORT_ENABLE_ALL
  default, saved-optimised   the ORT_ENABLE_ALL-optimised model saved, then loaded with
                   optimisations off (as a server could ship it; hardware-specific)
  default, OnnxEncoder       through the runtime API (`encode()` -> dict), as the server calls it
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

GOAL_LATENCY_US = 120.0
GOAL_THROUGHPUT = 12_000.0


def _time_call(fn, n: int) -> float:
    """Median seconds of n calls (after 3 warm-up calls)."""
    for _ in range(3):
        fn()
    times = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def _session(path: Path, level: str = "ALL", save: Path | None = None):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.log_severity_level = 3
    opts.graph_optimization_level = {
        "DISABLE": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
        "BASIC": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
        "EXTENDED": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
        "ALL": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
    }[level]
    if save is not None:
        opts.optimized_model_filepath = str(save)
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def _model(args):
    import torch

    from phasematch.model import VQPAE, CharacterSpec, VQPAEConfig

    if args.checkpoint:
        from phasematch.exporter.source import build_model, load_export_checkpoint

        ckpt = load_export_checkpoint(args.checkpoint)
        norm = ckpt["character_data"][args.character]["velocity_norm"]
        return (build_model(ckpt), args.character, np.asarray(norm["mean"], np.float32),
                np.asarray(norm["std"], np.float32))
    torch.manual_seed(0)
    spec = CharacterSpec("dog", n_channels=63, fps=60.0, pose_size=63)  # T = 61
    model = VQPAE(VQPAEConfig(latent_channels=10), [spec]).eval()
    rng = np.random.default_rng(0)  # normalisation of centimetre-scale velocities
    return model, "dog", rng.normal(0, 20, 63).astype(np.float32), rng.uniform(10, 80, 63).astype(np.float32)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=7, help="interleaved rounds (default 7)")
    parser.add_argument("--n1", type=int, default=400, help="batch-1 calls per round")
    parser.add_argument("--checkpoint", help="time this checkpoint's encoder instead")
    parser.add_argument("--character", default="dog")
    parser.add_argument("--no-torch", action="store_true", help="skip torch eager")
    args = parser.parse_args()

    import onnx
    import onnxruntime as ort
    import torch

    from phasematch.exporter.export import export_encoder
    from phasematch.runtime.sessions import OnnxEncoder

    torch.set_num_threads(1)
    model, name, mean, std = _model(args)
    C, T = model.characters[name].n_channels, model.window_frames(name)
    L = model.config.latent_channels
    rng = np.random.default_rng(1)
    batches = {b: (rng.normal(size=(b, C, T)) * std[:, None] + mean[:, None]).astype(np.float32)
               for b in (1, 64, 256)}
    reps = {1: args.n1, 64: max(20, args.n1 // 16), 256: max(10, args.n1 // 40)}

    tmp_dir = tempfile.TemporaryDirectory(prefix="bench_exporter-")
    tmp = Path(tmp_dir.name)
    plain = {"fold_normalisation": False, "dense_phase_conv": False, "conv_phases": (1, 1)}
    files = {
        "plain": plain,
        "+fold": {**plain, "fold_normalisation": True},
        "+dense": {**plain, "fold_normalisation": True, "dense_phase_conv": True},
        "export default": {},
    }
    paths = {}
    for label, opts in files.items():
        paths[label] = tmp / f"{len(paths)}.onnx"
        export_encoder(model, name, mean, std, paths[label], **opts)
    default = paths["export default"]
    opt_path = tmp / "optimised.onnx"
    _session(default, "ALL", save=opt_path)
    runners = {label: _session(p) for label, p in paths.items()}
    runners["default, BASIC"] = _session(default, "BASIC")
    runners["default, EXTENDED"] = _session(default, "EXTENDED")
    runners["default, saved-optimised"] = _session(opt_path, "DISABLE")
    api = OnnxEncoder(default, threads=1)

    calls = {}
    for label, sess in runners.items():
        iname = sess.get_inputs()[0].name
        calls[label] = {b: (lambda s=sess, i=iname, x=x: s.run(None, {i: x})) for b, x in batches.items()}
    calls["default, OnnxEncoder"] = {b: (lambda x=x: api.encode(x)) for b, x in batches.items()}
    if not args.no_torch:
        tm = torch.from_numpy(mean)[:, None]
        ts = torch.from_numpy(std)[:, None]
        tx = {b: torch.from_numpy(x) for b, x in batches.items()}

        def torch_call(x):
            with torch.inference_mode():
                return model.encode((x - tm) / ts, name)

        calls["torch eager (1 thread)"] = {b: (lambda x=x: torch_call(x)) for b, x in tx.items()}

    # correctness guard: every onnxruntime variant agrees with torch on the same windows
    with torch.no_grad():
        want = model.encode((torch.from_numpy(batches[256]) - torch.from_numpy(mean)[:, None])
                            / torch.from_numpy(std)[:, None], name)
    for label, sess in runners.items():
        got = sess.run(None, {sess.get_inputs()[0].name: batches[256]})
        dphase = np.abs((got[0] - want.phase.numpy() + 0.5) % 1.0 - 0.5).max()
        assert (got[3] == want.code.numpy()).mean() >= 0.99 and dphase < 1e-3, (label, dphase)

    load0 = os.getloadavg()
    results = {label: {b: [] for b in batches} for label in calls}
    for _ in range(args.rounds):
        for label, by_batch in calls.items():
            for b, fn in by_batch.items():
                results[label][b].append(_time_call(fn, reps[b]) / b)  # seconds per window
    load1 = os.getloadavg()

    enc = onnx.load(str(default))
    inits = [i.name for i in enc.graph.initializer]
    tmp_dir.cleanup()
    print(f"{name}: C={C}, T={T}, L={L}; onnxruntime {ort.__version__}, torch {torch.__version__}, "
          f"{os.cpu_count()} CPUs, python {sys.version.split()[0]}")
    print(f"encoder graph: {len(enc.graph.node)} nodes, {len(inits)} initializers, decoder or "
          f"average pose in it: {any('decoder' in i or 'avg_pose' in i for i in inits)}")
    print(f"load average {load0[0]:.2f} before, {load1[0]:.2f} after ({args.rounds} rounds)")
    print(f"{'variant':<28} {'batch 1 (us)':>18} {'batch 64 (us/win)':>20} {'batch 256 (win/s)':>22}")
    for label, r in results.items():
        b1 = (min(r[1]) * 1e6, statistics.median(r[1]) * 1e6)
        b64 = (min(r[64]) * 1e6, statistics.median(r[64]) * 1e6)
        b256 = (1 / min(r[256]), 1 / statistics.median(r[256]))
        print(f"{label:<28} {b1[0]:8.1f} / {b1[1]:7.1f} {b64[0]:9.1f} / {b64[1]:7.1f} "
              f"{b256[0]:10,.0f} / {b256[1]:9,.0f}")
    d = results["export default"]
    lat, thr = min(d[1]) * 1e6, 1 / min(d[256])
    print(f"goals (export default, best round): batch-1 latency {lat:.1f} us "
          f"({'met' if lat <= GOAL_LATENCY_US else 'MISSED'}, goal <= {GOAL_LATENCY_US:.0f}); "
          f"batch 256 {thr:,.0f} windows/s ({'met' if thr >= GOAL_THROUGHPUT else 'MISSED'}, "
          f"goal >= {GOAL_THROUGHPUT:,.0f})")


if __name__ == "__main__":
    main()
