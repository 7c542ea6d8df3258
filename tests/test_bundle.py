"""Building, verifying, corrupting, reindexing and killing bundles."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from phasematch.bundle import MANIFEST, BundleError, read_manifest
from phasematch.database_builder.verify import verify_bundle
from phasematch.engine import Engine


def _cli(*args, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "phasematch.cli", *args], capture_output=True,
                          text=True, check=False, timeout=300, **kw)


def test_bundle_manifest_describes_everything(tiny_bundle):
    manifest = read_manifest(tiny_bundle)
    assert manifest["format"] == "phasematch-bundle/1"
    assert {"phasematch", "onnx", "faiss"} <= set(manifest["versions"])
    assert set(manifest["characters"]) == {"biped", "quad"}
    quad = manifest["characters"]["quad"]
    assert quad["fps"] == 60 and quad["window"] == 61 and len(quad["skeleton"]["names"]) == 21
    assert manifest["training"]["model_config"]["codebook_size"] == 32
    for rel, entry in manifest["files"].items():
        assert (tiny_bundle / rel).stat().st_size == entry["size"]
    clips = json.loads((tiny_bundle / "databases" / "biped" / "clips.json").read_text())
    assert len(clips) == 12 and sum(c["mirrored"] for c in clips) == 6
    assert not any(p.suffix in (".pkl", ".pickle", ".pt") for p in tiny_bundle.rglob("*"))


def test_arrays_load_without_pickle(tiny_bundle):
    for path in tiny_bundle.rglob("*.npy"):
        np.load(path, allow_pickle=False)


def test_verify_passes_and_reports_oracle_agreement(tiny_bundle):
    report = verify_bundle(tiny_bundle, sample=40)
    for name, r in report["databases"].items():
        assert r["agree"] == r["searches"] == 40, name
    result = _cli("verify", str(tiny_bundle))
    assert result.returncode == 0 and "OK" in result.stdout


def test_build_calibrates_each_databases_search_policy_and_verify_shows_it(tiny_bundle):
    """Every mode of every database calibrated on queries of both characters (100 each by
    default) to the 99% / 1% target, stored in matching.json, and printed by verify."""
    for name in ("biped", "quad"):
        meta = json.loads((tiny_bundle / "databases" / name / "matching" / "matching.json")
                          .read_text())
        modes = meta["calibration"]["modes"]
        assert set(modes) == {"cycle_pose", "cycle", "fixed_pose", "fixed"}, name
        for mode, r in modes.items():
            assert r["queries"] == 200 and r["met"], (name, mode, r)
            assert r["agreement"] >= 0.99 and r["worst_excess"] <= 0.01, (name, mode, r)
        assert set(meta["policy"]) == set(modes) | {"k_max", "max_rounds"}
    out = _cli("verify", str(tiny_bundle)).stdout
    lines = [line for line in out.splitlines() if "calibrated against the oracle" in line]
    assert len(lines) == 2 and all("cycle_pose near" in line and "optimal" in line
                                   for line in lines), out


def _corrupt_copy(tiny_bundle, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(tiny_bundle, copy)
    return copy


def _flip_byte(path, offset=None):
    data = bytearray(path.read_bytes())
    i = len(data) // 2 if offset is None else offset
    data[i] ^= 0xFF
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("damage", ["flip_array", "flip_onnx", "truncate_index", "edit_manifest",
                                    "delete_file", "extra_file"])
def test_corruption_is_caught_by_verify_and_by_loading(damage, tiny_bundle, tmp_path):
    copy = _corrupt_copy(tiny_bundle, tmp_path)
    db = copy / "databases" / "quad"
    if damage == "flip_array":
        _flip_byte(db / "embedding" / "phase.npy")
    elif damage == "flip_onnx":
        _flip_byte(copy / "model" / "quad" / "encoder.onnx")
    elif damage == "truncate_index":
        index = next((db / "matching").glob("*.faiss"))
        index.write_bytes(index.read_bytes()[: index.stat().st_size // 2])
    elif damage == "edit_manifest":
        manifest = json.loads((copy / MANIFEST).read_text())
        manifest["characters"]["quad"]["fps"] = 30
        (copy / MANIFEST).write_text(json.dumps(manifest))
    elif damage == "delete_file":
        (db / "clips.json").unlink()
    elif damage == "extra_file":
        (db / "stray.npy").write_bytes(b"x")
    with pytest.raises(BundleError):
        Engine(copy)
    result = _cli("verify", str(copy))
    assert result.returncode == 2 and "FAILED" in result.stderr


def test_reindex_removes_clips_without_training(tiny_bundle, synth_dirs, tmp_path):
    fewer = tmp_path / "quad-fewer"
    fewer.mkdir()
    for bvh in sorted(synth_dirs["quadruped"].glob("*.bvh"))[:3]:
        os.symlink(bvh, fewer / bvh.name)
    out = tmp_path / "reindexed"
    result = _cli("reindex", str(tiny_bundle), "--character", f"quad={fewer}",
                  "--character", f"biped={synth_dirs['biped']}", "--out", str(out), "--quiet")
    assert result.returncode == 0, result.stderr
    new = read_manifest(out)
    assert new["databases"]["quad"]["clips"] == 6  # 3 clips and their mirrors
    assert new["databases"]["biped"]["clips"] == 12
    old = read_manifest(tiny_bundle)
    assert new["files"]["model/quad/encoder.onnx"] == old["files"]["model/quad/encoder.onnx"]
    Engine(out)


def _reindex_synth(source, out, synth_dirs, *flags) -> subprocess.CompletedProcess:
    """`phasematch reindex` of both synthetic databases from source into out."""
    return _cli("reindex", str(source), "--character", f"quad={synth_dirs['quadruped']}",
                "--character", f"biped={synth_dirs['biped']}", "--quiet", "--out", str(out),
                *flags)


def test_reindex_changes_the_cost_weights_and_keeps_them(tiny_bundle, synth_dirs, tmp_path):
    light = tmp_path / "light"
    result = _reindex_synth(tiny_bundle, light, synth_dirs, "--lambda-pose", "0.1")
    assert result.returncode == 0, result.stderr
    assert read_manifest(light)["match_config"]["lambda_pose"] == 0.1
    assert Engine(light).databases["quad"].index.config.lambda_pose == 0.1
    assert read_manifest(tiny_bundle)["match_config"]["lambda_pose"] == 0.5
    # a reindex without the flag keeps the source bundle's weights, not the paper's
    again = tmp_path / "again"
    result = _reindex_synth(light, again, synth_dirs)
    assert result.returncode == 0, result.stderr
    assert read_manifest(again)["match_config"]["lambda_pose"] == 0.1
    result = _reindex_synth(light, tmp_path / "bad", synth_dirs, "--max-frequency-ratio", "1")
    assert result.returncode != 0 and "--max-frequency-ratio" in result.stderr
    assert not (tmp_path / "bad").exists()


def test_reindex_with_a_speed_weight_adds_the_speed_term_and_keeps_it(tiny_bundle, synth_dirs,
                                                                       tmp_path):
    from phasematch.motion import read_bvh

    fast = tmp_path / "fast"
    result = _reindex_synth(tiny_bundle, fast, synth_dirs, "--lambda-speed", "3")
    assert result.returncode == 0, result.stderr
    assert read_manifest(fast)["window_config"]["speed_weight"] == 3.0
    engine = Engine(fast)
    quad = engine.databases["quad"]
    assert quad.index.database.cycle.vectors.shape[1] == Engine(tiny_bundle).databases[
        "quad"].index.database.cycle.vectors.shape[1] + 1
    # the last coordinate is sqrt(3) times each frame's body speed
    np.testing.assert_allclose(quad.index.database.cycle.vectors[:, -1],
                               np.sqrt(3.0) * quad.body_speed, rtol=1e-5, atol=1e-6)
    clip = read_bvh(min(synth_dirs["biped"].glob("*_walk-*.bvh")))  # starts walking
    positions = clip.global_positions()[:90]
    # the online query's speed is the clip's body speed at the window's pivot (the last
    # frame differs: one-sided here, central in the whole clip)
    biped = engine.characters["biped"]
    whole = engine.embed_clip_frames("biped", clip.global_positions())["speed"]
    online = engine.embed("biped", positions, clip.fps).speed
    assert online > 0.1 and online == pytest.approx(whole[89 - biped.window // 2], rel=0.05)
    answer = engine.match("biped", "quad", positions, clip.fps)
    cost = answer.results[0].cost
    assert cost["total"] == pytest.approx(cost["phase"] + cost["pose"] + cost["frequency"]
                                          + cost["speed"])
    assert cost["speed"] >= 0 and Engine(tiny_bundle).match(
        "biped", "quad", positions, clip.fps).results[0].cost["speed"] == 0.0
    again = tmp_path / "again"
    result = _reindex_synth(fast, again, synth_dirs)
    assert result.returncode == 0, result.stderr
    assert read_manifest(again)["window_config"]["speed_weight"] == 3.0
    result = _reindex_synth(fast, tmp_path / "bad", synth_dirs, "--lambda-speed", "-1")
    assert result.returncode != 0 and "--lambda-speed" in result.stderr


def test_reindex_with_a_side_weight_adds_the_side_term_and_keeps_it(tiny_bundle, synth_dirs,
                                                                     tmp_path):
    from phasematch.motion import read_bvh
    from phasematch.motion.footfalls import side_offset

    sided = tmp_path / "sided"
    result = _reindex_synth(tiny_bundle, sided, synth_dirs, "--lambda-side", "40")
    assert result.returncode == 0, result.stderr
    assert read_manifest(sided)["match_config"]["lambda_side"] == 40.0
    assert "lambda_side" not in read_manifest(tiny_bundle)["match_config"] or read_manifest(
        tiny_bundle)["match_config"]["lambda_side"] == 0.0
    engine = Engine(sided)
    quad = engine.databases["quad"]
    md = quad.index.database
    assert md.side_weight == 40.0 and np.isfinite(md.side_phase).mean() > 0.3
    # the stored phases are the counting foot's less the database's offset from the manifold
    raw = (md.side_phase + quad.side_offset) % 1.0
    assert side_offset(raw, quad.embedding["phase"]) == pytest.approx(quad.side_offset, abs=1e-6)
    clip = read_bvh(min(synth_dirs["biped"].glob("*_run-*.bvh")))
    positions = clip.global_positions()[:90]
    tail, _ = engine.posted_tail("biped", positions, clip.fps)
    steps = engine.source_steps("biped", tail)
    assert steps is not None and steps.side is not None
    # the answer reports the side term, lambda_side circ(sigma_i - sigma_k)^2, with or without
    # the footfall sync (with it, the source's side is its foot's stride phase less the
    # target's offset, as the rows' are: Engine.phase_shift; without, less its own)
    for sync in (True, False):
        r = engine.match("biped", "quad", positions, clip.fps, footfall_sync=sync).results[0]
        k = quad.global_frame(r.clip_index, r.frame)
        side = steps.side + (engine.phase_shift("biped", "quad", None)[1] if sync else 0.0)
        d = abs(side - md.side_phase[int(k)]) % 1.0
        d = min(d, 1 - d) if np.isfinite(d) else 0.25
        want = 40.0 / np.pi ** 2 * np.sin(np.pi * d) ** 2
        assert r.cost["side"] == pytest.approx(want, rel=1e-6, abs=1e-9)
        assert r.cost["total"] == pytest.approx(r.cost["phase"] + r.cost["pose"] + r.cost[
            "frequency"] + r.cost["side"] + r.cost.get("bias", 0.0))
    assert "side" not in Engine(tiny_bundle).match("biped", "quad", positions,
                                                   clip.fps).results[0].cost
    again = tmp_path / "again"
    result = _reindex_synth(sided, again, synth_dirs)
    assert result.returncode == 0, result.stderr
    assert read_manifest(again)["match_config"]["lambda_side"] == 40.0
    result = _reindex_synth(sided, tmp_path / "bad", synth_dirs, "--lambda-side", "-1")
    assert result.returncode != 0 and "--lambda-side" in result.stderr
    # verify searches with the side term, and the index agrees with the oracle on them
    report = verify_bundle(sided, sample=40)["databases"]["quad"]
    assert report["sided"] > 10 and report["agree"] == report["searches"] == 40


def test_reindex_needs_every_database(tiny_bundle, synth_dirs, tmp_path):
    result = _cli("reindex", str(tiny_bundle), "--character", f"quad={synth_dirs['quadruped']}",
                  "--out", str(tmp_path / "x"))
    assert result.returncode == 2 and "biped" in result.stderr


def test_build_reports_unknown_character_and_empty_folder(tiny_model, synth_dirs, tmp_path):
    (tmp_path / "empty").mkdir()
    result = _cli("build", "--model", str(tiny_model), "--character", f"cat={synth_dirs['biped']}",
                  "--out", str(tmp_path / "b"), "--quiet")
    assert result.returncode == 2 and "no character 'cat'" in result.stderr
    result = _cli("build", "--model", str(tiny_model), "--character", f"quad={tmp_path / 'empty'}",
                  "--out", str(tmp_path / "b"), "--quiet")
    assert result.returncode != 0 and "no .bvh files" in result.stderr
    assert not (tmp_path / "b").exists()


def test_killed_builds_leave_the_old_bundle(tiny_bundle, tiny_model, synth_dirs, tmp_path):
    out = tmp_path / "live"
    shutil.copytree(tiny_bundle, out)
    old_hash = read_manifest(out)["bundle_hash"]
    rng = np.random.default_rng(0)
    args = [sys.executable, "-m", "phasematch.cli", "build", "--model", str(tiny_model),
            "--character", f"biped={synth_dirs['biped']}", "--character",
            f"quad={synth_dirs['quadruped']}", "--out", str(out), "--quiet"]
    for delay in rng.uniform(0.5, 6.0, size=4):
        proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(delay)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        engine = Engine(out)  # loadable after every kill
        if engine.version != old_hash:  # the kill came after the publish: a complete new bundle
            verify_bundle(out, sample=5)
            old_hash = engine.version
        # Leftover temporaries are never at the bundle path and carry no valid manifest.
        for tmp in tmp_path.glob(".live.tmp-*"):
            with pytest.raises(BundleError):
                Engine(tmp)


def test_embedding_threads_keep_every_frame_in_order(tiny_bundle, synth_dirs):
    """The build embeds batches in several threads: the same embedding, frame for frame,
    as one batch in one thread, and as the bundle stores."""
    from phasematch.bundle import read_manifest
    from phasematch.database_builder.build import embed_with_onnx, load_for_model
    from phasematch.database_builder.data import character_arrays
    from phasematch.motion import Normalizer
    from phasematch.runtime.loaded import LoadedExport

    meta = read_manifest(tiny_bundle)["characters"]
    data = load_for_model(meta, "biped", synth_dirs["biped"])
    m = meta["biped"]
    arr = character_arrays(data, window_seconds=m["window_seconds"],
                           velocity_norm=Normalizer.from_dict(m["velocity_norm"]),
                           pose_norm=Normalizer.from_dict(m["pose_norm"]))
    encoder = LoadedExport(tiny_bundle / "model").encoder("biped")
    whole = embed_with_onnx(encoder, arr, batch=arr.n_frames, workers=1)
    threaded = embed_with_onnx(encoder, arr, batch=37, workers=3)
    stored = {k: np.load(tiny_bundle / "databases" / "biped" / "embedding" / f"{k}.npy")
              for k in whole}
    for other in (threaded, stored):
        assert other["frequency"].shape == (arr.n_frames,)
        np.testing.assert_allclose(other["frequency"], whole["frequency"], rtol=1e-5)
        np.testing.assert_allclose(other["manifold"], whole["manifold"], atol=1e-4)
        turn = np.abs(other["phase"] - whole["phase"])
        assert np.minimum(turn, 1.0 - turn).max() < 1e-4  # cycles, across the 0/1 wrap
        assert (other["code"] == whole["code"]).mean() >= 0.99




def test_shared_codes_quantise_every_character_to_the_entries_all_of_them_use(
        tiny_bundle, tiny_model, synth_dirs, tmp_path):
    """build --shared-codes quad: the tiny model's characters share no entry; with it the
    manifold overlap (the paper's Table 2) is 100% for both, in the bundle's embedding and
    through its served encoders, on entries the quad used before."""
    from phasematch.evaluation.tables import manifold_overlap
    from phasematch.motion import read_bvh

    plain = Engine(tiny_bundle)
    assert max(r["overlap"] for r in manifold_overlap(plain).values()) < 1.0
    before = set(np.unique(plain.database("quad").embedding["code"]).tolist())

    def build(out, *more):
        return _cli("build", "--model", str(tiny_model), "--character", f"biped={synth_dirs['biped']}",
                    "--character", f"quad={synth_dirs['quadruped']}", "--out", str(out),
                    "--quiet", "--calibration-queries", "20", *more)

    result = build(tmp_path / "shared", "--shared-codes", "quad")
    assert result.returncode == 0, result.stderr[-2000:]
    engine = Engine(tmp_path / "shared")
    assert all(r["overlap"] == 1.0 for r in manifold_overlap(engine).values())
    entries = read_manifest(tmp_path / "shared")["training"]["shared_codes"]
    assert entries and set(entries) <= before
    for name, folder in (("biped", "biped"), ("quad", "quadruped")):  # the served encoders
        clip = read_bvh(min(synth_dirs[folder].glob("*.bvh")))
        served = engine.embed_clip_frames(name, clip.global_positions())["code"]
        assert set(served.tolist()) <= set(entries)
    reindexed = tmp_path / "reindexed"  # the bundle's own encoders, so its entries stay
    result = _cli("reindex", str(tmp_path / "shared"), "--character", f"biped={synth_dirs['biped']}",
                  "--character", f"quad={synth_dirs['quadruped']}", "--out", str(reindexed),
                  "--quiet", "--calibration-queries", "20")
    assert result.returncode == 0, result.stderr[-2000:]
    assert read_manifest(reindexed)["training"]["shared_codes"] == entries
    assert all(r["overlap"] == 1.0 for r in manifold_overlap(Engine(reindexed)).values())
    result = build(tmp_path / "cat", "--shared-codes", "cat")
    assert result.returncode == 2 and result.stderr.count("\n") == 1
    assert "--shared-codes cat: not a character of this build" in result.stderr
    assert not (tmp_path / "cat").exists()
