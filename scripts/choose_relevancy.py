"""Query quality of a fitted scene under each choice of negatives, mean filter and threshold: the
table the relevancy defaults (`render.negatives`, `evaluate.relevancy_threshold`) were chosen from,
on the validation scene `configs/val.yaml` (never on the demo the README reports).

    .venv/bin/python scripts/choose_relevancy.py configs/val.yaml
    .venv/bin/python scripts/choose_relevancy.py configs/val-fixed.yaml scene.synthetic.seed=101

The localisation filter is not chosen here but by the field's protocol (`evaluate.loc_filter`:
LangSplat's 30 px at LERF-OVS's size, scaled to the view); the rows show how much it matters.

Reads render's latent maps and stored negatives, the autoencoder's g(T) and the ground truth; the
metrics are `stages.evaluate.relevancy_scores`, the relevancy `stages.render.class_relevancy`.

The last table scores the same maps other ways, at the protocol's filter (vocabulary negatives):
`lerf` (the default: LERF's min over the negatives of the two-way softmax at scale 10),
`softmax s` (one softmax at scale s over the class and all its negatives: a pixel between two
classes shares its mass), `composited` (each Gaussian's own LERF relevancy, alpha-composited like
any channel: what `econsg view` colours, rendered). `hits/trials` adds up over rooms.
"""

from __future__ import annotations

import pathlib
import sys

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from stages.evaluate import LERF_FILTER_FRACTION, filter_side  # noqa: E402

THRESHOLDS = (0.3, 0.4, 0.5, 0.6, 0.7)
FILTERS = (0.0, 0.015, LERF_FILTER_FRACTION, 0.06, 0.12, 0.22)
"""Fractions of sqrt(H W) (0.22: LERF's 30 px unscaled at 160x120)."""


def main(config: str, overrides: list[str]) -> None:
    import torch

    from pipeline.api import session
    from stages.evaluate import relevancy_scores
    from stages.render import class_relevancy

    torch.set_num_threads(1)
    s = session(config, overrides)
    ingest, render, ae, features = (s.open_latest(n) for n in ("ingest", "render", "autoencoder", "features"))
    gt_names = ingest.strings("class_names")
    vocab = features.strings("class_names") if "class_names" in features else gt_names
    maps = torch.as_tensor(np.asarray(render["latent_maps"][...], np.float32))  # [V, H, W, k]
    text = torch.as_tensor(ae.np("text_latents").astype(np.float32))
    canonical = torch.as_tensor(render.np("canonical_latents").astype(np.float32))
    iou_labels = s.open_latest("evaluate").attrs.get("miou")
    print(f"{config} {' '.join(overrides)}: label mIoU {iou_labels:.3f}")
    print(f"{'negatives':<11} {'filter':>6} {'loc_acc':>8}  " + "  ".join(f"mIoU@{t:g}" for t in THRESHOLDS))
    for negatives in ("canonical", "vocabulary"):
        with torch.no_grad():
            rel = torch.stack([class_relevancy(F, text, canonical, negatives == "vocabulary") for F in maps])
        fake = {"relevancy": rel.numpy()}
        for fraction in FILTERS:
            rows = [relevancy_scores(ingest, fake, vocab, gt_names, t, fraction) for t in THRESHOLDS]
            print(f"{negatives:<11} {filter_side(fraction, tuple(maps.shape[1:3])):>6} {rows[0]['loc_acc']:>8.3f}  "
                  + "  ".join(f"{r['relevancy_miou']:>8.3f}" for r in rows))
    scorings(s, ingest, maps, text, canonical, vocab, gt_names)
    stored = {"relevancy": np.asarray(render["relevancy"][...], np.float32)}
    print(f"render's own maps ({render.attrs.get('relevancy_negatives')} negatives, from the unrounded field): loc_acc "
          + "  ".join(f"{filter_side(f, tuple(maps.shape[1:3]))} px {relevancy_scores(ingest, stored, vocab, gt_names, 0.3, f)['loc_acc']:.3f}"
                      for f in FILTERS))


def softmax_relevancy(field, text, canonical, scale: float):  # [C, ...]
    """Each class's share of one softmax at `scale` over the cosines to every class and the canonical
    phrases (the class's negatives are the same as `class_relevancy`'s with the vocabulary)."""
    import torch
    import torch.nn.functional as F

    f = F.normalize(field.float(), dim=-1)
    every = F.normalize(torch.cat([text, canonical], 0).float(), dim=-1)
    return (scale * (f @ every.T)).softmax(-1)[..., :text.shape[0]].movedim(-1, 0)


def scorings(s, ingest, maps, text, canonical, vocab, gt_names) -> None:
    import torch

    from semantic.rendering import Camera, Geometry, render_channels
    from stages.evaluate import relevancy_scores
    from stages.render import class_relevancy, scene_arrays

    sem = s.open_latest("splat_semantic")
    arrays = scene_arrays(s.open_latest("splat_rgb"), sem)
    t = lambda n: torch.as_tensor(arrays[n])  # noqa: E731
    geom = Geometry.from_raw(t("means"), t("log_scales"), t("quats"), t("opacity_logits"))
    latents = torch.as_tensor(np.asarray(sem["latents"][...], np.float32))
    views = ingest.np("test").tolist()
    with torch.no_grad():
        per_gaussian = class_relevancy(latents, text, canonical, True).T.contiguous()  # [N, C]
        rows = {"lerf": torch.stack([class_relevancy(F, text, canonical, True) for F in maps]).numpy(),
                **{f"softmax {sc}": torch.stack([softmax_relevancy(F, text, canonical, sc) for F in maps]).numpy()
                   for sc in (10, 20)},
                "composited": np.stack([render_channels(geom, per_gaussian, Camera.from_ingest(ingest, v))
                                        .movedim(-1, 0).numpy() for v in views])}
    trials = sum(int(len(set(np.unique(ingest.np("labels")[v])) & {gt_names.index(c) for c in vocab if c in gt_names}))
                 for v in views)
    print(f"{'scoring':<11} {'loc_acc':>8} {'hits/trials':>12}  " + "  ".join(f"mIoU@{t:g}" for t in THRESHOLDS))
    for name, rel in rows.items():
        got = [relevancy_scores(ingest, {"relevancy": rel}, vocab, gt_names, th, LERF_FILTER_FRACTION) for th in THRESHOLDS]
        loc = got[0]["loc_acc"]
        print(f"{name:<11} {loc:>8.3f} {round(loc * trials):>6}/{trials:<5}  "
              + "  ".join(f"{r['relevancy_miou']:>8.3f}" for r in got))


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit("usage: choose_relevancy.py CONFIG [KEY=VALUE ...]")
    main(sys.argv[1], sys.argv[2:])
