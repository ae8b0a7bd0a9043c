"""A simulated pixel-level VLM: per-pixel features built from ground-truth labels and text embeddings.

No VLM weights exist offline, so for scenes with ground-truth labels we build what a model like
OpenSeg would output — features that live in the text-embedding space — and corrupt them with the
failure modes CRR exists to repair (paper §4.2, Fig. 5 column (a)). Every corruption is seeded by
(seed, view), so it differs from view to view (multi-view inconsistency) yet is reproducible.

The pipeline of one view (labels [H, W] -> features [fh, fw, D], fh = ceil(H / s)):
0. unlabelled pixels (-1, e.g. Replica's void) take the class of the nearest labelled pixel: a
   real VLM sees whatever is there and answers with confidence like anywhere else, so the
   ground truth's "unlabelled" mask never shows in the features (it would leak into step a).
1. class fractions: the one-hot labels average-pooled over s x s blocks (the VLM's resolution).
2. whole-object confusions (`confusion_prob`, `confusion_strength`, `confusion_top_k`,
   `confusion_max_area`): each connected object (a connected component of one class) is, with
   probability `confusion_prob`, given the features of a confusable other class — one of the
   `confusion_top_k` classes whose text embedding is closest to its own. A fraction
   s ~ U(`confusion_strength`, 1) of its mass moves to that class, so its argmax flips and it stays
   confident. Objects larger than `confusion_max_area` of the image are never confused.
3. missed regions (`missed_per_view`, `missed_size`, `missed_background_prob`): a Poisson number of
   rectangles per view (side ~ U(0.5, 1) * `missed_size` of the shorter image side) whose content
   is replaced — with probability `missed_background_prob` by the view's most frequent class
   (a confident "wall" hallucination), otherwise by noise (a random direction, unconfident).
4. blurred, bleeding boundaries (`boundary_blur`): the fractions are smoothed by a Gaussian of
   `boundary_blur` feature pixels, so classes bleed into their neighbours across boundaries.
5. embedding: features = fractions @ T (a view with no labelled pixel at all gets random directions).
6. reduced confidence (`lowconf_fraction`, `lowconf_strength`, `lowconf_class_weight`): on a smooth
   random field covering about `lowconf_fraction` of the image, features are mixed by up to
   `lowconf_strength` with a distractor: a random direction pulled towards the mean embedding of
   three random classes of the vocabulary (weight `lowconf_class_weight`, drawn per view). The VLM
   hesitates there: the confidence falls below tau1 and, where the mix is strong, the argmax is one
   of the distractor's classes — wrong pixels that step a exists to keep out of 3D.
7. additive noise (`noise_std`): i.i.d. Gaussian noise of norm ~ `noise_std` per feature.
8. L2 normalisation.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np


@dataclass(frozen=True)
class SimulatedVLM:
    """Corruption knobs (see the module docstring for what each does)."""

    boundary_blur: float = 1.5
    """Gaussian sigma, in feature pixels, smoothing class fractions across boundaries (bleeding)."""
    confusion_prob: float = 0.35
    """Probability that an object (connected class component) is given a confusable class, per view."""
    confusion_strength: float = 0.75
    """A confused object moves U(confusion_strength, 1) of its mass to the other class."""
    confusion_top_k: int = 3
    """The confusable class is drawn from the k nearest classes in text space."""
    confusion_max_area: float = 0.35
    """Objects covering more than this fraction of the image are never confused."""
    missed_per_view: float = 1.0
    """Mean (Poisson) number of missed rectangles per view."""
    missed_size: float = 0.3
    """Side of a missed rectangle, U(0.5, 1) times this fraction of the shorter side."""
    missed_background_prob: float = 0.5
    """A missed rectangle becomes the view's dominant class with this probability, else noise."""
    lowconf_fraction: float = 0.5
    """Fraction of each view on which features are mixed with a random direction."""
    lowconf_strength: float = 0.9
    """The largest weight of the distractor mixed in there (1 = the distractor alone)."""
    lowconf_class_weight: float = 0.6
    """How much the distractor leans to one random class (per view) rather than a random direction."""
    noise_std: float = 0.05
    """Norm of the additive i.i.d. Gaussian noise per feature (features are unit vectors)."""
    min_object_px: int = 64
    """Objects smaller than this many image pixels are never confused."""
    seed: int = 0
    """Seed of the simulated corruptions (each view draws from (seed, view))."""

    # checked when a config loads (pipeline/config.py: features.simulated.*)
    RANGES: ClassVar[dict] = {
        "boundary_blur": {"range": (0, None, False, False)}, "confusion_prob": {"range": (0, 1, False, False)},
        "confusion_strength": {"range": (0, 1, False, False)}, "confusion_top_k": {"range": (1, None, False, False)},
        "confusion_max_area": {"range": (0, 1, False, False)}, "min_object_px": {"range": (0, None, False, False)},
        "missed_per_view": {"range": (0, None, False, False)}, "missed_size": {"range": (0, 1, False, False)},
        "missed_background_prob": {"range": (0, 1, False, False)}, "lowconf_fraction": {"range": (0, 1, False, False)},
        "lowconf_strength": {"range": (0, 1, False, False)}, "lowconf_class_weight": {"range": (0, 1, False, False)},
        "noise_std": {"range": (0, None, False, False)}, "seed": {"range": (0, None, False, False)},
    }


