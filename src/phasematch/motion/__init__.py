"""Motion data: BVH I/O, kinematics, skeleton detection, mirroring, resampling, features."""

from phasematch.motion.bvh import (
    BVHError,
    LoadedClips,
    Motion,
    Skeleton,
    load_folder,
    parse_bvh,
    read_bvh,
    write_bvh,
)
from phasematch.motion.dataset import CharacterData, Clip, guess_units, parse_labels
from phasematch.motion.features import ClipFeatures, Normalizer, compute_features
from phasematch.motion.skeleton import SkeletonError, SkeletonInfo, detect
from phasematch.motion.transform import Mirror, resample, sample_frames

__all__ = [
    "BVHError", "CharacterData", "Clip", "ClipFeatures", "LoadedClips", "Mirror", "Motion",
    "Normalizer", "Skeleton", "SkeletonError", "SkeletonInfo", "compute_features", "detect",
    "guess_units", "load_folder", "parse_bvh", "parse_labels", "read_bvh", "resample",
    "sample_frames", "write_bvh",
]
