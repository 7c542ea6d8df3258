"""VQ-PAE: shapes, phase maths and convention, shared codebook, gradients, re-init,
a tiny overfit, checkpoint round-trip and ONNX export of `encode`."""

import math
import warnings

import numpy as np
import pytest
import torch

from phasematch.model import (
    VQPAE,
    CharacterSpec,
    VQPAEConfig,
    atan2,
    manifold_curve,
    phase_from_signal,
    window_times,
)

HUMAN = CharacterSpec("human", n_channels=63, fps=60, pose_size=63)  # T = 61
DOG = CharacterSpec("dog", n_channels=66, fps=30, pose_size=66)  # T = 31


def circ_diff(a, b):
    """Signed circular difference in cycles, in [-0.5, 0.5)."""
    return (a - b + 0.5) % 1.0 - 0.5


@pytest.fixture
def model():
    torch.manual_seed(0)
    return VQPAE(VQPAEConfig(), [HUMAN, DOG])


def test_window_frames():
    assert HUMAN.window_frames() == 61
    assert DOG.window_frames() == 31
    t = window_times(61, 60.0)
    assert t[30] == 0 and t[0].item() == pytest.approx(-0.5) and t[-1].item() == pytest.approx(0.5)


def test_forward_shapes_two_characters(model):
    L = model.config.latent_channels
    for spec, T in [(HUMAN, 61), (DOG, 31)]:
        B = 4
        x = torch.randn(B, spec.n_channels, T)
        pose = torch.randn(B, spec.pose_size)
        out = model(x, spec.name, pose)
        assert out.recon.shape == (B, spec.n_channels, T)
        assert out.latent.shape == (B, L, T)
        assert out.signal.shape == (B, T)
        assert out.phase.shape == (B,) and out.frequency.shape == (B,)
        assert out.amplitude.shape == (B, L, 2)
        assert out.raw_amplitude.shape == (B, 2 * L)
        assert out.code.shape == (B,) and out.code.dtype == torch.int64
        assert out.manifold.shape == (B, L)
        assert out.avg_pose.shape == (B, spec.pose_size)
        for loss in (out.recon_loss, out.vq_loss, out.pose_loss, out.loss):
            assert loss.shape == () and torch.isfinite(loss)
        assert ((out.phase >= 0) & (out.phase < 1)).all()
        assert (out.frequency > model.config.min_frequency).all()
        # the initial frequency is the spectrum's centroid: inside the spectrum, not collapsed
        assert out.frequency.max().item() < spec.fps / 2 + 1
        enc = model.encode(x, spec.name)
        torch.testing.assert_close(enc.phase, out.phase)
        torch.testing.assert_close(enc.amplitude, out.amplitude)
        torch.testing.assert_close(enc.manifold, out.manifold)
    with pytest.raises(ValueError):
        model(torch.randn(2, 63, 31), "human")
    assert model(torch.randn(2, 66, 31), "dog").pose_loss is None


def test_atan2_matches_torch():
    g = torch.Generator().manual_seed(0)
    y = torch.randn(10_000, generator=g) * torch.exp(3 * torch.randn(10_000, generator=g))
    x = torch.randn(10_000, generator=g) * torch.exp(3 * torch.randn(10_000, generator=g))
    # axes, diagonals (quadrant boundaries of the |x| >= |y| switch) and the origin
    edge = torch.tensor(
        [
            (0.0, 1.0),
            (0.0, -1.0),
            (1.0, 0.0),
            (-1.0, 0.0),
            (0.0, 0.0),
            (1.0, 1.0),
            (1.0, -1.0),
            (-1.0, 1.0),
            (-1.0, -1.0),
            (1e-30, -1.0),
            (-1e-30, -1.0),
            (3.0, 1e-38),
            (-3.0, 1e-38),
            (2.5, -2.5),
        ]
    )
    y = torch.cat([y, edge[:, 0]])
    x = torch.cat([x, edge[:, 1]])
    torch.testing.assert_close(atan2(y, x), torch.atan2(y, x), atol=1e-6, rtol=0)
    # finite gradients everywhere, including the origin
    yg, xg = y.clone().requires_grad_(), x.clone().requires_grad_()
    atan2(yg, xg).sum().backward()
    assert torch.isfinite(yg.grad).all() and torch.isfinite(xg.grad).all()


