"""The C++ depth order (`econsg_raster::depth_order`, a radix sort) is torch's stable argsort of
the visible Gaussians: ties keep index order, invisible entries are left out, NaN goes last."""

import pytest
import torch

from raster import _ext

pytestmark = pytest.mark.skipif(_ext.module() is None, reason="C++ rasteriser extension unavailable")


def _torch_order(radii, depths):
    visible = torch.nonzero(radii > 0).squeeze(1)
    return visible[torch.argsort(depths[visible], stable=True)]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("n", [0, 1, 7, 5000])
def test_matches_stable_argsort_with_ties_and_negatives(dtype, n):
    g = torch.Generator().manual_seed(n)
    depths = torch.randn(n, generator=g, dtype=dtype) * 10
    depths[::3] = torch.round(depths[::3])  # ties
    depths[1::11] = 0.5  # many equal keys
    depths[2::13] = float("inf")
    radii = torch.randint(0, 3, (n,), generator=g, dtype=torch.int32)
    got = torch.ops.econsg_raster.depth_order(radii, depths)
    assert got.dtype == torch.int64
    assert torch.equal(got, _torch_order(radii, depths))


def test_nan_goes_last_and_the_fallback_agrees():
    depths = torch.tensor([3.0, float("nan"), 1.0, 2.0, float("nan"), 1.0])
    radii = torch.ones(6, dtype=torch.int32)
    got = torch.ops.econsg_raster.depth_order(radii, depths)
    assert got.tolist()[:4] == [2, 5, 3, 0] and sorted(got.tolist()[4:]) == [1, 4]
    # the Python entry point takes the fallback for other index types and gives the same order
    depths = depths.nan_to_num(5.0)
    assert torch.equal(_ext.depth_order(radii, depths), _ext.depth_order(radii.long(), depths))


def test_bad_input_is_refused():
    with pytest.raises(RuntimeError, match="radii"):
        torch.ops.econsg_raster.depth_order(torch.ones(3, dtype=torch.int64), torch.ones(3))
    with pytest.raises(RuntimeError, match="depths"):
        torch.ops.econsg_raster.depth_order(torch.ones(3, dtype=torch.int32), torch.ones(4))
