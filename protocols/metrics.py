"""Segmentation and image metrics shared by every protocol.

Convention (DESIGN.md, "metrics.json"): a global confusion matrix over all evaluated pixels, rows
= ground truth, columns = prediction; pixels whose ground truth is unlabelled (< 0 or outside the
vocabulary) are ignored; mIoU and mAcc average over the classes present in the ground truth only,
so a class the scene does not contain neither helps nor hurts. A labelled pixel the model left
without a prediction (pred < 0) counts as a miss of its true class.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SegmentationScores:
    """Scores derived from one confusion matrix; NaN per class where the class is absent from GT."""

    class_iou: np.ndarray  # [C] f64, NaN where the class has no GT pixel
    class_acc: np.ndarray  # [C] f64 (recall), NaN where the class has no GT pixel
    present: np.ndarray  # [C] bool, class has GT pixels
    miou: float
    macc: float
    pixel_acc: float


def confusion_matrix(gt: np.ndarray,  # [...] int, any shape
                     pred: np.ndarray,  # same shape as gt
                     num_classes: int) -> tuple[np.ndarray, np.ndarray]:
    """Counts of (gt, pred) pairs over labelled pixels.

    gt, pred: integer arrays of the same shape; gt < 0 or >= num_classes is unlabelled (ignored).
    Returns (confusion [C, C] int64, unpredicted [C] int64): the second counts labelled pixels whose
    prediction is < 0 or >= num_classes, which are misses of their true class.
    """
    gt = np.asarray(gt).reshape(-1).astype(np.int64)
    pred = np.asarray(pred).reshape(-1).astype(np.int64)
    if gt.shape != pred.shape:
        raise ValueError(f"confusion_matrix: gt has {gt.size} pixels, pred {pred.size}")
    labelled = (gt >= 0) & (gt < num_classes)
    gt, pred = gt[labelled], pred[labelled]
    predicted = (pred >= 0) & (pred < num_classes)
    conf = np.bincount(gt[predicted] * num_classes + pred[predicted], minlength=num_classes * num_classes)
    unpredicted = np.bincount(gt[~predicted], minlength=num_classes)
    return conf.reshape(num_classes, num_classes).astype(np.int64), unpredicted.astype(np.int64)


def scores_from_confusion(confusion: np.ndarray,  # [C, C] rows GT, columns prediction
                          unpredicted: np.ndarray | None = None,  # [C]
                          ) -> SegmentationScores:
    """Per-class IoU = TP / (TP + FP + FN), accuracy = TP / (TP + FN), means over present classes."""
    conf = np.asarray(confusion, dtype=np.float64)
    num_classes = conf.shape[0]
    missed = np.zeros(num_classes) if unpredicted is None else np.asarray(unpredicted, dtype=np.float64)
    tp = np.diag(conf)
    gt_count = conf.sum(axis=1) + missed
    pred_count = conf.sum(axis=0)
    present = gt_count > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        iou = np.where(present, tp / (gt_count + pred_count - tp), np.nan)
        acc = np.where(present, tp / gt_count, np.nan)
    total = gt_count.sum()
    return SegmentationScores(
        class_iou=iou,
        class_acc=acc,
        present=present,
        miou=float(np.mean(iou[present])) if present.any() else float("nan"),
        macc=float(np.mean(acc[present])) if present.any() else float("nan"),
        pixel_acc=float(tp.sum() / total) if total > 0 else float("nan"),
    )


def segmentation_scores(gt: np.ndarray, pred: np.ndarray, num_classes: int) -> SegmentationScores:
    """`scores_from_confusion(confusion_matrix(gt, pred, num_classes))`."""
    conf, unpredicted = confusion_matrix(gt, pred, num_classes)
    return scores_from_confusion(conf, unpredicted)


def psnr(rendered: np.ndarray,  # [H, W, 3] (any shape)
         reference: np.ndarray,  # same shape
         max_value: float = 255.0) -> float:
    """Peak signal-to-noise ratio in dB of one image (any shape, same for both); inf when equal."""
    a = np.asarray(rendered, dtype=np.float64)
    b = np.asarray(reference, dtype=np.float64)
    if a.shape != b.shape:
        raise ValueError(f"psnr: rendered {a.shape} vs reference {b.shape}")
    mse = float(np.mean((a - b) ** 2))
    if mse == 0.0:
        return float("inf")
    return float(10.0 * np.log10(max_value**2 / mse))


def mean_psnr(rendered: np.ndarray,  # [V, H, W, 3]
              reference: np.ndarray,  # [V, H, W, 3]
              max_value: float = 255.0) -> float:
    """Mean over views of per-view PSNR (the 3DGS convention), for stacks [V, H, W, 3]."""
    if len(rendered) != len(reference):
        raise ValueError(f"mean_psnr: {len(rendered)} rendered views vs {len(reference)} references")
    return float(np.mean([psnr(r, g, max_value) for r, g in zip(rendered, reference)]))