@pytest.mark.parametrize("fps", [60.0, 30.0])
def test_phase_recovers_pure_cosine(fps):
    """y = b + a cos(2 pi (phi0 + f t)) -> phi0: the phase advances with time."""
    T = round(fps) + 1
    t = window_times(T, fps)
    g = torch.Generator().manual_seed(1)
    B = 256
    phi0 = torch.rand(B, generator=g)
    f = 0.6 + 3.0 * torch.rand(B, generator=g)  # Hz, not whole cycles per window
    a = 0.1 + 2 * torch.rand(B, 1, generator=g)
    b = torch.randn(B, 1, generator=g)
    y = b + a * torch.cos(2 * math.pi * (phi0[:, None] + f[:, None] * t[None, :]))
    phi = phase_from_signal(y, f, t)
    assert ((phi >= 0) & (phi < 1)).all()
    assert circ_diff(phi, phi0).abs().max() < 1e-3
    # one step later the phase has advanced by f / fps
    y_next = b + a * torch.cos(2 * math.pi * (phi0[:, None] + f[:, None] * (t[None, :] + 1 / fps)))
    adv = circ_diff(phase_from_signal(y_next, f, t), phi)
    torch.testing.assert_close(adv, f / fps, atol=1e-3, rtol=0)
    # the paper's literal sums: same sign, only approximate
    literal = phase_from_signal(y, f, t, least_squares=False)
    assert circ_diff(literal, phi0).abs().mean() < 0.03


def test_decoder_and_encoder_share_the_convention():
    """The decoder's z(t) for phase phi, read back by the phase estimator, gives phi."""
    t = window_times(61, 60.0)
    phase = torch.tensor([0.0, 0.1, 0.37, 0.5, 0.8, 0.99])
    freq = torch.tensor([1.0, 1.3, 2.0, 0.7, 3.1, 1.8])
    A = torch.zeros(6, 1, 2)
    A[:, 0, 0], A[:, 0, 1] = 1.0, 0.5
    z = manifold_curve(A, phase, freq, t)[:, 0]  # (B, T) = cos(.) + 0.5 sin(.)
    # A0 cos(w) + A1 sin(w) = |A| cos(w - atan2(A1, A0))
    offset = math.atan2(0.5, 1.0) / (2 * math.pi)
    got = phase_from_signal(z, freq, t)
    assert circ_diff(got, phase - offset).abs().max() < 1e-3


def test_codebook_is_shared(model):
    codebooks = [n for n, _ in model.named_parameters() if "codebook" in n]
    assert codebooks == ["quantizer.codebook"]
    model.eval()
    for spec in (HUMAN, DOG):
        enc = model.encode(torch.randn(3, spec.n_channels, spec.window_frames()), spec.name)
        assert torch.equal(enc.amplitude.reshape(3, -1), model.codebook[enc.code])
    assert model.codebook.shape == (32, 20)


def test_straight_through_gradient_reaches_encoder(model):
    out = model(torch.randn(8, 63, 61), "human")
    model.zero_grad()
    out.recon_loss.backward()  # recon only: the amplitude MLP is reached only straight-through
    enc = model.encoders["human"]
    assert enc.amp_mlp[0].weight.grad.abs().sum() > 0
    assert enc.conv1.weight.grad.abs().sum() > 0
    assert enc.freq_mlp[0].weight.grad.abs().sum() > 0
    assert model.codebook.grad is None or model.codebook.grad.abs().sum() == 0
    assert model.encoders["dog"].conv1.weight.grad is None


