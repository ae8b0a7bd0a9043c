"""Open-vocabulary queries on a fitted scene: free text -> the field's space, relevancy maps,
3D selection of Gaussians, and the two edits (remove, recolour). Plain functions on arrays; the
commands in `apps/` only open artifacts and write files."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch
from torch import Tensor

from gaussians.sh import rgb_to_sh
from pipeline.stage import ArtifactView, StageError
from semantic.autoencoder import LatentAutoencoder
from semantic.light import check_query  # noqa: F401 - one check for every query command
from semantic.relevancy import lerf_relevancy
from semantic.text import CANONICAL_NEGATIVES, encode_texts


@dataclass
class FieldSpace:
    """The space the semantic field lives in (g's latent space, or D itself for the full baseline),
    and the text encoder + prompt template that embedded the vocabulary T."""

    encoder: LatentAutoencoder | None  # None: the field is at full D
    text_encoder: str = "minilm"
    checkpoint: str = ""
    template: str = "{}"

    @classmethod
    def from_artifacts(cls, splat_semantic: ArtifactView, autoencoder: ArtifactView | None,
                       features: ArtifactView | None = None, text_encoder: str = "auto") -> "FieldSpace":
        """`text_encoder` "auto": the one `features` recorded (its name, checkpoint, prompt template)."""
        checkpoint, template = "", "{}"
        if features is not None:
            fp = features.params
            checkpoint, template = str(fp.get("checkpoint", "") or ""), str(fp.get("prompt_template", "{}") or "{}")
        if text_encoder == "auto":
            text_encoder = str(features.attrs.get("text_encoder", "minilm")) if features is not None else "minilm"
            if text_encoder == "precomputed":
                raise StageError("render.text_encoder: the vocabulary came with precomputed features; name the text "
                                 "encoder that made them ('minilm' or 'clip')")
        if splat_semantic.attrs.get("latent_mode", "autoencoder") in ("full", "lift"):
            return cls(None, text_encoder, checkpoint, template)
        if autoencoder is None:
            raise StageError("autoencoder: the latent field needs the autoencoder artifact; run the autoencoder stage")
        return cls(LatentAutoencoder.from_arrays(autoencoder), text_encoder, checkpoint, template)

    @torch.no_grad()
    def embed_features(self, features: np.ndarray) -> Tensor:  # [n, D] -> [n, k]
        f = torch.as_tensor(np.asarray(features, np.float32))
        return f if self.encoder is None else self.encoder.encode(f)

    def text_features(self, texts: Sequence[str]) -> np.ndarray:  # [n, D], in the space of T
        prompts = [self.template.replace("{}", t) for t in texts]
        return encode_texts(prompts, self.text_encoder, self.checkpoint)

    def embed_texts(self, texts: Sequence[str]) -> Tensor:  # [n, k]
        return self.embed_features(self.text_features(texts))

    def negatives(self, texts: Sequence[str] = CANONICAL_NEGATIVES) -> Tensor:  # [K, k]
        return self.embed_texts(texts)


def contrast_set(query_text: np.ndarray,  # [D] the query in the text space of T
                 vocabulary_text: np.ndarray,  # [C, D] T
                 vocabulary_field: Tensor,  # [C, k] T in the field's space (g(T) or T)
                 canonical: Tensor,  # [K, k] canonical negatives in the field's space
                 margin: float = 0.05) -> Tensor:  # [K + C', k]
    """The negatives a free-text query is scored against: LERF's canonical phrases plus the scene's
    vocabulary classes the query is not (those whose text cosine to the query is more than `margin`
    below the closest class's). g was trained to separate the vocabulary, not the canonical phrases,
    so in a 6-D latent space the canonical phrases alone land anywhere and let a query light up every
    class; the other classes are the distractors that make a mask mean "this, not those"."""
    q = query_text / max(float(np.linalg.norm(query_text)), 1e-12)
    T = vocabulary_text / np.maximum(np.linalg.norm(vocabulary_text, axis=1, keepdims=True), 1e-12)
    sims = T @ q
    others = torch.as_tensor(sims < sims.max() - margin)
    return torch.cat([canonical, vocabulary_field[others]], 0)


def relevancy_map(field_map: Tensor,  # [H, W, k] rendered field
                  query: Tensor,  # [k]
                  negatives: Tensor,  # [K, k]
                  ) -> Tensor:  # [H, W] in [0, 1]
    return lerf_relevancy(field_map, query[None], negatives)[0]


def select_gaussians(latents: Tensor,  # [N, k] per-Gaussian field
                     query: Tensor,  # [k]
                     negatives: Tensor,  # [K, k]
                     threshold: float = 0.5,
                     opacities: Tensor | None = None,  # [N] in (0, 1)
                     min_opacity: float = 0.0) -> Tensor:  # [N] bool
    """Gaussians whose own latent scores above `threshold` (LERF relevancy, 0.5 = as close to the
    query as to the nearest canonical negative), ignoring near-transparent ones."""
    rel = lerf_relevancy(latents, query[None], negatives)[0]
    keep = rel > threshold
    if opacities is not None and min_opacity > 0:
        keep &= opacities > min_opacity
    return keep


def largest_cluster(means: Tensor,  # [N, 3]
                    selected: Tensor,  # [N] bool
                    cell_fraction: float = 0.03) -> Tensor:  # [N] bool
    """`semantic.light.largest_cluster` (one implementation, numpy) for tensors."""
    from semantic import light

    return torch.from_numpy(light.largest_cluster(means.detach().numpy(), selected.numpy(), cell_fraction))


def bounding_box(means: Tensor, selected: Tensor, trim: float = 0.02) -> tuple[list[float], list[float]] | None:
    """`semantic.light.bounding_box` for tensors: trimmed quantiles of the selected centres."""
    from semantic import light

    return light.bounding_box(means.detach().double().numpy(), selected.numpy(), trim)


def parse_color(text: str) -> tuple[int, int, int]:
    """'255,0,0' -> (255, 0, 0); ValueError naming the expected form otherwise."""
    parts = [p.strip() for p in str(text).split(",")]
    try:
        rgb = tuple(int(p) for p in parts)
    except ValueError:
        raise ValueError(f"--color: expected three integers R,G,B in 0..255, got {text!r}") from None
    if len(rgb) != 3 or any(c < 0 or c > 255 for c in rgb):
        raise ValueError(f"--color: expected three integers R,G,B in 0..255, got {text!r}")
    return rgb  # type: ignore[return-value]


def remove_gaussians(scene: dict[str, np.ndarray], selected: np.ndarray) -> dict[str, np.ndarray]:
    """The scene (arrays with a leading gaussian axis) without the selected Gaussians."""
    keep = ~np.asarray(selected, bool)
    return {n: np.asarray(a)[keep] for n, a in scene.items()}


def recolor_gaussians(scene: dict[str, np.ndarray], selected: np.ndarray, rgb: tuple[int, int, int]
                      ) -> dict[str, np.ndarray]:
    """Selected Gaussians get a flat colour: SH DC set to it, view-dependent terms zeroed."""
    sel = np.asarray(selected, bool)
    sh = np.array(scene["sh"], np.float32, copy=True)  # [N, coeff, 3]
    dc = rgb_to_sh(torch.tensor(rgb, dtype=torch.float32) / 255.0).numpy()
    sh[sel, 0] = dc
    sh[sel, 1:] = 0.0
    return {**scene, "sh": sh}


@dataclass
class QueryAnswer:
    relevancy: dict[int, Tensor]  # view -> [H, W] in [0, 1]
    masks: dict[int, Tensor]  # view -> [H, W] bool, relevancy > threshold
    selected: Tensor  # [N] bool, Gaussians whose own latent is relevant
    bbox: tuple[list[float], list[float]] | None  # of the largest cluster of the selection
    cluster: Tensor | None = None  # [N] bool, the largest cluster of `selected`


def answer_query(query: Tensor,  # [k] g(text)
                 negatives: Tensor,  # [K, k]
                 latents: Tensor,  # [N, k]
                 means: Tensor,  # [N, 3]
                 opacities: Tensor,  # [N]
                 view_fields: dict[int, Tensor],  # view -> [H, W, k] rendered field
                 threshold: float = 0.5, min_opacity: float = 0.1) -> QueryAnswer:
    """Relevancy maps + masks of the given views and the 3D selection, all in the field's space."""
    rel = {v: relevancy_map(F.float(), query, negatives) for v, F in view_fields.items()}
    selected = select_gaussians(latents, query, negatives, threshold, opacities, min_opacity)
    cluster = largest_cluster(means, selected)
    return QueryAnswer(rel, {v: r > threshold for v, r in rel.items()}, selected, bounding_box(means, cluster),
                       cluster)
