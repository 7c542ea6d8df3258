"""BVH reading and writing, and forward kinematics.

A `Motion` holds local joint rotations as quaternions and local translations
per frame; the Euler order of each joint is kept only to write the file back.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from phasematch.motion.rotations import (
    euler_from_quat,
    quat_from_euler,
    quat_mul,
    quat_rotate,
)

_POS = ("Xposition", "Yposition", "Zposition")
_ROT = ("Xrotation", "Yrotation", "Zrotation")
MAX_FPS = 10_000


class BVHError(ValueError):
    """A BVH file that cannot be read; the message names the file and the line."""

    def __init__(self, path: str | os.PathLike | None, line: int | None, message: str):
        self.path = str(path) if path is not None else "<string>"
        self.line = line
        self.reason = message
        where = f"{self.path}, line {line}" if line is not None else self.path
        super().__init__(f"{where}: {message}")


@dataclass
class Skeleton:
    """Joint hierarchy: names, parent indices (-1 for the root), rest offsets."""

    names: list[str]
    parents: np.ndarray  # (J,) int
    offsets: np.ndarray  # (J, 3) rest offset from the parent
    channels: list[tuple[str, ...]]  # per joint, in file order
    end_sites: dict[int, np.ndarray] = field(default_factory=dict)  # joint -> end offset (3,)

    @property
    def n_joints(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"no joint named {name!r}; joints are {', '.join(self.names)}") from None

    def children(self, j: int) -> list[int]:
        return [c for c in range(self.n_joints) if self.parents[c] == j]

    def rotation_order(self, j: int) -> str:
        rot = [c[0] for c in self.channels[j] if c in _ROT]
        return "".join(rot) if len(rot) == 3 else "ZXY"

    def has_position(self, j: int) -> bool:
        return any(c in _POS for c in self.channels[j])

    def to_dict(self) -> dict:
        return {
            "names": list(self.names),
            "parents": [int(p) for p in self.parents],
            "offsets": np.asarray(self.offsets).tolist(),
            "channels": [list(c) for c in self.channels],
            "end_sites": {str(k): np.asarray(v).tolist() for k, v in self.end_sites.items()},
        }

    @classmethod
    def from_dict(cls, d: dict) -> Skeleton:
        return cls(
            names=list(d["names"]),
            parents=np.asarray(d["parents"], dtype=np.int64),
            offsets=np.asarray(d["offsets"], dtype=np.float64).reshape(-1, 3),
            channels=[tuple(c) for c in d["channels"]],
            end_sites={int(k): np.asarray(v, dtype=np.float64) for k, v in d["end_sites"].items()},
        )


@dataclass
class Motion:
    """A clip: skeleton, frame rate, local rotations (F, J, 4) wxyz and translations (F, J, 3)."""

    skeleton: Skeleton
    fps: float
    rotations: np.ndarray
    translations: np.ndarray
    name: str = "clip"

    @property
    def n_frames(self) -> int:
        return int(self.rotations.shape[0])

    @property
    def duration(self) -> float:
        return self.n_frames / self.fps

    def global_transforms(self) -> tuple[np.ndarray, np.ndarray]:
        """Forward kinematics: global rotations (F, J, 4) and positions (F, J, 3)."""
        parents = self.skeleton.parents
        # Joint-major copies keep each joint's frames contiguous for the per-joint loop.
        lrot = np.ascontiguousarray(self.rotations.transpose(1, 0, 2))  # (J, F, 4)
        ltrans = np.ascontiguousarray(self.translations.transpose(1, 0, 2))  # (J, F, 3)
        grot = np.empty_like(lrot)
        gpos = np.empty_like(ltrans)
        for j, p in enumerate(parents):  # parents precede children in BVH order
            if p < 0:
                grot[j] = lrot[j]
                gpos[j] = ltrans[j]
            else:
                grot[j] = quat_mul(grot[p], lrot[j])
                gpos[j] = gpos[p] + quat_rotate(grot[p], ltrans[j])
        return grot.transpose(1, 0, 2), gpos.transpose(1, 0, 2)

    def global_positions(self) -> np.ndarray:
        return self.global_transforms()[1]

    def slice(self, start: int, stop: int) -> Motion:
        return replace(self, rotations=self.rotations[start:stop],
                       translations=self.translations[start:stop])


# ---------------------------------------------------------------- reading


def _fps_from_frame_time(frame_time: float) -> float:
    fps = 1.0 / frame_time
    # "0.0166667" is 60 fps written with 6 decimals; snap such rates to the integer.
    return float(round(fps)) if abs(fps - round(fps)) < 1e-3 * fps else fps


def read_bvh(path: str | os.PathLike, *, name: str | None = None) -> Motion:
    """Read a BVH file. Raises BVHError naming the file and line on any problem."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="strict")
    except UnicodeDecodeError as exc:
        raise BVHError(path, None, f"not a text file ({exc.reason})") from None
    except OSError as exc:
        raise BVHError(path, None, f"cannot read: {exc.strerror}") from None
    return parse_bvh(text, path=path, name=name or path.stem)


