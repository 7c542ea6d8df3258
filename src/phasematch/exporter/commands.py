"""The `export` subcommand: checkpoint -> ONNX files + codebook + export.json, then parity."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from phasematch.errors import error_message, positive
from phasematch.exporter import MIN_OPSET, ExportError
from phasematch.exporter.source import load_export_checkpoint, select_characters


def _data_arg(text: str) -> tuple[str, str]:
    name, sep, folder = text.partition("=")
    if not sep or not name or not folder:
        raise argparse.ArgumentTypeError(f"expected NAME=DIR, got {text!r}")
    return name, folder


def _parity_windows(ckpt: dict, names: list[str], data: dict[str, str], n: int, seed: int,
                    log) -> tuple[dict, dict]:
    """Real windows from each character's BVH folder (--data, else the folder it was
    trained on); Gaussian windows with its statistics where no folder is usable."""
    # lazy, as in every command module: `phasematch --help` loads no numpy or onnxruntime
    from phasematch.exporter.export import synthetic_windows, windows_from_folder

    trained_on = (ckpt.get("train_config") or {}).get("characters") or {}
    windows, sources = {}, {}
    for name in names:
        folder = data.get(name) or trained_on.get(name)
        reason = "no data folder known"
        if folder and Path(folder).is_dir():
            try:
                windows[name] = windows_from_folder(ckpt, name, folder, n, seed=seed)
                sources[name] = f"real, {folder}"
                continue
            except ExportError as exc:
                reason = str(exc)
        elif folder:
            reason = f"{folder} is absent"
        log(f"parity {name}: {reason}; using Gaussian windows with its velocity statistics")
        windows[name] = synthetic_windows(ckpt, name, n, seed=seed)
        sources[name] = "synthetic"
    return windows, sources


def _export(args: argparse.Namespace) -> int:
    # lazy: see _parity_windows
    from phasematch.exporter.export import ParityError, check_opset, export_checkpoint
    from phasematch.exporter.parity import format_line

    def log(msg: str) -> None:
        print(msg, file=sys.stderr)

    try:
        check_opset(args.opset)
        windows = sources = None
        if not args.no_parity:
            ckpt = load_export_checkpoint(args.checkpoint)
            names = select_characters(ckpt, args.character, args.checkpoint)
            data = dict(args.data or [])
            windows, sources = _parity_windows(ckpt, names, data, args.parity_windows,
                                               args.seed, log)
        manifest = export_checkpoint(args.checkpoint, args.out, characters=args.character,
                                     opset=args.opset, parity_windows=windows,
                                     parity_sources=sources, log=log)
    except ParityError as exc:
        for name, r in exc.report["characters"].items():
            print(format_line(name, r))
        print(f"phasematch export: error: {exc}", file=sys.stderr)
        return 1
    except ExportError as exc:
        print(f"phasematch export: error: {error_message(exc)}", file=sys.stderr)
        return 2
    if manifest["parity"]:
        for name, r in manifest["parity"]["characters"].items():
            print(format_line(name, r))
    chars = ", ".join(manifest["characters"])
    print(f"exported {chars} (opset {manifest['opset']}) to {args.out}")
    return 0


def register(sub) -> None:
    p = sub.add_parser(
        "export", help="export a checkpoint to ONNX and check it against torch",
        description="Write, per character, encoder.onnx (RAW local joint velocities (B, C, T) "
        "in units/s -> phase, frequency, amplitude, code, manifold; normalisation inside) and "
        "avgpose.onnx (manifold point (B, L) -> de-normalised local joint positions (B, 3J)), "
        "plus the shared codebook.npy and export.json, as DIR/<character>/... Written to a "
        "temporary folder and renamed at the end; an earlier export in DIR is replaced. Then "
        "compares onnxruntime with torch on sample windows (one line per character) and "
        "writes nothing, exiting 1, if they disagree.")
    p.add_argument("checkpoint", metavar="CKPT", help="a training checkpoint (phasematch train)")
    p.add_argument("--out", required=True, metavar="DIR", help="export folder")
    p.add_argument("--character", action="extend", nargs="+", metavar="NAME",
                   help="characters to export (default: every one in the checkpoint)")
    p.add_argument("--opset", type=int, default=17, help=f"ONNX opset (default 17, at least {MIN_OPSET})")
    p.add_argument("--no-parity", action="store_true", help="skip the onnxruntime/torch comparison")
    p.add_argument("--parity-windows", type=positive(int), default=1000, metavar="N",
                   help="windows per character for the comparison (default 1000)")
    p.add_argument("--data", action="append", type=_data_arg, metavar="NAME=DIR",
                   help="BVH folder of a character for the comparison windows (default: the "
                   "folder the checkpoint was trained on; Gaussian windows if none is found)")
    p.add_argument("--seed", type=int, default=0, help="seed of the window sample")
    p.set_defaults(func=_export)