@pytest.mark.parametrize("reach", ["none", "phase", "all"])
def test_the_pose_loss_shapes_only_what_pose_gradient_names(reach):
    torch.manual_seed(0)
    model = VQPAE(VQPAEConfig(pose_gradient=reach), [HUMAN, DOG])
    model(torch.randn(8, 63, 61), "human", torch.randn(8, 63)).pose_loss.backward()
    enc = model.encoders["human"]

    def moved(p):
        return p.grad is not None and p.grad.abs().sum().item() > 0

    # the phase comes from the frequency MLP and the timing convolution; the amplitude
    # from its MLP (straight-through the codebook); both from the first convolution
    assert moved(enc.freq_mlp[0].weight) == (reach != "none")
    assert moved(enc.amp_mlp[0].weight) == (reach == "all")
    assert moved(enc.conv1.weight) == (reach != "none")
    assert model.avg_pose["human"][0].weight.grad.abs().sum() > 0


def test_reinit_unused_codes(model):
    assert model.reinit_unused_codes() == 0  # nothing recorded yet
    model.train()
    model(torch.randn(16, 63, 61), "human")
    model(torch.randn(16, 66, 31), "dog")
    used = model.quantizer.usage > 0
    assert used.sum() >= 1 and used.sum() < 32
    before = model.codebook.detach().clone()
    n = model.reinit_unused_codes(torch.Generator().manual_seed(0))
    after = model.codebook.detach()
    assert n == int((~used).sum())
    assert torch.equal(after[used], before[used])
    assert not torch.isclose(after[~used], before[~used]).all(dim=1).any()
    # reset entries are recent raw encoder outputs
    recent = model.quantizer.recent[:32]
    # exact distances (cdist's matmul form leaves ~1e-4 of rounding on equal rows)
    d = ((after[~used][:, None] - recent[None]) ** 2).sum(-1).min(dim=1).values
    assert (d < 1e-6).all()
    assert model.quantizer.usage.sum() == 0


def test_tiny_overfit_reduces_recon():
    torch.manual_seed(0)
    spec = CharacterSpec("walker", n_channels=12, fps=30, pose_size=12)
    model = VQPAE(VQPAEConfig(), [spec])
    T = spec.window_frames()
    t = window_times(T, spec.fps)
    B = 16
    freq = 1.0 + 2.0 * torch.rand(B, 1, 1)
    phase = torch.rand(B, 1, 1)
    chan_amp = 0.5 + torch.rand(1, spec.n_channels, 1)
    chan_off = torch.rand(1, spec.n_channels, 1)
    x = chan_amp * torch.cos(2 * math.pi * (phase + chan_off + freq * t))  # (B, C, T)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    losses = []
    for step in range(300):
        out = model(x, "walker")
        opt.zero_grad(set_to_none=True)
        out.loss.backward()
        opt.step()
        losses.append(out.recon_loss.item())
        if step % 50 == 49:
            model.reinit_unused_codes()
    assert np.mean(losses[-10:]) < 0.5 * losses[0], (losses[0], losses[-10:])


def test_config_and_checkpoint_round_trip(model, tmp_path):
    cfg = VQPAEConfig(latent_channels=6, codebook_size=8)
    assert VQPAEConfig.from_dict(cfg.asdict()) == cfg
    with pytest.raises(ValueError):
        VQPAEConfig.from_dict({"latent_chanels": 3})
    assert CharacterSpec.from_dict(DOG.asdict()) == DOG
    path = tmp_path / "ckpt.pt"
    torch.save({**model.checkpoint_dict(), "step": 7}, path)
    ckpt = torch.load(path, weights_only=True)
    clone = VQPAE.from_checkpoint_dict(ckpt)
    model.eval()
    clone.eval()
    x = torch.randn(3, 66, 31)
    a, b = model.encode(x, "dog"), clone.encode(x, "dog")
    for u, v in zip(a, b, strict=True):
        torch.testing.assert_close(u, v)


