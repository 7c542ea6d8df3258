"""`phasematch build`: train (or reuse) a model, export it, embed every frame, index, publish.

Bundle layout (DESIGN section 4):

    BUNDLE/manifest.json                  written last: versions, characters, files + SHA-256
    BUNDLE/model/...                      the ONNX export (encoders, avgpose, codebook)
    BUNDLE/databases/<name>/clips.json    clip table: name, first frame, frames, fps, labels
    BUNDLE/databases/<name>/embedding/    per frame: phase, frequency, amplitude, code, manifold
    BUNDLE/databases/<name>/motion/       per frame: local rotations and translations (playback)
    BUNDLE/databases/<name>/matching/     windows, pose descriptors, FAISS indices (matching.json)
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict
from pathlib import Path

import faiss
import numpy as np
import onnxruntime

from phasematch import __version__
from phasematch.bundle import (
    BundleError,
    publish,
    read_manifest,
    remove_stale_temporaries,
    save_array,
    temporary_dir,
    write_manifest,
)
from phasematch.checkpoint import load_checkpoint, save_checkpoint
from phasematch.database_builder import annotations as notes
from phasematch.database_builder import frame_controls as per_frame
from phasematch.database_builder.data import (
    CharacterArrays,
    character_arrays,
    database_footfalls,
    load_character,
)
from phasematch.database_builder.verify import verify_bundle
from phasematch.exporter.export import export_checkpoint, raw_windows
from phasematch.matching import (
    MatchConfig,
    QuerySource,
    WindowConfig,
    build_database,
    build_index,
    calibrate,
    index_save,
    sample_queries,
)
from phasematch.motion import CharacterData, Normalizer, SkeletonInfo
from phasematch.motion.footfalls import database_sides
from phasematch.progress import progress_bar
from phasematch.runtime import ENCODER_OUTPUTS
from phasematch.runtime.loaded import LoadedExport


def load_for_model(characters: dict, name: str, folder: str | os.PathLike, *, mirror: bool = True,
                   on_error: str = "raise") -> CharacterData:
    """Read a character's folder with the model's skeleton detection (manifest entries)."""
    meta = characters.get(name)
    if meta is None:
        raise ValueError(f"the model has no character {name!r} (it knows {', '.join(characters)})")
    data = load_character(name, folder, mirror=mirror, on_error=on_error)
    if data.skeleton.names != meta["skeleton"]["names"]:
        raise ValueError(f"{folder}: skeleton differs from the one {name!r} was trained on")
    if abs(data.fps - meta["fps"]) > 1e-6:
        raise ValueError(f"{folder}: {data.fps:g} fps, the model's {name!r} runs at {meta['fps']:g}")
    info = SkeletonInfo.from_dict(meta["skeleton_info"])
    if info != data.info:
        data = CharacterData.from_motions(name, [c.motion for c in data.clips if not c.mirrored],
                                          mirror=mirror, info=info)
    return data


def embed_with_onnx(encoder, arr: CharacterArrays, *, batch: int = 256, workers: int = 1,
                    progress: bool = False) -> dict[str, np.ndarray]:
    """Every frame's centred window through the exported encoder (the server's own graph).

    ``workers`` threads share the (one-thread) session, each running whole batches: on the
    2-core benchmark machine the dog's 173k windows took 4.6 s so, 11 s in one session with
    two intra-op threads (onnxruntime splits a batch's small convolutions poorly)."""
    raw = arr.velocity_norm.invert(arr.velocities).astype(np.float32)  # (N, C) units/s
    frame_clip = arr.frame_clip()

    def encode(start: int) -> dict[str, np.ndarray]:
        pivots = np.arange(start, min(start + batch, arr.n_frames))
        return encoder.encode(arr.windows(pivots, frame_clip=frame_clip, source=raw))

    steps = range(0, arr.n_frames, batch)
    with ThreadPoolExecutor(max(1, workers)) as pool:
        parts = pool.map(encode, steps)  # in order
        if progress:
            parts = progress_bar(parts, total=len(steps), desc=f"embed {arr.name}", unit="batch",
                             leave=False)
        parts = list(parts)
    return {k: np.concatenate([p[k] for p in parts]) for k in ENCODER_OUTPUTS}


def embed_database(root: Path, meta: dict, encoder, data: CharacterData, *,
                   progress: bool = False, workers: int = 1
                   ) -> tuple[CharacterArrays, dict[str, np.ndarray], np.ndarray, float]:
    """Embed (``workers`` threads) one character's clips into root/databases/<name>, with the
    playback data; returns the arrays, the embedding, the footfalls (database_footfalls)
    and the seconds it took."""
    out = root / "databases" / data.name
    started = time.perf_counter()
    arr = character_arrays(data, window_seconds=meta["window_seconds"],
                           velocity_norm=Normalizer.from_dict(meta["velocity_norm"]),
                           pose_norm=Normalizer.from_dict(meta["pose_norm"]))
    emb = embed_with_onnx(encoder, arr, workers=workers, progress=progress)
    for key in ENCODER_OUTPUTS:
        save_array(out / "embedding" / f"{key}.npy", emb[key])
    # Playback data: what a client needs to pose the target at any database frame.
    save_array(out / "motion" / "rotations.npy",
               np.concatenate([c.motion.rotations for c in data.clips]).astype(np.float32))
    save_array(out / "motion" / "translations.npy",
               np.concatenate([c.motion.translations for c in data.clips]).astype(np.float32))
    save_array(out / "motion" / "root_speed.npy", arr.root_speed.astype(np.float32))
    footfalls = database_footfalls(data, arr.clip_starts)
    save_array(out / "motion" / "footfalls.npy", footfalls)
    return arr, emb, footfalls, time.perf_counter() - started


def query_source(arr: CharacterArrays, emb: dict[str, np.ndarray], footfalls: np.ndarray
                 ) -> QuerySource:
    """A character's embedded frames as calibration queries come from them, each with its
    side phase (motion.footfalls.database_sides, as the engine loads it: a query's side is
    its source's stride phase less the same offset; also the database's own side term)."""
    side = database_sides(footfalls, arr.clip_starts, arr.n_frames, arr.fps, emb["phase"])[0]
    return QuerySource(phase=emb["phase"], frequency=emb["frequency"], amplitude=emb["amplitude"],
                       speed=arr.body_speed(), fps=arr.fps, side=side)


def index_database(root: Path, arr: CharacterArrays, emb: dict[str, np.ndarray], *,
                   window_config: WindowConfig, match_config: MatchConfig,
                   sources: dict[str, QuerySource], calibration_queries: int,
                   log: Callable[[str], None], embed_seconds: float = 0.0,
                   annotations: notes.Annotations | None = None) -> dict:
    """Window and index one embedded character into root/databases/<name>, its search
    policy calibrated against the oracle on calibration_queries queries per mode from each
    source (0: the default policy, uncalibrated); annotations: its tags, blocked and excluded
    ranges and biases (None: file-name tags only)."""
    name = arr.name
    out = root / "databases" / name
    started = time.perf_counter()
    # -- annotations (issue 27, database_builder/annotations.py): per-frame controls, the file
    # stored as databases/<name>/annotations.toml, each clip's tags in clips.json
    controls = per_frame.controls_for(arr, annotations)
    table = per_frame.ClipTable.of(arr)
    if annotations is not None and annotations.text is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / notes.BUNDLE_FILE).write_text(annotations.text, encoding="utf-8")
        log(f"database {name}: annotations from {annotations.source}")
    # -- end of the annotation hook
    db = build_database(emb["manifold"], emb["frequency"], arr.poses, arr.clip_starts,
                        arr.clip_lengths, arr.fps, window_config,
                        speed=arr.body_speed() if window_config.speed_weight > 0 else None,
                        controls=controls)
    # the side term, whose coordinates the index's vectors carry (its own source's phases)
    db.with_sides(sources[name].side, match_config.lambda_side)
    index = build_index(db, match_config)
    calibrated = ""
    if calibration_queries > 0:
        samples = sample_queries(index, sources, calibration_queries)
        index.policy, index.calibration = calibrate(index, samples)
        modes = index.calibration["modes"]
        calibrated = "; search policy: " + ", ".join(
            f"{m} {r['agreement']:.1%}{'' if r['met'] else ' (below target)'}"
            for m, r in modes.items())
        for m, r in modes.items():
            if not r["met"]:
                log(f"database {name}: warning: the {m} search agrees with the oracle on "
                    f"{r['agreement']:.1%} of {r['queries']} queries (worst "
                    f"+{r['worst_excess']:.2%}) after {r['steps']} calibration steps")
    index_save(index, out / "matching")
    clips = [{"name": n, "start": int(s), "frames": int(l), "fps": arr.fps, "mirrored": bool(m),
              "labels": lab, "tags": tags}
             for n, s, l, m, lab, tags in zip(arr.clip_names, arr.clip_starts, arr.clip_lengths,
                                              arr.mirrored, arr.labels,
                                              per_frame.clip_tags(controls, table))]
    (out / "clips.json").write_text(json.dumps(clips, indent=1))
    elapsed = time.perf_counter() - started
    codes = np.bincount(emb["code"])
    valid = int(db.starts(True).sum())  # windows that may start a segment (not blocked)
    log(f"database {name}: {arr.n_frames} frames, {len(clips)} clips, {valid} candidate windows, "
        f"{int((codes > 0).sum())} codes; embed {embed_seconds:.1f} s, index {elapsed:.1f} s"
        f"{calibrated}")
    return {"frames": arr.n_frames, "clips": len(clips), "candidate_windows": valid,
            "codes_used": int((codes > 0).sum()),
            "build_seconds": round(embed_seconds + elapsed, 2)}


