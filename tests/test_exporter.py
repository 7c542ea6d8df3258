"""ONNX export: files and manifest, graph checks, onnxruntime/torch parity on real
windows, the torch-free runtime, errors, atomic writes, and the `export` command."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

from phasematch.bundle import sha256_file
from phasematch.cli import main
from phasematch.exporter import (
    AVGPOSE_FILE,
    CODEBOOK,
    ENCODER_FILE,
    ENCODER_OUTPUTS,
    EXPORT_FORMAT,
    MANIFEST,
    ExportError,
)
from phasematch.exporter.export import (
    FORBIDDEN_OPS,
    ParityError,
    export_checkpoint,
    raw_windows,
    synthetic_windows,
)
from phasematch.exporter.parity import TOLERANCES, parity_report
from phasematch.phase import circular_difference
from phasematch.runtime.loaded import load_export
from phasematch.runtime.sessions import OnnxAvgPose, OnnxEncoder

SRC = Path(__file__).resolve().parents[1] / "src"


def _train_checkpoint(out: Path, folders: dict[str, Path], clips: dict[str, int], steps: int,
                      *, seed: int = 0, batch_size: int = 16):
    """A briefly trained checkpoint in the train.py format on a few clips per character.

    Returns (path, checkpoint dict, {name: CharacterData}).
    """
    from phasematch.database_builder.data import character_arrays
    from phasematch.database_builder.train import Prepared, TrainConfig, train
    from phasematch.model import VQPAEConfig
    from phasematch.motion import CharacterData, read_bvh

    arrays, data_by, train_p, val_p, train_c, val_c = {}, {}, {}, {}, {}, {}
    for name, folder in folders.items():
        files = sorted(folder.glob("*.bvh"))
        files = [files[i] for i in np.unique(np.linspace(0, len(files) - 1, clips[name]).astype(int))]
        data = CharacterData.from_motions(name, [read_bvh(f) for f in files], mirror=False)
        arr = character_arrays(data)
        every = np.arange(len(arr.clip_names))
        arrays[name], data_by[name] = arr, data
        train_p[name], val_p[name] = arr.interior_pivots(every), arr.interior_pivots(every[:1])
        train_c[name], val_c[name] = list(arr.clip_names), list(arr.clip_names[:1])
    cfg = TrainConfig(characters={n: str(f) for n, f in folders.items()}, out=str(out),
                      epochs=1, steps_per_epoch=steps, progress=False, eval_windows=64, seed=seed,
                      model=VQPAEConfig(batch_size=batch_size))
    ckpt = train(cfg, prepared=Prepared(arrays, train_p, val_p, train_c, val_c), log=lambda m: None)
    return out, ckpt, data_by


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    """Tiny models: a second torch thread only waits, and on a busy 2-core machine it
    makes training ten times slower. Restored after this module."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def real(tmp_path_factory, dog_dir, human_dir):
    """50 steps on 4 dog and 20 human clips; 1,000 raw windows of each; one export."""
    root = tmp_path_factory.mktemp("export_real")
    path, ckpt, data = _train_checkpoint(root / "model.pt", {"dog": dog_dir, "human": human_dir},
                                         {"dog": 4, "human": 20}, steps=50)
    windows = {n: raw_windows(d, 1000, seed=0) for n, d in data.items()}
    out = root / "export"
    manifest = export_checkpoint(path, out)
    return {"path": path, "ckpt": ckpt, "data": data, "windows": windows, "out": out,
            "manifest": manifest}


@pytest.fixture(scope="module")
def synth(tmp_path_factory, synth_dirs):
    """A checkpoint on the synthetic biped and quadruped (no real data needed)."""
    root = tmp_path_factory.mktemp("export_synth")
    path, ckpt, data = _train_checkpoint(root / "model.pt", synth_dirs,
                                         {"biped": 6, "quadruped": 6}, steps=2)
    out = root / "export"
    manifest = export_checkpoint(path, out)
    return {"path": path, "ckpt": ckpt, "data": data, "out": out, "manifest": manifest,
            "root": root}


# -----------------------------------------------------------------------------
# files, manifest, graphs


