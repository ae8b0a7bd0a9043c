"""Per-frame feature files produced elsewhere (e.g. OpenSeg or LSeg), with their text embeddings.

Layout of `features.features_dir`: one file per view, in ingest order when sorted by name, each
`.npy` (an [fh, fw, D] array) or `.npz` (array `features`, [fh, fw, D]); and the vocabulary's
embeddings T ([K, D], rows in ingest class order) in `text_embeddings.npy` in the same folder or
at `features.text_embeddings`. Features and T are L2-normalised on load.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.stage import StageError


class PrecomputedFeatures:
    def __init__(self, features_dir: str, text_embeddings: str = "", num_views: int | None = None):
        if not features_dir:
            raise StageError("features.features_dir: the 'precomputed' backend needs a folder of per-frame .npy/.npz files")
        self.dir = Path(features_dir).expanduser()
        if not self.dir.is_dir():
            raise StageError(f"features.features_dir: {self.dir} is not a folder")
        self.text_path = Path(text_embeddings).expanduser() if text_embeddings else self.dir / "text_embeddings.npy"
        self.frames = sorted(p for p in self.dir.iterdir()
                             if p.suffix in {".npy", ".npz"} and p.resolve() != self.text_path.resolve())
        if num_views is not None and len(self.frames) != num_views:
            raise StageError(f"features.features_dir: {self.dir} holds {len(self.frames)} feature files; "
                             f"expected one per view ({num_views})")

    def files(self) -> list[Path]:
        return [*self.frames, self.text_path]

    def text_embeddings(self) -> np.ndarray:  # -> [K, D]
        if not self.text_path.is_file():
            raise StageError(f"features.text_embeddings: {self.text_path} does not exist; expected a [K, D] .npy file")
        t = np.load(self.text_path)
        if t.ndim != 2:
            raise StageError(f"features.text_embeddings: {self.text_path} has shape {t.shape}; expected [K, D]")
        return t.astype(np.float32) / np.maximum(np.linalg.norm(t, axis=-1, keepdims=True), 1e-12)

    def shape(self, view: int) -> tuple[int, ...]:
        p = self.frames[view]
        if p.suffix == ".npy":
            return tuple(np.load(p, mmap_mode="r").shape)
        return tuple(self.load(view).shape)

    def load(self, view: int) -> np.ndarray:  # -> [fh, fw, D] float32, unit rows
        p = self.frames[view]
        if p.suffix == ".npz":
            with np.load(p) as z:
                if "features" not in z:
                    raise StageError(f"features.features_dir: {p} has no array 'features' (has {sorted(z.files)})")
                f = z["features"]
        else:
            f = np.load(p)
        if f.ndim != 3:
            raise StageError(f"features.features_dir: {p} has shape {f.shape}; expected [fh, fw, D]")
        f = f.astype(np.float32)
        return f / np.maximum(np.linalg.norm(f, axis=-1, keepdims=True), 1e-12)
