"""3D localisation against oriented 3D boxes: a text query selects Gaussians, and it is a hit when
the centroid of its selected Gaussians lies inside a ground-truth box of its label.

Replica's `info_semantic.json` (habitat export) lists
`objects: [{"id", "class_id", "class_name", "oriented_bbox": {"abb": {"center", "sizes"},
"orientation": {"rotation": [x, y, z, w], "translation": [tx, ty, tz]}}}]`: an axis-aligned box
(`abb`) in the box frame and the box-to-world transform; as habitat-sim reads it
(`ReplicaSemanticScene.cpp`: Eigen quaternion coefficients, x y z w), the world centre is
R @ abb.center + t and the box's axes are R's columns. Undefined objects (class id < 0 or a name
"undefined") are dropped. The habitat frame need not be the frame of a capture's poses: pass
`world_from_boxes` (4x4) to bring the boxes into the scene's frame.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from pipeline.stage import StageError


@dataclass(frozen=True)
class OrientedBox:
    label: str
    class_id: int
    object_id: int
    center: np.ndarray  # [3] world centre
    half_sizes: np.ndarray  # [3] half extents along the box axes
    rotation: np.ndarray  # [3, 3] box-to-world; columns are the box axes

    def contains(self, points: np.ndarray, eps: float = 1e-9) -> np.ndarray:
        """points [N, 3] (or [3]) -> [N] bool, inside or on the box."""
        p = np.atleast_2d(np.asarray(points, dtype=np.float64))
        local = (p - self.center) @ self.rotation  # R^T (p - c), row-wise
        return np.all(np.abs(local) <= self.half_sizes + eps, axis=1)


def quat_xyzw_to_matrix(q: Sequence[float]) -> np.ndarray:
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def read_replica_boxes(path: Path | str, world_from_boxes: np.ndarray | None = None) -> list[OrientedBox]:
    """Every defined object's oriented box from a Replica `info_semantic.json`."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
        objects = data["objects"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise StageError(f"{path}: expected Replica info_semantic.json with an 'objects' list ({e})") from None
    transform = np.eye(4) if world_from_boxes is None else np.asarray(world_from_boxes, dtype=np.float64)
    if transform.shape != (4, 4):
        raise StageError(f"world_from_boxes: expected a 4x4 matrix, got {transform.shape}")
    boxes = []
    for k, obj in enumerate(objects):
        try:
            name, class_id = str(obj["class_name"]), int(obj["class_id"])
            obb = obj["oriented_bbox"]
            center = np.asarray(obb["abb"]["center"], dtype=np.float64)
            sizes = np.asarray(obb["abb"]["sizes"], dtype=np.float64)
            rot = quat_xyzw_to_matrix(obb["orientation"]["rotation"])
            trans = np.asarray(obb["orientation"].get("translation", [0, 0, 0]), dtype=np.float64)
        except (KeyError, ValueError, TypeError, ZeroDivisionError) as e:
            raise StageError(f"{path}: objects[{k}]: expected class_name, class_id and oriented_bbox "
                             f"{{abb: {{center, sizes}}, orientation: {{rotation xyzw, translation}}}} ({e})") from None
        if class_id < 0 or name == "undefined":
            continue
        rotation = transform[:3, :3] @ rot
        world_center = transform[:3, :3] @ (rot @ center + trans) + transform[:3, 3]
        # a similarity transform scales the extents; the rotation part is re-orthonormalised
        scale = np.cbrt(abs(np.linalg.det(transform[:3, :3])))
        boxes.append(OrientedBox(name, class_id, int(obj.get("id", k)), world_center, sizes / 2 * scale, rotation / scale))
    return boxes


def selection_centroid(means: np.ndarray,  # [N, 3]
                       selected: np.ndarray,  # [N] bool
                       weights: np.ndarray | None = None,  # [N], e.g. opacities
                       ) -> np.ndarray | None:
    """Centroid [3] of the selected Gaussians (means [N, 3], selected [N] bool), None when empty."""
    sel = np.asarray(selected, dtype=bool)
    if not sel.any():
        return None
    pts = np.asarray(means, dtype=np.float64)[sel]
    if weights is None:
        return pts.mean(axis=0)
    w = np.asarray(weights, dtype=np.float64)[sel]
    return (pts * w[:, None]).sum(axis=0) / max(w.sum(), 1e-12)


@dataclass
class Loc3dResult:
    accuracy: float  # hits / queries
    hits: dict[str, bool]


def evaluate_loc3d(boxes: Sequence[OrientedBox], centroids: Mapping[str, np.ndarray | None]) -> Loc3dResult:
    """A query (label -> centroid of its selection, None when it selected nothing) hits when the
    centroid lies in any box of that label. Every label must name at least one box."""
    by_label: dict[str, list[OrientedBox]] = {}
    for b in boxes:
        by_label.setdefault(b.label, []).append(b)
    hits = {}
    for label, centroid in centroids.items():
        if label not in by_label:
            raise StageError(f"3D localisation: query {label!r} has no ground-truth box; labels are {sorted(by_label)}")
        hits[label] = centroid is not None and any(bool(b.contains(centroid)[0]) for b in by_label[label])
    if not hits:
        raise StageError("3D localisation: no queries to score")
    return Loc3dResult(float(np.mean(list(hits.values()))), hits)