@pytest.mark.parametrize("options", [{}, {"frequency_source": "hidden", "frequency_range": 1.5}])
def test_onnx_export_of_encode_matches_torch(options, tmp_path):
    ort = pytest.importorskip("onnxruntime")
    onnx = pytest.importorskip("onnx")
    torch.manual_seed(0)
    model = VQPAE(VQPAEConfig(**options), [HUMAN, DOG]).eval()
    names = ["phase", "frequency", "amplitude", "code", "manifold"]
    path = tmp_path / "dog.onnx"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter is deprecated
        torch.onnx.export(
            model.encoder_for("dog"),
            (torch.randn(2, 66, 31),),
            str(path),
            dynamo=False,
            opset_version=17,
            input_names=["x"],
            output_names=names,
            dynamic_axes={"x": {0: "batch"}, **{n: {0: "batch"} for n in names}},
        )
    ops = {node.op_type for node in onnx.load(str(path)).graph.node}
    assert "MatMul" in ops and not ops & {"DFT", "Atan2", "Loop", "If"}
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    x = torch.randn(5, 66, 31)  # another batch size than exported with
    got = dict(zip(names, sess.run(None, {"x": x.numpy()}), strict=True))
    with torch.no_grad():
        want = model.encode(x, "dog")._asdict()
    assert np.abs(circ_diff(got["phase"], want["phase"].numpy())).max() < 1e-4
    np.testing.assert_array_equal(got["code"], want["code"].numpy())
    for n in ("frequency", "amplitude", "manifold"):
        np.testing.assert_allclose(got[n], want[n].numpy(), atol=1e-4, rtol=1e-4)


def test_usage_divergence_pulls_characters_onto_shared_entries(model):
    from phasematch.model import usage_divergence

    same = torch.tensor([0.5, 0.5, 0.0, 0.0])
    apart = torch.tensor([0.0, 0.0, 0.5, 0.5])
    assert usage_divergence([same, same.clone()]) < 1e-6
    assert usage_divergence([same, apart]) > 0.6  # ln 2 for disjoint supports
    # as a loss its gradient reaches the encoders' raw amplitudes and the codebook
    q = model.quantizer
    z_dog = torch.randn(16, q.codebook.shape[1], requires_grad=True)
    z_human = (torch.randn(16, q.codebook.shape[1]) + 3.0).requires_grad_()
    loss = usage_divergence([q.soft_usage(z_dog, 10.0), q.soft_usage(z_human, 10.0)])
    loss.backward()
    assert z_dog.grad.abs().sum() > 0 and q.codebook.grad.abs().sum() > 0
    assert torch.allclose(q.soft_usage(z_dog, 10.0).sum(), torch.tensor(1.0))


def test_decoder_adds_the_window_mean_to_a_centred_periodic_part(model):
    """The manifold explains the motion around the window's mean; the mean itself is given
    (no f -> 0 collapse to reconstruct it), and it carries no shape of the stride."""
    dec = model.decoders["dog"]
    amp, phase, freq = torch.randn(2, 10, 2), torch.rand(2), torch.full((2,), 1.5)
    periodic = dec(amp, phase, freq)
    assert periodic.abs().max() > 1e-4
    assert torch.allclose(periodic.mean(dim=-1), torch.zeros(2, 66), atol=1e-5)
    mean = torch.randn(2, 66)
    assert torch.allclose(dec(amp, phase, freq, mean), periodic + mean[:, :, None], atol=1e-6)