def test_layout_and_manifest(synth):
    out, m, ckpt = synth["out"], synth["manifest"], synth["ckpt"]
    assert json.loads((out / MANIFEST).read_text()) == m
    assert m["format"] == EXPORT_FORMAT and m["opset"] == 17
    assert m["source_checkpoint"]["sha256"] == sha256_file(synth["path"])
    assert m["source_checkpoint"]["format"] == "phasematch-checkpoint/1"
    codebook = np.load(out / CODEBOOK, allow_pickle=False)
    assert codebook.dtype == np.float32 and list(codebook.shape) == m["codebook"]["shape"]
    np.testing.assert_array_equal(codebook, ckpt["model"]["quantizer.codebook"].numpy())
    L = m["latent_channels"]
    assert set(m["characters"]) == {"biped", "quadruped"}
    for name, c in m["characters"].items():
        spec = next(s for s in ckpt["characters"] if s["name"] == name)
        C, T = spec["n_channels"], c["window"]
        assert (out / name / ENCODER_FILE).is_file() and (out / name / AVGPOSE_FILE).is_file()
        assert c["encoder"]["file"] == f"{name}/{ENCODER_FILE}"
        assert c["encoder"]["sha256"] == sha256_file(out / c["encoder"]["file"])
        assert c["encoder"]["inputs"] == [{"name": "velocities", "shape": ["batch", C, T],
                                           "dtype": "float32",
                                           "description": c["encoder"]["inputs"][0]["description"]}]
        outs = {o["name"]: (o["shape"], o["dtype"]) for o in c["encoder"]["outputs"]}
        assert list(outs) == list(ENCODER_OUTPUTS)
        assert outs == {"phase": (["batch"], "float32"), "frequency": (["batch"], "float32"),
                        "amplitude": (["batch", L, 2], "float32"), "code": (["batch"], "int64"),
                        "manifold": (["batch", L], "float32")}
        assert c["avgpose"]["inputs"][0]["shape"] == ["batch", L]
        assert c["avgpose"]["outputs"][0]["shape"] == ["batch", spec["pose_size"]]
        assert c["skeleton"]["names"] and "root" in c["skeleton_info"]
    # nothing else beside the export (no temporary folders left)
    assert sorted(p.name for p in out.parent.iterdir() if p.name.startswith(".")) == []


def test_onnx_checker_opset_and_ops(synth):
    out = synth["out"]
    for name in synth["manifest"]["characters"]:
        enc = onnx.load(str(out / name / ENCODER_FILE))
        onnx.checker.check_model(enc, full_check=True)
        assert max(o.version for o in enc.opset_import if o.domain in ("", "ai.onnx")) >= 17
        ops = {n.op_type for n in enc.graph.node}
        assert not ops & FORBIDDEN_OPS
        assert {"MatMul", "Atan", "Where", "Conv", "ArgMin"} <= ops
        inits = [i.name for i in enc.graph.initializer]
        # only this character's encoder and the codebook: no decoder, no average pose
        assert not any("decoder" in i or "avg_pose" in i for i in inits), inits
        other = next(n for n in synth["manifest"]["characters"] if n != name)
        assert not any(f".{other}." in i for i in inits)
        pose = onnx.load(str(out / name / AVGPOSE_FILE))
        onnx.checker.check_model(pose, full_check=True)
        assert {n.op_type for n in pose.graph.node} & {"Conv", "Atan"} == set()


def test_graph_rewrites_are_exact_in_float64():
    """Folded normalisation, polyphase convolutions and the dense phase conv compute
    exactly the model's encode: in float64 they agree to rounding."""
    from phasematch.exporter.graphs import EncoderGraph
    from phasematch.model import VQPAE, CharacterSpec, VQPAEConfig

    torch.manual_seed(0)
    specs = [CharacterSpec("a", 63, 60.0, 63), CharacterSpec("b", 66, 30.0, 66)]
    model = VQPAE(VQPAEConfig(), specs).double().eval()
    rng = np.random.default_rng(0)
    for spec in specs:
        T = model.window_frames(spec.name)
        mean = rng.normal(0, 20, spec.n_channels)
        std = rng.uniform(10, 60, spec.n_channels)
        raw = torch.from_numpy(rng.normal(size=(16, spec.n_channels, T)) * std[:, None] + mean[:, None])
        m32 = torch.from_numpy(mean.astype(np.float32)).double()[:, None]
        s32 = torch.from_numpy(std.astype(np.float32)).double()[:, None]
        with torch.no_grad():
            want = model.encode((raw - m32) / s32, spec.name)
            for opts in [{"fold_normalisation": False, "dense_phase_conv": False, "conv_phases": (1, 1)},
                         {"conv_phases": (1, 1)}, {"conv_phases": (2, 5)}, {}]:
                got = EncoderGraph(model, spec.name, mean, std, **opts)(raw)
                for g, w, field in zip(got, want, want._fields):
                    assert torch.equal(g, w) if field == "code" else (g - w).abs().max() < 1e-9, (opts, field)