def feature_shape(height: int, width: int, scale: int) -> tuple[int, int]:
    """(fh, fw): image pixel (v, u) belongs to feature pixel (v // scale, u // scale)."""
    return -(-height // scale), -(-width // scale)


def pooled_fractions(labels: np.ndarray, num_classes: int, scale: int) -> np.ndarray:
    """Per-block class fractions, [fh, fw, K] float32; unlabelled (-1) pixels count for no class.

    labels: [H, W] int, -1 unlabelled.
    """
    H, W = labels.shape
    fh, fw = feature_shape(H, W, scale)
    padded = np.full((fh * scale, fw * scale), -1, dtype=np.int64)
    padded[:H, :W] = labels
    valid = padded >= 0
    onehot = np.zeros((fh * scale * fw * scale, num_classes), np.float32)
    idx = np.flatnonzero(valid)
    onehot[idx, padded.reshape(-1)[idx]] = 1.0
    blocks = onehot.reshape(fh, scale, fw, scale, num_classes).sum(axis=(1, 3))
    return blocks / float(scale * scale)


def _pooled_mask(mask: np.ndarray, scale: int) -> np.ndarray:  # mask [H, W] bool -> [fh, fw] fraction
    H, W = mask.shape
    fh, fw = feature_shape(H, W, scale)
    padded = np.zeros((fh * scale, fw * scale), np.float32)
    padded[:H, :W] = mask
    return padded.reshape(fh, scale, fw, scale).mean(axis=(1, 3))


def _random_unit(rng: np.random.Generator, shape: tuple[int, ...], dim: int) -> np.ndarray:
    r = rng.standard_normal((*shape, dim), dtype=np.float32)
    return r / np.maximum(np.linalg.norm(r, axis=-1, keepdims=True), 1e-12)


def _smooth_field(rng: np.random.Generator, fh: int, fw: int, fraction: float) -> np.ndarray:
    """A smooth [fh, fw] field in [0, 1] that is positive on about `fraction` of the cells."""
    import cv2

    if fraction <= 0:
        return np.zeros((fh, fw), np.float32)
    coarse = rng.random((4, 4)).astype(np.float32)
    field = cv2.resize(coarse, (fw, fh), interpolation=cv2.INTER_CUBIC)
    thresh = np.quantile(field, 1.0 - min(fraction, 1.0))
    field = np.clip((field - thresh) / max(float(field.max() - thresh), 1e-6), 0.0, 1.0)
    return field


def fill_unlabelled(labels: np.ndarray) -> np.ndarray:
    """Every unlabelled (< 0) pixel takes the class of its nearest labelled pixel (step 0)."""
    from scipy import ndimage

    void = labels < 0
    if not void.any() or void.all():
        return labels
    _, (iy, ix) = ndimage.distance_transform_edt(void, return_indices=True)
    return labels[iy, ix]


def simulate_view(labels: np.ndarray, text: np.ndarray, view: int, cfg: SimulatedVLM,
                  feature_scale: int = 4) -> np.ndarray:
    """Simulated VLM features of one view, [fh, fw, D] float32, unit rows.

    labels: [H, W] int ground-truth class indices, -1 unlabelled; text: [K, D] unit text embeddings.
    """
    import cv2
    from scipy import ndimage

    K, D = text.shape
    s = int(feature_scale)
    H, W = labels.shape
    fh, fw = feature_shape(H, W, s)
    rng = np.random.default_rng([int(cfg.seed), int(view)])
    labels = fill_unlabelled(labels)
    frac = pooled_fractions(labels, K, s)  # [fh, fw, K]

    # Whole-object confusions: confusable partners are the nearest classes in text space.
    if cfg.confusion_prob > 0 and K > 1:
        sim = text @ text.T
        np.fill_diagonal(sim, -np.inf)
        partners = np.argsort(-sim, axis=1)[:, : max(1, min(cfg.confusion_top_k, K - 1))]
        for c in np.unique(labels[labels >= 0]):
            n, comp = cv2.connectedComponents((labels == c).astype(np.uint8), connectivity=8)
            for obj in range(1, n):
                # Draw for every object so the random stream does not depend on object sizes.
                draw, strength, pick = rng.random(), rng.uniform(cfg.confusion_strength, 1.0), rng.integers(1 << 30)
                obj_mask = comp == obj
                area = int(obj_mask.sum())
                if area < cfg.min_object_px or area > cfg.confusion_max_area * H * W or draw >= cfg.confusion_prob:
                    continue
                other = int(partners[c][pick % partners.shape[1]])
                moved = strength * _pooled_mask(obj_mask, s) * frac[..., c]
                frac[..., c] -= moved
                frac[..., other] += moved

    # Missed regions: a confident background hallucination or plain noise.
    noise_cells = np.zeros((fh, fw), bool)
    if cfg.missed_per_view > 0:
        present = labels[labels >= 0]
        background = int(np.bincount(present, minlength=K).argmax()) if present.size else 0
        for _ in range(int(rng.poisson(cfg.missed_per_view))):
            side = max(1, int(round(rng.uniform(0.5, 1.0) * cfg.missed_size * min(fh, fw))))
            y0, x0 = int(rng.integers(0, max(1, fh - side + 1))), int(rng.integers(0, max(1, fw - side + 1)))
            box = (slice(y0, y0 + side), slice(x0, x0 + side))
            if rng.random() < cfg.missed_background_prob:
                mass = frac[box].sum(axis=-1)
                frac[box] = 0.0
                frac[box + (background,)] = mass
            else:
                noise_cells[box] = True

    if cfg.boundary_blur > 0:
        frac = ndimage.gaussian_filter(frac, sigma=(cfg.boundary_blur, cfg.boundary_blur, 0), mode="nearest")

    feats = frac.reshape(-1, K).astype(np.float32) @ text  # [fh*fw, D]
    feats = feats.reshape(fh, fw, D)
    empty = frac.sum(axis=-1) < 1e-6
    feats /= np.maximum(np.linalg.norm(feats, axis=-1, keepdims=True), 1e-12)
    replaced = empty | noise_cells
    feats[replaced] = _random_unit(rng, (int(replaced.sum()),), D)

    if cfg.lowconf_strength > 0:
        a = (cfg.lowconf_strength * _smooth_field(rng, fh, fw, cfg.lowconf_fraction))[..., None]
        hesitant = text[rng.choice(K, size=min(3, K), replace=False)].mean(axis=0)
        distractor = cfg.lowconf_class_weight * hesitant + \
            (1.0 - cfg.lowconf_class_weight) * _random_unit(rng, (fh, fw), D)
        distractor /= np.maximum(np.linalg.norm(distractor, axis=-1, keepdims=True), 1e-12)
        feats = (1.0 - a) * feats + a * distractor
    if cfg.noise_std > 0:
        feats += (cfg.noise_std / np.sqrt(D)) * rng.standard_normal(feats.shape, dtype=np.float32)
    feats /= np.maximum(np.linalg.norm(feats, axis=-1, keepdims=True), 1e-12)
    return feats.astype(np.float32)
