"""Simulated VLM v2 (`features.model: v2`): errors that look like those of real dense VLMs.

v1 (backends/vlm_simulated.py) draws every corruption independently per view, so a multi-view
average undoes it by construction. Real dense VLMs (OpenSeg, LSeg, MaskCLIP) fail *consistently*.
v2 builds the features of one view from its ground-truth labels with these failures, each a switch
(features.Params field in brackets; its "alone" 2D mIoU is measured by `python -m apps.study
simulator` and written to the README, never quoted here):

1. view-consistent confusions [`consistent_confusion`, `..._classes`, `..._views`, `..._strength`]:
   a scene-level plan picks a fraction of the scene's classes and gives each one confusable partner,
   its nearest class in text-embedding space among the whole queried vocabulary (distractors
   included). In a fraction `consistent_confusion_views` of the views (drawn per view) a smooth random
   part of the class's pixels, covering U(0.5, 1) of them (per-view extent), moves
   `consistent_confusion_strength` of its mass to the partner. Stands for: the same object read as a
   near class from most viewpoints (the cabinet that is "shelf" everywhere), the multi-view
   inconsistency and wrong labels of econSG's Fig. 1 / Fig. 5(a) that voting cannot outvote.
2. patch-resolution features [`patch_stride`, image pixels; 0 = off]: class fractions are averaged
   over stride x stride patches and bilinearly upsampled to the output grid, as dense CLIP-style
   features are (MaskCLIP: ViT patch tokens at stride 14-16 upsampled; LSeg / OpenSeg decode at
   1/2 - 1/4 resolution): blocky, bleeding boundaries aligned with the patch grid.
3. image-text modality gap [`modality_gap`, `gap_text_weight`, `gap_offset_weight`,
   `gap_perp_weight`]: image feature = a * (fractions @ T) + b * g + c * n, normalised, where g is one
   offset shared by every pixel (a fixed random direction of the "model", i.e. of `seed`) and n a
   component outside the span of the text embeddings (a shared direction plus per-pixel jitter,
   projected off span(T)). Cosines then sit in the low range real CLIP image-text cosines have
   (about 0.1 - 0.35; Liang et al., "Mind the Gap", NeurIPS 2022), and a fixed softmax temperature
   means nothing: features.temperature_rule derives it from the features (stages/features.py).
4. context absorption [`absorb_small`, `absorb_prob`, `absorb_area`, `absorb_thin_px`,
   `absorb_corr_views`]: connected objects smaller than `absorb_area` of the image or thinner than
   `absorb_thin_px` (largest inscribed radius) take the label of what surrounds them, in runs of
   neighbouring views (a per-class random process over the view index with correlation length
   `absorb_corr_views`, below `absorb_prob`). Stands for: small and thin objects melting into the
   wall or floor in patch-level CLIP features, whose tokens are dominated by their context
   (MaskCLIP, SCLIP; the small-object misses LERF and LangSplat report).
5. open vocabulary with distractors [`open_vocabulary`: "scannet20" or "none"]: the queried vocabulary
   is ScanNet's 20 benchmark classes mapped to the scene's classes by name (`ALIASES`), plus the
   scene's classes the list lacks; the list's other classes are distractors that compete in every
   softmax and can be confusion partners (item 1) — classes a real query list holds and the room has
   not.
6. per-view randomness [`per_view_weight`; 0 = off]: v1's corruptions (whole-object confusions per
   view, missed rectangles, low-confidence distractor mixing, noise) at `per_view_weight` times
   v1's default rates.

Unlabelled pixels (-1) are never passed on as a marker: they take the nearest labelled pixel's class
before anything else, so they get features like any other pixel, as a real VLM's would be.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

SCANNET20 = ("wall", "floor", "cabinet", "bed", "chair", "sofa", "table", "door", "window", "bookshelf",
             "picture", "counter", "desk", "curtain", "refrigerator", "shower curtain", "toilet", "sink",
             "bathtub", "otherfurniture")
"""ScanNet's 20 benchmark classes (the queried vocabulary of `open_vocabulary: scannet20`)."""