def test_encoder_dynamic_batch_and_shapes(synth):
    enc = OnnxEncoder(synth["out"] / "quadruped" / ENCODER_FILE)
    C, T = enc.n_channels, enc.n_frames
    x = synthetic_windows(synth["ckpt"], "quadruped", 7, seed=1)
    assert x.shape == (7, C, T)
    full = enc.encode(x)
    L = synth["manifest"]["latent_channels"]
    assert full["amplitude"].shape == (7, L, 2) and full["manifold"].shape == (7, L)
    assert full["code"].dtype == np.int64 and ((full["phase"] >= 0) & (full["phase"] < 1)).all()
    for b in (1, 3):
        part = enc.encode(x[:b])
        for k in ENCODER_OUTPUTS:
            np.testing.assert_allclose(part[k], full[k][:b], rtol=1e-5, atol=1e-6)
    one = enc.encode(x[0])  # a single (C, T) window gives a batch of one
    assert one["phase"].shape == (1,)
    empty = enc.encode(np.zeros((0, C, T), np.float32))
    assert empty["amplitude"].shape == (0, L, 2) and empty["code"].dtype == np.int64
    with pytest.raises(ValueError, match=rf"\(B, {C}, {T}\)"):
        enc.encode(np.zeros((2, C, T + 1), np.float32))


def test_avgpose_is_denormalised(synth):
    ckpt, name = synth["ckpt"], "biped"
    from phasematch.model import VQPAE

    model = VQPAE.from_checkpoint_dict(ckpt).eval()
    norm = ckpt["character_data"][name]["pose_norm"]
    P = np.random.default_rng(0).normal(size=(9, model.config.latent_channels)).astype(np.float32)
    with torch.no_grad():
        want = model.avg_pose[name](torch.from_numpy(P)).numpy() * np.asarray(norm["std"]) + norm["mean"]
    got = OnnxAvgPose(synth["out"] / name / AVGPOSE_FILE).predict(P)
    assert got.shape == (9, model.characters[name].pose_size)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-4 * float(np.max(norm["std"])))


# -----------------------------------------------------------------------------
# parity on real windows


def test_raw_windows_are_unnormalised(real):
    """raw_windows gives velocities in units/s: normalised they are the training windows."""
    from phasematch.database_builder.data import character_arrays

    data = real["data"]["dog"]
    arr = character_arrays(data)
    pivots = arr.interior_pivots()
    pick = np.sort(np.random.default_rng(0).choice(pivots, 1000, replace=False))
    raw = real["windows"]["dog"]
    norm = arr.velocity_norm
    np.testing.assert_allclose((raw - norm.mean[:, None]) / norm.std[:, None], arr.windows(pick),
                               rtol=1e-5, atol=1e-5)


def test_parity_on_real_windows(real):
    report = parity_report(real["ckpt"], real["out"], real["windows"])
    assert set(report["characters"]) == {"dog", "human"}
    for name, r in report["characters"].items():
        assert r["windows"] == 1000, name
        assert r["frequency_rel_max"] <= 1e-4, (name, r)
        assert r["phase_max_cycles"] <= 1e-4, (name, r)
        assert r["code_agreement"] >= 0.999, (name, r)
        assert r["manifold_max_abs"] <= 1e-4, (name, r)
        assert r["pose_max_rel"] <= 1e-4, (name, r)
        assert r["passed"] and r["finite"], (name, r)
    assert report["passed"]


