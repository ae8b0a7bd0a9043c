"""Inference (paper §4.4): render the semantic field for every test view and read it in latent space.

Per test view: the latent map F, per-pixel labels = argmax of cos(F, g(T)) (no decoding to D), the
LERF relevancy map of every vocabulary class, and the RGB render; per Gaussian, the class of its own latent (`gaussian_labels`, what the
report's 3D view and `econsg view` colour by). A class's relevancy is scored
against LERF's canonical negatives (encoded by the same text encoder, then g) and, with
`negatives: vocabulary` (the default), the scene's other classes too: in a 6-D latent space the
canonical phrases alone do not push back on the room's other surfaces, so "table" lit the floor.
The values are LERF's, in [0, 1] on one fixed scale (0.5: as close to the query as to the nearest
negative), never rescaled per view. The negatives' latents are stored (`canonical_latents`) so a
query needs the text encoder for its own text only. No ground truth is read here.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from pipeline.stage import Context, Inputs, Outputs, StageError
from pipeline.config import one_of
from semantic.text import CANONICAL_NEGATIVES

VERSION = 1
INPUTS = ("ingest", "features", "splat_rgb", "splat_semantic", "autoencoder")


@dataclass(frozen=True)
class Params:
    text_encoder: str = "auto"
    """Text encoder of the canonical negatives: "auto" = the one `features` used for the vocabulary T
    (with its checkpoint and prompt template), or "minilm" / "clip"."""
    canonical_negatives: tuple[str, ...] = CANONICAL_NEGATIVES
    """LERF's canonical negative phrases."""
    negatives: str = "vocabulary"
    """Negatives of a class's relevancy: "vocabulary" = the canonical phrases + every other class of
    the vocabulary (what `econsg query` scores a free text against); "canonical" = LERF's phrases alone."""


def scene_arrays(splat_rgb, splat_semantic) -> dict[str, np.ndarray]:
    """Geometry + SH of the fitted scene: `splat_semantic`'s when it refined them, else `splat_rgb`'s."""
    src = splat_semantic if "means" in splat_semantic else splat_rgb
    from gaussians.params import STORED

    return {n: np.asarray(src[n][...], np.float32) for n in STORED}


def class_relevancy(field, text, canonical, with_vocabulary: bool = True):  # -> [C, ...]
    """LERF relevancy of every vocabulary class c (`text` [C, k]) over `field` [..., k], against the
    canonical negatives [K, k] and, `with_vocabulary`, the other C - 1 classes."""
    import torch

    from semantic.relevancy import lerf_relevancy

    if not with_vocabulary:
        return lerf_relevancy(field, text, canonical)
    C = text.shape[0]
    return torch.stack([lerf_relevancy(field, text[c:c + 1],
                                       torch.cat([canonical, text[torch.arange(C) != c]], 0))[0] for c in range(C)])


def run(params: Params, inputs: Inputs, ctx: Context) -> Outputs:
    import torch

    from semantic.query import FieldSpace
    from semantic.relevancy import argmax_labels, lerf_relevancy
    from semantic.rendering import Camera, Geometry, render_channels, render_rgb

    if params.negatives not in ("vocabulary", "canonical"):
        raise StageError(f"render.negatives: expected 'vocabulary' or 'canonical', got {params.negatives!r}")
    ingest, features, rgb_art, sem, ae = (inputs[s] for s in INPUTS)
    scene = scene_arrays(rgb_art, sem)
    t = lambda n: torch.as_tensor(scene[n])  # noqa: E731
    geom = Geometry.from_raw(t("means"), t("log_scales"), t("quats"), t("opacity_logits"))
    latents = torch.as_tensor(np.asarray(sem["latents"][...], np.float32))
    if latents.shape[0] != geom.means.shape[0]:
        raise StageError(f"splat_semantic.latents: {latents.shape[0]} rows but the scene has {geom.means.shape[0]} Gaussians")
    space = FieldSpace.from_artifacts(sem, ae, features, params.text_encoder)
    if space.encoder is None:
        text = torch.as_tensor(np.asarray(features["text_embeddings"][...], np.float32))
    else:
        text = torch.as_tensor(np.asarray(ae["text_latents"][...], np.float32))
    negatives = space.negatives(params.canonical_negatives)
    bg = ingest.attrs.get("background")
    bg_t = torch.tensor(bg, dtype=torch.float32) if bg is not None else None
    test = np.asarray(ingest["test"][...], np.int64).tolist()
    W, H = int(ingest.attrs["width"]), int(ingest.attrs["height"])
    k, C = latents.shape[1], text.shape[0]
    maps = np.zeros((len(test), H, W, k), np.float16)
    labels = np.full((len(test), H, W), -1, np.int16)
    relevancy = np.zeros((len(test), C, H, W), np.float32)  # float32: a map's peak must not be a tie made by rounding
    rgb = np.zeros((len(test), H, W, 3), np.uint8)
    sh = t("sh")
    times = []
    with torch.no_grad():
        for i, v in enumerate(ctx.progress(test, desc="render: test views")):
            cam = Camera.from_ingest(ingest, v)
            t0 = time.perf_counter()
            F = render_channels(geom, latents, cam)
            lab = argmax_labels(F, text)
            times.append((time.perf_counter() - t0) * 1000.0)
            maps[i] = F.numpy().astype(np.float16)
            labels[i] = lab.numpy().astype(np.int16)
            relevancy[i] = class_relevancy(F, text, negatives, params.negatives == "vocabulary").numpy()
            rgb[i] = (render_rgb(geom, sh, cam, bg_t).numpy() * 255.0 + 0.5).astype(np.uint8)
    out = Outputs()
    out.add("latent_maps", maps, ("test_view", "y", "x", "latent"))
    out.add("labels", labels, ("test_view", "y", "x"))
    out.add("relevancy", relevancy, ("test_view", "class", "y", "x"))
    out.add("rgb", rgb, ("test_view", "y", "x", "rgb"))
    out.add("gaussian_labels", argmax_labels(latents, text).numpy().astype(np.int16), ("gaussian",))
    out.add("canonical_latents", negatives.numpy().astype(np.float32), ("negative", "latent"))
    out.attrs.update(render_ms=float(np.mean(times)) if times else 0.0, latent_dim=int(k),
                     num_test_views=len(test), canonical_negatives=list(params.canonical_negatives),
                     relevancy_negatives=params.negatives)
    return out


# Checked when the config loads (pipeline/config.py), before any stage runs.
RANGES = {"text_encoder": one_of("auto", "minilm", "clip"), "negatives": one_of("vocabulary", "canonical")}
