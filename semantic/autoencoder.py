"""The MLP autoencoder [g, h] of the paper's appendix that maps VLM features (D) to latents (d).

Encoder D-256-128-64-32-d, decoder d-16-32-64-128-256-256-D, ReLU between layers, none after
the last of each. Weights travel as plain arrays `enc_<i>_w` (out, in), `enc_<i>_b`, `dec_<i>_*`.
"""

from __future__ import annotations

from typing import Callable, Iterable, Mapping

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

ENCODER_HIDDEN = (256, 128, 64, 32)
DECODER_HIDDEN = (16, 32, 64, 128, 256, 256)
LATENT_DIMS = (3, 6, 16, 32)


def _mlp(dims: Iterable[int]) -> nn.ModuleList:
    dims = list(dims)
    return nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))


def _forward(layers: nn.ModuleList, x: Tensor) -> Tensor:
    for i, layer in enumerate(layers):
        x = layer(x)
        if i < len(layers) - 1:
            x = F.relu(x)
    return x


class LatentAutoencoder(nn.Module):
    def __init__(self, feature_dim: int, latent_dim: int = 6):
        super().__init__()
        self.feature_dim = int(feature_dim)
        self.latent_dim = int(latent_dim)
        self.encoder_dims = (self.feature_dim, *ENCODER_HIDDEN, self.latent_dim)
        self.decoder_dims = (self.latent_dim, *DECODER_HIDDEN, self.feature_dim)
        self.encoder = _mlp(self.encoder_dims)
        self.decoder = _mlp(self.decoder_dims)

    def encode(self, f: Tensor) -> Tensor:  # f: [..., D] -> [..., d]
        return _forward(self.encoder, f)

    def decode(self, z: Tensor) -> Tensor:  # z: [..., d] -> [..., D]
        return _forward(self.decoder, z)

    def forward(self, f: Tensor) -> tuple[Tensor, Tensor]:
        z = self.encode(f)
        return z, self.decode(z)

    def to_arrays(self) -> dict[str, np.ndarray]:
        out: dict[str, np.ndarray] = {}
        for prefix, layers in (("enc", self.encoder), ("dec", self.decoder)):
            for i, layer in enumerate(layers):
                out[f"{prefix}_{i}_w"] = layer.weight.detach().cpu().numpy().astype(np.float32)
                out[f"{prefix}_{i}_b"] = layer.bias.detach().cpu().numpy().astype(np.float32)
        return out

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray]) -> "LatentAutoencoder":
        """Rebuild from `to_arrays` output (or an autoencoder artifact, read array by array)."""
        def get(name: str) -> np.ndarray:
            return np.asarray(arrays[name][...], dtype=np.float32)
        first = get("enc_0_w")
        last = get(f"enc_{len(ENCODER_HIDDEN)}_w")
        model = cls(feature_dim=first.shape[1], latent_dim=last.shape[0])
        with torch.no_grad():
            for prefix, layers in (("enc", model.encoder), ("dec", model.decoder)):
                for i, layer in enumerate(layers):
                    layer.weight.copy_(torch.from_numpy(get(f"{prefix}_{i}_w")))
                    layer.bias.copy_(torch.from_numpy(get(f"{prefix}_{i}_b")))
        return model.eval()


def cosine_logits(x: Tensor, text: Tensor, temperature: float) -> Tensor:
    """x: [n, k], text: [C, k] -> [n, C] cosine similarities divided by the temperature."""
    return F.normalize(x, dim=-1) @ F.normalize(text, dim=-1).T / temperature


def masked_cross_entropy(logits: Tensor, labels: Tensor) -> Tensor:
    """Cross entropy over rows with label >= 0; 0 (still differentiable) when no row has one."""
    keep = labels >= 0
    if not bool(keep.any()):
        return logits.sum() * 0.0
    return F.cross_entropy(logits[keep], labels[keep].long())


def autoencoder_loss(model: LatentAutoencoder, f: Tensor, y: Tensor, text: Tensor,
                     temperature: float) -> tuple[Tensor, dict[str, float]]:
    """The paper's L_ae = L2(f, h(g(f))) + CE(cos(h(g(f)), T), y) + CE(cos(g(f), g(T)), y).

    f: [n, D] features, y: [n] class or -1 (CE skips it), text: [C, D] class embeddings T.
    L2 is the squared Euclidean distance per row (mean over rows), so it is O(1) for unit features
    whatever D is.
    """
    z, o = model(f)
    l2 = ((o - f) ** 2).sum(-1).mean()
    ce_decoded = masked_cross_entropy(cosine_logits(o, text, temperature), y)
    ce_latent = masked_cross_entropy(cosine_logits(z, model.encode(text), temperature), y)
    total = l2 + ce_decoded + ce_latent
    return total, {"l2": float(l2.detach()), "ce_decoded": float(ce_decoded.detach()), "ce_latent": float(ce_latent.detach())}


def train_autoencoder(features: np.ndarray,  # [n, D] f32
                      labels: np.ndarray,  # [n] class or -1
                      text: np.ndarray,  # [C, D] T
                      latent_dim: int = 6, epochs: int = 100, batch_size: int = 256,
                      lr: float = 1e-3, temperature: float = 0.1, seed: int = 0,
                      progress: Callable[[Iterable], Iterable] = iter,
                      ) -> tuple[LatentAutoencoder, list[float]]:
    """Adam on shuffled minibatches, seeded; returns the model (eval mode) and the mean loss per epoch."""
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    f = torch.as_tensor(np.asarray(features, dtype=np.float32))
    y = torch.as_tensor(np.asarray(labels, dtype=np.int64))
    t = torch.as_tensor(np.asarray(text, dtype=np.float32))
    model = LatentAutoencoder(f.shape[1], latent_dim)
    # foreach: the update's ops called once a step for all 24 weight tensors (from C++, which on
    # the CPU still runs them tensor by tensor) instead of torch's default there, a Python loop
    # over the tensors; the same update, bit for bit (tests/semantic/test_autoencoder.py)
    opt = torch.optim.Adam(model.parameters(), lr=lr, foreach=True)
    history: list[float] = []
    n = f.shape[0]
    for _ in progress(range(epochs)):
        order = torch.randperm(n, generator=gen)
        total, batches = 0.0, 0
        for start in range(0, n, batch_size):
            idx = order[start:start + batch_size]
            loss, _ = autoencoder_loss(model, f[idx], y[idx], t, temperature)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += float(loss.detach())
            batches += 1
        history.append(total / max(batches, 1))
    return model.eval(), history


@torch.no_grad()
def encode_numpy(model: LatentAutoencoder, x: np.ndarray, chunk: int = 65536) -> np.ndarray:
    """g(x) for a big [n, D] array (any float dtype), chunked so f16 tables never blow up in f32."""
    x = np.asarray(x)
    out = np.empty((x.shape[0], model.latent_dim), np.float32)
    for s in range(0, x.shape[0], chunk):
        out[s:s + chunk] = model.encode(torch.from_numpy(np.asarray(x[s:s + chunk], np.float32))).numpy()
    return out