def test_parity_detects_a_wrong_export(real, tmp_path):
    """A checkpoint whose encoder differs slightly exports graphs that fail parity."""
    import copy

    from phasematch.checkpoint import save_checkpoint

    other = copy.deepcopy(real["ckpt"])
    w = other["model"]["encoders.dog.conv1.weight"]
    other["model"]["encoders.dog.conv1.weight"] = w * 1.01
    path = tmp_path / "other.pt"
    save_checkpoint(path, other)
    export_checkpoint(path, tmp_path / "other", characters=["dog"])
    report = parity_report(real["ckpt"], tmp_path / "other", {"dog": real["windows"]["dog"]})
    assert not report["passed"] and report["characters"]["dog"]["failures"]


def test_export_with_parity_records_it(real, tmp_path):
    few = {n: w[:200] for n, w in real["windows"].items()}
    m = export_checkpoint(real["path"], tmp_path / "e", parity_windows=few,
                          parity_sources={"dog": "test"})
    assert m["parity"]["passed"] and m["parity"]["characters"]["dog"]["source"] == "test"
    assert json.loads((tmp_path / "e" / MANIFEST).read_text())["parity"] == m["parity"]


# -----------------------------------------------------------------------------
# the runtime needs no torch


def _fresh_python(code: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(SRC), os.environ.get("PYTHONPATH", "")])}
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=120, check=False)


def test_runtime_import_does_not_import_torch(tmp_path):
    code = (
        "import sys\n"
        "import phasematch.exporter, phasematch.runtime.loaded, phasematch.exporter.commands\n"
        "import phasematch.cli; phasematch.cli.build_parser()\n"
        "heavy = [m for m in ('torch', 'onnx') if m in sys.modules]\n"
        "assert not heavy, heavy\n"
        "print('ok')\n"
    )
    r = _fresh_python(code, tmp_path)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr


def test_runtime_runs_the_export_without_torch(synth, tmp_path):
    x = synthetic_windows(synth["ckpt"], "quadruped", 16, seed=3)
    np.save(tmp_path / "x.npy", x)
    want = OnnxEncoder(synth["out"] / "quadruped" / ENCODER_FILE).encode(x)
    code = (
        "import sys, json\n"
        "import numpy as np\n"
        "from phasematch.runtime.loaded import load_export\n"
        f"export = load_export({str(synth['out'])!r}, threads=1)\n"
        "x = np.load('x.npy', allow_pickle=False)\n"
        "out = export.encoder('quadruped').encode(x)\n"
        "pose = export.avgpose('quadruped').predict(out['manifold'])\n"
        "np.savez('out.npz', pose=pose, **out)\n"
        "assert export.codebook.shape[0] == 32\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
        "print(json.dumps({'pose': list(pose.shape), 'torch': 'torch' in sys.modules}))\n"
    )
    r = _fresh_python(code, tmp_path)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout) == {"pose": [16, synth["ckpt"]["character_data"]["quadruped"]
                                             ["pose_norm"]["mean"].__len__()], "torch": False}
    with np.load(tmp_path / "out.npz") as got:
        for k in ENCODER_OUTPUTS:
            np.testing.assert_array_equal(got[k], want[k])


def test_load_export_errors(synth, tmp_path):
    with pytest.raises(ExportError, match="not an export"):
        load_export(tmp_path)
    (tmp_path / MANIFEST).write_text(json.dumps({"format": "something/9"}))
    with pytest.raises(ExportError, match="something/9"):
        load_export(tmp_path)
    export = load_export(synth["out"])
    with pytest.raises(ExportError, match="no character 'cat'"):
        export.encoder("cat")
    with pytest.raises(ExportError, match="no such ONNX file"):
        OnnxEncoder(tmp_path / "missing.onnx")


# -----------------------------------------------------------------------------
# bad input, atomic writes, the command


def test_bad_checkpoints_raise_export_error(synth, tmp_path):
    from phasematch.checkpoint import save_checkpoint

    old = dict(synth["ckpt"], format="phasematch-checkpoint/0")
    save_checkpoint(tmp_path / "old.pt", old)
    with pytest.raises(ExportError, match="phasematch-checkpoint/0"):
        export_checkpoint(tmp_path / "old.pt", tmp_path / "a")
    (tmp_path / "text.pt").write_text("not a checkpoint\n")
    with pytest.raises(ExportError, match="not a readable checkpoint"):
        export_checkpoint(tmp_path / "text.pt", tmp_path / "b")
    with pytest.raises(ExportError, match="no such checkpoint"):
        export_checkpoint(tmp_path / "absent.pt", tmp_path / "c")
    with pytest.raises(ExportError, match="no character 'cat'.*biped, quadruped"):
        export_checkpoint(synth["path"], tmp_path / "d", characters=["cat"])
    with pytest.raises(ExportError, match="opset 16"):
        export_checkpoint(synth["path"], tmp_path / "e", opset=16)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.pt", "text.pt"]