def parse_bvh(text: str, *, path: str | os.PathLike | None = None, name: str = "clip") -> Motion:
    lines = text.splitlines()
    skeleton, n_channels, motion_line = _parse_hierarchy(lines, path)
    n_frames, fps, data_line = _parse_motion_header(lines, motion_line, path)
    values = _parse_frames(lines, data_line, n_frames, n_channels, path)
    rotations, translations = _channels_to_local(skeleton, values)
    return Motion(skeleton, fps, rotations, translations, name)


def _parse_hierarchy(lines: list[str], path) -> tuple[Skeleton, int, int]:
    names: list[str] = []
    parents: list[int] = []
    offsets: list[list[float]] = []
    channels: list[tuple[str, ...]] = []
    end_sites: dict[int, np.ndarray] = {}
    stack: list[int] = []  # joint indices; -2 marks an End Site block
    pending: int | None = None  # joint or end site waiting for its "{"
    n_channels = 0
    i = 0
    while i < len(lines) and not lines[i].strip():
        i += 1
    if i >= len(lines) or lines[i].strip() != "HIERARCHY":
        raise BVHError(path, i + 1 if i < len(lines) else None, "expected 'HIERARCHY' at the start")
    i += 1
    while i < len(lines):
        tokens = lines[i].split()
        lineno = i + 1
        i += 1
        if not tokens:
            continue
        key = tokens[0]
        if key in ("ROOT", "JOINT"):
            if len(tokens) < 2:
                raise BVHError(path, lineno, f"{key} without a joint name")
            if (key == "ROOT") != (not stack):
                raise BVHError(path, lineno, f"{key} {tokens[1]} is misplaced in the hierarchy")
            if key == "ROOT" and names:
                raise BVHError(path, lineno, "more than one ROOT (only one skeleton per file)")
            jname = " ".join(tokens[1:])
            if jname in names:
                raise BVHError(path, lineno, f"duplicate joint name {jname!r}")
            names.append(jname)
            parents.append(stack[-1] if stack else -1)
            offsets.append([0.0, 0.0, 0.0])
            channels.append(())
            pending = len(names) - 1
        elif key == "End" and len(tokens) >= 2 and tokens[1] == "Site":
            if not stack or stack[-1] < 0:
                raise BVHError(path, lineno, "End Site outside a joint")
            pending = -2
        elif key == "{":
            if pending is None:
                raise BVHError(path, lineno, "unexpected '{'")
            stack.append(pending)
            pending = None
        elif key == "}":
            if not stack:
                raise BVHError(path, lineno, "unbalanced '}'")
            stack.pop()
        elif key == "OFFSET":
            if not stack:
                raise BVHError(path, lineno, "OFFSET outside a joint")
            try:
                vec = [float(v) for v in tokens[1:4]]
            except ValueError:
                raise BVHError(path, lineno, f"non-numeric OFFSET {' '.join(tokens[1:])!r}") from None
            if len(vec) != 3 or not all(math.isfinite(v) for v in vec):
                raise BVHError(path, lineno, "OFFSET needs three finite numbers")
            if stack[-1] == -2:
                end_sites[stack[-2]] = np.array(vec)
            else:
                offsets[stack[-1]] = vec
        elif key == "CHANNELS":
            if not stack or stack[-1] < 0:
                raise BVHError(path, lineno, "CHANNELS outside a joint")
            try:
                count = int(tokens[1])
            except (IndexError, ValueError):
                raise BVHError(path, lineno, "CHANNELS needs a count") from None
            chans = tuple(tokens[2:])
            if len(chans) != count or count not in (3, 6):
                raise BVHError(path, lineno, f"CHANNELS {count} lists {len(chans)} names (need 3 or 6)")
            unknown = [c for c in chans if c not in _POS + _ROT]
            if unknown:
                raise BVHError(path, lineno, f"unknown channel {unknown[0]!r}")
            if sum(c in _ROT for c in chans) != 3 or len(set(chans)) != count:
                raise BVHError(path, lineno, "a joint needs exactly one channel for each rotation axis")
            channels[stack[-1]] = chans
            n_channels += count
        elif key == "MOTION":
            if stack:
                raise BVHError(path, lineno, "MOTION before the hierarchy was closed (missing '}')")
            if not names:
                raise BVHError(path, lineno, "no joints before MOTION")
            for j, c in enumerate(channels):
                if not c:
                    raise BVHError(path, None, f"joint {names[j]!r} has no CHANNELS")
            skel = Skeleton(names, np.array(parents, dtype=np.int64),
                            np.array(offsets, dtype=np.float64), channels, end_sites)
            return skel, n_channels, i
        else:
            raise BVHError(path, lineno, f"unexpected {key!r} in the hierarchy")
    raise BVHError(path, len(lines), "file ends before the MOTION section (truncated?)")


