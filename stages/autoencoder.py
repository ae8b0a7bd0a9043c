"""The low-dimensional 3D contextual space (paper §4.3): an autoencoder [g, h] trained once on M.

L_ae = L2(f, h(g(f))) + CE(cos(h(g(f)), T) / t, y) + CE(cos(g(f), g(T)) / t, y), y the CRR labels.

`mode` picks what it is trained on:
- "3d" (econSG): the fused point features M of `fuse` (observed points), targets = fuse labels
  (majority CRR label per point); with `include_assign_rows`, also the CRR feature table of
  `assign` (each row's target = the majority CRR label of the pixels that use it).
- "2d" (LangSplat-like baseline): the raw per-pixel VLM features of the train views, before any
  lifting or CRR (`features.features`, every feature pixel of every train view, then a seeded
  random subset of `max_samples`), targets = the CRR label at each feature pixel's centre pixel
  (`assign.labels` at (feature_scale * (x + 0.5) - 0.5, same for y), rounded), so the baseline
  differs from econSG only in what g is fitted to.
Either way it outputs g(M), g(T) and g(assign.features).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.stage import Context, Inputs, Outputs, StageError
from pipeline.config import between, positive, one_of

VERSION = 1
INPUTS = ("ingest", "features", "fuse", "assign")


@dataclass(frozen=True)
class Params:
    latent_dim: int = 6
    """d, the latent size (the paper's 6; 3, 16 and 32 for the ablation)."""
    mode: str = "3d"
    """"3d": train on the fused 3D contextual space M (econSG); "2d": train on per-view 2D VLM
    features before lifting (LangSplat-like baseline)."""
    epochs: int = 40
    """Passes over the training set (the paper does not say), raised when needed to reach
    `min_steps`."""
    min_steps: int = 1000
    """At least this many Adam steps, whatever the number of rows: epochs is raised to
    ceil(min_steps / batches per epoch). M holds one row per observed SfM point, so on a small scene
    (about a thousand points at 128x96) 40 epochs are only ~80 steps, too few for g to keep the
    classes apart (g(T) rows of different classes end up nearly parallel). The paper gives no
    training length; chosen on validation scenes (README, "Study results"). 0 = epochs alone."""
    batch_size: int = 512
    """Rows per Adam step."""
    lr: float = 2e-3
    """Adam learning rate."""
    temperature: float = 0.1
    """Cosine similarities are divided by it before the cross entropies (not in the paper: raw
    cosines in [-1, 1] make a nearly flat softmax)."""
    include_assign_rows: bool = False
    """In mode "3d", also train on the rows of the CRR feature table of `assign`."""
    max_samples: int = 200000
    """Mode "2d": at most this many feature pixels (seeded random subset)."""
    seed: int = 0
    """Seed of the initial weights, the shuffles and the "2d" subset."""
    threads: int = 1
    """Torch threads the training runs on (this stage's own, whatever the machine or the stages
    beside it). The sums of a matrix product depend on how many threads split them, so a fixed
    count gives the same weights on every machine; one, because a 512-row batch of these small
    layers gains little from a second (README, "Stages side by side")."""


def epochs_for(rows: int, epochs: int, batch_size: int, min_steps: int) -> int:
    """`epochs`, raised so that epochs * ceil(rows / batch_size) >= min_steps."""
    per_epoch = max(1, -(-int(rows) // int(batch_size)))
    return max(int(epochs), -(-int(min_steps) // per_epoch))


def assign_row_labels(inputs: Inputs, train: np.ndarray, rows: int, num_classes: int) -> np.ndarray:
    """[rows] majority CRR label of the train pixels that use each CRR feature row, -1 when none."""
    assign, C = inputs["assign"], max(num_classes, 1)
    votes = np.zeros(rows * C, np.int64)
    for v in train:
        fi = np.asarray(assign["feature_index"][v]).ravel().astype(np.int64)
        lab = np.asarray(assign["labels"][v]).ravel().astype(np.int64)
        ok = (fi >= 0) & (lab >= 0) & (lab < C)
        votes += np.bincount(fi[ok] * C + lab[ok], minlength=rows * C)
    votes = votes.reshape(rows, C)
    return np.where(votes.sum(1) > 0, votes.argmax(1), -1)


def per_view_2d_samples(inputs: Inputs, train: np.ndarray, max_samples: int, seed: int
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Raw VLM feature pixels of the train views with the CRR label at each one's centre pixel."""
    feats, assign = inputs["features"], inputs["assign"]
    scale = float(feats.attrs.get("feature_scale", 1.0))
    xs, ys = [], []
    for v in train:
        f = np.asarray(feats["features"][v])  # [fy, fx, D]
        lab = np.asarray(assign["labels"][v])  # [H, W]
        fy, fx = f.shape[:2]
        H, W = lab.shape
        py = np.clip(np.rint(scale * (np.arange(fy) + 0.5) - 0.5).astype(int), 0, H - 1)
        px = np.clip(np.rint(scale * (np.arange(fx) + 0.5) - 0.5).astype(int), 0, W - 1)
        xs.append(f.reshape(-1, f.shape[-1]))
        ys.append(lab[np.ix_(py, px)].reshape(-1).astype(np.int64))
    X, Y = np.concatenate(xs), np.concatenate(ys)
    if len(X) > max_samples:
        keep = np.sort(np.random.default_rng(seed).choice(len(X), max_samples, replace=False))
        X, Y = X[keep], Y[keep]
    return X.astype(np.float32), Y


def run(params: Params, inputs: Inputs, ctx: Context) -> Outputs:
    import torch

    from semantic.autoencoder import LATENT_DIMS

    if params.latent_dim not in LATENT_DIMS:
        raise StageError(f"autoencoder.latent_dim: expected one of {LATENT_DIMS}, got {params.latent_dim}")
    if params.mode not in ("3d", "2d"):
        raise StageError(f"autoencoder.mode: expected '3d' or '2d', got {params.mode!r}")
    ingest, features, fuse, assign = (inputs[s] for s in INPUTS)
    T = np.asarray(features["text_embeddings"][...], np.float32)
    M = np.asarray(fuse["features"][...], np.float32)
    observed = np.asarray(fuse["observed"][...], bool)
    if M.shape[1] != T.shape[1]:
        raise StageError(f"fuse.features: feature dim {M.shape[1]} differs from features.text_embeddings {T.shape[1]}")
    table = np.asarray(assign["features"][...])
    train = np.asarray(ingest["train"][...], np.int64)
    if params.mode == "3d":
        if not observed.any():
            raise StageError("fuse.observed: no SfM point saw a CRR feature; nothing to train the autoencoder on")
        X, Y = M[observed], np.asarray(fuse["labels"][...], np.int64)[observed]
        if params.include_assign_rows and len(table):
            X = np.concatenate([X, table.astype(np.float32)])
            Y = np.concatenate([Y, assign_row_labels(inputs, train, len(table), len(T))])
    else:
        X, Y = per_view_2d_samples(inputs, train, params.max_samples, params.seed)
    epochs = epochs_for(len(X), params.epochs, params.batch_size, params.min_steps)
    ctx.log(f"autoencoder: mode {params.mode}, {len(X)} rows of dim {X.shape[1]}, d = {params.latent_dim}, "
            f"{epochs} epochs on {params.threads} thread(s)")
    previous = torch.get_num_threads()
    torch.set_num_threads(params.threads)  # this thread's own count (the runner's other threads keep theirs)
    try:
        return _train_and_encode(params, ctx, X, Y, T, M, table, epochs)
    finally:
        torch.set_num_threads(previous)


def _train_and_encode(params: Params, ctx: Context, X: np.ndarray, Y: np.ndarray, T: np.ndarray, M: np.ndarray,
                      table: np.ndarray, epochs: int) -> Outputs:
    import torch

    from semantic.autoencoder import encode_numpy, train_autoencoder

    model, history = train_autoencoder(X, Y, T, params.latent_dim, epochs, params.batch_size, params.lr,
                                       params.temperature, params.seed,
                                       progress=lambda it: ctx.progress(it, total=epochs, desc="autoencoder"))
    with torch.no_grad():
        Xt = torch.from_numpy(X)
        z, o = model(Xt)
        Tz = model.encode(torch.from_numpy(T))
        cos = torch.nn.functional.normalize
        keep = torch.from_numpy(Y >= 0)
        acc_latent = float(((cos(z, dim=-1) @ cos(Tz, dim=-1).T).argmax(1) == torch.from_numpy(Y))[keep].float().mean()) if keep.any() else 0.0
        acc_decoded = float(((cos(o, dim=-1) @ cos(torch.from_numpy(T), dim=-1).T).argmax(1) == torch.from_numpy(Y))[keep].float().mean()) if keep.any() else 0.0
        recon_cos = float((cos(o, dim=-1) * cos(Xt, dim=-1)).sum(-1).mean())
    out = Outputs()
    for name, arr in model.to_arrays().items():
        out.add(name, arr, ("out", "in") if name.endswith("_w") else ("out",))
    out.add("point_latents", encode_numpy(model, M), ("point", "latent"))
    out.add("text_latents", encode_numpy(model, T), ("class", "latent"))
    out.add("feature_latents", encode_numpy(model, table), ("row", "latent"))
    out.add("loss", np.asarray(history, np.float32), ("epoch",))
    out.attrs.update(latent_dim=params.latent_dim, feature_dim=int(T.shape[1]), mode=params.mode,
                     encoder_dims=list(model.encoder_dims), decoder_dims=list(model.decoder_dims),
                     num_train_rows=int(len(X)), epochs=int(epochs),
                     adam_steps=int(epochs * max(1, -(-len(X) // params.batch_size))), final_loss=float(history[-1]) if history else None,
                     train_latent_accuracy=acc_latent, train_decoded_accuracy=acc_decoded,
                     train_reconstruction_cos=recon_cos)
    return out


# Checked when the config loads (pipeline/config.py), before any stage runs.
RANGES = {
    "latent_dim": one_of(3, 6, 16, 32),  # semantic/autoencoder.py LATENT_DIMS (tested equal)
    "mode": one_of("3d", "2d"), "epochs": between(1), "min_steps": between(0),
    "batch_size": between(1), "lr": positive(), "temperature": positive(), "max_samples": between(1),
    "threads": between(1),
}