ALIASES = {"shelf": "bookshelf", "bookcase": "bookshelf", "fridge": "refrigerator", "couch": "sofa",
           "tv": "television"}
"""Scene class name -> the vocabulary's name for it."""


@dataclass(frozen=True)
class SimulatedVLMv2:
    """Switches and knobs of v2 (see the module docstring)."""

    consistent_confusion: bool = True
    """Scene-level confusions of classes with their nearest class in text space."""
    consistent_confusion_classes: float = 0.5
    """Fraction of the scene's classes given a consistent confusion."""
    consistent_confusion_views: float = 0.8
    """Fraction of the views (drawn per view) in which a confused class is confused."""
    consistent_confusion_strength: float = 0.75
    """Share of the confused part's mass moved to the partner class."""
    patch_stride: int = 8
    """Patch size in image pixels the features are computed at (0 or 1 = off)."""
    modality_gap: bool = True
    """Image features = a mix of text embeddings plus a shared offset and a component outside the text
    span (low cosine range, like CLIP's)."""
    gap_text_weight: float = 0.3
    """Weight a of the text-space part."""
    gap_offset_weight: float = 0.8
    """Weight b of the shared offset."""
    gap_perp_weight: float = 0.5
    """Weight c of the component outside span(T)."""
    absorb_small: bool = True
    """Small / thin objects take their surroundings' label, in runs of neighbouring views."""
    absorb_prob: float = 0.6
    """Fraction of the views in which a class's small / thin objects are absorbed."""
    absorb_area: float = 0.01
    """Objects below this fraction of the image count as small."""
    absorb_thin_px: float = 3.0
    """Objects whose largest inscribed radius is below this many pixels count as thin."""
    absorb_corr_views: float = 6.0
    """Correlation length, in views, of absorption along the camera path."""
    per_view_weight: float = 0.3
    """V1's per-view corruptions at this fraction of v1's default rates (0 = off)."""
    noise_std: float = 0.05
    """Norm of the additive i.i.d. Gaussian noise per feature (features are unit vectors)."""
    seed: int = 0
    """Seed of the simulated corruptions (each view draws from (seed, view))."""

    # checked when a config loads (pipeline/config.py: features.simulated_v2.*)
    RANGES: ClassVar[dict] = {
        "consistent_confusion_classes": {"range": (0, 1, False, False)},
        "consistent_confusion_views": {"range": (0, 1, False, False)},
        "consistent_confusion_strength": {"range": (0, 1, False, False)},
        "patch_stride": {"range": (0, 256, False, False)}, "gap_text_weight": {"range": (0, None, False, False)},
        "gap_offset_weight": {"range": (0, None, False, False)}, "gap_perp_weight": {"range": (0, None, False, False)},
        "absorb_prob": {"range": (0, 1, False, False)}, "absorb_area": {"range": (0, 1, False, False)},
        "absorb_thin_px": {"range": (0, None, False, False)}, "absorb_corr_views": {"range": (0, None, True, False)},
        "per_view_weight": {"range": (0, None, False, False)}, "noise_std": {"range": (0, None, False, False)},
        "seed": {"range": (0, None, False, False)},
    }


def vocabulary(scene_names: list[str], open_vocabulary: str) -> tuple[list[str], list[str], int]:
    """(class names, names to embed, number of scene classes): the scene's classes first, in their
    order (so index k < K_scene is scene class k), then the list's classes the scene lacks."""
    if open_vocabulary == "none":
        return list(scene_names), list(scene_names), len(scene_names)
    if open_vocabulary != "scannet20":
        raise ValueError(f"features.open_vocabulary: expected 'scannet20' or 'none', got {open_vocabulary!r}")
    embed = [ALIASES.get(n.lower(), n) for n in scene_names]
    taken = {e.lower() for e in embed}
    extra = [c for c in SCANNET20 if c not in taken]
    return list(scene_names) + extra, embed + extra, len(scene_names)


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)


