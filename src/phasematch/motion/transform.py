"""Editing whole clips: left/right mirroring and resampling to another frame rate."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from phasematch.motion.bvh import Motion, Skeleton
from phasematch.motion.rotations import (
    quat_conj,
    quat_from_matrix,
    quat_mul,
    quat_rotate,
    quat_slerp,
)
from phasematch.motion.skeleton import SkeletonInfo

# ---------------------------------------------------------------- mirroring


def _rest_subtree(skel: Skeleton, j: int) -> list[tuple[tuple, np.ndarray]]:
    """Rest-pose vectors from joint j to each descendant and end site, keyed by path."""
    out = []

    def walk(k: int, key: tuple, base: np.ndarray) -> None:
        for c in skel.children(k):
            pos = base + skel.offsets[c]
            out.append((key + (c,), pos))
            walk(c, key + (c,), pos)
        if k in skel.end_sites:
            out.append((key + ("end",), base + skel.end_sites[k]))

    walk(j, (j,), np.zeros(3))
    return out


def _rotation_between(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Rotation matrix R with R x ~ y for point sets x, y (n, 3), the minimal one if rank 1."""
    if len(x) == 0:
        return np.eye(3)
    h = y.T @ x
    u, s, vt = np.linalg.svd(h)
    if s[0] < 1e-9:
        return np.eye(3)
    if s[1] > 1e-6 * s[0]:
        d = np.sign(np.linalg.det(u @ vt)) or 1.0
        return u @ np.diag([1.0, 1.0, d]) @ vt
    # Collinear: the smallest rotation taking the main direction of x onto that of y.
    a = x[np.argmax(np.linalg.norm(x, axis=1))]
    b = y[np.argmax(np.linalg.norm(y, axis=1))]
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    if c < -1 + 1e-9:  # opposite: half turn about any axis perpendicular to a
        axis = np.cross(a, [1.0, 0, 0])
        if np.linalg.norm(axis) < 1e-6:
            axis = np.cross(a, [0, 1.0, 0])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


def _reflect_quat(q: np.ndarray, axis: int) -> np.ndarray:
    """M R M for the reflection M across the plane whose normal is `axis`."""
    sign = -np.ones(4)
    sign[0] = 1.0
    sign[1 + axis] = 1.0
    return q * sign


class Mirror:
    """Left/right mirroring of clips of one skeleton, by joint-name pairs.

    Global positions are reflected across a vertical plane and the joints of each
    pair swap roles. Rotations get a per-joint rest correction so that skeletons
    whose rest pose is not symmetric in the file's axes (the human data's limbs
    point along +X on one side and -X on the other) still mirror exactly.
    """

    def __init__(self, skeleton: Skeleton, info: SkeletonInfo):
        self.skeleton = skeleton
        self.partner = info.mirror_map(skeleton.n_joints)
        for j, p in enumerate(skeleton.parents):
            if p >= 0 and skeleton.parents[self.partner[j]] != self.partner[p]:
                raise ValueError(
                    f"joints {skeleton.names[j]!r} and {skeleton.names[self.partner[j]]!r} "
                    "are paired but their parents are not mirror partners")
        best = None
        for axis in (a for a in range(3) if a != info.up_axis):
            corr = self._corrections(axis)
            angle = sum(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1)) for r in corr)
            if best is None or angle < best[0] - 1e-9:
                best = (angle, axis, corr)
        _, self.axis, corrections = best
        self.correction = quat_from_matrix(np.stack(corrections))  # (J, 4)
        self.reflect = np.ones(3)
        self.reflect[self.axis] = -1.0

    def _corrections(self, axis: int) -> list[np.ndarray]:
        skel = self.skeleton
        m = np.ones(3)
        m[axis] = -1.0
        out = []
        for j in range(skel.n_joints):
            src = dict(_rest_subtree(skel, j))
            dst = dict(_rest_subtree(skel, int(self.partner[j])))
            keys, x, y = [], [], []
            for key, vec in src.items():
                mkey = tuple(k if k == "end" else int(self.partner[k]) for k in key)
                if mkey in dst:
                    keys.append(key)
                    x.append(dst[mkey])
                    y.append(m * vec)
            out.append(_rotation_between(np.array(x).reshape(-1, 3), np.array(y).reshape(-1, 3)))
        return out

    def __call__(self, motion: Motion) -> Motion:
        skel = self.skeleton
        grot, _ = motion.global_transforms()
        new_grot = np.empty_like(grot)
        new_trans = np.empty_like(motion.translations)
        for j in range(skel.n_joints):
            k = self.partner[j]
            new_grot[:, k] = quat_mul(_reflect_quat(grot[:, j], self.axis), self.correction[j])
            p = skel.parents[j]
            t = motion.translations[:, j] * self.reflect
            if p >= 0:
                t = quat_rotate(quat_conj(self.correction[p]), t)
            new_trans[:, k] = t
        new_rot = np.empty_like(new_grot)
        for k, p in enumerate(skel.parents):
            new_rot[:, k] = new_grot[:, k] if p < 0 else quat_mul(quat_conj(new_grot[:, p]), new_grot[:, k])
        return replace(motion, rotations=new_rot, translations=new_trans,
                       name=f"{motion.name}_mirror")

    def positions(self, positions: np.ndarray) -> np.ndarray:
        """Mirror global positions (F, J, 3) directly (what the features see)."""
        return (positions * self.reflect)[:, np.argsort(self.partner)]


# ---------------------------------------------------------------- resampling


def resample(motion: Motion, fps: float) -> Motion:
    """Resample to `fps`: linear for translations, quaternion slerp for rotations."""
    if abs(fps - motion.fps) < 1e-9:
        return motion
    n = int(np.floor((motion.n_frames - 1) * fps / motion.fps + 1e-9)) + 1
    frames = np.arange(n) * (motion.fps / fps)  # fractional source frames
    return replace(sample_frames(motion, frames), fps=float(fps))


def sample_frames(motion: Motion, frames: np.ndarray) -> Motion:
    """The motion at fractional frame indices (clamped to the clip), interpolated."""
    u = np.clip(np.asarray(frames, dtype=np.float64), 0, motion.n_frames - 1)
    lo = np.minimum(np.floor(u).astype(int), motion.n_frames - 1)
    hi = np.minimum(lo + 1, motion.n_frames - 1)
    t = u - lo
    trans = motion.translations[lo] * (1 - t[:, None, None]) + motion.translations[hi] * t[:, None, None]
    rot = quat_slerp(motion.rotations[lo], motion.rotations[hi],
                     np.repeat(t[:, None], motion.skeleton.n_joints, 1))
    return replace(motion, rotations=rot, translations=trans)
