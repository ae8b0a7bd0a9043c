"""2D VLM features (paper §4.1): per-pixel features F2D and the vocabulary's text embeddings T.

F2D lives in the text space, so a pixel's label is argmax_k cos(F2D, T_k) and its confidence is
max_k softmax(cos(F2D, T) / temperature) — the quantity step a thresholds with tau1.

Back-ends (`backend`): `simulated` (offline default; features built from the ground-truth labels
with seeded corruptions, backends/vlm_simulated.py), `clip` (dense MaskCLIP features from a local
CLIP checkpoint, backends/vlm_clip.py), `precomputed` (per-frame files, backends/vlm_precomputed.py).
Features are produced one view at a time and streamed out as float16.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from backends.scoring import classify
from backends.text import check_vocabulary, checkpoint_files, prompts_for
from backends.vlm_simulated import SimulatedVLM, feature_shape, simulate_view
from backends.vlm_simulated_v2 import SimulatedVLMv2
from pipeline.stage import Context, Inputs, Outputs, StageError
from semantic.text import load_text_encoder
from pipeline.config import between, positive, non_negative, unit, one_of

VERSION = 1
INPUTS = ("ingest",)
# the `simulated` backend builds its features from the ground-truth labels (and only it reads them)
READS_GROUND_TRUTH = True


@dataclass(frozen=True)
class Params:
    backend: str = "simulated"
    """'simulated' (needs ingest labels), 'clip' (local CLIP checkpoint) or 'precomputed' (feature files)."""
    feature_scale: int = 4
    """Image pixels per feature pixel along each axis (the VLM's output stride; OpenSeg/LSeg work at 1/4..1/2)."""
    text_encoder: str = "auto"
    """'minilm' (all-MiniLM-L6-v2, 384-d), 'clip' (the checkpoint's text tower) or 'auto' (clip for the
    clip backend, minilm otherwise; precomputed reads its own text_embeddings file)."""
    prompt_template: str = "{}"
    """Text embedded per class, '{}' = the class name. The plain name: with MiniLM, 'a photo of a {}'
    raises the mean inter-class cosine from 0.38 to 0.55 and so blurs the classes together."""
    vocabulary: tuple[str, ...] = ()
    """Class names to embed; empty = ingest's class_names (the simulated backend always uses those)."""
    temperature: float = 0.15
    """Softmax temperature of confidence = max softmax(cos(F, T) / temperature), used when
    `temperature_rule` is 'fixed' (v1's default). 0.15 for 384-d MiniLM class names (inter-class
    cosine ~0.4): a clean pixel is confident while a 50/50 boundary mix, or a feature mostly replaced
    by noise, falls below tau1. Use ~0.01 for CLIP (its logit scale is 100)."""
    checkpoint: str = field(default="", metadata={"key": False})
    """Local CLIP checkpoint directory (clip backend / clip text encoder); its files enter the key."""
    clip_short_side: int = 336
    """Short image side fed to CLIP (rounded to whole patches; position embeddings are interpolated)."""
    features_dir: str = field(default="", metadata={"key": False})
    """Precomputed backend: folder of per-view .npy/.npz files (sorted = ingest order); files enter the key."""
    text_embeddings: str = field(default="", metadata={"key": False})
    """Precomputed backend: [K, D] .npy of the vocabulary's embeddings; default features_dir/text_embeddings.npy."""
    precomputed_source: str = ""
    """Precomputed backend: what made the feature files (e.g. 'OpenSeg ViT-L/14'), as the report
    states it; empty = the report says the config does not tell."""
    simulated: SimulatedVLM = SimulatedVLM()
    """The `simulated` backend's v1 corruptions (`backends/vlm_simulated.py` SimulatedVLM: one help
    text per field there), all drawn per view: `features.simulated.confusion_prob` ..."""
    simulated_v2: SimulatedVLMv2 = SimulatedVLMv2()
    """The `simulated` backend's v2 failures (`backends/vlm_simulated_v2.py` SimulatedVLMv2), used when
    `model` is 'v2': `features.simulated_v2.patch_stride` ..."""
    model: str = "v1"
    """Simulated: 'v1' (every corruption drawn per view, `simulated`) or 'v2' (view-consistent
    errors of real dense VLMs, `simulated_v2`; backends/vlm_simulated_v2.py says which published
    failure each switch stands for). v1 stays the default so the demo's figures keep their meaning;
    `make study` runs v2."""
    temperature_rule: str = "auto"
    """'fixed' (use `temperature`), 'margin' (derived from the features: median top-1 - top-2 cosine
    over up to 4 evenly spaced views / ln(K - 1), backends/vlm_simulated_v2.py `margin_temperature`),
    or 'auto' (margin for simulated v2, whose modality gap leaves a fixed temperature meaningless;
    fixed otherwise)."""
    open_vocabulary: str = "scannet20"
    """Simulated v2: 'scannet20' (query ScanNet's 20 classes mapped to the scene's by name, plus the
    scene's classes the list lacks; the rest are distractors) or 'none' (the scene's classes only)."""


def raw_inputs(params: Params) -> list[Path]:
    """Checkpoint and precomputed files: their content, not their path, identifies the features."""
    files: list[Path] = []
    if params.backend == "clip" or params.text_encoder == "clip":
        files += checkpoint_files(params.checkpoint)
    if params.backend == "precomputed" and params.features_dir and Path(params.features_dir).is_dir():
        from backends.vlm_precomputed import PrecomputedFeatures

        files += [f for f in PrecomputedFeatures(params.features_dir, params.text_embeddings).files() if f.is_file()]
    return files


class _Frames:
    """Computes one view's features on demand; keeps only the small label/confidence maps.

    The features stream is usually written first, filling labels and confidence as it goes, so no
    view is computed twice; a consumer asking for labels first still gets correct frames.
    """

    def __init__(self, compute, num_views: int, text: np.ndarray, temperature: float):
        self.compute, self.num_views, self.text, self.temperature = compute, num_views, text, temperature
        self.labels: dict[int, np.ndarray] = {}
        self.confidence: dict[int, np.ndarray] = {}

    def features(self, view: int) -> np.ndarray:  # -> [fh, fw, D] float16
        f = self.compute(view).astype(np.float16)
        self.labels[view], self.confidence[view] = classify(f, self.text, self.temperature)
        return f

    def iter_features(self, progress):
        for v in progress(range(self.num_views), total=self.num_views, desc="features"):
            yield self.features(v)

    def iter_small(self, which: str):
        store = self.labels if which == "labels" else self.confidence
        for v in range(self.num_views):
            if v not in store:
                self.features(v)
            yield store.pop(v)


def run(params: Params, inputs: Inputs, ctx: Context) -> Outputs:
    ingest = inputs["ingest"]
    images = ingest["images"]  # [N, H, W, 3] u8, read per frame
    N, H, W = int(images.shape[0]), int(images.shape[1]), int(images.shape[2])
    if params.feature_scale < 1:
        raise StageError(f"features.feature_scale: expected an integer >= 1, got {params.feature_scale}")
    if params.temperature <= 0:
        raise StageError(f"features.temperature: expected > 0, got {params.temperature}")
    class_names = ingest.strings("class_names")
    scale = int(params.feature_scale)

    if params.backend == "simulated":
        if not ingest.attrs.get("has_labels", False):
            raise StageError("features.backend: 'simulated' builds features from ground-truth labels, and this scene "
                             "has none (ingest has_labels is false); set features.backend=clip with "
                             "features.checkpoint=PATH, or features.backend=precomputed")
        if params.model not in ("v1", "v2"):
            raise StageError(f"features.model: expected 'v1' or 'v2', got {params.model!r}")
        names = check_vocabulary(class_names, "ingest.class_names")
        # the process's cached encoder: `render` encodes the canonical negatives with the same one,
        # so a run of the whole graph loads it once
        encoder = load_text_encoder("minilm" if params.text_encoder == "auto" else params.text_encoder,
                                    params.checkpoint)
        labels_gt = ingest["labels"]
        fh, fw = feature_shape(H, W, scale)
        if params.model == "v1":
            text = encoder.encode(prompts_for(names, params.prompt_template))
            sim = params.simulated

            def compute(v: int) -> np.ndarray:
                return simulate_view(np.asarray(labels_gt[v]).astype(np.int64), text, v, sim, scale)
        else:
            from backends.vlm_simulated_v2 import ScenePlan, simulate_view_v2, vocabulary

            try:
                names, embed, num_scene = vocabulary(names, params.open_vocabulary)
            except ValueError as err:
                raise StageError(str(err)) from None
            text = encoder.encode(prompts_for(embed, params.prompt_template))
            plan = ScenePlan(params.simulated_v2, text, num_scene, N)

            def compute(v: int) -> np.ndarray:
                return simulate_view_v2(np.asarray(labels_gt[v]).astype(np.int64), plan, v, scale)

    elif params.backend == "clip":
        from backends.vlm_clip import MaskCLIPFeatures

        names = check_vocabulary(list(params.vocabulary) or class_names, "features.vocabulary")
        extractor = MaskCLIPFeatures(params.checkpoint, "features.checkpoint", params.clip_short_side)
        encoder = load_text_encoder("clip" if params.text_encoder == "auto" else params.text_encoder, params.checkpoint)
        text = encoder.encode(prompts_for(names, params.prompt_template))
        if text.shape[1] != extractor.dim:
            raise StageError(f"features.text_encoder: {encoder.name} gives {text.shape[1]}-d embeddings but the CLIP "
                             f"image features are {extractor.dim}-d; use text_encoder=clip")
        fh, fw = feature_shape(H, W, scale)

        def compute(v: int) -> np.ndarray:
            return extractor(np.asarray(images[v]), (fh, fw))

    elif params.backend == "precomputed":
        from backends.vlm_precomputed import PrecomputedFeatures

        names = check_vocabulary(list(params.vocabulary) or class_names, "features.vocabulary")
        source = PrecomputedFeatures(params.features_dir, params.text_embeddings, N)
        text = source.text_embeddings()
        if text.shape[0] != len(names):
            raise StageError(f"features.text_embeddings: {source.text_path} has {text.shape[0]} rows; the vocabulary "
                             f"has {len(names)} classes")
        fh, fw, D0 = source.shape(0)
        # The stride is whatever the files were made with; it must be one integer for both axes.
        scale = int(round(H / fh))
        if scale < 1 or feature_shape(H, W, scale) != (fh, fw):
            raise StageError(f"features.features_dir: {source.frames[0].name} is {fh}x{fw} features for {H}x{W} images; "
                             f"expected ceil(H/s) x ceil(W/s) for one integer stride s")
        if D0 != text.shape[1]:
            raise StageError(f"features.features_dir: features are {D0}-d but text embeddings are {text.shape[1]}-d")

        def compute(v: int) -> np.ndarray:
            f = source.load(v)
            if f.shape != (fh, fw, D0):
                raise StageError(f"features.features_dir: {source.frames[v].name} has shape {f.shape}; "
                                 f"expected {(fh, fw, D0)} like the first file")
            return f
    else:
        raise StageError(f"features.backend: unknown backend {params.backend!r}; expected simulated, clip or precomputed")

    D = int(text.shape[1])
    rule = params.temperature_rule
    if rule not in ("auto", "fixed", "margin"):
        raise StageError(f"features.temperature_rule: expected 'auto', 'fixed' or 'margin', got {rule!r}")
    if rule == "auto":
        rule = "margin" if params.backend == "simulated" and params.model == "v2" else "fixed"
    temperature = float(params.temperature)
    if rule == "margin":
        from backends.vlm_simulated_v2 import margin_temperature

        calib = sorted({int(round(i * (N - 1) / 3)) for i in range(min(4, N))})
        cached = {v: compute(v) for v in calib}
        temperature = margin_temperature([cached[v] for v in calib], text)
        ctx.log(f"features: temperature {temperature:.4f} by the margin rule over views {calib}")
        base = compute
        compute = lambda v: cached.pop(v) if v in cached else base(v)  # noqa: E731
    frames = _Frames(compute, N, text, temperature)
    out = Outputs()
    out.stream("features", (N, fh, fw, D), np.float16, ("view", "fy", "fx", "feat"),
               frames.iter_features(ctx.progress))
    out.stream("labels", (N, fh, fw), np.int16, ("view", "fy", "fx"), frames.iter_small("labels"))
    out.stream("confidence", (N, fh, fw), np.float32, ("view", "fy", "fx"), frames.iter_small("confidence"))
    out.add("text_embeddings", text.astype(np.float32), ("class", "feat"))
    out.add("class_names", np.asarray(names, dtype=object), ("class",))
    out.attrs.update(backend=params.backend, simulated=params.backend == "simulated", feature_dim=D,
                     feature_scale=scale, temperature=temperature, temperature_rule=rule,
                     simulator_model=params.model if params.backend == "simulated" else None,
                     text_encoder=encoder.name if params.backend != "precomputed" else "precomputed",
                     num_classes=len(names))
    if params.backend == "precomputed":
        out.attrs["precomputed_source"] = params.precomputed_source
    return out


# Checked when the config loads (pipeline/config.py), before any stage runs.
RANGES = {
    "backend": one_of("simulated", "clip", "precomputed"), "text_encoder": one_of("auto", "minilm", "clip"),
    "feature_scale": between(1, 64), "temperature": positive(), "clip_short_side": between(16),
    "model": one_of("v1", "v2"), "temperature_rule": one_of("auto", "fixed", "margin"),
    "open_vocabulary": one_of("scannet20", "none"),
}  # the simulators' own fields: SimulatedVLM.RANGES, SimulatedVLMv2.RANGES
