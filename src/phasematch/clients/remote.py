"""Replay through a running server: `phasematch replay SOURCE.bvh --target T --server URL
[--bundle BUNDLE]`.

Matching goes through the server (POST /v1/match, the online path: the last second of
source frames, with the previous answer's continuation token). The target's skeleton and
per-frame local motion come from the server (GET /v1/databases/{target}/clips, and each
played clip's .../motion?local=true, fetched once when first played), or with `--bundle`
straight from the bundle's arrays, which must be the bundle the server serves.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from phasematch.bundle import BundleError, load_array, read_manifest
from phasematch.clients._bodies import Payload
from phasematch.clients._client import Client
from phasematch.clients._exceptions import PhasematchError
from phasematch.clients.replay import (
    Segment,
    TargetDatabase,
    check_joints,
    load_source,
    online_window,
)
from phasematch.motion import Motion, Skeleton, SkeletonInfo, read_bvh
from phasematch.motion.transform import sample_frames

__all__ = ["RemoteSetupError", "ServerMatcher", "ServerTarget", "remote_setup",
           "target_from_bundle", "target_from_server"]


class RemoteSetupError(PhasematchError):
    """The server and the command line's arguments do not fit together."""


class ServerMatcher:
    """A `Matcher` (replay) that asks the server: `next_segment(frame)` posts the window
    `online_window(positions, frame, window)` with the previous continuation token."""

    def __init__(self, client: Client, source: str, target: str, positions: np.ndarray, fps: float,
                 frequency_scaling: bool = True, *, window: int | None = None,
                 payload: Payload | None = None, tags=(), exclude_tags=(),
                 footfall_sync: bool = True):
        self.client, self.source, self.target = client, source, target
        self.footfall_sync = footfall_sync
        self.tags, self.exclude_tags = tuple(tags), tuple(exclude_tags)
        self.positions, self.fps = np.asarray(positions, dtype=np.float64), float(fps)
        self.scaled, self.payload = frequency_scaling, payload
        if window is None:
            info = client.databases()
            if source not in info.characters:
                raise RemoteSetupError(f"the server has no character {source!r} "
                                       f"(it has {', '.join(info.characters)})")
            window = info.characters[source].window
        self.window = int(window)
        self.continuation: str | None = None

    def next_segment(self, frame: int) -> Segment:
        window = online_window(self.positions, frame, self.window)
        answer = self.client.match(window, character=self.source, database=self.target,
                                   fps=self.fps, continuation=self.continuation,
                                   frequency_scaling=self.scaled, payload=self.payload,
                                   tags=self.tags, exclude_tags=self.exclude_tags,
                                   footfall_sync=self.footfall_sync)
        self.continuation = answer.continuation
        r = answer.best
        return Segment(frame, r.clip, r.clip_index, list(r.frames), r.playback_rate,
                       {"total": r.cost.total, "phase": r.cost.phase, "pose": r.cost.pose,
                        "frequency": r.cost.frequency}, r.next_frame, answer.continuation,
                       widened=r.widened, widened_ratio=r.widened_ratio)

    def close(self) -> None:
        self.client.close()


