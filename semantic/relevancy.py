"""Open-vocabulary scoring of a (rendered or per-Gaussian) field against text, in whatever space the
field lives in (latent d, or D for the full-dimension baseline)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

LERF_SCALE = 10.0


def lerf_relevancy(field: Tensor,  # [..., k] rendered features or per-Gaussian latents
                   positives: Tensor,  # [Q, k] query embeddings
                   negatives: Tensor,  # [K, k] canonical negatives ("object", "things", ...)
                   scale: float = LERF_SCALE) -> Tensor:  # [Q, ...]
    """LERF relevancy: min over negatives of softmax(scale * [cos(f, pos), cos(f, neg)])[pos].

    The two-way softmax is a sigmoid of the scaled difference, which needs no exp overflow guard.
    """
    f = F.normalize(field.float(), dim=-1)
    pos = f @ F.normalize(positives.float(), dim=-1).T  # [..., Q]
    neg = f @ F.normalize(negatives.float(), dim=-1).T  # [..., K]
    rel = torch.sigmoid(scale * (pos.unsqueeze(-1) - neg.unsqueeze(-2))).amin(-1)  # [..., Q]
    return rel.movedim(-1, 0)


def argmax_labels(field: Tensor,  # [..., k]
                  text: Tensor,  # [C, k]
                  ) -> Tensor:  # [...] i64, -1 where the field is empty (nothing rendered there)
    norm = field.float().norm(dim=-1)
    labels = (F.normalize(field.float(), dim=-1) @ F.normalize(text.float(), dim=-1).T).argmax(-1)
    return torch.where(norm > 1e-8, labels, torch.full_like(labels, -1))