def _parse_motion_header(lines: list[str], i: int, path) -> tuple[int, float, int]:
    def header(i: int, label: str) -> tuple[str, int]:
        while i < len(lines) and not lines[i].strip():
            i += 1
        if i >= len(lines):
            raise BVHError(path, len(lines), f"file ends before '{label}' (truncated?)")
        line = lines[i].strip()
        if not line.startswith(label):
            raise BVHError(path, i + 1, f"expected '{label}', found {line[:40]!r}")
        return line[len(label):].strip(), i + 1

    value, i = header(i, "Frames:")
    try:
        n_frames = int(value)
    except ValueError:
        raise BVHError(path, i, f"frame count {value!r} is not an integer") from None
    if n_frames <= 0:
        raise BVHError(path, i, "the clip has zero frames")
    value, i = header(i, "Frame Time:")
    try:
        frame_time = float(value)
    except ValueError:
        raise BVHError(path, i, f"frame time {value!r} is not a number") from None
    if not (math.isfinite(frame_time) and frame_time > 0):
        raise BVHError(path, i, f"frame time must be positive, got {value}")
    # 1/frame_time overflows for subnormal times, and a window of a second would hold that
    # many frames: refuse rates no capture system records (the server takes up to 1000 fps)
    if frame_time < 1.0 / MAX_FPS:
        raise BVHError(path, i, f"frame time {value} s is a rate above {MAX_FPS} fps")
    return n_frames, _fps_from_frame_time(frame_time), i


def _parse_frames(lines: list[str], start: int, n_frames: int, n_channels: int, path) -> np.ndarray:
    rows = lines[start:]
    while rows and not rows[-1].strip():
        rows.pop()
    if len(rows) < n_frames:
        raise BVHError(path, len(lines), f"file declares {n_frames} frames but has {len(rows)} (truncated?)")
    rows = rows[:n_frames]
    try:
        # Fast path: one conversion of all tokens; per-line checks only when it fails.
        values = np.fromstring("\n".join(rows), dtype=np.float64, sep=" ")
    except ValueError:
        values = None
    if values is None or values.size != n_frames * n_channels:
        for r, row in enumerate(rows):
            tokens = row.split()
            if len(tokens) != n_channels:
                raise BVHError(path, start + r + 1,
                               f"frame {r} has {len(tokens)} values, expected {n_channels}")
            for t in tokens:
                try:
                    float(t)
                except ValueError:
                    raise BVHError(path, start + r + 1, f"non-numeric value {t!r} in frame {r}") from None
        raise BVHError(path, None, "frame data could not be parsed")
    values = values.reshape(n_frames, n_channels)
    bad = ~np.isfinite(values)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise BVHError(path, start + r + 1, f"NaN or infinite value in frame {r}, channel {c}")
    return values