def target_from_bundle(bundle: str | Path, target: str) -> tuple[TargetDatabase, dict[int, int], str]:
    """The target's skeleton, clip table and motion arrays (memory-mapped) from a bundle,
    plus the bundle's hash (to check it is the one the server serves)."""
    root = Path(bundle)
    manifest = read_manifest(root)
    if target not in manifest.get("databases", {}) or target not in manifest.get("characters", {}):
        raise BundleError(f"{root}: no database {target!r} "
                          f"(it has {', '.join(manifest.get('databases', {}))})")
    meta = manifest["characters"][target]
    skeleton = Skeleton.from_dict(meta["skeleton"])
    info = SkeletonInfo.from_dict(meta["skeleton_info"])
    db = root / "databases" / target
    try:
        clips = json.loads((db / "clips.json").read_text())
        starts = np.array([int(c["start"]) for c in clips])
        frames = {i: int(c["frames"]) for i, c in enumerate(clips)}
        fps = float(clips[0]["fps"]) if clips else float(meta["fps"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise BundleError(f"{db / 'clips.json'}: unreadable clip table ({exc})") from None
    n, J = sum(frames.values()), skeleton.n_joints
    rotations = load_array(db / "motion" / "rotations.npy", dtype=np.float32, shape=(n, J, 4), mmap=True)
    translations = load_array(db / "motion" / "translations.npy", dtype=np.float32, shape=(n, J, 3),
                              mmap=True)
    return (TargetDatabase(skeleton, info, fps, starts, rotations, translations), frames,
            manifest["bundle_hash"])


class ServerTarget(TargetDatabase):
    """A TargetDatabase whose clips' local motion is fetched from the server when first played."""

    def __init__(self, client: Client, database: str, skeleton: Skeleton, info: SkeletonInfo,
                 fps: float, clip_starts: np.ndarray):
        super().__init__(skeleton, info, fps, clip_starts, rotations=None, translations=None)
        self.client, self.database = client, database
        self.clips: dict[int, Motion] = {}

    def sample(self, clip_index: int, frames: np.ndarray, clip_frames: int) -> Motion:
        clip = self.clips.get(clip_index)
        if clip is None:
            m = self.client.motion(self.database, clip_index, local=True)
            if m["rotations"].shape[:2] != (clip_frames, self.skeleton.n_joints):
                raise RemoteSetupError(f"clip {clip_index} of {self.database!r}: the server sent "
                                       f"{m['rotations'].shape[0]} frames, its clip table says "
                                       f"{clip_frames}")
            clip = self.clips[clip_index] = Motion(self.skeleton, self.fps,
                                                   m["rotations"].astype(np.float64),
                                                   m["translations"].astype(np.float64))
        return sample_frames(clip, frames)


def target_from_server(client: Client, target: str) -> tuple[ServerTarget, dict[int, int]]:
    """The target's skeleton and clip table from GET /v1/databases/{target}/clips."""
    table = client.clips(target)
    skeleton = Skeleton.from_dict(table["skeleton"])
    info = SkeletonInfo.from_dict(table["skeleton_info"])
    clips = table["clips"]
    frames = {int(c["index"]): int(c["frames"]) for c in clips}
    starts = np.cumsum([0] + [int(c["frames"]) for c in clips[:-1]])
    return ServerTarget(client, target, skeleton, info, float(table["fps"]), starts), frames


def remote_setup(args):
    """-> (matcher, target, clip_frames, motion, fps, source_character) for `replay --server`."""
    client = Client(base_url=args.server, timeout=30.0, retries=3,
                    api_key=os.environ.get("PHASEMATCH_API_KEY"),
                    payload=getattr(args, "payload", None) or "json")
    try:
        info = client.databases()
        if args.target not in info.databases:
            raise RemoteSetupError(f"the server has no database {args.target!r} "
                                   f"(it has {', '.join(info.databases)})")
        if not args.bundle:
            target, clip_frames = target_from_server(client, args.target)
        else:
            target, clip_frames, version = target_from_bundle(args.bundle, args.target)
        if args.bundle and version != info.bundle:
            raise RemoteSetupError(f"{args.bundle} is bundle {version[:12]}, the server serves "
                                   f"{info.bundle[:12]}: give the bundle the server serves")
        joints = read_bvh(args.source).skeleton.names
        source = args.source_character or info.character_for(joints)
        if source is None:
            raise RemoteSetupError(f"{args.source}: no character of the server has this skeleton "
                                   f"({', '.join(info.characters)}); pass --source-character")
        if source not in info.characters:
            raise RemoteSetupError(f"the server has no character {source!r} "
                                   f"(it has {', '.join(info.characters)})")
        ch = info.characters[source]
        check_joints(args.source, joints, source, list(ch.joints))
        motion = load_source(args.source, ch.fps)
        matcher = ServerMatcher(client, source, args.target, motion.global_positions(), ch.fps,
                                frequency_scaling=not args.no_frequency_scaling, window=ch.window,
                                tags=getattr(args, "tag", ()),
                                exclude_tags=getattr(args, "exclude_tag", ()),
                                footfall_sync=not getattr(args, "no_footfall_sync", False))
    except BaseException:
        client.close()
        raise
    return matcher, target, clip_frames, motion, ch.fps, source