def _smooth(rng: np.random.Generator, h: int, w: int, cells: int = 4) -> np.ndarray:
    """A smooth random [h, w] field, values roughly uniform in rank."""
    import cv2

    coarse = rng.random((cells, cells)).astype(np.float32)
    return cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)


class ScenePlan:
    """What is fixed for a whole scene (or model): confusion partners, gap directions, absorption runs."""

    def __init__(self, cfg: SimulatedVLMv2, text: np.ndarray, num_scene_classes: int, num_views: int):
        self.cfg, self.text, self.Ks, self.num_views = cfg, text, int(num_scene_classes), int(num_views)
        K, D = text.shape
        rng = np.random.default_rng([int(cfg.seed), 7_000_001])
        sim = text @ text.T
        np.fill_diagonal(sim, -np.inf)
        self.partner = np.argmax(sim, axis=1)  # nearest class in text space, distractors included
        n_conf = int(round(cfg.consistent_confusion_classes * self.Ks)) if cfg.consistent_confusion else 0
        order = rng.permutation(self.Ks)
        self.confused = np.zeros(K, bool)
        self.confused[order[:n_conf]] = True
        # modality gap: a shared offset and a direction outside span(T)
        q, _ = np.linalg.qr(text.T.astype(np.float64))  # [D, K] orthonormal basis of span(T)
        self.span = q.astype(np.float32)
        self.offset = _unit(rng.standard_normal(D).astype(np.float32))
        perp = rng.standard_normal(D).astype(np.float32)
        self.perp = _unit(perp - self.span @ (self.span.T @ perp))
        # absorption: per class a random process over views, knots every absorb_corr_views views
        step = max(float(cfg.absorb_corr_views), 1.0)
        knots = int(np.ceil(max(num_views, 1) / step)) + 2
        self.absorb_knots = rng.random((K, knots)).astype(np.float32)
        self.absorb_step = step

    def absorbed(self, cls: int, view: int) -> bool:
        x = view / self.absorb_step
        i = int(np.floor(x))
        f = x - i
        row = self.absorb_knots[cls]
        value = (1 - f) * row[min(i, len(row) - 1)] + f * row[min(i + 1, len(row) - 1)]
        # the average of two uniforms is not uniform: compare with the matching quantile
        return bool(value < _mix_quantile(self.cfg.absorb_prob, f))

    def to_text_space(self, frac: np.ndarray) -> np.ndarray:
        return frac.reshape(-1, frac.shape[-1]) @ self.text


def _mix_quantile(p: float, f: float) -> float:
    """q with P((1 - f) U1 + f U2 < q) = p for independent uniforms (a triangular-ish law)."""
    a, b = min(f, 1 - f), max(f, 1 - f)
    if a < 1e-6:
        return p
    # CDF of the sum of U(0, a) and U(0, b), a <= b, on [0, 1]
    if p <= a / (2 * b):
        return float(np.sqrt(2 * a * b * p))
    if p <= 1 - a / (2 * b):
        return float(b * p + a / 2)
    return float(1 - np.sqrt(2 * a * b * (1 - p)))


def fill_unlabelled(labels: np.ndarray) -> np.ndarray:
    """Unlabelled pixels (-1) take the class of the nearest labelled pixel (all -1 stays -1)."""
    from scipy import ndimage

    missing = labels < 0
    if not missing.any() or missing.all():
        return labels
    idx = ndimage.distance_transform_edt(missing, return_distances=False, return_indices=True)
    return labels[idx[0], idx[1]]


