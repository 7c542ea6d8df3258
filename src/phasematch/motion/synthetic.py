"""Procedural biped and quadruped gaits, written as real BVH with per-frame ground truth.

The project's own data: the real motion capture cannot be shipped, and these clips
have known answers. Each clip is a few gait segments joined by smooth transitions.
Ground truth per frame: gait label, frequency (Hz) and phase (cycles in [0, 1),
0 at the strike of the left foot for bipeds, of the left forefoot for quadrupeds).

Axes: Y up, the character walks along its facing direction, its left is +X when it
faces +Z. Units are centimetres.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from phasematch.motion.bvh import Motion, Skeleton, write_bvh
from phasematch.motion.rotations import quat_from_euler


@dataclass(frozen=True)
class Gait:
    name: str
    frequency: float  # cycles per second (one cycle = one stride of every leg)
    stride: float  # cm per cycle
    hip_swing: float  # degrees
    knee_bend: float  # degrees, peak during swing
    bob: float  # cm of vertical root motion
    offsets: tuple[float, ...]  # per-leg phase offsets (cycles), legs in LEG_ORDER


# Legs: biped (left, right); quadruped (left fore, right fore, left hind, right hind).
BIPED_GAITS = {
    "idle": Gait("idle", 0.4, 0.0, 2.0, 2.0, 0.3, (0.0, 0.5)),
    "walk": Gait("walk", 0.9, 140.0, 22.0, 45.0, 2.0, (0.0, 0.5)),
    "run": Gait("run", 1.4, 240.0, 38.0, 85.0, 5.0, (0.0, 0.5)),
}
QUADRUPED_GAITS = {
    "idle": Gait("idle", 0.5, 0.0, 2.0, 2.0, 0.2, (0.0, 0.5, 0.75, 0.25)),
    "walk": Gait("walk", 1.2, 70.0, 18.0, 35.0, 0.8, (0.0, 0.5, 0.75, 0.25)),
    "trot": Gait("trot", 2.0, 100.0, 24.0, 50.0, 1.5, (0.0, 0.5, 0.5, 0.0)),
    "gallop": Gait("gallop", 2.8, 150.0, 34.0, 70.0, 3.0, (0.0, 0.1, 0.55, 0.65)),
}
GAITS = {"biped": BIPED_GAITS, "quadruped": QUADRUPED_GAITS}
DEFAULT_FPS = {"biped": 30.0, "quadruped": 60.0}


def _skeleton(character: str) -> tuple[Skeleton, list[tuple[str, str, str]], str]:
    """The skeleton, its legs as (upper, lower, foot) joint names, and its spine root."""
    names, parents, offsets = [], [], []
    end_sites: dict[int, np.ndarray] = {}

    def add(name: str, parent: str | None, offset, end=None) -> None:
        names.append(name)
        parents.append(names.index(parent) if parent else -1)
        offsets.append(offset)
        if end is not None:
            end_sites[len(names) - 1] = np.array(end, dtype=float)

    if character == "biped":
        add("Hips", None, [0, 95, 0])
        add("Spine", "Hips", [0, 12, 0])
        add("Chest", "Spine", [0, 18, 0])
        add("Neck", "Chest", [0, 20, 0])
        add("Head", "Neck", [0, 10, 0], end=[0, 18, 0])
        for side, sx in (("Left", 1), ("Right", -1)):
            add(f"{side}Shoulder", "Chest", [sx * 4, 16, 0])
            add(f"{side}Arm", f"{side}Shoulder", [sx * 14, 0, 0])
            add(f"{side}ForeArm", f"{side}Arm", [0, -28, 0])
            add(f"{side}Hand", f"{side}ForeArm", [0, -25, 0], end=[0, -16, 0])
        for side, sx in (("Left", 1), ("Right", -1)):
            add(f"{side}UpLeg", "Hips", [sx * 10, -5, 0])
            add(f"{side}Leg", f"{side}UpLeg", [0, -42, 0])
            add(f"{side}Foot", f"{side}Leg", [0, -42, 0])
            add(f"{side}Toe", f"{side}Foot", [0, -6, 12], end=[0, 0, 6])
        legs = [("LeftUpLeg", "LeftLeg", "LeftFoot"), ("RightUpLeg", "RightLeg", "RightFoot")]
        arms = [("LeftArm", "LeftForeArm"), ("RightArm", "RightForeArm")]
    elif character == "quadruped":
        add("Hips", None, [0, 50, 0])
        add("Spine", "Hips", [0, 2, 15])
        add("Spine1", "Spine", [0, 0, 20])
        add("Neck", "Spine1", [0, 8, 10])
        add("Head", "Neck", [0, 10, 8], end=[0, 0, 14])
        for side, sx in (("Left", 1), ("Right", -1)):
            add(f"{side}Shoulder", "Spine1", [sx * 7, -4, 2])
            add(f"{side}Arm", f"{side}Shoulder", [0, -10, 0])
            add(f"{side}ForeArm", f"{side}Arm", [0, -16, 0])
            add(f"{side}Hand", f"{side}ForeArm", [0, -18, 0], end=[0, -2, 5])
        for side, sx in (("Left", 1), ("Right", -1)):
            add(f"{side}UpLeg", "Hips", [sx * 7, -4, -4])
            add(f"{side}Leg", f"{side}UpLeg", [0, -18, 0])
            add(f"{side}Foot", f"{side}Leg", [0, -22, 0], end=[0, -6, 2])
        add("Tail", "Hips", [0, 2, -8])
        add("Tail1", "Tail", [0, 0, -12], end=[0, 0, -12])
        legs = [("LeftArm", "LeftForeArm", "LeftHand"), ("RightArm", "RightForeArm", "RightHand"),
                ("LeftUpLeg", "LeftLeg", "LeftFoot"), ("RightUpLeg", "RightLeg", "RightFoot")]
        arms = []
    else:
        raise ValueError(f"character must be 'biped' or 'quadruped', not {character!r}")
    root_ch = ("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation")
    joint_ch = ("Zrotation", "Xrotation", "Yrotation")
    skel = Skeleton(names, np.array(parents), np.array(offsets, dtype=float),
                    [root_ch] + [joint_ch] * (len(names) - 1), end_sites)
    return skel, legs, arms  # type: ignore[return-value]


def _schedule(gaits: list[Gait], durations: list[float], transition: float, fps: float,
              rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Per-frame blend weights over the clip's gait segments, and each frame's label."""
    n = round(sum(durations) * fps)
    t = np.arange(n) / fps
    bounds = np.cumsum(durations)[:-1]
    weights = np.zeros((n, len(gaits)))
    weights[:, 0] = 1.0
    for s, b in enumerate(bounds):
        x = np.clip((t - (b - transition / 2)) / transition, 0.0, 1.0)
        x = x * x * (3 - 2 * x)  # smoothstep
        weights[:, s + 1] = x
        weights[:, : s + 1] *= (1 - x)[:, None]
    steady = (np.abs(t[:, None] - bounds[None, :]).min(axis=1) >= transition / 2 if len(bounds)
              else np.ones(n, bool))
    labels = [gaits[int(np.argmax(w))].name if st else "transition" for w, st in zip(weights, steady)]
    return t, weights, labels


