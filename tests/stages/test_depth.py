import numpy as np
import pytest

from geometry.cameras import backproject, project, visible
from pipeline.stage import ArtifactView, Context, Inputs, Outputs, StageError, Stream, memory_artifact
from stages import depth as depth_stage
from tests.stages._textured_room import ingest_artifact

WIDTH, HEIGHT = 64, 48


def _run(params: depth_stage.Params, **artifacts) -> Outputs:
    return depth_stage.run(params, Inputs(artifacts), Context())


def _with(ingest: ArtifactView, attrs: dict | None = None, **arrays) -> ArtifactView:
    return ArtifactView("ingest", "test", {**{n: ingest[n] for n in ingest.names()}, **arrays},
                        {**ingest.attrs, **(attrs or {})})


@pytest.fixture(scope="module")
def room():
    return ingest_artifact(num_views=3, width=WIDTH, height=HEIGHT)[0]


def _wall_splats(z: float, x_max: float, spacing: float = 0.15) -> Outputs:
    """A dense sheet of flat, nearly opaque Gaussians at world z, covering x in [-2, x_max]."""
    xs = np.arange(-2.0, x_max + 1e-9, spacing)
    ys = np.arange(-1.6, 1.6 + 1e-9, spacing)
    gx, gy = np.meshgrid(xs, ys)
    means = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)], -1)
    n = len(means)
    out = Outputs()
    out.add("means", means.astype(np.float32), ("gaussian", "xyz"))
    out.add("log_scales", np.log(np.tile([spacing, spacing, 0.002], (n, 1))).astype(np.float32), ("gaussian", "xyz"))
    out.add("quats", np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)).astype(np.float32), ("gaussian", "wxyz"))
    out.add("opacity_logits", np.full(n, 5.0, np.float32), ("gaussian",))
    out.add("sh", np.zeros((n, 1, 3), np.float32), ("gaussian", "coeff", "rgb"))
    return out


def _camera_ingest(c2w: np.ndarray) -> ArtifactView:
    views = len(c2w)
    f = 50.0
    K = np.array([[f, 0, (WIDTH - 1) / 2], [0, f, (HEIGHT - 1) / 2], [0, 0, 1]])
    out = Outputs()
    out.add("images", np.zeros((views, HEIGHT, WIDTH, 3), np.uint8), ("view", "y", "x", "rgb"))
    out.add("K", np.repeat(K[None], views, 0), ("view", "r", "c"))
    out.add("c2w", c2w, ("view", "r", "c"))
    out.add("depth", np.full((views, HEIGHT, WIDTH), np.nan, np.float32), ("view", "y", "x"))
    out.add("train", np.arange(views), ("train_view",))
    out.add("test", np.zeros(0, np.int64), ("test_view",))
    out.attrs.update(has_depth=False, width=WIDTH, height=HEIGHT, num_views=views)
    return memory_artifact("ingest", out)


def test_dataset_depth_passes_through_with_unknowns_invalid(room):
    truth = room.np("depth").copy()
    truth[0, :5] = np.nan
    truth[1, :, :3] = 0.0
    ingest = _with(room, depth=truth)
    out = _run(depth_stage.Params(), ingest=ingest)
    assert out.attrs["source"] == "dataset"
    assert isinstance(out.arrays["depth"], Stream)
    result = memory_artifact("depth", out)
    depth, valid = result.np("depth"), result.np("valid")
    expected_valid = np.isfinite(truth) & (truth > 0)
    np.testing.assert_array_equal(valid, expected_valid)
    np.testing.assert_array_equal(depth[valid], truth[valid])
    assert np.isnan(depth[~valid]).all()
    assert result.attrs["valid_fraction_per_view"][0] == pytest.approx(1 - 5 / HEIGHT)
    assert result.attrs["valid_fraction_per_view"][2] == 1.0
    assert result.attrs["median_depth_per_view"][2] == pytest.approx(float(np.median(truth[2])))