def _absorb(labels: np.ndarray, plan: ScenePlan, view: int) -> np.ndarray:
    import cv2

    cfg = plan.cfg
    H, W = labels.shape
    out = labels.copy()
    ring_kernel = np.ones((5, 5), np.uint8)
    for c in np.unique(labels[labels >= 0]):
        if not plan.absorbed(int(c), view):
            continue
        n, comp = cv2.connectedComponents((labels == c).astype(np.uint8), connectivity=8)
        for obj in range(1, n):
            m = comp == obj
            area = int(m.sum())
            radius = float(cv2.distanceTransform(np.pad(m, 1).astype(np.uint8), cv2.DIST_L2, 3).max())
            if area > cfg.absorb_area * H * W and radius > cfg.absorb_thin_px:
                continue
            ring = (cv2.dilate(m.astype(np.uint8), ring_kernel) > 0) & ~m & (labels >= 0) & (labels != c)
            if not ring.any():
                continue
            out[m] = np.bincount(labels[ring]).argmax()
    return out


def simulate_view_v2(labels: np.ndarray, plan: ScenePlan, view: int, feature_scale: int = 4) -> np.ndarray:
    """Features of one view, [fh, fw, D] float32 unit rows (fh = ceil(H / feature_scale)).

    labels: [H, W] int scene class indices, -1 unlabelled.
    """
    import cv2

    from backends.vlm_simulated import _random_unit, _smooth_field, feature_shape, pooled_fractions

    cfg, text = plan.cfg, plan.text
    K, D = text.shape
    H, W = labels.shape
    s = int(feature_scale)
    fh, fw = feature_shape(H, W, s)
    rng = np.random.default_rng([int(cfg.seed), int(view), 2])
    w = float(cfg.per_view_weight)

    labels = fill_unlabelled(np.asarray(labels, np.int64))
    if cfg.absorb_small:
        labels = _absorb(labels, plan, view)
    frac = pooled_fractions(labels, K, 1)  # [H, W, K] one-hot (unlabelled stays 0)

    present = np.unique(labels[labels >= 0])
    if cfg.consistent_confusion:
        for c in range(plan.Ks):  # draw for every class so the stream does not depend on the view's content
            active = rng.random() < cfg.consistent_confusion_views
            extent = rng.uniform(0.5, 1.0)
            field = _smooth(rng, H, W)
            if not plan.confused[c] or not active or c not in present:
                continue
            m = labels == c
            thresh = np.quantile(field[m], 1.0 - extent)
            region = m & (field >= thresh)
            moved = cfg.consistent_confusion_strength * region
            frac[..., c] -= moved
            frac[..., plan.partner[c]] += moved

    if w > 0 and K > 1:  # v1's whole-object confusions per view, at lower weight
        sim = text @ text.T
        np.fill_diagonal(sim, -np.inf)
        partners = np.argsort(-sim, axis=1)[:, :3]
        for c in present:
            n, comp = cv2.connectedComponents((labels == c).astype(np.uint8), connectivity=8)
            for obj in range(1, n):
                draw, strength, pick = rng.random(), rng.uniform(0.75, 1.0), rng.integers(1 << 30)
                m = comp == obj
                if m.sum() < 64 or m.sum() > 0.35 * H * W or draw >= 0.35 * w:
                    continue
                other = int(partners[c][pick % 3])
                moved = strength * m * frac[..., c]
                frac[..., c] -= moved
                frac[..., other] += moved

    # patch resolution: average over patches, bilinear upsampling onto the output grid
    p = int(cfg.patch_stride)
    if p > 1:
        patches = pooled_fractions_soft(frac, p)  # [ph, pw, K]
        frac_out = _resize(patches, fh, fw)
    else:
        frac_out = pooled_fractions_soft(frac, s)

    noise_cells = np.zeros((fh, fw), bool)
    if w > 0:  # missed rectangles: background hallucination or noise
        bg = int(np.bincount(labels[labels >= 0], minlength=K).argmax()) if (labels >= 0).any() else 0
        for _ in range(int(rng.poisson(1.0 * w))):
            side = max(1, int(round(rng.uniform(0.5, 1.0) * 0.3 * min(fh, fw))))
            y0, x0 = int(rng.integers(0, max(1, fh - side + 1))), int(rng.integers(0, max(1, fw - side + 1)))
            box = (slice(y0, y0 + side), slice(x0, x0 + side))
            if rng.random() < 0.5:
                mass = frac_out[box].sum(axis=-1)
                frac_out[box] = 0.0
                frac_out[box + (bg,)] = mass
            else:
                noise_cells[box] = True

    e = _unit(frac_out.reshape(-1, K).astype(np.float32) @ text).reshape(fh, fw, D)
    empty = frac_out.sum(axis=-1) < 1e-6
    replaced = empty | noise_cells
    if replaced.any():
        r = _random_unit(rng, (int(replaced.sum()),), D)
        e[replaced] = _unit(r @ plan.span @ plan.span.T) if cfg.modality_gap else r
    if w > 0:  # low-confidence distractor mixing
        a = (0.9 * _smooth_field(rng, fh, fw, 0.5 * w))[..., None]
        hesitant = text[rng.choice(K, size=min(3, K), replace=False)].mean(axis=0)
        distractor = _unit(0.6 * hesitant + 0.4 * _random_unit(rng, (fh, fw), D))
        e = _unit((1.0 - a) * e + a * distractor)
    if cfg.modality_gap:
        jitter = rng.standard_normal((fh, fw, D)).astype(np.float32)
        jitter -= (jitter @ plan.span) @ plan.span.T
        n = _unit(plan.perp + 0.5 * _unit(jitter))
        e = cfg.gap_text_weight * e + cfg.gap_offset_weight * plan.offset + cfg.gap_perp_weight * n
    if cfg.noise_std > 0:
        e = e + (cfg.noise_std / np.sqrt(D)) * rng.standard_normal(e.shape).astype(np.float32)
    return _unit(e).astype(np.float32)