def generate_clip(character: str, gait_names: list[str], *, seed: int = 0,
                  segment_seconds: float = 4.0, transition: float = 1.0,
                  fps: float | None = None, cadence: dict[str, float] | None = None,
                  name: str = "clip") -> tuple[Motion, dict]:
    """One clip of the given gait sequence and its ground truth."""
    rng = np.random.default_rng(seed)
    fps = fps or DEFAULT_FPS[character]
    table = GAITS[character]
    unknown = [g for g in gait_names if g not in table]
    if unknown:
        raise ValueError(f"unknown {character} gait {unknown[0]!r}; choose from {', '.join(table)}")
    gaits = []
    for g in gait_names:
        base = table[g]
        freq = (cadence or {}).get(g, base.frequency) * rng.uniform(0.92, 1.08)
        gaits.append(Gait(g, freq, base.stride * rng.uniform(0.9, 1.1),
                          base.hip_swing * rng.uniform(0.9, 1.1),
                          base.knee_bend * rng.uniform(0.9, 1.1), base.bob, base.offsets))
    durations = [segment_seconds * rng.uniform(0.85, 1.15) for _ in gaits]
    t, w, labels = _schedule(gaits, durations, transition, fps, rng)
    n = len(t)

    def blend(attr: str) -> np.ndarray:
        return w @ np.array([getattr(g, attr) for g in gaits])

    freq = blend("frequency")
    phase = np.concatenate([[0.0], np.cumsum(freq[:-1] / fps)]) + rng.uniform(0, 1)
    speed = blend("stride") * freq  # cm/s
    swing, knee, bob = blend("hip_swing"), blend("knee_bend"), blend("bob")
    leg_offsets = w @ np.array([g.offsets for g in gaits])  # (n, legs)

    skel, legs, arms = _skeleton(character)
    euler = np.zeros((n, skel.n_joints, 3))  # Z, X, Y angles in degrees per joint
    heading = rng.uniform(-180, 180) + np.cumsum(rng.normal(0, 0.02, n))  # slight wander, degrees
    yaw = np.radians(heading)
    direction = np.stack([np.sin(yaw), np.zeros(n), np.cos(yaw)], 1)
    root = np.cumsum(direction * (speed / fps)[:, None], axis=0)
    root[:, 1] = skel.offsets[0, 1] + bob * np.cos(4 * np.pi * phase) - 0.3 * bob
    translations = np.broadcast_to(skel.offsets, (n, skel.n_joints, 3)).copy()
    translations[:, 0] = root
    euler[:, 0, 2] = heading
    euler[:, 0, 0] = 2.0 * np.sin(2 * np.pi * phase) * np.minimum(1.0, swing / 20)  # roll sway
    noise = rng.normal(0, 0.3, (n, skel.n_joints, 3))
    for leg, (upper, lower, _foot) in enumerate(legs):
        leg_phase = phase - leg_offsets[:, leg]  # phase 0 of the leg = its strike
        u, k = skel.index(upper), skel.index(lower)
        # Forward-most at the strike (phase 0), swinging back through stance.
        euler[:, u, 1] = -swing * np.cos(2 * np.pi * leg_phase)
        frac = np.mod(leg_phase, 1.0)
        in_swing = frac > 0.6
        euler[:, k, 1] = np.where(in_swing, knee * np.sin(np.pi * (frac - 0.6) / 0.4), 0.0) + 3.0
    for arm, (upper, lower) in enumerate(arms):  # biped arms swing against the legs
        euler[:, skel.index(upper), 1] = 0.6 * swing * np.cos(2 * np.pi * (phase - 0.5 * arm))
        euler[:, skel.index(lower), 1] = -10.0 - 0.3 * swing
    if character == "quadruped":
        tail = skel.index("Tail")
        euler[:, tail, 2] = 15 * np.sin(2 * np.pi * phase)
    euler[:, 1:] += noise[:, 1:] * np.minimum(1.0, swing / 10)[:, None, None]
    rotations = np.empty((n, skel.n_joints, 4))
    for j in range(skel.n_joints):
        # Channel order Z X Y: the Euler triple is stored as (Z, X, Y).
        rotations[:, j] = quat_from_euler(euler[:, j], "ZXY")
    motion = Motion(skel, fps, rotations, translations, name)
    truth = {
        "fps": fps,
        "character": character,
        "gait": labels,
        "frequency": freq.round(6).tolist(),
        "phase": np.mod(phase, 1.0).round(6).tolist(),
        "speed": speed.round(4).tolist(),
    }
    return motion, truth


def write_dataset(out_dir: str | os.PathLike, character: str = "biped", *, clips: int = 6,
                  seed: int = 0, segment_seconds: float = 4.0, fps: float | None = None) -> list[Path]:
    """Write `clips` synthetic clips (BVH + `.truth.json`) covering every gait of the character."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    names = list(GAITS[character])
    rng = np.random.default_rng(seed)
    written = []
    for c in range(clips):
        first = names[c % len(names)]
        others = [g for g in names if g != first]
        sequence = [first] + list(rng.choice(others, size=2, replace=False))
        stem = f"synth-{character}_{'-'.join(sequence)}_{c:03d}"
        motion, truth = generate_clip(character, sequence, seed=seed * 1000 + c,
                                      segment_seconds=segment_seconds, fps=fps, name=stem)
        path = out / f"{stem}.bvh"
        write_bvh(motion, path)
        (out / f"{stem}.truth.json").write_text(json.dumps(truth))
        written.append(path)
    return written


def read_truth(bvh_path: str | os.PathLike) -> dict:
    """The ground truth written beside a synthetic clip."""
    p = Path(bvh_path)
    return json.loads(p.with_name(p.stem + ".truth.json").read_text())
