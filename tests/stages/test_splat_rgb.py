import dataclasses
import functools
import math

import numpy as np
import pytest
import torch

import raster
from gaussians.model import GaussianModel
from gaussians.train import render_view
from pipeline.stage import Context, Inputs, Outputs, StageError, memory_artifact
from gaussians.config import TrainConfig
from stages import splat_rgb

W, H = 32, 24


@pytest.fixture(autouse=True)
def torch_tiles(monkeypatch):
    # the pure-PyTorch tile rasteriser (same rules as the C++ one) keeps this test free of a build
    monkeypatch.setattr(raster, "render", functools.partial(raster.render, backend="torch"))


def look_at(campos):
    z = -campos / np.linalg.norm(campos)
    x = np.cross(np.array([0.0, -1.0, 0.0]), z)
    x /= np.linalg.norm(x)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = x, np.cross(z, x), z, campos
    return c2w


def tiny_inputs(background=(1.0, 1.0, 1.0), n_points=40) -> Inputs:
    """Five views of 40 opaque coloured Gaussians on white; views 0, 1, 3, 4 train, 2 test."""
    rng = np.random.default_rng(0)
    points = rng.uniform(-0.6, 0.6, (n_points, 3)).astype(np.float32)
    colors = rng.uniform(0.1, 0.9, (n_points, 3)).astype(np.float32)
    # small, opaque Gaussians leave some pure background around them
    gt = GaussianModel.from_points(points, colors, 0, init_opacity=0.8, scale_multiplier=0.4)
    angles = np.linspace(-0.5, 0.5, 5)
    c2w = np.stack([look_at(np.array([2.5 * math.sin(a), 0.3, -2.5 * math.cos(a)])) for a in angles])
    K = np.repeat(np.array([[[30.0, 0, (W - 1) / 2], [0, 30.0, (H - 1) / 2], [0, 0, 1]]]), 5, axis=0)
    bg = None if background is None else torch.tensor(background, dtype=torch.float32)
    with torch.no_grad():
        images = np.stack([
            render_view(gt, torch.tensor(np.linalg.inv(c), dtype=torch.float32), torch.tensor(k, dtype=torch.float32),
                        W, H, bg).image.clamp(0, 1).numpy() for c, k in zip(c2w, K)])
    ingest = Outputs()
    ingest.add("images", np.round(images * 255).astype(np.uint8), ("view", "y", "x", "rgb"))
    ingest.add("K", K, ("view", "r", "c"))
    ingest.add("c2w", c2w, ("view", "r", "c"))
    ingest.add("train", np.array([0, 1, 3, 4]), ("train_view",))
    ingest.add("test", np.array([2]), ("test_view",))
    ingest.attrs.update(width=W, height=H, num_views=5, background=None if background is None else list(background))
    sfm = Outputs()
    jitter = rng.normal(0, 0.03, points.shape).astype(np.float32)
    sfm.add("points", points + jitter, ("point", "xyz"))
    sfm.add("colors", np.full((n_points, 3), 128, np.uint8), ("point", "rgb"))
    return Inputs({"ingest": memory_artifact("ingest", ingest), "sfm": memory_artifact("sfm", sfm)})


FAST = splat_rgb.Params(train=TrainConfig(iterations=40, sh_degree=1, lr_sh_dc=0.03, lr_means_init=1.6e-3,
                                          lr_means_final=1.6e-4, densify_from_frac=0.2, densify_until_frac=0.7,
                                          densify_interval_frac=0.1, densify_min_interval=1, opacity_reset_frac=0.0,
                                          max_gaussians=200))


def fast(**train):
    """FAST with some of its 3DGS fit's fields changed."""
    return dataclasses.replace(FAST, train=dataclasses.replace(FAST.train, **train))


@pytest.fixture(scope="module")
def fitted():
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(raster, "render", functools.partial(raster.render, backend="torch"))
        return splat_rgb.run(FAST, tiny_inputs(), Context())


def test_outputs_follow_the_schema(fitted):
    out = fitted
    n = out.attrs["num_gaussians"]
    want = {"means": ((n, 3), ("gaussian", "xyz")), "log_scales": ((n, 3), ("gaussian", "xyz")),
            "quats": ((n, 4), ("gaussian", "wxyz")), "opacity_logits": ((n,), ("gaussian",)),
            "sh": ((n, 4, 3), ("gaussian", "coeff", "rgb")), "loss": ((40,), ("iteration",)),
            "test_renders": ((1, H, W, 3), ("test_view", "y", "x", "rgb"))}
    assert {k: (a.data.shape, a.dims) for k, a in out.arrays.items()} == want
    assert out.arrays["test_renders"].data.dtype == np.uint8
    assert out.arrays["means"].data.dtype == np.float32
    assert set(out.attrs) == {"test_psnr", "test_ssim", "num_gaussians", "sh_degree", "reproducible"}
    assert out.attrs["reproducible"] is True  # CPU: fixed-order gradient sums
    assert out.attrs["sh_degree"] == 1 and 40 < n <= 200
    np.testing.assert_allclose(np.linalg.norm(out.arrays["quats"].data, axis=1), 1.0, atol=1e-5)