def test_render_depth_of_a_gaussian_wall():
    c2w = np.stack([np.eye(4), np.eye(4)])
    c2w[1, 2, 3] = -1.0  # second camera one metre further back
    ingest = _camera_ingest(c2w)
    splats = memory_artifact("splat_rgb", _wall_splats(z=2.0, x_max=0.0))
    out = _run(depth_stage.Params(), ingest=ingest, splat_rgb=splats)
    assert out.attrs["source"] == "render"
    result = memory_artifact("depth", out)
    depth, valid = result.np("depth"), result.np("valid")
    for view, z in ((0, 2.0), (1, 3.0)):
        # the sheet covers world x <= 0, i.e. the left half of each image
        assert valid[view, 8:-8, 4:WIDTH // 2 - 4].all()
        assert not valid[view, :, WIDTH // 2 + 8:].any()  # a sigma or two of fall-off past the edge
        np.testing.assert_allclose(depth[view][valid[view]], z, rtol=0.01)
    assert np.isnan(depth[~valid]).all()


def test_render_depth_sees_the_nearest_surface():
    ingest = _camera_ingest(np.eye(4)[None])
    near, far = _wall_splats(z=1.5, x_max=-0.6), _wall_splats(z=3.0, x_max=2.0)
    both = Outputs()
    for name in near.arrays:
        both.add(name, np.concatenate([near.arrays[name].data, far.arrays[name].data]), near.arrays[name].dims)
    result = memory_artifact("depth", _run(depth_stage.Params(source="render"), ingest=ingest,
                                           splat_rgb=memory_artifact("splat_rgb", both)))
    depth = result.np("depth")[0]
    u_edge = int((WIDTH - 1) / 2 + 50.0 * -0.6 / 1.5)  # where the near sheet ends in the image
    np.testing.assert_allclose(depth[10:-10, 2:u_edge - 3], 1.5, rtol=0.01)
    np.testing.assert_allclose(depth[10:-10, u_edge + 16:-2], 3.0, rtol=0.01)  # past 3 sigma of the edge
    assert result.np("valid").all()


def test_source_choice_and_bad_input(room):
    no_depth = _with(room, attrs={"has_depth": False})
    assert depth_stage.resolve_source(depth_stage.Params(), room) == "dataset"
    assert depth_stage.resolve_source(depth_stage.Params(), no_depth) in ("render", "patchmatch")
    with pytest.raises(StageError, match="depth.source: 'dataset' needs depth"):
        depth_stage.resolve_source(depth_stage.Params(source="dataset"), no_depth)
    with pytest.raises(StageError, match="depth.source: expected one of"):
        depth_stage.resolve_source(depth_stage.Params(source="lidar"), room)
    if not depth_stage._cuda_patchmatch_available():
        assert depth_stage.resolve_source(depth_stage.Params(), no_depth) == "render"
        with pytest.raises(StageError, match="'patchmatch' needs CUDA"):
            _run(depth_stage.Params(source="patchmatch"), ingest=room)
    with pytest.raises(StageError, match="splat_rgb"):
        _run(depth_stage.Params(source="render"), ingest=room)


def _sfm_from_depth(ingest: ArtifactView, stride: int = 6) -> ArtifactView:
    """An sfm artifact of surface points seen in view 0, tracked into every view that sees them."""
    depth, K, c2w = ingest.np("depth"), ingest.np("K"), ingest.np("c2w")
    points = backproject(depth[0].astype(np.float64), K[0], c2w[0])[::stride, ::stride].reshape(-1, 3)
    views_of = [np.flatnonzero([visible(p[None], K[v], c2w[v], depth[v], 0.01)[0] for v in range(len(K))]) for p in points]
    ptr, track_view, track_xy = [0], [], []
    for p, views in zip(points, views_of):
        for v in views:
            track_view.append(v)
            track_xy.append(project(p[None], K[v], c2w[v])[0][0])
        ptr.append(len(track_view))
    out = Outputs()
    out.add("points", points.astype(np.float32), ("point", "xyz"))
    out.add("colors", np.full((len(points), 3), 128, np.uint8), ("point", "rgb"))
    out.add("errors", np.zeros(len(points), np.float32), ("point",))
    out.add("track_ptr", np.array(ptr, np.int64), ("point+1",))
    out.add("track_view", np.array(track_view, np.int32), ("obs",))
    out.add("track_xy", np.array(track_xy, np.float32), ("obs", "xy"))
    return memory_artifact("sfm", out)


def test_patchmatch_workspace_holds_the_posed_sparse_model(room, tmp_path):
    import pycolmap

    sfm = _sfm_from_depth(room)
    dense = depth_stage.patchmatch_workspace(room, sfm, np.array([0, 1, 2]), tmp_path)
    assert (dense / "stereo" / "patch-match.cfg").exists()
    model = pycolmap.Reconstruction(str(dense / "sparse"))
    assert model.num_reg_images() == 3
    assert model.num_points3D() == int((np.diff(sfm.np("track_ptr")) >= 2).sum())
    # COLMAP's own projection of the stored points lands on our track pixels (+0.5 convention)
    model.update_point_3d_errors()
    assert np.mean([pt.error for pt in model.points3D.values()]) < 1e-3


@pytest.mark.cuda
def test_patchmatch_on_cuda(room):
    if not depth_stage._cuda_patchmatch_available():
        pytest.skip("patch-match needs CUDA and pycolmap built with CUDA")
    sfm = _sfm_from_depth(room)
    result = memory_artifact("depth", _run(depth_stage.Params(source="patchmatch"), ingest=room, sfm=sfm))
    depth, valid = result.np("depth"), result.np("valid")
    truth = room.np("depth")
    assert valid.mean() > 0.3
    assert np.median(np.abs(depth[valid] - truth[valid]) / truth[valid]) < 0.02


def test_render_depth_matches_the_surfaces_its_gaussians_sit_on(room):
    # small opaque Gaussians on the true surfaces seen by all views: rendered depth = true depth
    truth, K, c2w = room.np("depth"), room.np("K"), room.np("c2w")
    points = np.concatenate([backproject(truth[v].astype(np.float64), K[v], c2w[v]).reshape(-1, 3) for v in range(3)])
    n = len(points)
    splats = Outputs()
    splats.add("means", points.astype(np.float32), ("gaussian", "xyz"))
    splats.add("log_scales", np.full((n, 3), np.log(0.02), np.float32), ("gaussian", "xyz"))
    splats.add("quats", np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)).astype(np.float32), ("gaussian", "wxyz"))
    splats.add("opacity_logits", np.full(n, 4.0, np.float32), ("gaussian",))
    splats.add("sh", np.zeros((n, 1, 3), np.float32), ("gaussian", "coeff", "rgb"))
    no_depth = _with(room, attrs={"has_depth": False})
    result = memory_artifact("depth", _run(depth_stage.Params(source="render"), ingest=no_depth,
                                           splat_rgb=memory_artifact("splat_rgb", splats)))
    depth, valid = result.np("depth"), result.np("valid")
    assert valid.mean() > 0.98
    # slanted floor and walls at 64x48 blend neighbouring depths; a convention error is > 10 %
    assert np.median(np.abs(depth[valid] - truth[valid]) / truth[valid]) < 0.025
    assert result.attrs["valid_fraction"] == pytest.approx(valid.mean())
