"""A sparse voxel grid keyed by packed integer coordinates, shared by CRR steps b and c.

Voxel (i, j, k) = floor(point / voxel_size) (origin at the world origin, so the grid is a pure
function of voxel_size); the three 21-bit offsets pack into one int64 key, so a sorted key array
is the grid and `np.searchsorted` is the lookup.
"""

from __future__ import annotations

import numpy as np

_BITS = 21
_OFFSET = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1


def voxel_coords(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """points [P, 3] -> integer voxel coordinates [P, 3] int64."""
    return np.floor(np.asarray(points, np.float64) / float(voxel_size)).astype(np.int64)


def pack(coords: np.ndarray) -> np.ndarray:
    """[P, 3] int voxel coordinates (|c| < 2^20) -> [P] int64 keys."""
    c = np.asarray(coords, np.int64) + _OFFSET
    return (c[:, 0] << (2 * _BITS)) | (c[:, 1] << _BITS) | c[:, 2]


def unpack(keys: np.ndarray) -> np.ndarray:
    """[P] int64 keys -> [P, 3] int64 voxel coordinates."""
    k = np.asarray(keys, np.int64)
    return np.stack([(k >> (2 * _BITS)) & _MASK, (k >> _BITS) & _MASK, k & _MASK], axis=-1) - _OFFSET


def lookup(sorted_keys: np.ndarray, keys: np.ndarray) -> np.ndarray:
    """Row of each key in `sorted_keys`, -1 where absent. sorted_keys [M] ascending; keys [P]."""
    if sorted_keys.size == 0:
        return np.full(keys.shape, -1, np.int64)
    idx = np.searchsorted(sorted_keys, keys)
    idx = np.minimum(idx, sorted_keys.size - 1)
    return np.where(sorted_keys[idx] == keys, idx, -1)


def lift_pixels(u: np.ndarray, v: np.ndarray, depth: np.ndarray, K: np.ndarray, c2w: np.ndarray) -> np.ndarray:
    """World points of pixels (u, v) at z-depth `depth`, all [P]; K [3, 3], c2w [4, 4] -> [P, 3]."""
    from geometry.cameras import lift

    return lift(u, v, depth, np.asarray(K), np.asarray(c2w))


def valid_depth(depth: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(depth) & (depth > 0)
    return ok if valid is None else ok & np.asarray(valid, bool)