def pooled_fractions_soft(frac: np.ndarray, stride: int) -> np.ndarray:
    """Block means [ceil(H/s), ceil(W/s), K] of a soft fraction map [H, W, K] (edge blocks padded
    with zeros, like `pooled_fractions`)."""
    H, W, K = frac.shape
    ph, pw = -(-H // stride), -(-W // stride)
    padded = np.zeros((ph * stride, pw * stride, K), np.float32)
    padded[:H, :W] = frac
    return padded.reshape(ph, stride, pw, stride, K).mean(axis=(1, 3))


def _resize(x: np.ndarray, h: int, w: int) -> np.ndarray:
    """Bilinear resize of [h0, w0, K] (cv2 half-pixel centres), in slices of <= 4 channels."""
    import cv2

    parts = [cv2.resize(np.ascontiguousarray(x[..., i:i + 4]), (w, h), interpolation=cv2.INTER_LINEAR)
             for i in range(0, x.shape[-1], 4)]
    parts = [p[..., None] if p.ndim == 2 else p for p in parts]
    return np.concatenate(parts, axis=-1)


def margin_temperature(features: list[np.ndarray], text: np.ndarray) -> float:
    """The calibration rule of `features.temperature_rule: margin`, label-free.

    t = median over pixels of (top-1 - top-2 cosine) / ln(K - 1): a pixel at the median margin whose
    K - 1 rivals all sat at the runner-up's level would score confidence exactly 0.5. It reads only
    the features and the text embeddings, so it applies to a real VLM as well.
    """
    f = np.concatenate([np.asarray(x, np.float32).reshape(-1, text.shape[1]) for x in features])
    cos = f @ text.T
    top2 = -np.sort(-cos, axis=1)[:, :2]
    margin = float(np.median(top2[:, 0] - top2[:, 1]))
    K = text.shape[0]
    return max(margin / np.log(max(K - 1, 2)), 1e-4)
