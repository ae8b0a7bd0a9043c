import cv2
import numpy as np
import pytest

from pipeline.stage import StageError
from readers.synthetic import CLASS_NAMES, RoomOptions, build_room, camera_path, generate
from tests.readers.reader_helpers import reproject_depth

FURNITURE = {"table", "chair", "sofa", "bed", "shelf", "lamp", "cabinet", "plant", "television"}


@pytest.fixture(scope="module")
def room():
    # 24 views of the 48-view path: every other one, at the default 160x120
    return generate(RoomOptions(), views=range(0, 48, 2))


def test_shapes_and_conventions(room):
    n = 24
    assert room.images.shape == (n, 120, 160, 3) and room.images.dtype == np.uint8
    assert room.depth.shape == (n, 120, 160) and room.labels.dtype == np.int16
    assert room.class_names == list(CLASS_NAMES)
    np.testing.assert_allclose(room.K[0, :2, 2], [79.5, 59.5])
    for c2w in room.c2w:
        R = c2w[:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
        assert np.linalg.det(R) > 0
        # OpenCV: image y points down, so the camera's y axis has a negative world-z component
        assert c2w[2, 1] < 0


def test_labels_cover_the_room_and_depth_is_exact(room):
    assert np.all(np.isfinite(room.depth)) and np.all(room.labels >= 0)
    seen = {CLASS_NAMES[i] for i in np.unique(room.labels)}
    assert len(seen & FURNITURE) >= 8 and {"floor", "wall"} <= seen
    # the camera never stands inside furniture: nothing nearer than 30 cm, walls within the room
    assert room.depth.min() > 0.3 and room.depth.max() < 9.5
    for lab in room.labels:  # every view looks across the room at several objects
        assert len({CLASS_NAMES[i] for i in np.unique(lab)} & FURNITURE) >= 3


def test_depth_reprojects_between_neighbouring_views(room):
    for a in (0, 7, 15):
        inside, rel = reproject_depth(room.depth[a], room.K[a], room.c2w[a], room.depth[a + 1], room.K[a + 1],
                                      room.c2w[a + 1])
        assert inside > 0.4
        assert np.median(rel) < 0.01
        assert np.mean(rel < 0.03) > 0.75  # the rest: occlusions and edges


def test_texture_is_rich_and_multiview_consistent(room):
    sift = cv2.SIFT_create()
    counts = [len(sift.detect(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY))) for img in room.images[::4]]
    assert min(counts) > 100
    # colour at the same surface point in two views agrees (texture lives on the 3D point)
    a, b = 3, 4
    h, w = room.depth.shape[1:]
    v, u = np.mgrid[0:h, 0:w]
    z = room.depth[a]
    pc = np.stack([(u - room.K[a][0, 2]) / room.K[a][0, 0] * z, (v - room.K[a][1, 2]) / room.K[a][1, 1] * z, z], -1)
    pw = pc.reshape(-1, 3) @ room.c2w[a][:3, :3].T + room.c2w[a][:3, 3]
    w2c = np.linalg.inv(room.c2w[b])
    pb = pw @ w2c[:3, :3].T + w2c[:3, 3]
    ub = np.round(room.K[b][0, 0] * pb[:, 0] / pb[:, 2] + room.K[b][0, 2]).astype(int)
    vb = np.round(room.K[b][1, 1] * pb[:, 1] / pb[:, 2] + room.K[b][1, 2]).astype(int)
    ok = (ub >= 0) & (ub < w) & (vb >= 0) & (vb < h)
    visible = np.zeros_like(ok)
    visible[ok] = np.abs(room.depth[b][vb[ok], ub[ok]] - pb[ok, 2]) < 0.01 * pb[ok, 2]
    ca = room.images[a].reshape(-1, 3)[visible].astype(float)
    cb = room.images[b][vb[visible], ub[visible]].astype(float)
    same = np.median(np.abs(ca - cb))
    shuffled = np.median(np.abs(ca - np.random.default_rng(0).permutation(cb)))
    assert same < 12 and shuffled > 2.5 * same


def test_seeded_and_deterministic():
    small = RoomOptions(width=40, height=30, num_views=4)
    a, b = generate(small), generate(small)
    np.testing.assert_array_equal(a.images, b.images)
    c = generate(RoomOptions(width=40, height=30, num_views=4, seed=1))
    assert np.abs(a.images.astype(int) - c.images.astype(int)).mean() > 5
    assert len(build_room(0, ceiling=False)) == len(build_room(0)) - 1
    np.testing.assert_allclose(camera_path(48)[[0, 2, 4]], generate(RoomOptions(width=16, height=12), views=[0, 2, 4]).c2w)


def test_bad_options():
    with pytest.raises(StageError, match="scene.synthetic.num_views"):
        generate(RoomOptions(num_views=0))
    with pytest.raises(StageError, match="scene.synthetic.width"):
        generate(RoomOptions(width=4))


def test_omitting_a_class_reveals_what_stood_behind_it():
    """The room without the sofa (ground truth of a removal): no sofa pixel, the rest of the layout
    unchanged, and where the sofa stood the wall or floor behind it."""
    opts = RoomOptions(width=48, height=36, num_views=48)
    views = [16, 24]
    full, empty = generate(opts, views=views), generate(opts, views=views, omit_classes=("sofa",))
    sofa = CLASS_NAMES.index("sofa")
    assert (full.labels == sofa).sum() > 20 and not (empty.labels == sofa).any()
    kept = full.labels != sofa
    np.testing.assert_array_equal(empty.labels[kept], full.labels[kept])
    assert set(np.unique(empty.labels[~kept])) <= {CLASS_NAMES.index("wall"), CLASS_NAMES.index("floor")}
    assert (empty.depth[~kept] > full.depth[~kept]).all()
    with pytest.raises(StageError, match="omit_classes.*'couch'"):
        generate(opts, views=[0], omit_classes=("couch",))


def test_split_of_fixed_room_validation_seeds():
    from readers.synthetic import SPLITS, split_of

    assert split_of(0, "fixed") == "test"  # the demo
    assert all(split_of(s, "fixed") == "validation" for s in SPLITS["validation"])
    assert split_of(1, "fixed") == "unsplit" and split_of(99, "fixed") == "unsplit"
    assert split_of(1) == "test" and split_of(100) == "validation" and split_of(500) == "unsplit"