def test_config_overrides_from_the_command_line():
    cfg = VQPAEConfig().with_overrides(["share_weight=0", "batch_size=16",
                                        "phase_least_squares=false"])
    assert (cfg.share_weight, cfg.batch_size, cfg.phase_least_squares) == (0.0, 16, False)
    assert VQPAEConfig().share_weight > 0  # the default is untouched
    for bad, says in (("nope=1", "FIELD one of"), ("batch_size=1.5", "takes a int"),
                      ("phase_least_squares=maybe", "takes a bool"), ("share_weight", "FIELD=VALUE")):
        with pytest.raises(ValueError, match=says):
            VQPAEConfig().with_overrides([bad])


def test_speed_anchor_is_in_leg_lengths_per_second_and_trains_the_amplitude(synth_dirs, model):
    from phasematch.database_builder.data import character_arrays
    from phasematch.motion import CharacterData, read_bvh
    from phasematch.motion.skeleton import leg_length

    files = sorted(synth_dirs["quadruped"].glob("*.bvh"))[:2]
    arr = character_arrays(CharacterData.from_motions("quad", [read_bvh(f) for f in files],
                                                      mirror=False))
    speed = arr.body_speed()
    assert speed.shape == (arr.n_frames,) and np.isfinite(speed).all() and (speed >= 0).all()
    # a frame's anchor is log1p of the window's mean root speed over the leg length
    s, n, half = arr.clip_starts[0], arr.clip_lengths[0], arr.window // 2
    i = s + n // 2
    want = np.log1p(arr.root_speed[i - half:i + half + 1].mean() / leg_length(arr.skeleton, arr.info))
    assert speed[i] == pytest.approx(want, rel=1e-5)
    # the loss reaches the encoder through the quantised amplitude (straight through)
    model.zero_grad()
    out = model(torch.randn(8, 63, 61), "human", speed=torch.rand(8))
    assert out.speed_loss is not None
    out.speed_loss.backward()
    assert model.speed_head.weight.grad.abs().sum() > 0
    assert model.encoders["human"].amp_mlp[0].weight.grad.abs().sum() > 0
    # off: no head, no loss, and checkpoints from before the anchor load with it off
    off = VQPAE(VQPAEConfig(speed_weight=0.0), [HUMAN, DOG])
    assert off.speed_head is None
    assert off(torch.randn(4, 63, 61), "human", speed=torch.rand(4)).speed_loss is None
    old = off.checkpoint_dict()
    del old["model_config"]["speed_weight"]
    assert VQPAE.from_checkpoint_dict(old).speed_head is None


def test_a_bounded_frequency_stays_within_its_range_of_the_centroid():
    torch.manual_seed(0)
    model = VQPAE(VQPAEConfig(frequency_source="hidden", frequency_range=1.5), [HUMAN, DOG])
    enc = model.encoders["dog"]
    x = torch.randn(16, 66, 31) * 2.0
    with torch.no_grad():
        enc.freq_mlp[-1].weight.zero_()
        base = enc(x)["frequency"]  # the centroid alone (a correction of x1)
        enc.freq_mlp[-1].bias.fill_(50.0)  # the MLP asks for far more: tanh saturates at 1.5x
        high = enc(x)["frequency"]
        enc.freq_mlp[-1].bias.fill_(-50.0)
        low = enc(x)["frequency"]
    assert (low > enc.min_frequency).all()
    assert (high > base).all()
    # (the softplus floor adds a little near the centroid: ~2%)
    assert torch.allclose(high, 1.5 * base, rtol=0.05)  # no octave jump, whatever the MLP says
    assert (low < base).all() and (low >= base / 1.5 - 1e-4).all()  # and no octave down
    with pytest.raises(ValueError, match="frequency_source"):
        VQPAEConfig(frequency_source="input")


