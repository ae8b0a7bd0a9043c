"""Inference (paper §4.4): render the semantic field for every test view and read it in latent space.

Per test view: the latent map F, per-pixel labels = argmax of cos(F, g(T)) (no decoding to D), the
LERF relevancy map of every vocabulary class against the canonical negatives (encoded by the same
text encoder, then g), and the RGB render.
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


def scene_arrays(splat_rgb, splat_semantic) -> dict[str, np.ndarray]:
    """Geometry + SH of the fitted scene: `splat_semantic`'s when it refined them, else `splat_rgb`'s."""
    src = splat_semantic if "means" in splat_semantic else splat_rgb
    return {n: np.asarray(src[n][...], np.float32) for n in ("means", "log_scales", "quats", "opacity_logits", "sh")}


def run(params: Params, inputs: Inputs, ctx: Context) -> Outputs:
    import torch

    from semantic.query import FieldSpace
    from semantic.relevancy import argmax_labels, lerf_relevancy
    from semantic.rendering import Camera, Geometry, render_channels, render_rgb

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
    relevancy = np.zeros((len(test), C, H, W), np.float16)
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
            relevancy[i] = lerf_relevancy(F, text, negatives).numpy().astype(np.float16)
            rgb[i] = (render_rgb(geom, sh, cam, bg_t).numpy() * 255.0 + 0.5).astype(np.uint8)
    out = Outputs()
    out.add("latent_maps", maps, ("test_view", "y", "x", "latent"))
    out.add("labels", labels, ("test_view", "y", "x"))
    out.add("relevancy", relevancy, ("test_view", "class", "y", "x"))
    out.add("rgb", rgb, ("test_view", "y", "x", "rgb"))
    out.attrs.update(render_ms=float(np.mean(times)) if times else 0.0, latent_dim=int(k),
                     num_test_views=len(test), canonical_negatives=list(params.canonical_negatives))
    return out


# Checked when the config loads (pipeline/config.py), before any stage runs.
RANGES = {"text_encoder": one_of("auto", "minilm", "clip")}
