import numpy as np
import pytest
import torch

from pipeline.stage import Context, Inputs, Outputs, StageError, memory_artifact
from semantic.toy import gaussian_classes, two_class_scene
from stages import fuse


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def scene():
    return two_class_scene(feature_dim=16)


def test_every_visible_point_gets_its_class_feature(scene):
    out = fuse.run(fuse.Params(), Inputs(scene), Context())
    M, labels, observed = (out.arrays[n].data for n in ("features", "labels", "observed"))
    assert M.shape == (221, 16) and M.dtype == np.float32
    cls = gaussian_classes(scene)
    assert observed.mean() > 0.9
    assert (labels[observed] == cls[observed]).mean() == 1.0
    T = scene["features"].np("text_embeddings")
    cos_own = (M[observed] * T[cls[observed]]).sum(1)
    assert cos_own.min() > 0.9  # the table rows are T + noise; the mean of one row is that row
    assert out.attrs["num_observed"] == int(observed.sum())


def test_occluded_points_are_not_fused(scene):
    """A point behind the wall projects into every view but fails the depth test."""
    sfm = scene["sfm"]
    pts = np.concatenate([sfm.np("points"), [[-1.0, 0.0, 5.0], [-1.0, 0.0, 3.05]]]).astype(np.float32)
    ptr = np.concatenate([sfm.np("track_ptr"), [sfm.np("track_ptr")[-1]] * 2])
    o = Outputs()
    for n, d in (("colors", ("point", "rgb")), ("errors", ("point",))):
        a = sfm.np(n)
        o.add(n, np.concatenate([a, a[:2]]), d)
    o.add("points", pts, ("point", "xyz")); o.add("track_ptr", ptr, ("point1",))
    o.add("track_view", sfm.np("track_view"), ("obs",)); o.add("track_xy", sfm.np("track_xy"), ("obs", "xy"))
    inputs = Inputs({**scene, "sfm": memory_artifact("sfm", o)})
    out = fuse.run(fuse.Params(depth_tolerance=0.05), inputs, Context())
    observed, counts, labels = out.arrays["observed"].data, out.arrays["counts"].data, out.arrays["labels"].data
    assert not observed[-2] and labels[-2] == -1  # 5 m behind a 3 m surface
    assert observed[-1] and labels[-1] == 0 and counts[-1] == 4  # 1.7 % off the surface: seen by all 4 train views
    loose = fuse.run(fuse.Params(depth_tolerance=1.0), inputs, Context())
    assert loose.arrays["observed"].data[-2]


def test_tracks_alone_when_projection_is_off(scene):
    out = fuse.run(fuse.Params(use_projection=False), Inputs(scene), Context())
    counts = out.arrays["counts"].data
    tracks = np.diff(scene["sfm"].np("track_ptr"))
    assert (counts <= tracks).all() and counts.sum() > 0


def test_bad_track_pointer_is_a_clear_error(scene):
    o = Outputs()
    for n in ("points", "colors", "errors", "track_view", "track_xy"):
        a = scene["sfm"][n]
        o.add(n, a, tuple(f"d{i}" for i in range(a.ndim)))
    o.add("track_ptr", np.zeros(3, np.int64), ("p",))
    with pytest.raises(StageError, match="sfm.track_ptr"):
        fuse.run(fuse.Params(), Inputs({**scene, "sfm": memory_artifact("sfm", o)}), Context())
