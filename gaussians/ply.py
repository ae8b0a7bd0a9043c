"""The standard 3DGS PLY layout, written and read with plyfile.

One binary little-endian `vertex` element with float32 properties, in this order:
`x y z nx ny nz f_dc_0..2 f_rest_0..f_rest_{3(K-1)-1} opacity scale_0..2 rot_0..3`, then, when a
semantic latent is present, `f_sem_0..f_sem_{d-1}`. Values are the raw (pre-activation) ones the
3DGS reference writes: log scales, opacity logits, quaternions wxyz, SH coefficients. `f_rest` is
channel-major (all red coefficients of bands >= 1, then green, then blue), the order viewers
expect. Normals are written as zeros. Extra properties after the standard ones are ignored by
common splat viewers.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from plyfile import PlyData, PlyElement

from gaussians.params import STORED as REQUIRED


def _check(arrays: dict) -> int:
    missing = [k for k in REQUIRED if k not in arrays]
    if missing:
        raise ValueError(f"gaussian arrays: missing {missing}; expected {list(REQUIRED)}")
    n = np.asarray(arrays["means"]).shape[0]
    expected = {"means": (n, 3), "log_scales": (n, 3), "quats": (n, 4), "opacity_logits": (n,)}
    for k, shape in expected.items():
        if np.asarray(arrays[k]).shape != shape:
            raise ValueError(f"gaussian arrays: {k} has shape {np.asarray(arrays[k]).shape}, expected {shape}")
    sh = np.asarray(arrays["sh"])
    if sh.ndim != 3 or sh.shape[0] != n or sh.shape[2] != 3 or int(round(np.sqrt(sh.shape[1]))) ** 2 != sh.shape[1]:
        raise ValueError(f"gaussian arrays: sh has shape {sh.shape}, expected ({n}, (degree+1)^2, 3)")
    return n


def write_ply(path: str | os.PathLike, means: np.ndarray, log_scales: np.ndarray, quats: np.ndarray,
              opacity_logits: np.ndarray, sh: np.ndarray, latents: np.ndarray | None = None) -> Path:
    """Write Gaussians as a 3DGS PLY.

    means: [N, 3]; log_scales: [N, 3]; quats: [N, 4] wxyz; opacity_logits: [N];
    sh: [N, K, 3] with K = (degree+1)^2; latents: optional [N, d] -> f_sem_*.
    """
    arrays = {"means": means, "log_scales": log_scales, "quats": quats, "opacity_logits": opacity_logits, "sh": sh}
    n = _check(arrays)
    sh = np.asarray(sh, dtype=np.float32)
    k = sh.shape[1]
    rest = sh[:, 1:, :].transpose(0, 2, 1).reshape(n, 3 * (k - 1))  # channel-major
    columns: list[tuple[str, np.ndarray]] = []
    columns += [(c, np.asarray(means, np.float32)[:, i]) for i, c in enumerate("xyz")]
    columns += [(c, np.zeros(n, np.float32)) for c in ("nx", "ny", "nz")]
    columns += [(f"f_dc_{i}", sh[:, 0, i]) for i in range(3)]
    columns += [(f"f_rest_{i}", rest[:, i]) for i in range(rest.shape[1])]
    columns += [("opacity", np.asarray(opacity_logits, np.float32))]
    columns += [(f"scale_{i}", np.asarray(log_scales, np.float32)[:, i]) for i in range(3)]
    columns += [(f"rot_{i}", np.asarray(quats, np.float32)[:, i]) for i in range(4)]
    if latents is not None:
        lat = np.asarray(latents, np.float32)
        if lat.ndim != 2 or lat.shape[0] != n:
            raise ValueError(f"gaussian arrays: latents has shape {lat.shape}, expected ({n}, d)")
        columns += [(f"f_sem_{i}", lat[:, i]) for i in range(lat.shape[1])]
    vertex = np.empty(n, dtype=[(name, "<f4") for name, _ in columns])
    for name, col in columns:
        vertex[name] = col
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    PlyData([PlyElement.describe(vertex, "vertex")], byte_order="<").write(str(path))
    return path


def _numbered(names: list[str], prefix: str) -> list[str]:
    found = [p for p in names if p.startswith(prefix) and p[len(prefix):].isdigit()]
    return sorted(found, key=lambda p: int(p[len(prefix):]))


def read_ply(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a 3DGS PLY into the splat_rgb array layout (plus `latents` when f_sem_* are present)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such PLY file")
    ply = PlyData.read(str(path))
    if "vertex" not in ply:
        raise ValueError(f"{path}: no 'vertex' element; not a 3DGS PLY")
    v = ply["vertex"].data
    names = list(v.dtype.names)
    needed = ["x", "y", "z", "opacity", *[f"f_dc_{i}" for i in range(3)], *[f"scale_{i}" for i in range(3)],
              *[f"rot_{i}" for i in range(4)]]
    missing = [p for p in needed if p not in names]
    if missing:
        raise ValueError(f"{path}: vertex lacks {missing}; not a 3DGS PLY")
    n = len(v)
    col = lambda p: np.asarray(v[p], dtype=np.float32)  # noqa: E731
    rest_names = _numbered(names, "f_rest_")
    if len(rest_names) % 3:
        raise ValueError(f"{path}: {len(rest_names)} f_rest_* properties, expected a multiple of 3")
    k = 1 + len(rest_names) // 3
    if int(round(np.sqrt(k))) ** 2 != k:
        raise ValueError(f"{path}: {len(rest_names)} f_rest_* properties do not make a full SH degree")
    sh = np.zeros((n, k, 3), np.float32)
    sh[:, 0, :] = np.stack([col(f"f_dc_{i}") for i in range(3)], axis=1)
    if rest_names:
        rest = np.stack([col(p) for p in rest_names], axis=1).reshape(n, 3, k - 1)
        sh[:, 1:, :] = rest.transpose(0, 2, 1)
    out = {
        "means": np.stack([col("x"), col("y"), col("z")], axis=1),
        "log_scales": np.stack([col(f"scale_{i}") for i in range(3)], axis=1),
        "quats": np.stack([col(f"rot_{i}") for i in range(4)], axis=1),
        "opacity_logits": col("opacity"),
        "sh": sh,
    }
    sem = _numbered(names, "f_sem_")
    if sem:
        out["latents"] = np.stack([col(p) for p in sem], axis=1)
    return out


def export_ply(artifact_arrays: dict, path: str | os.PathLike) -> Path:
    """Write the Gaussians of a splat_rgb artifact (and, if given, splat_semantic's `latents`) as PLY.

    artifact_arrays: `means`, `log_scales`, `quats`, `opacity_logits`, `sh`, optional `latents`;
    each an array or anything `np.asarray` reads (a lazily read zarr array works).
    """
    arrays = {k: np.asarray(artifact_arrays[k][...] if hasattr(artifact_arrays[k], "shape") else artifact_arrays[k])
              for k in artifact_arrays if k in (*REQUIRED, "latents")}
    _check(arrays)
    return write_ply(path, arrays["means"], arrays["log_scales"], arrays["quats"], arrays["opacity_logits"],
                     arrays["sh"], arrays.get("latents"))