def _channels_to_local(skel: Skeleton, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n_frames = values.shape[0]
    rotations = np.empty((n_frames, skel.n_joints, 4))
    translations = np.broadcast_to(skel.offsets, (n_frames, skel.n_joints, 3)).copy()
    col = 0
    for j, chans in enumerate(skel.channels):
        block = values[:, col:col + len(chans)]
        col += len(chans)
        rot_idx = [n for n, c in enumerate(chans) if c in _ROT]
        rotations[:, j] = quat_from_euler(block[:, rot_idx], skel.rotation_order(j))
        for n, c in enumerate(chans):
            if c in _POS:
                translations[:, j, _POS.index(c)] = block[:, n]
    return rotations, translations


# ---------------------------------------------------------------- writing


def format_bvh(motion: Motion, *, precision: int = 6) -> str:
    skel = motion.skeleton
    out = ["HIERARCHY"]

    def fmt(v) -> str:
        return " ".join(f"{x:.{precision}f}" for x in v)

    def emit(j: int, depth: int) -> None:
        pad = "  " * depth
        out.append(f"{pad}{'ROOT' if skel.parents[j] < 0 else 'JOINT'} {skel.names[j]}")
        out.append(f"{pad}{{")
        out.append(f"{pad}  OFFSET {fmt(skel.offsets[j])}")
        out.append(f"{pad}  CHANNELS {len(skel.channels[j])} {' '.join(skel.channels[j])}")
        for c in skel.children(j):
            emit(c, depth + 1)
        if j in skel.end_sites:
            out.append(f"{pad}  End Site")
            out.append(f"{pad}  {{")
            out.append(f"{pad}    OFFSET {fmt(skel.end_sites[j])}")
            out.append(f"{pad}  }}")
        out.append(f"{pad}}}")

    emit(0, 0)
    out.append("MOTION")
    out.append(f"Frames: {motion.n_frames}")
    out.append(f"Frame Time: {1.0 / motion.fps:.8f}")
    columns = []
    for j, chans in enumerate(skel.channels):
        euler = euler_from_quat(motion.rotations[:, j], skel.rotation_order(j))
        rot_n = 0
        for c in chans:
            if c in _POS:
                columns.append(motion.translations[:, j, _POS.index(c)])
            else:
                columns.append(euler[:, rot_n])
                rot_n += 1
    table = np.stack(columns, axis=1)
    rowfmt = " ".join([f"%.{precision}f"] * table.shape[1])
    out.extend(rowfmt % tuple(row) for row in table)
    return "\n".join(out) + "\n"


def write_bvh(motion: Motion, path: str | os.PathLike, *, precision: int = 6) -> None:
    """Write a motion as BVH; written to a temporary file first, then renamed into place."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(format_bvh(motion, precision=precision))
    os.replace(tmp, path)


def load_folder(folder: str | os.PathLike, *, on_error: str = "raise") -> list[Motion]:
    """Read every .bvh file of a folder, sorted by name.

    on_error="raise" stops at the first bad file with a BVHError listing all bad files
    found; on_error="skip" leaves bad files out and reports each by name through the
    `errors` attribute of the returned list.
    """
    if on_error not in ("raise", "skip"):
        raise ValueError("on_error must be 'raise' or 'skip'")
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: not a folder")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() == ".bvh")
    if not files:
        raise BVHError(folder, None, "the folder holds no .bvh files")
    clips = LoadedClips()
    for f in files:
        try:
            clips.append(read_bvh(f))
        except BVHError as exc:
            clips.errors.append(exc)
    if clips.errors and on_error == "raise":
        listed = "; ".join(str(e) for e in clips.errors)
        raise BVHError(folder, None, f"{len(clips.errors)} bad file(s): {listed}")
    if not clips:
        raise BVHError(folder, None, "no readable .bvh files")
    return clips


class LoadedClips(list):
    """A list of Motions with the errors of the files that were skipped."""

    def __init__(self, *args):
        super().__init__(*args)
        self.errors: list[BVHError] = []
