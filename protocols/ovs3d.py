"""3D-OVS (Liu et al. 2023): mIoU / mAcc of per-pixel argmax over the scene's classes.

Layout of a scene's ground truth, as published:

    <scene>/segmentations/classes.txt            one class name per line (the scene's vocabulary)
    <scene>/segmentations/<view>/<class>.png     a binary mask (255 = the class) per class per view

`<view>` is the image's index in the scene (e.g. `00`, `12`). A class with no file in a view is
absent from it. Masks are read as greyscale (RGB masks use their first channel's value > 127).
A pixel covered by no mask is unlabelled and ignored; a pixel covered by several takes the first of
them in `classes.txt` order. The prediction of a pixel is the argmax over the scene's classes of
its score (relevancy or similarity), or a label map in `classes.txt` order. Scores are the global
confusion matrix over all labelled pixels of all views (`protocols.metrics`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import cv2
import numpy as np

from pipeline.stage import StageError
from protocols.metrics import SegmentationScores, confusion_matrix, scores_from_confusion


@dataclass
class Ovs3dGroundTruth:
    classes: list[str]
    labels: dict[str, np.ndarray]  # view name -> [H, W] i16 class index, -1 unlabelled


def read_classes(path: Path) -> list[str]:
    try:
        lines = Path(path).read_text().splitlines()
    except OSError as e:
        raise StageError(f"{path}: expected the 3D-OVS class list classes.txt ({e})") from None
    classes = [line.strip() for line in lines if line.strip()]
    if not classes:
        raise StageError(f"{path}: expected one class name per line, found none")
    return classes


def read_mask(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise StageError(f"{path}: expected a readable PNG mask")
    return img > 127


def read_ovs3d_segmentations(scene_root: Path | str) -> Ovs3dGroundTruth:
    """Read `<scene_root>/segmentations/` into one label map per view."""
    seg = Path(scene_root) / "segmentations"
    classes = read_classes(seg / "classes.txt")
    views = sorted(p for p in seg.iterdir() if p.is_dir()) if seg.is_dir() else []
    if not views:
        raise StageError(f"{seg}: expected one folder per annotated view, found none")
    labels: dict[str, np.ndarray] = {}
    for view in views:
        label_map: np.ndarray | None = None
        for index, name in enumerate(classes):
            path = view / f"{name}.png"
            if not path.exists():
                continue
            mask = read_mask(path)
            if label_map is None:
                label_map = np.full(mask.shape, -1, dtype=np.int16)
            elif mask.shape != label_map.shape:
                raise StageError(f"{path}: mask {mask.shape} but other masks of view {view.name} are {label_map.shape}")
            label_map[mask & (label_map < 0)] = index
        if label_map is None:
            raise StageError(f"{view}: expected masks named after classes.txt ({classes}), found none")
        labels[view.name] = label_map
    return Ovs3dGroundTruth(classes, labels)


def _resize_labels(labels: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    if labels.shape == shape:
        return labels
    return cv2.resize(labels.astype(np.int16), (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST)


def evaluate_ovs3d(gt: Ovs3dGroundTruth, predictions: Mapping[str, np.ndarray]) -> SegmentationScores:
    """Score predictions of the annotated views.

    predictions: view name -> [C, H, W] scores over `gt.classes` (argmax taken) or [H, W] labels in
    `gt.classes` order. Ground truth is resized (nearest) to the prediction's resolution, since the
    benchmark's masks are full resolution (4032 x 3024) and renders usually are not.
    """
    num_classes = len(gt.classes)
    conf = np.zeros((num_classes, num_classes), dtype=np.int64)
    missed = np.zeros(num_classes, dtype=np.int64)
    for view, gt_labels in gt.labels.items():
        if view not in predictions:
            raise StageError(f"3D-OVS: no prediction for annotated view {view!r}; have {sorted(predictions)}")
        pred = np.asarray(predictions[view])
        if pred.ndim == 3:
            if pred.shape[0] != num_classes:
                raise StageError(f"3D-OVS view {view}: scores for {pred.shape[0]} classes, classes.txt has {num_classes}")
            pred = np.argmax(pred, axis=0)
        c, m = confusion_matrix(_resize_labels(gt_labels, pred.shape), pred, num_classes)
        conf += c
        missed += m
    return scores_from_confusion(conf, missed)
