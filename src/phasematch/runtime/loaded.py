"""An export folder loaded for inference: its manifest, the codebook, sessions on demand.

    export = load_export("export", threads=1)
    export.encoder("dog").encode(windows); export.avgpose("dog").predict(P); export.codebook
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from phasematch.runtime import (
    AVGPOSE_FILE,
    CODEBOOK,
    ENCODER_FILE,
    EXPORT_FORMAT,
    MANIFEST,
    ExportError,
)
from phasematch.runtime.sessions import OnnxAvgPose, OnnxEncoder


class LoadedExport:
    """An export folder: its manifest, the shared codebook, sessions made on demand."""

    def __init__(self, folder: str | os.PathLike, threads: int = 1):
        self.folder = Path(folder)
        self.threads = threads
        self.manifest = read_export_manifest(self.folder)
        path = self.folder / self.manifest.get("codebook", {}).get("file", CODEBOOK)
        try:
            self.codebook = np.load(path, allow_pickle=False)  # (K, 2L) float32
        except (OSError, ValueError) as exc:
            raise ExportError(f"{path}: cannot read the codebook ({exc})") from None
        self._encoders: dict[str, OnnxEncoder] = {}
        self._avgposes: dict[str, OnnxAvgPose] = {}

    @property
    def characters(self) -> list[str]:
        return list(self.manifest["characters"])

    def character(self, name: str) -> dict[str, Any]:
        """The manifest entry of a character (fps, window, channels, skeleton, files...)."""
        try:
            return self.manifest["characters"][name]
        except KeyError:
            raise ExportError(f"{self.folder}: no character {name!r}; "
                              f"the export has {', '.join(self.characters)}") from None

    def encoder(self, name: str) -> OnnxEncoder:
        if name not in self._encoders:
            file = self.character(name)["encoder"]["file"]
            self._encoders[name] = OnnxEncoder(self.folder / file, self.threads)
        return self._encoders[name]

    def avgpose(self, name: str) -> OnnxAvgPose:
        if name not in self._avgposes:
            file = self.character(name)["avgpose"]["file"]
            self._avgposes[name] = OnnxAvgPose(self.folder / file, self.threads)
        return self._avgposes[name]


def read_export_manifest(folder: str | os.PathLike) -> dict[str, Any]:
    """The `export.json` of an export folder, checked for its format."""
    path = Path(folder) / MANIFEST
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError:
        raise ExportError(f"{folder}: not an export (no {MANIFEST})") from None
    except (OSError, ValueError) as exc:
        raise ExportError(f"{path}: unreadable ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != EXPORT_FORMAT:
        found = manifest.get("format") if isinstance(manifest, dict) else type(manifest).__name__
        raise ExportError(f"{path}: export format {found!r}, expected {EXPORT_FORMAT!r}")
    return manifest


def load_export(folder: str | os.PathLike, threads: int = 1) -> LoadedExport:
    return LoadedExport(folder, threads)


def encoder_path(folder: str | os.PathLike, character: str) -> Path:
    return Path(folder) / character / ENCODER_FILE


def avgpose_path(folder: str | os.PathLike, character: str) -> Path:
    return Path(folder) / character / AVGPOSE_FILE


__all__ = ["LoadedExport", "avgpose_path", "encoder_path", "load_export", "read_export_manifest"]
