"""What a skeleton's joints mean: root, left/right pairs, feet, up axis.

Detected from joint names and from the motion itself, overridable by the caller
(`SkeletonInfo` is a plain dataclass). A skeleton where detection fails gets an
error saying which field to configure.
"""

from __future__ import annotations

import re
from dataclasses import asdict, dataclass

import numpy as np

from phasematch.motion.bvh import Motion, Skeleton

# (left pattern, right pattern) pairs; each is tried as a whole-token substitution.
_SIDE_PATTERNS = [
    (r"Left", "Right"),
    (r"left", "right"),
    (r"LEFT", "RIGHT"),
    (r"(?<=_)L$", "R"),
    (r"(?<=\.)L$", "R"),
    (r"(?<=_)l$", "r"),
    (r"(?<=\.)l$", "r"),
    (r"^L(?=_)", "R"),
    (r"^l(?=_)", "r"),
    (r"(?<=_)L(?=_)", "R"),
    (r"^L(?=[A-Z])", "R"),
]


class SkeletonError(ValueError):
    """Detection of root, pairs or feet failed; the message names what to configure."""


@dataclass
class SkeletonInfo:
    root: int  # the joint whose ground projection is the character's position
    pairs: list[tuple[int, int]]  # (left, right) joint indices
    feet: list[int]  # joints whose ground contacts define footfalls, left ones first
    up_axis: int = 1  # 0, 1 or 2 (BVH is Y-up by convention)

    def mirror_map(self, n_joints: int) -> np.ndarray:
        """For each joint, the index of its mirror partner (itself for centre joints)."""
        m = np.arange(n_joints)
        for a, b in self.pairs:
            m[a], m[b] = b, a
        return m

    def to_dict(self, skeleton: Skeleton) -> dict:
        d = asdict(self)
        d["root_name"] = skeleton.names[self.root]
        d["pair_names"] = [[skeleton.names[a], skeleton.names[b]] for a, b in self.pairs]
        d["feet_names"] = [skeleton.names[f] for f in self.feet]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> SkeletonInfo:
        return cls(root=int(d["root"]), pairs=[(int(a), int(b)) for a, b in d["pairs"]],
                   feet=[int(f) for f in d["feet"]], up_axis=int(d.get("up_axis", 1)))


def leg_length(skeleton: Skeleton, info: SkeletonInfo) -> float:
    """Mean bone-chain length from the character root to each foot (the body's size)."""
    lengths = []
    for foot in info.feet:
        j, total = int(foot), 0.0
        while j >= 0 and j != info.root:
            total += float(np.linalg.norm(skeleton.offsets[j]))
            j = int(skeleton.parents[j])
        lengths.append(total)
    return float(np.mean(lengths)) if lengths else 1.0


def find_pairs(names: list[str]) -> list[tuple[int, int]]:
    """Left/right joint pairs by name: Left/Right, _L/_R, .L/.R, l_/r_ and similar."""
    index = {n: i for i, n in enumerate(names)}
    pairs = []
    for i, name in enumerate(names):
        for left, right in _SIDE_PATTERNS:
            if re.search(left, name):
                partner = re.sub(left, right, name, count=1)
                if partner in index and partner != name:
                    pairs.append((i, index[partner]))
                    break
    return pairs


def _ancestors(parents: np.ndarray, j: int) -> list[int]:
    chain = []
    while j >= 0:
        chain.append(j)
        j = int(parents[j])
    return chain


def find_root(skeleton: Skeleton, pairs: list[tuple[int, int]]) -> int:
    """The lowest common ancestor of all paired joints (the hips: the joint that moves).

    A file's ROOT can be a static joint at the origin (the human data's `joint_Root`);
    the hips, where the limbs branch off, carry the motion.
    """
    if not pairs:
        return 0
    chains = [_ancestors(skeleton.parents, j)[::-1] for p in pairs for j in p]
    lca = 0
    for depth in range(min(len(c) for c in chains)):
        ids = {c[depth] for c in chains}
        if len(ids) != 1:
            break
        lca = ids.pop()
    return lca


def find_feet(skeleton: Skeleton, pairs: list[tuple[int, int]], positions: np.ndarray,
              root: int, up_axis: int) -> list[int]:
    """Paired end joints that stay near the ground: the lowest joint of each leg chain."""
    children = np.zeros(skeleton.n_joints, dtype=int)
    for p in skeleton.parents:
        if p >= 0:
            children[p] += 1
    height = positions[..., up_axis]
    ground = np.percentile(height.min(axis=1), 5)
    root_h = np.median(height[:, root]) - ground
    feet_l, feet_r = [], []
    for a, b in pairs:
        if children[a] or children[b]:
            continue
        ha = np.median(height[:, a]) - ground
        hb = np.median(height[:, b]) - ground
        if max(ha, hb) < 0.4 * root_h:
            feet_l.append(a)
            feet_r.append(b)
    return feet_l + feet_r


def detect(motion: Motion, *, positions: np.ndarray | None = None,
           pairs: list[tuple[str, str]] | None = None, root: str | None = None,
           feet: list[str] | None = None, up_axis: int = 1) -> SkeletonInfo:
    """Detect root, pairs and feet; any of them can be given by joint name instead."""
    skel = motion.skeleton
    if pairs is not None:
        pair_idx = [(skel.index(a), skel.index(b)) for a, b in pairs]
    else:
        pair_idx = find_pairs(skel.names)
    if not pair_idx:
        raise SkeletonError(
            f"{motion.name}: no left/right joint pairs found in {', '.join(skel.names)}; "
            "name them (Left*/Right*, *_L/*_R, l_*/r_*) or pass pairs=[(left, right), ...]")
    root_idx = skel.index(root) if root is not None else find_root(skel, pair_idx)
    if positions is None:
        positions = motion.global_positions()
    if feet is not None:
        feet_idx = [skel.index(f) for f in feet]
    else:
        feet_idx = find_feet(skel, pair_idx, positions, root_idx, up_axis)
    if not feet_idx:
        raise SkeletonError(
            f"{motion.name}: no feet found (paired end joints near the ground); "
            "pass feet=[joint names]")
    return SkeletonInfo(root=root_idx, pairs=pair_idx, feet=feet_idx, up_axis=up_axis)