def test_fit_improves_and_scores_the_held_out_view(fitted):
    loss = fitted.arrays["loss"].data
    assert loss[-6:].mean() < 0.75 * loss[:3].mean()
    # grey Gaussians at the jittered points score about 12 dB here before fitting
    assert fitted.attrs["test_psnr"] > 18.0 and fitted.attrs["test_ssim"] > 0.6, fitted.attrs


def test_deterministic_given_the_seed():
    p = fast(iterations=15, densify_from_frac=0.3, densify_interval_frac=0.3)
    a, b = (splat_rgb.run(p, tiny_inputs(), Context()) for _ in range(2))
    for k in ("means", "sh", "loss"):
        np.testing.assert_array_equal(a.arrays[k].data, b.arrays[k].data)


def test_progress_goes_through_the_context():
    seen = {}

    def factory(iterable, total, desc, unit):
        seen.update(total=total, desc=desc)
        return iter(iterable)

    splat_rgb.run(fast(iterations=3), tiny_inputs(), Context(progress_factory=factory))
    assert seen == {"total": 3, "desc": "splat_rgb"}


def test_nonfinite_stops_with_the_iteration():
    with pytest.raises(StageError, match=r"iteration \d+ .*splat_rgb.train.lr_"):
        splat_rgb.run(fast(iterations=5, lr_means_init=1e38), tiny_inputs(), Context())


def test_bad_input_is_named():
    with pytest.raises(StageError, match="sfm.points"):
        splat_rgb.run(FAST, tiny_inputs(n_points=3), Context())
    with pytest.raises(StageError, match="splat_rgb.random_background"):
        splat_rgb.run(fast(random_background=True), tiny_inputs(), Context())
    with pytest.raises(StageError, match="splat_rgb.train.sh_degree"):
        splat_rgb.run(fast(sh_degree=4), tiny_inputs(), Context())


@pytest.mark.parametrize("background", [(1.0, 1.0, 1.0), None])
def test_renders_over_the_ingest_background(background):
    inputs = tiny_inputs(background=background)
    out = splat_rgb.run(fast(iterations=3), inputs, Context())
    gt = inputs["ingest"]["images"][2]
    render = out.arrays["test_renders"].data[0]
    if background is None:
        empty = gt.max(axis=-1) == 0
        assert empty.sum() > 20 and render[empty].mean() < 40
    else:
        empty = gt.min(axis=-1) == 255
        assert empty.sum() > 20 and render[empty].mean() > 215


def _with_depth(inputs: Inputs) -> Inputs:
    """The tiny scene with a depth map: a plane at z = 2.5 in front of every camera (NaN on the
    left half, unknown), so lifted points are exactly checkable."""
    ing = inputs["ingest"]
    o = Outputs()
    for n in ing.names():
        a = np.asarray(ing[n])
        o.add(n, a, tuple(f"d{i}" for i in range(a.ndim)))
    depth = np.full((5, H, W), 2.5, np.float32)
    depth[:, :, : W // 2] = np.nan
    o.add("depth", depth, ("view", "y", "x"))
    o.attrs.update(ing.attrs)
    o.attrs["has_depth"] = True
    return Inputs({"ingest": memory_artifact("ingest", o), "sfm": inputs["sfm"]})


def test_depth_init_lifts_valid_pixels_of_the_train_views():
    inputs = _with_depth(tiny_inputs())
    ing = inputs["ingest"]
    p = dataclasses.replace(fast(max_gaussians=0), init="auto", init_depth_points=64)
    points, colors = splat_rgb.initial_points(p, ing, inputs["sfm"], np.array([0, 1, 3, 4]), lambda m: None)
    assert len(points) == 40 + 64 and colors.dtype == np.uint8
    lifted = points[40:]
    # every lifted point lies on the z = 2.5 plane of one of the train cameras
    z_cam = [((np.linalg.inv(c) @ np.c_[lifted, np.ones(len(lifted))].T).T[:, 2]) for c in ing.np("c2w")[[0, 1, 3, 4]]]
    assert np.all(np.min(np.abs(np.stack(z_cam) - 2.5), axis=0) < 1e-4)
    # capped by max_gaussians, and 'sfm' or a scene without depth keeps the SfM points alone
    capped = dataclasses.replace(p, train=dataclasses.replace(p.train, max_gaussians=50))
    assert len(splat_rgb.initial_points(capped, ing, inputs["sfm"], np.array([0, 1, 3, 4]), print)[0]) == 50
    sfm_only = dataclasses.replace(p, init="sfm")
    assert len(splat_rgb.initial_points(sfm_only, ing, inputs["sfm"], np.array([0, 1]), print)[0]) == 40
    plain = tiny_inputs()
    assert len(splat_rgb.initial_points(p, plain["ingest"], plain["sfm"], np.array([0, 1]), print)[0]) == 40


def test_depth_init_without_depth_or_a_bad_mode_is_named():
    with pytest.raises(StageError, match="splat_rgb.init: 'depth' needs depth maps"):
        splat_rgb.run(dataclasses.replace(FAST, init="depth"), tiny_inputs(), Context())
    with pytest.raises(StageError, match="splat_rgb.init: expected one of"):
        splat_rgb.run(dataclasses.replace(FAST, init="dense"), tiny_inputs(), Context())