def _embed_on_shared_codes(embedded: dict, target: str, checkpoint, restricted_path: Path,
                           export_and_embed: Callable, log: Callable[[str], None]
                           ) -> tuple[dict, list[int]]:
    """assemble_bundle's shared_codes: every other character restricted to the entries the
    target's frames use, then every character to the entries all of them then use. After
    each step that moves a frame, the model is exported and every character embedded again.
    Returns the embedding and the shared entries."""
    def used(embedded: dict, name: str) -> set[int]:
        return set(np.unique(embedded[name][1]["code"]).tolist())

    def restricted(embedded: dict, allowed: dict[str, list[int]]) -> dict:
        """The embedding with each named character on its allowed entries. Each step starts
        from the checkpoint: the second step's entries lie within the first's."""
        if all(np.isin(embedded[n][1]["code"], a).all() for n, a in allowed.items()):
            return embedded
        log(f"shared codes: {', '.join(f'{n} on {len(a)} entries' for n, a in allowed.items())}; "
            "exporting and embedding again")
        try:
            restrict_checkpoint(checkpoint, allowed, restricted_path)
        except ValueError as exc:
            raise BundleError(f"--shared-codes {target}: {exc}") from None
        out = export_and_embed(restricted_path)
        restricted_path.unlink()
        return out

    target_entries = sorted(used(embedded, target))
    embedded = restricted(embedded, {n: target_entries for n in embedded if n != target})
    entries = sorted(set.intersection(*(used(embedded, n) for n in embedded)))
    return restricted(embedded, {n: entries for n in embedded}), entries


