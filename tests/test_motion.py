"""BVH I/O, kinematics, skeleton detection, mirroring, resampling and features."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from phasematch.motion import (
    BVHError,
    CharacterData,
    Mirror,
    Normalizer,
    compute_features,
    detect,
    load_folder,
    parse_bvh,
    read_bvh,
    resample,
    write_bvh,
)
from phasematch.motion.rotations import euler_from_quat, quat_from_euler, quat_to_matrix
from phasematch.motion.synthetic import generate_clip, read_truth

SMALL_BVH = """HIERARCHY
ROOT Hips
{
\tOFFSET 0 90 0
\tCHANNELS 6 Xposition Yposition Zposition Yrotation Xrotation Zrotation
\tJOINT LeftLeg
\t{
\t\tOFFSET 10 -5 0
\t\tCHANNELS 3 Xrotation Zrotation Yrotation
\t\tEnd Site
\t\t{
\t\t\tOFFSET 0 -80 0
\t\t}
\t}
\tJOINT RightLeg
\t{
\t\tOFFSET -10 -5 0
\t\tCHANNELS 3 Zrotation Yrotation Xrotation
\t\tEnd Site
\t\t{
\t\t\tOFFSET 0 -80 0
\t\t}
\t}
}
MOTION
Frames: 3
Frame Time: 0.0333333
0 90 0 10 20 30 5 6 7 8 9 10
1 90 2 15 25 35 6 7 8 9 10 11
2 90 4 20 30 40 7 8 9 10 11 12
"""


def _fk_scipy(motion, path) -> np.ndarray:
    """Independent FK: Euler channels re-read from the file, rotations by scipy."""
    text = path.read_text()
    body = text[text.index("Frame Time"):].splitlines()[1:]
    values = np.array([[float(v) for v in line.split()] for line in body if line.strip()])
    skel = motion.skeleton
    col = 0
    rots, trans = [], []
    for j, chans in enumerate(skel.channels):
        block = values[:, col:col + len(chans)]
        col += len(chans)
        order = "".join(c[0] for c in chans if c.endswith("rotation"))
        angles = block[:, [n for n, c in enumerate(chans) if c.endswith("rotation")]]
        rots.append(Rotation.from_euler(order.upper(), angles, degrees=True))
        t = np.tile(skel.offsets[j], (len(values), 1))
        for n, c in enumerate(chans):
            if c.endswith("position"):
                t[:, "XYZ".index(c[0])] = block[:, n]
        trans.append(t)
    grot, gpos = [None] * skel.n_joints, np.zeros((len(values), skel.n_joints, 3))
    for j, p in enumerate(skel.parents):
        if p < 0:
            grot[j], gpos[:, j] = rots[j], trans[j]
        else:
            grot[j] = grot[p] * rots[j]
            gpos[:, j] = gpos[:, p] + grot[p].apply(trans[j])
    return gpos


@pytest.mark.parametrize("character", ["dog", "human"])
def test_forward_kinematics_matches_scipy_on_real_clips(character, request):
    folder = request.getfixturevalue(f"{character}_dir")
    path = sorted(folder.glob("*.bvh"))[3]
    motion = read_bvh(path)
    ours = motion.global_positions()
    assert np.abs(ours - _fk_scipy(motion, path)).max() < 1e-6


def test_parser_handles_any_channel_order_tabs_and_crlf():
    lf = parse_bvh(SMALL_BVH)
    crlf = parse_bvh(SMALL_BVH.replace("\n", "\r\n").replace("\t", "  "))
    assert lf.skeleton.names == ["Hips", "LeftLeg", "RightLeg"]
    assert lf.fps == 30.0 and lf.n_frames == 3
    assert set(lf.skeleton.end_sites) == {1, 2}
    np.testing.assert_allclose(lf.rotations, crlf.rotations)
    # RightLeg's channels are Z Y X: its rotation is Rz(8) Ry(9) Rx(10) for frame 0.
    expected = Rotation.from_euler("ZYX", [8, 9, 10], degrees=True).as_matrix()
    np.testing.assert_allclose(quat_to_matrix(lf.rotations[0, 2]), expected, atol=1e-12)


@pytest.mark.parametrize("order", ["XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"])
def test_euler_round_trip_every_order(order):
    rng = np.random.default_rng(0)
    angles = rng.uniform(-180, 180, (500, 3))
    angles[:, 1] = rng.uniform(-89, 89, 500)
    q = quat_from_euler(angles, order)
    back = quat_from_euler(euler_from_quat(q, order), order)
    assert np.abs(np.abs(np.sum(q * back, -1)) - 1).max() < 1e-10
    ref = Rotation.from_euler(order, angles, degrees=True).as_matrix()
    np.testing.assert_allclose(quat_to_matrix(q), ref, atol=1e-10)


def _assert_same_motion(a, b, tol=1e-4):
    assert a.skeleton.names == b.skeleton.names
    assert a.n_frames == b.n_frames and abs(a.fps - b.fps) < 1e-6
    dots = np.abs(np.sum(a.rotations * b.rotations, -1))
    assert np.abs(1 - dots).max() < tol
    assert np.abs(a.global_positions() - b.global_positions()).max() < tol


def test_writer_round_trip_on_real_clips(dog_dir, human_dir, tmp_path):
    for folder in (dog_dir, human_dir):
        motion = read_bvh(min(folder.glob("*.bvh")))
        write_bvh(motion, tmp_path / "out.bvh")
        _assert_same_motion(motion, read_bvh(tmp_path / "out.bvh"))


def test_writer_round_trip_on_synthetic_clips(tmp_path):
    for character in ("biped", "quadruped"):
        motion, _ = generate_clip(character, ["walk", "run" if character == "biped" else "gallop"])
        write_bvh(motion, tmp_path / "s.bvh")
        _assert_same_motion(motion, read_bvh(tmp_path / "s.bvh"))


@pytest.mark.parametrize("character", ["dog", "human"])
def test_mirroring_twice_is_identity_on_real_clips(character, request):
    folder = request.getfixturevalue(f"{character}_dir")
    motion = read_bvh(sorted(folder.glob("*.bvh"))[1])
    info = detect(motion)
    mirror = Mirror(motion.skeleton, info)
    once = mirror(motion)
    np.testing.assert_allclose(once.global_positions(), mirror.positions(motion.global_positions()),
                               atol=1e-6)
    _assert_same_motion(motion, mirror(once), tol=1e-8)


def test_mirrored_walk_leads_with_the_other_foot():
    motion, truth = generate_clip("biped", ["walk"], segment_seconds=6)
    info = detect(motion)
    left, right = (motion.skeleton.index(n) for n in ("LeftToe", "RightToe"))
    pos = motion.global_positions()
    mirrored = Mirror(motion.skeleton, info)(motion).global_positions()
    # The mirrored right foot does what the original left foot did (heights are unchanged).
    np.testing.assert_allclose(mirrored[:, right, 1], pos[:, left, 1], atol=1e-6)
    # Original: the left foot is forward at phase 0 (its strike); mirrored: the right one is.
    feats = compute_features(pos, info, motion.skeleton.parents, motion.fps)
    mfeats = compute_features(mirrored, info, motion.skeleton.parents, motion.fps)
    strikes = np.flatnonzero(np.abs(((np.array(truth["phase"]) + 0.5) % 1) - 0.5) < 0.02)
    fwd = feats.local_positions[strikes]
    mfwd = mfeats.local_positions[strikes]
    assert np.all(fwd[:, left, 2] > fwd[:, right, 2])
    assert np.all(mfwd[:, right, 2] > mfwd[:, left, 2])


def test_resampling_30_to_60_fps_keeps_poses():
    motion, _ = generate_clip("biped", ["walk"], fps=30, segment_seconds=3)
    up = resample(motion, 60)
    assert up.fps == 60 and up.n_frames == 2 * motion.n_frames - 1
    # Even frames of the 60 fps clip are the 30 fps frames.
    np.testing.assert_allclose(up.global_positions()[::2], motion.global_positions(), atol=1e-9)
    back = resample(up, 30)
    _assert_same_motion(motion, back, tol=1e-9)
    # Odd frames lie between their neighbours (slerp halfway): angle to each is equal.
    q0, q1, qm = motion.rotations[:-1], motion.rotations[1:], up.rotations[1::2]
    a0 = np.abs(np.sum(q0 * qm, -1))
    a1 = np.abs(np.sum(q1 * qm, -1))
    np.testing.assert_allclose(a0, a1, atol=1e-9)


def test_synthetic_phase_advances_by_frequency_over_fps():
    for character in ("biped", "quadruped"):
        motion, truth = generate_clip(character, ["walk", "run" if character == "biped" else "trot"])
        phase, freq = np.array(truth["phase"]), np.array(truth["frequency"])
        step = np.mod(np.diff(phase), 1.0)
        np.testing.assert_allclose(step, freq[:-1] / motion.fps, atol=1e-5)
        assert len(truth["gait"]) == motion.n_frames


def test_synthetic_clips_are_deterministic_per_seed(synth_dirs):
    from phasematch.motion.synthetic import write_dataset

    first = next(synth_dirs["biped"].glob("*_000.bvh"))
    again = write_dataset(first.parent.parent / "again", "biped", clips=1, seed=7)[0]
    assert again.read_text() == first.read_text()
    assert read_truth(first)["gait"][0] == "idle"


def test_synthetic_walk_is_slower_than_run(synth_dirs):
    data = CharacterData.load("biped", synth_dirs["biped"])
    speeds: dict[str, list[float]] = {}
    for clip in data.clips:
        truth = read_truth(synth_dirs["biped"] / f"{clip.name}.bvh")
        for gait, s in zip(truth["gait"], clip.features.root_speed):
            speeds.setdefault(gait, []).append(s)
    assert np.median(speeds["idle"]) < np.median(speeds["walk"]) < np.median(speeds["run"])


@pytest.mark.parametrize("character", ["dog", "human"])
def test_facing_agrees_with_travel_on_straight_walks(character, request):
    folder = request.getfixturevalue(f"{character}_dir")
    files = sorted(folder.glob("dataset-2_walk_*.bvh"))[:8] if character == "human" else None
    data = CharacterData.from_motions(character, [read_bvh(f) for f in files]) if files \
        else CharacterData.load(character, folder)
    angles = []
    for clip in data.clips:
        f = clip.features
        vel = np.gradient(f.root_position, axis=0) * f.fps
        speed = np.linalg.norm(vel, axis=1)
        # Straight walking: moving at 60 cm/s or more and turning less than 20 degrees/s.
        sel = (speed > 60) & (np.abs(f.turning_rate) < np.radians(20))
        cos = np.sum(vel[sel] * f.facing[sel], 1) / speed[sel]
        angles.append(np.degrees(np.arccos(np.clip(cos, -1, 1))))
    angles = np.concatenate(angles)
    assert len(angles) > 500
    assert angles.mean() < 20


def test_real_skeletons_are_detected(dog_dir, human_dir):
    dog = CharacterData.load("dog", dog_dir)
    assert dog.skeleton.n_joints == 21 and dog.fps == 60
    assert dog.skeleton.names[dog.info.root] == "Hips"
    assert sorted(dog.skeleton.names[f] for f in dog.info.feet) == \
        ["LeftFoot", "LeftHand", "RightFoot", "RightHand"]
    human_files = sorted(human_dir.glob("dataset-1_walk_*.bvh"))[:4]
    human = CharacterData.from_motions("human", [read_bvh(f) for f in human_files])
    assert human.skeleton.n_joints == 22 and human.fps == 30
    assert human.skeleton.names[0] == "joint_Root"
    # The file's ROOT stays at the origin; the character frame follows the hips.
    assert human.skeleton.names[human.info.root] == "Hips"
    assert sorted(human.skeleton.names[f] for f in human.info.feet) == ["Toes_L", "Toes_R"]
    assert ("Shoulder_L", "Shoulder_R") in [(human.skeleton.names[a], human.skeleton.names[b])
                                            for a, b in human.info.pairs]


def test_skeleton_without_pairs_says_what_to_configure():
    text = SMALL_BVH.replace("LeftLeg", "LegA").replace("RightLeg", "LegB")
    with pytest.raises(ValueError, match="pairs"):
        detect(parse_bvh(text))


def test_static_channels_stay_finite_after_normalisation(tmp_path):
    rng = np.random.default_rng(0)
    x = rng.normal(size=(100, 6))
    x[:, 2] = 5.0  # a joint that never moves
    norm = Normalizer.fit([x])
    y = norm.apply(x)
    assert np.isfinite(y).all() and np.abs(y[:, 2]).max() == 0
    norm.save(tmp_path / "n.npz")
    back = Normalizer.load(tmp_path / "n.npz")
    np.testing.assert_array_equal(back.std, norm.std)
    np.testing.assert_array_equal(Normalizer.from_dict(json.loads(json.dumps(norm.to_dict()))).mean,
                                  norm.mean)


def test_human_static_root_has_no_nan_features(human_dir):
    data = CharacterData.from_motions("human", [read_bvh(min(human_dir.glob("*.bvh")))])
    vel = data.clips[0].features.velocities
    norm = Normalizer.fit([vel])
    assert np.isfinite(norm.apply(vel)).all()


# ---------------------------------------------------------------- bad input

BAD_CASES = {
    "truncated": (lambda s: s[: s.index("MOTION") - 20], "truncated"),
    "wrong value count": (lambda s: s.replace("1 90 2 15 25 35 6 7 8 9 10 11", "1 90 2 15 25"), "line 29"),
    "non-numeric": (lambda s: s.replace("1 90 2 15", "1 90 abc 15"), "abc"),
    "no motion": (lambda s: s[: s.index("MOTION")], "MOTION"),
    "zero frames": (lambda s: s.replace("Frames: 3", "Frames: 0"), "zero frames"),
    "duplicate joint": (lambda s: s.replace("RightLeg", "LeftLeg"), "duplicate joint"),
    "nan": (lambda s: s.replace("1 90 2 15", "1 nan 2 15"), "NaN"),
    "inf": (lambda s: s.replace("1 90 2 15", "1 inf 2 15"), "line 29"),
    "missing frames": (lambda s: s.replace("Frames: 3", "Frames: 5"), "truncated"),
}


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_bvh_raises_bvherror_naming_file_and_line(case, tmp_path):
    edit, fragment = BAD_CASES[case]
    path = tmp_path / f"{case.replace(' ', '_')}.bvh"
    path.write_text(edit(SMALL_BVH))
    with pytest.raises(BVHError) as err:
        read_bvh(path)
    message = str(err.value)
    assert str(path) in message
    assert fragment in message


def test_bad_value_count_names_its_line(tmp_path):
    path = tmp_path / "bad.bvh"
    path.write_text(SMALL_BVH.replace("1 90 2 15 25 35 6 7 8 9 10 11", "1 90 2 15 25"))
    with pytest.raises(BVHError) as err:
        read_bvh(path)
    assert err.value.line == 29 and "5 values, expected 12" in str(err.value)


def test_folder_with_bad_files_reports_each_and_skips_only_when_asked(tmp_path):
    (tmp_path / "good.bvh").write_text(SMALL_BVH)
    (tmp_path / "bad1.bvh").write_text(SMALL_BVH.replace("Frames: 3", "Frames: 0"))
    (tmp_path / "bad2.bvh").write_text(SMALL_BVH.replace("1 90 2", "1 x 2"))
    with pytest.raises(BVHError) as err:
        load_folder(tmp_path)
    assert "bad1.bvh" in str(err.value) and "bad2.bvh" in str(err.value)
    clips = load_folder(tmp_path, on_error="skip")
    assert [c.name for c in clips] == ["good"]
    assert sorted(e.path.rsplit("/", 1)[-1] for e in clips.errors) == ["bad1.bvh", "bad2.bvh"]


def test_empty_folder_is_a_clear_error(tmp_path):
    with pytest.raises(BVHError, match="no .bvh files"):
        load_folder(tmp_path)


# ---------------------------------------------------------------- command line


def _run_cli(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "phasematch.cli", *args],
                          capture_output=True, check=False, text=True, timeout=120)


def test_inspect_json_on_real_folders(dog_dir, human_dir):
    dog = json.loads(_run_cli("inspect", str(dog_dir), "--json").stdout)
    assert len(dog["clips"]) == 40 and dog["total_frames"] == 86634 and dog["fps"] == 60
    assert dog["root"] == "Hips" and len(dog["feet"]) == 4
    human = json.loads(_run_cli("inspect", str(human_dir), "--json").stdout)
    assert len(human["clips"]) == 425 and human["total_frames"] == 70779 and human["fps"] == 30
    assert human["bvh_root"] == "joint_Root" and human["root"] == "Hips"
    assert ["Foot_L", "Foot_R"] in human["pairs"]


def test_synth_then_inspect(tmp_path):
    out = tmp_path / "quad"
    assert _run_cli("synth", str(out), "--character", "quadruped", "--clips", "2").returncode == 0
    report = json.loads(_run_cli("inspect", str(out), "--json").stdout)
    assert len(report["clips"]) == 2 and report["fps"] == 60 and len(report["feet"]) == 4
    assert len(list(out.glob("*.truth.json"))) == 2


def test_inspect_bad_file_exits_with_message(tmp_path):
    path = tmp_path / "broken.bvh"
    path.write_text(SMALL_BVH.replace("Frames: 3", "Frames: 0"))
    result = _run_cli("inspect", str(path))
    assert result.returncode == 2 and "broken.bvh" in result.stderr and "zero frames" in result.stderr


def test_window_features_of_a_batch_equal_those_of_each_window(synth_dirs):
    """The server computes the velocities of the requests waiting together, frames first
    and the batch second: each must equal its window's own (and compute_features')."""
    from phasematch.motion.features import compute_features, local_velocities, root_speed

    data = CharacterData.load("biped", synth_dirs["biped"])
    motion = read_bvh(min(synth_dirs["biped"].glob("*.bvh")))
    pos, info, parents = motion.global_positions(), data.info, data.skeleton.parents
    windows = [pos[s:s + 33] for s in range(0, 200, 20)]
    batch = np.stack(windows, axis=1)  # (F, B, J, 3)
    vel, speed = local_velocities(batch, info, parents, 30.0), root_speed(batch, info, 30.0)
    assert vel.shape == batch.shape and speed.shape == batch.shape[:2]
    for b, w in enumerate(windows):
        np.testing.assert_allclose(vel[:, b], local_velocities(w, info, parents, 30.0),
                                   rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(speed[:, b], root_speed(w, info, 30.0), rtol=1e-12)
    whole = compute_features(pos[:33], info, parents, 30.0)
    np.testing.assert_array_equal(local_velocities(pos[:33], info, parents, 30.0)
                                  .astype(np.float32), whole.velocities)


@pytest.mark.parametrize("character", ["biped", "quadruped"])
def test_window_velocities_equal_local_velocities(synth_dirs, character):
    """The server's matrix form of the network input: the last `window` frames of
    local_velocities, for tails of a window and up to two more frames, one or a batch."""
    from phasematch.motion.features import WindowVelocities, local_velocities, root_speed

    data = CharacterData.load(character, synth_dirs[character])
    motion = read_bvh(min(synth_dirs[character].glob("*.bvh")))
    pos, info, parents = motion.global_positions(), data.info, data.skeleton.parents
    fps, window = motion.fps, 31
    for n_frames in (window, window + 1, window + 2):
        velocities = WindowVelocities(info, parents, pos.shape[1], fps, n_frames, window)
        tails = [pos[s:s + n_frames] for s in range(0, 150, 30)]
        for tail in tails:
            want = local_velocities(tail, info, parents, fps)[-window:]
            np.testing.assert_allclose(velocities(tail), want, rtol=1e-9,
                                       atol=1e-9 * np.abs(want).max())
        batch = np.stack(tails, axis=1)  # (F, B, J, 3)
        want = local_velocities(batch, info, parents, fps)[-window:]
        np.testing.assert_allclose(velocities(batch), want, rtol=1e-9,
                                   atol=1e-9 * np.abs(want).max())
        # the encoder's layout (B, 3J, window) float32, and the window's mean root speed
        windows, speed = velocities.network_input(batch, info.root)
        assert windows.shape == (len(tails), 3 * pos.shape[1], window)
        assert windows.dtype == np.float32 and windows.flags.c_contiguous
        np.testing.assert_allclose(windows, want.reshape(window, len(tails), -1).transpose(1, 2, 0),
                                   rtol=1e-6, atol=1e-6 * np.abs(want).max())
        np.testing.assert_allclose(speed, root_speed(batch, info, fps)[-window:].mean(0),
                                   rtol=1e-9)
    with pytest.raises(ValueError, match="expected 33 frames, got 32"):
        velocities(pos[:32])