def test_cli_errors_exit_nonzero(synth, tmp_path, capsys):
    (tmp_path / "text.pt").write_text("not a checkpoint\n")
    cases = [
        (["export", str(tmp_path / "text.pt"), "--out", str(tmp_path / "a")], "not a readable"),
        (["export", str(synth["path"]), "--out", str(tmp_path / "b"), "--character", "cat"],
         "no character 'cat'"),
        (["export", str(synth["path"]), "--out", str(tmp_path / "c"), "--opset", "12"], "opset 12"),
    ]
    for argv, message in cases:
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert "phasematch export: error:" in err and message in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["text.pt"]


def test_failed_export_leaves_nothing_and_keeps_the_old_one(synth, tmp_path, monkeypatch):
    from phasematch.exporter import graphs

    out = tmp_path / "export"
    export_checkpoint(synth["path"], out, characters=["biped"])
    before = (out / MANIFEST).read_text()

    def boom(self, manifold):
        raise RuntimeError("boom")

    monkeypatch.setattr(graphs.AvgPoseGraph, "forward", boom)
    with pytest.raises(RuntimeError, match="boom"):
        export_checkpoint(synth["path"], out)
    assert (out / MANIFEST).read_text() == before  # the previous export is untouched
    with pytest.raises(RuntimeError, match="boom"):
        export_checkpoint(synth["path"], tmp_path / "new")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["export"]


def test_replaces_an_export_but_not_other_folders(synth, tmp_path):
    out = tmp_path / "export"
    export_checkpoint(synth["path"], out, characters=["biped"])
    m = export_checkpoint(synth["path"], out, characters=["quadruped"])
    assert set(m["characters"]) == {"quadruped"} and not (out / "biped").exists()
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(ExportError, match="not an export"):
        export_checkpoint(synth["path"], other)
    assert (other / "notes.txt").read_text() == "mine"


def test_parity_failure_writes_nothing(synth, tmp_path, monkeypatch, capsys):
    from phasematch.exporter import parity

    monkeypatch.setitem(parity.TOLERANCES, "frequency_rel", -1.0)  # nothing can pass
    x = {"biped": synthetic_windows(synth["ckpt"], "biped", 32)}
    with pytest.raises(ParityError) as err:
        export_checkpoint(synth["path"], tmp_path / "a", parity_windows=x)
    assert not err.value.report["passed"]
    assert main(["export", str(synth["path"]), "--out", str(tmp_path / "b"),
                 "--character", "biped", "--parity-windows", "32"]) == 1
    io = capsys.readouterr()
    assert "FAIL" in io.out and "parity with torch fails" in io.err
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_cli_export_runs_parity(synth, tmp_path, capsys):
    out = tmp_path / "export"
    rc = main(["export", str(synth["path"]), "--out", str(out), "--parity-windows", "100",
               "--character", "quadruped", "biped"])
    io = capsys.readouterr()
    assert rc == 0, io.err
    lines = [ln for ln in io.out.splitlines() if ln.startswith("parity ")]
    assert len(lines) == 2 and all(ln.endswith("-> ok") for ln in lines), io.out
    assert "real, " in lines[0]  # windows from the folder the checkpoint was trained on
    m = json.loads((out / MANIFEST).read_text())
    assert m["parity"]["passed"] and list(m["characters"]) == ["quadruped", "biped"]
    assert main(["export", str(synth["path"]), "--out", str(tmp_path / "np"), "--no-parity",
                 "--opset", "18", "--character", "biped"]) == 0
    m = json.loads((tmp_path / "np" / MANIFEST).read_text())
    assert m["parity"] is None and m["opset"] == 18


def test_circular_difference():
    assert circular_difference(np.array([0.99]), np.array([0.01]))[0] == pytest.approx(-0.02)
    assert circular_difference(np.array([0.01]), np.array([0.99]))[0] == pytest.approx(0.02)
    assert TOLERANCES["phase_cycles"] == 1e-4