def test_phase_advance_loss_is_the_circular_error_and_trains_the_frequency(synth_dirs):
    from types import SimpleNamespace

    from phasematch.database_builder.data import character_arrays
    from phasematch.database_builder.train import _advance_loss
    from phasematch.motion import CharacterData, read_bvh

    files = sorted(synth_dirs["quadruped"].glob("*.bvh"))[:2]
    arr = character_arrays(CharacterData.from_motions("quad", [read_bvh(f) for f in files],
                                                      mirror=False))
    torch.manual_seed(0)
    config = VQPAEConfig()
    model = VQPAE(config, [CharacterSpec("quad", arr.n_channels, arr.fps, arr.pose_size)])
    clip = arr.frame_clip()
    last = (arr.clip_starts + arr.clip_lengths - 1)[clip]
    pivots = np.array([arr.clip_starts[0] + 40, arr.clip_starts[1] + 80, last[0]])  # last: no later frame
    shift = round(arr.fps * config.advance_seconds)
    later = np.minimum(pivots + shift, last[pivots])
    with torch.no_grad():
        phase2 = model.encoders["quad"](torch.from_numpy(arr.windows(later, frame_clip=clip)))["phase"]
    f = torch.tensor([1.0, 2.0, 3.0])
    dt = torch.from_numpy((later - pivots) / arr.fps).float()
    for offset, want in ((0.0, 0.0), (0.25, 1 / (2 * math.pi ** 2)), (1.0, 0.0)):
        out = SimpleNamespace(phase=phase2 - f * dt - offset, frequency=f)
        got = _advance_loss(model, "quad", arr, pivots, clip, last, out, "cpu")
        assert got.item() == pytest.approx(want, abs=1e-5)  # circular: a whole cycle costs 0
    # through the real encoder, the loss reaches the frequency branch
    x = torch.from_numpy(arr.windows(pivots, frame_clip=clip))
    out = model(x, "quad")
    _advance_loss(model, "quad", arr, pivots, clip, last, out, "cpu").backward()
    assert model.encoders["quad"].freq_mlp[0].weight.grad.abs().sum() > 0


@pytest.fixture(scope="module")
def standing_dirs(tmp_path_factory):
    """Synthetic quadruped walks and trots, each clip standing still for its middle 4 s:
    every joint frozen but for capture noise (the root jitters by 0.05 cm a frame)."""
    from phasematch.motion import Motion, write_bvh
    from phasematch.motion.synthetic import generate_clip

    root = tmp_path_factory.mktemp("standing")
    for c, gait in enumerate(("walk", "trot", "walk", "trot")):
        motion, _ = generate_clip("quadruped", [gait], seed=20 + c, segment_seconds=12)
        n, fps = motion.n_frames, motion.fps
        a, b = n // 2 - round(2 * fps), n // 2 + round(2 * fps)
        rotations, translations = motion.rotations.copy(), motion.translations.copy()
        rotations[a:b], translations[a:b] = rotations[a], translations[a]
        translations[a:b, 0] += np.random.default_rng(c).normal(0.0, 0.05, (b - a, 3))
        write_bvh(Motion(motion.skeleton, fps, rotations, translations, f"stand{c}"),
                  root / f"stand{c}.bvh")
    return root


@pytest.mark.parametrize("still_weight", [1.0, 0.0])
def test_the_stillness_anchor_takes_the_amplitude_of_a_standing_body(standing_dirs,
                                                                     still_weight, tmp_path):
    """Trained on gaits with standing stretches, the windows where the body stands still
    carry a near-zero amplitude (under a fifth of the moving windows') with the anchor's
    stillness half; without it, they keep much more."""
    from phasematch.database_builder.embed import embed_frames
    from phasematch.database_builder.train import TrainConfig, prepare, train

    cfg = TrainConfig(characters={"quad": str(standing_dirs)}, out=str(tmp_path / "m.pt"),
                      epochs=1, steps_per_epoch=300, progress=False, eval_windows=64,
                      mirror=False, model=VQPAEConfig(  # the speed anchor off: it too
                          # pulls a standing body's amplitude down (towards log(1 + 0))
                          still_weight=still_weight, speed_weight=0.0, learning_rate=1e-3))
    torch.manual_seed(0)
    prep = prepare(cfg, log=lambda m: None)
    model = VQPAE.from_checkpoint_dict(train(cfg, prepared=prep, log=lambda m: None))
    arr = prep.arrays["quad"]
    amplitude = np.linalg.norm(embed_frames(model, arr)["amplitude"], axis=-1).mean(1)
    still, stepping = arr.stride == 0, arr.stride > 0
    assert still.sum() > 300 and stepping.sum() > 1000
    ratio = np.median(amplitude[still]) / np.median(amplitude[stepping])
    assert ratio < 0.2 if still_weight else ratio > 0.3, ratio


