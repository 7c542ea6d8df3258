"""A stream's first second: the history before its first posted frame, from the database.

A query is the last second of the source.  At a stream's start fewer frames exist, and
repeating the oldest one says the character stood frozen before it: a running source
then reads as a start from standing for a whole second (a still or hesitant target, its
footfalls out of step, a same-character match labelled idle).  Where the bundle holds
a database of the source character itself, the missing frames are instead the frames
that precede the database motion most like the posted ones: the database frame whose
pose (joint positions about the root, in the character's own frame) and root travel over
up to the first 16 posted frames are nearest, its preceding frames placed (turned about
the up axis and moved on the ground) so that it lands on the first posted frame.  Joints
outside the root's subtree (a world-anchored reference joint) keep the first posted
frame's position, as padding did.  Motion matching over the source's own motion, as a
game predicts a trajectory: the window the encoder reads is then one the character could
have moved through, and its answers are the steady gait's from the first query on.
"""

from __future__ import annotations

import numpy as np

from phasematch.motion import Motion
from phasematch.motion.features import facing_directions, ground_root, horizontal_axes, to_character_frame

# Posted frames compared, as offsets from the first: a pose alone says little of speed, and
# a fifth of a second more of travel does (one frame posted: its pose only).
OFFSETS = (0, 3, 7, 15)
# Poses are compared in their first principal components (nearest neighbours much as in all
# 3 x joints coordinates, at a fraction of the memory and of the search).
COMPONENTS = 24
_CHUNK = 16384  # database frames posed at once while building


class HistoryCompleter:
    """The frames before a short window, from one character's own database (see module)."""

    def __init__(self, character, database):
        """character: engine Character; database: its engine Database (same fps)."""
        self.character, self.database = character, database
        info, parents = character.info, character.skeleton.parents
        self.body = np.array([_under(j, info.root, parents) for j in range(character.skeleton.n_joints)])
        lengths = np.array([c.frames for c in database.clips])
        starts = np.asarray(database.clip_starts)
        clip_of = np.repeat(np.arange(len(lengths)), lengths)
        frame = np.arange(int(lengths.sum()))
        self.before = (frame - starts[clip_of]).astype(np.int32)  # frames of its clip before each
        self.after = (starts[clip_of] + lengths[clip_of] - 1 - frame).astype(np.int32)  # and after
        parts = [self._features(self._positions(a, min(a + _CHUNK, len(frame))))
                 for a in range(0, len(frame), _CHUNK)]
        pose = np.concatenate([p[0] for p in parts])
        root = np.concatenate([p[1] for p in parts])
        facing = np.concatenate([p[2] for p in parts])
        self.mean = pose.mean(axis=0)
        _, _, vt = np.linalg.svd((pose - self.mean)[:: max(1, len(pose) // 20000)], full_matrices=False)
        self.basis = vt[:COMPONENTS].T  # (3 body joints, components)
        self.pose = self._project(pose)  # (F, components) float32
        self.sq = np.einsum("ij,ij->i", self.pose, self.pose)
        # root travel from each frame to OFFSETS on, in its own character frame
        self.travel = {j: _travel(root, facing, j, info.up_axis).astype(np.float32) for j in OFFSETS[1:]}

    def _project(self, pose: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray((pose - self.mean) @ self.basis, dtype=np.float32)

    def _positions(self, a: int, b: int) -> np.ndarray:
        db = self.database
        return Motion(self.character.skeleton, self.character.fps,
                      np.asarray(db.rotations[a:b], dtype=np.float64),
                      np.asarray(db.translations[a:b], dtype=np.float64)).global_positions()

    def _features(self, positions: np.ndarray):
        info = self.character.info
        root = ground_root(positions, info)
        facing = facing_directions(positions, info, self.character.skeleton.parents, fps=self.character.fps)
        local = to_character_frame(positions[:, self.body] - root[:, None], facing, info.up_axis)
        return local.reshape(len(positions), -1), root, facing

    def complete(self, posted: np.ndarray, missing: int) -> np.ndarray | None:
        """(missing >= 1, J, 3) global positions to put before posted (F, J, 3, at the character's
        fps, oldest first), or None where no database clip has that much before a match."""
        offsets = [j for j in OFFSETS if j < len(posted)]
        pose, root, facing = self._features(np.asarray(posted[: offsets[-1] + 1], dtype=np.float64))
        pose = self._project(pose)
        up = self.character.info.up_axis
        n = len(self.pose) - offsets[-1]
        ok = (self.before[:n] >= missing) & (self.after[:n] >= offsets[-1])
        if not ok.any():
            return None
        body = np.float32(self.body.sum())
        cost = np.zeros(n, dtype=np.float32)
        for j in offsets:
            q = pose[j]
            cost += self.sq[j:j + n] - 2.0 * (self.pose[j:j + n] @ q)
            if j:  # a root displaced moves every body joint with it
                seen = _travel(root[[0, j]], facing[[0, j]], 1, up)[0].astype(np.float32)
                cost += body * ((self.travel[j][:n] - seen) ** 2).sum(axis=1)
        cost[~ok] = np.inf
        best = int(np.argmin(cost))
        # FK of the frames before `best` and of `best` itself: its root and facing are the
        # last frame's (facing smoothed over the frames before it only)
        frames = self._positions(best - missing, best + 1)
        _, best_root, best_facing = self._features(frames)
        before = frames[:-1]
        # the database frame `best` onto the first posted frame: local to it, then global
        local = to_character_frame(before - best_root[-1], np.broadcast_to(best_facing[-1], (missing, 3)), up)
        placed = _from_character_frame(local, facing[0], up) + root[0]
        placed[:, ~self.body] = posted[0, ~self.body]
        return placed


def _under(j: int, root: int, parents) -> bool:
    while j >= 0:
        if j == root:
            return True
        j = int(parents[j])
    return False


def _travel(root: np.ndarray, facing: np.ndarray, offset: int, up: int) -> np.ndarray:
    """(F - offset, 2) the ground travel of the root from each frame to `offset` frames on,
    in the first frame's character frame (its horizontal axes)."""
    moved = (root[offset:] - root[: len(root) - offset])[:, None]
    local = to_character_frame(moved, facing[: len(root) - offset], up)[:, 0]
    return local[:, list(horizontal_axes(up))]


def _from_character_frame(local: np.ndarray, facing: np.ndarray, up: int) -> np.ndarray:
    """to_character_frame's inverse for one facing (3,): local (..., 3) -> global."""
    axis = np.zeros(3)
    axis[up] = 1.0
    side = np.cross(axis, facing)
    h0, h1 = horizontal_axes(up)
    return local[..., h0, None] * side + local[..., h1, None] * facing + local[..., up, None] * axis
