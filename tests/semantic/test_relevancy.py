import math

import numpy as np
import pytest
import torch

from semantic.relevancy import argmax_labels, lerf_relevancy


def unit(angle_cos: float) -> list[float]:
    return [angle_cos, math.sqrt(1 - angle_cos ** 2)]


def test_relevancy_matches_hand_computed_case():
    field = torch.tensor([[3.0, 0.0]])  # unnormalised on purpose: cosine only
    pos = torch.tensor([unit(0.8)])
    neg = torch.tensor([unit(0.5), unit(0.7)])
    rel = lerf_relevancy(field, pos, neg)
    # softmax(10*[0.8, 0.5])[0] = 1/(1+e^-3) = 0.9526; softmax(10*[0.8, 0.7])[0] = 1/(1+e^-1) = 0.7311; min
    assert rel.shape == (1, 1)
    assert rel.item() == pytest.approx(1 / (1 + math.exp(-1.0)), abs=1e-6)


def test_relevancy_equals_explicit_pairwise_softmax():
    g = torch.Generator().manual_seed(0)
    field, pos, neg = torch.randn(5, 7, 6, generator=g), torch.randn(3, 6, generator=g), torch.randn(4, 6, generator=g)
    rel = lerf_relevancy(field, pos, neg)
    f = torch.nn.functional.normalize(field, dim=-1)
    p = torch.nn.functional.normalize(pos, dim=-1)
    n = torch.nn.functional.normalize(neg, dim=-1)
    expected = torch.empty(3, 5, 7)
    for q in range(3):
        probs = [torch.softmax(10 * torch.stack([f @ p[q], f @ n[j]], -1), -1)[..., 0] for j in range(4)]
        expected[q] = torch.stack(probs).amin(0)
    assert rel.shape == (3, 5, 7)
    assert torch.allclose(rel, expected, atol=1e-6)


def test_argmax_labels_marks_empty_pixels():
    text = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    field = torch.tensor([[0.2, 0.9], [0.0, 0.0], [1.0, -0.1]])
    assert argmax_labels(field, text).tolist() == [1, -1, 0]


def test_contrast_set_keeps_the_classes_the_query_is_not():
    from semantic.query import contrast_set

    T = np.eye(3, dtype=np.float32)  # sofa, lamp, floor in text space
    field_T = torch.tensor([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    canonical = torch.tensor([[0.5, 0.5]])
    couch = np.array([0.9, 0.3, 0.1], np.float32)  # nearest to sofa
    negs = contrast_set(couch, T, field_T, canonical)
    assert negs.tolist() == [[0.5, 0.5], [0.0, 1.0], [-1.0, 0.0]]
    # a floor pixel is no longer relevant to "couch" once floor is a negative
    floor_pixel = torch.tensor([[-1.0, 0.05]])
    q = torch.tensor([0.9, 0.1])
    assert lerf_relevancy(floor_pixel, q[None], negs).item() < 0.01


def test_largest_cluster_drops_stray_gaussians_and_bounds_the_object():
    import torch

    from semantic.query import bounding_box, largest_cluster

    gen = torch.Generator().manual_seed(0)
    room = torch.rand(2000, 3, generator=gen) * 8 - 4  # the scene spreads over 8 m
    obj = torch.rand(300, 3, generator=gen) * 0.5 + torch.tensor([1.0, 1.0, 0.0])
    stray = torch.tensor([[-3.5, -3.5, -3.5], [3.5, -3.0, 3.0], [-3.0, 3.2, 0.0]])
    means = torch.cat([room, obj, stray])
    selected = torch.zeros(len(means), dtype=torch.bool)
    selected[2000:] = True
    cluster = largest_cluster(means, selected)
    assert int(cluster.sum()) == 300 and not bool(cluster[-3:].any())
    lo, hi = bounding_box(means, cluster)
    assert all(0.95 <= v <= 1.1 for v in lo[:2]) and all(1.4 <= v <= 1.55 for v in hi[:2])