def restrict_checkpoint(checkpoint: str | os.PathLike, masks: dict[str, list[int]],
                        dest: Path) -> None:
    """A copy of the checkpoint in which each named character quantises only to its
    entries (masks: name -> entry indices)."""
    from phasematch.model import VQPAE  # lazy: torch (a build from a checkpoint has it)

    ckpt = load_checkpoint(checkpoint)
    model = VQPAE.from_checkpoint_dict(ckpt)
    for name, entries in masks.items():
        model.restrict_codes(entries, [name])
    save_checkpoint(dest, {**ckpt, "model": model.state_dict()})


def character_manifest(ckpt: dict, name: str) -> dict:
    meta = ckpt["character_data"][name]
    spec = next(c for c in ckpt["characters"] if c["name"] == name)
    return {"fps": meta["fps"], "window": meta["window"], "n_channels": spec["n_channels"],
            "window_seconds": ckpt["model_config"]["window_seconds"],
            "pose_size": spec["pose_size"], "skeleton": meta["skeleton"],
            "skeleton_info": meta["skeleton_info"], "velocity_norm": meta["velocity_norm"],
            "pose_norm": meta["pose_norm"], "encoder": f"model/{name}/encoder.onnx",
            "avgpose": f"model/{name}/avgpose.onnx"}


def _versions() -> dict[str, str]:
    import onnx  # lazy: a heavy import (the build extra's), for its version string alone

    return {"phasematch": __version__, "onnx": onnx.__version__,
            "onnxruntime": onnxruntime.__version__, "faiss": faiss.__version__,
            "numpy": np.__version__}


def _os_error(exc: OSError) -> str:
    what = exc.strerror or str(exc)
    where = f" ({exc.filename})" if exc.filename else ""
    hint = "; free some space and build again" if exc.errno in (errno.ENOSPC, errno.EDQUOT) else ""
    return f"{what}{where}{hint}"


