"""The database bundle on disk: manifest, checksums, verification, atomic publishing.

A bundle is one directory. `manifest.json` is written last and lists every other
file with its size and SHA-256, so a directory without a manifest, or whose files
do not match it, is never a bundle. Publishing writes the whole directory under a
temporary name beside the destination, fsyncs it, verifies it, then swaps it into
place with one rename: a reader sees the old bundle or the new one, never a mix.

numpy + json only: the server imports this.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import hashlib
import json
import os
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np

BUNDLE_FORMAT = "phasematch-bundle/1"
MANIFEST = "manifest.json"


class BundleError(ValueError):
    """A bundle that cannot be used; the message names the file and what is wrong."""


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def file_table(root: Path) -> dict[str, dict[str, Any]]:
    """Every file under root except the manifest: relative path -> size and SHA-256."""
    table = {}
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        rel = path.relative_to(root).as_posix()
        if rel == MANIFEST:
            continue
        table[rel] = {"size": path.stat().st_size, "sha256": sha256_file(path)}
    return table


def write_manifest(root: Path, manifest: dict[str, Any]) -> dict[str, Any]:
    """Complete the manifest with the file table and the bundle hash, and write it last."""
    manifest = dict(manifest)
    manifest["format"] = BUNDLE_FORMAT
    manifest["files"] = file_table(root)
    manifest["bundle_hash"] = manifest_digest(manifest)
    _write_json(root / MANIFEST, manifest)
    return manifest


def manifest_digest(manifest: dict[str, Any]) -> str:
    """SHA-256 of the whole manifest but its own hash: an edit anywhere is caught."""
    body = {k: v for k, v in manifest.items() if k != "bundle_hash"}
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()


def _write_json(path: Path, obj: Any) -> None:
    with open(path, "w") as f:
        json.dump(obj, f, indent=1, sort_keys=False)
        f.flush()
        os.fsync(f.fileno())


def read_manifest(root: Path) -> dict[str, Any]:
    path = Path(root) / MANIFEST
    if not Path(root).is_dir():
        raise BundleError(f"{root}: no such bundle directory")
    if not path.is_file():
        raise BundleError(f"{path}: missing (not a bundle, or one whose build did not finish)")
    try:
        manifest = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BundleError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != BUNDLE_FORMAT:
        found = manifest.get("format") if isinstance(manifest, dict) else None
        raise BundleError(f"{path}: format {found!r}, expected {BUNDLE_FORMAT!r}")
    files = manifest.get("files")
    if not isinstance(files, dict):
        raise BundleError(f"{path}: no file table")
    if manifest.get("bundle_hash") != manifest_digest(manifest):
        raise BundleError(f"{path}: bundle_hash does not match the manifest's content (edited?)")
    return manifest


def verify_files(root: Path, manifest: dict[str, Any] | None = None, *, hashes: bool = True) -> None:
    """Every listed file present with its size (and SHA-256), and no file unlisted."""
    root = Path(root)
    manifest = manifest or read_manifest(root)
    listed = manifest["files"]
    present = {p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file()} - {MANIFEST}
    for rel in sorted(set(listed) - present):
        raise BundleError(f"{root / rel}: listed in the manifest but missing")
    for rel in sorted(present - set(listed)):
        raise BundleError(f"{root / rel}: not listed in the manifest")
    for rel, entry in listed.items():
        path = root / rel
        size = path.stat().st_size
        if size != entry["size"]:
            raise BundleError(f"{path}: {size} bytes, the manifest says {entry['size']} (truncated?)")
        if hashes and sha256_file(path) != entry["sha256"]:
            raise BundleError(f"{path}: SHA-256 differs from the manifest (corrupted)")


def save_array(path: Path, array: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.save(path, np.ascontiguousarray(array), allow_pickle=False)


def load_array(path: Path, *, dtype: Any = None, shape: tuple | None = None,
               mmap: bool = False) -> np.ndarray:
    """Load an .npy without pickle and check its dtype and shape (None entries match anything)."""
    try:
        array = np.load(path, allow_pickle=False, mmap_mode="r" if mmap else None)
    except (ValueError, OSError, EOFError) as exc:
        raise BundleError(f"{path}: not a readable array ({exc})") from None
    if dtype is not None and array.dtype != np.dtype(dtype):
        raise BundleError(f"{path}: dtype {array.dtype}, expected {np.dtype(dtype)}")
    if shape is not None and (array.ndim != len(shape)
                              or any(s is not None and s != a for s, a in zip(shape, array.shape))):
        raise BundleError(f"{path}: shape {array.shape}, expected {shape}")
    return array


# ---------------------------------------------------------------- publishing


def temporary_dir(dest: Path) -> Path:
    """A fresh directory beside dest for building (same filesystem, so rename is atomic)."""
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.parent / f".{dest.name}.tmp-{os.getpid()}-{time.time_ns()}"
    tmp.mkdir()
    return tmp


def remove_stale_temporaries(dest: Path) -> None:
    """Remove temporary directories left by builds that were killed."""
    for p in Path(dest).parent.glob(f".{Path(dest).name}.tmp-*"):
        pid = p.name.split(".tmp-")[1].split("-")[0]
        if pid.isdigit() and _pid_alive(int(pid)):
            continue
        shutil.rmtree(p, ignore_errors=True)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def fsync_tree(root: Path) -> None:
    for path in sorted(Path(root).rglob("*"), key=lambda p: len(p.parts), reverse=True):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    fd = os.open(root, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


_RENAME_EXCHANGE = 2


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two paths (Linux renameat2); False where unsupported."""
    libc_name = ctypes.util.find_library("c")
    if not libc_name:
        return False
    libc = ctypes.CDLL(libc_name, use_errno=True)
    if not hasattr(libc, "renameat2"):
        return False
    at_fdcwd = -100
    rc = libc.renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), _RENAME_EXCHANGE)
    return rc == 0


def publish(tmp: Path, dest: Path) -> None:
    """Move a finished, verified bundle directory into place atomically."""
    tmp, dest = Path(tmp), Path(dest)
    fsync_tree(tmp)
    if not dest.exists():
        os.rename(tmp, dest)
    elif _exchange(tmp, dest):
        shutil.rmtree(tmp)  # tmp now holds the previous bundle
    else:  # no renameat2: a short window without a bundle, never a half-written one
        old = dest.parent / f".{dest.name}.old-{time.time_ns()}"
        os.rename(dest, old)
        os.rename(tmp, dest)
        shutil.rmtree(old)
    fd = os.open(dest.parent, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