def test_keep_every_keeps_a_copy_of_every_kth_epochs_checkpoint(synth_dirs, tmp_path):
    """`train --keep-every 2` over 3 epochs keeps epoch 2's checkpoint beside the last one,
    each a complete checkpoint of its own epoch."""
    import subprocess
    import sys

    from phasematch.checkpoint import load_checkpoint

    out = tmp_path / "m.pt"
    run = subprocess.run([sys.executable, "-m", "phasematch", "train", "--character",
                          f"biped={synth_dirs['biped']}", "--epochs", "3", "--steps-per-epoch", "4",
                          "--keep-every", "2", "--quiet", "--set", "batch_size=8", "--out", str(out)],
                         capture_output=True, text=True, timeout=300, check=False)
    assert run.returncode == 0, run.stderr[-2000:]
    assert sorted(p.name for p in tmp_path.glob("*.pt")) == ["m.epoch002.pt", "m.pt"]
    kept, last = load_checkpoint(tmp_path / "m.epoch002.pt"), load_checkpoint(out)
    assert (kept["epoch"], kept["step"], len(kept["metrics"])) == (2, 8, 2)
    assert (last["epoch"], last["step"]) == (3, 12)
    assert any(not torch.equal(kept["model"][k], last["model"][k]) for k in last["model"])


def test_restricted_codes_hold_in_encode_training_checkpoint_and_onnx(tmp_path):
    """restrict_codes keeps a character on the entries named (and already allowed), in
    torch, through a checkpoint and in the exported graph; the others keep theirs."""
    ort = pytest.importorskip("onnxruntime")
    torch.manual_seed(0)
    model = VQPAE(VQPAEConfig(), [HUMAN, DOG]).eval()
    x = torch.randn(64, 63, 61)
    free = model.encode(x, "human").code
    allowed = [2, 5]
    assert not set(free.tolist()) <= set(allowed)  # the restriction has something to do
    model.restrict_codes(allowed, ["human"])
    assert set(model.encode(x, "human").code.tolist()) <= set(allowed)
    model.train()
    assert set(model(x, "human").code.tolist()) <= set(allowed)
    y = torch.randn(64, 66, 31)
    assert not set(model.encode(y, "dog").code.tolist()) <= set(allowed)
    with pytest.raises(ValueError, match="human: no codebook entry left"):
        model.restrict_codes([7], ["human"])  # 7 is not among the entries it may use
    model.eval()
    clone = VQPAE.from_checkpoint_dict(model.checkpoint_dict())
    torch.testing.assert_close(clone.encode(x, "human").code, model.encode(x, "human").code)
    old = model.checkpoint_dict()
    del old["model"]["code_mask"]  # a checkpoint from before masks: every entry allowed
    torch.testing.assert_close(VQPAE.from_checkpoint_dict(old).encode(x, "human").code, free)
    path = tmp_path / "human.onnx"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(model.encoder_for("human"), (x[:2],), str(path), dynamo=False,
                          opset_version=17, input_names=["x"],
                          output_names=["phase", "frequency", "amplitude", "code", "manifold"],
                          dynamic_axes={"x": {0: "batch"}})
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    code = sess.run(["code"], {"x": x.numpy()})[0]
    np.testing.assert_array_equal(code, model.encode(x, "human").code.numpy())