def assemble_bundle(out: str | os.PathLike, characters: dict[str, str], *,
                    checkpoint: str | os.PathLike | None = None,
                    source_bundle: str | os.PathLike | None = None,
                    window_config: WindowConfig = WindowConfig(),
                    match_config: MatchConfig = MatchConfig(), on_error: str = "raise",
                    log: Callable[[str], None] = print, progress: bool = False,
                    verify_sample: int = 50, threads: int | None = None,
                    calibration_queries: int = 100,
                    annotations: dict[str, notes.Annotations | str] | None = None,
                    shared_codes: str | None = None) -> dict:
    """Model + databases into a temporary directory, verify, then publish at `out`.

    The model comes from a training checkpoint (exported to ONNX here) or, for a
    reindex, from an existing bundle (its ONNX files are reused, no torch needed).
    threads: embedding threads (default: one per core).  calibration_queries: per mode and
    character, the queries each database's search policy is calibrated on (matching).
    annotations: per character, its annotation file or its path (docs/annotations.md); where
    one is not given, the clip folder's phasematch.toml, else (reindex) the source bundle's.
    shared_codes (with a checkpoint): a character whose codebook entries every character's
    frames must share (the paper's Table 2 at 100%; _embed_on_shared_codes).
    """
    if (checkpoint is None) == (source_bundle is None):
        raise ValueError("give exactly one of checkpoint and source_bundle")
    if shared_codes is not None and shared_codes not in characters:
        raise BundleError(f"--shared-codes {shared_codes}: not a character of this build "
                          f"({', '.join(characters)})")
    out = Path(out)
    remove_stale_temporaries(out)
    if checkpoint is not None:
        ckpt = load_checkpoint(checkpoint)
        char_meta = {name: character_manifest(ckpt, name) for name in ckpt["character_data"]}
        history = ckpt.get("metrics") or []
        training = {"model_config": ckpt["model_config"], "train_config": ckpt["train_config"],
                    "step": ckpt["step"], "epoch": ckpt["epoch"],
                    "metrics": history[-1] if history else None}
    else:
        old = read_manifest(Path(source_bundle))
        char_meta, training = old["characters"], old["training"]
    annotations = notes.database_annotations(characters, annotations, source_bundle)
    datas = {name: load_for_model(char_meta, name, folder, on_error=on_error)
             for name, folder in characters.items()}
    for name, data in datas.items():  # a range outside its clip stops the build before embedding
        per_frame.controls_for(data, annotations[name])
    tmp = temporary_dir(out)
    try:
        # ONNX against torch on real windows of every character built: a failed parity check
        # stops the build before anything is published (the same windows for every export).
        parity = ({name: raw_windows(data, 500) for name, data in datas.items()}
                  if checkpoint is not None else None)
        workers = threads or os.cpu_count() or 1

        def export_and_embed(model_checkpoint) -> dict:
            if model_checkpoint is not None:
                shutil.rmtree(tmp / "model", ignore_errors=True)
                export_checkpoint(model_checkpoint, tmp / "model", log=log, parity_windows=parity,
                                  parity_sources={name: str(characters[name]) for name in datas})
            else:
                shutil.copytree(Path(source_bundle) / "model", tmp / "model")
            export = LoadedExport(tmp / "model", threads=1)  # parallel batches instead
            return {name: embed_database(tmp, char_meta[name], export.encoder(name), data,
                                         progress=progress, workers=workers)
                    for name, data in datas.items()}

        embedded = export_and_embed(checkpoint)
        if shared_codes and checkpoint is not None:
            embedded, entries = _embed_on_shared_codes(embedded, shared_codes, checkpoint,
                                                       tmp / "shared-codes.pt", export_and_embed,
                                                       log)
            training = {**training, "shared_codes": entries}
        sources = {name: query_source(arr, emb, steps) for name, (arr, emb, steps, _)
                   in embedded.items()}
        databases = {name: index_database(tmp, arr, emb, window_config=window_config,
                                          match_config=match_config, sources=sources,
                                          calibration_queries=calibration_queries, log=log,
                                          embed_seconds=seconds,
                                          annotations=annotations[name])
                     for name, (arr, emb, _, seconds) in embedded.items()}
        manifest = {
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "versions": _versions(),
            "characters": char_meta,
            "databases": databases,
            "training": training,
            "window_config": asdict(window_config),
            "match_config": asdict(match_config),
        }
        manifest = write_manifest(tmp, manifest)
        report = verify_bundle(tmp, sample=verify_sample)
        log(f"verified: {report['summary']}")
        publish(tmp, out)
    except OSError as exc:  # a full disk, a quota, an I/O error: one clear line, not a trace
        shutil.rmtree(tmp, ignore_errors=True)
        raise BundleError(f"{out}: writing the bundle failed: {_os_error(exc)}; nothing was "
                          "published (the bundle already there, if any, is unchanged)") from exc
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log(f"published {out} (bundle {manifest['bundle_hash'][:12]})")
    return manifest
