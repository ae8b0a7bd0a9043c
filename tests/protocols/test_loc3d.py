import json
from pathlib import Path

import numpy as np
import pytest

from protocols.loc3d import evaluate_loc3d, quat_xyzw_to_matrix, read_replica_boxes, selection_centroid

INFO = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "replica" / "room0" / "info_semantic.json"


def obj(oid, name, class_id, center, sizes, quat=(0, 0, 0, 1), trans=(0, 0, 0)):
    return {"id": oid, "class_id": class_id, "class_name": name, "node_id": 0,
            "oriented_bbox": {"abb": {"center": list(center), "sizes": list(sizes)},
                              "orientation": {"rotation": list(quat), "translation": list(trans)}}}


def write_info(tmp_path, objects):
    path = tmp_path / "info_semantic.json"
    path.write_text(json.dumps({"classes": [], "objects": objects}))
    return path


def test_rotated_box_contains_points_along_its_own_axes(tmp_path):
    s = np.sqrt(0.5)
    # a 4 x 0.4 x 1 box rotated 90 degrees about z: its long axis lies along world y
    path = write_info(tmp_path, [obj(1, "table", 80, (0, 0, 0), (4, 0.4, 1), quat=(0, 0, s, s), trans=(1, 2, 0)),
                                 obj(2, "undefined", -1, (0, 0, 0), (1, 1, 1))])
    (box,) = read_replica_boxes(path)
    np.testing.assert_allclose(box.center, [1, 2, 0], atol=1e-12)
    assert box.contains(np.array([1.0, 3.9, 0.0]))[0]
    assert not box.contains(np.array([2.9, 2.0, 0.0]))[0]


def test_abb_center_is_rotated_into_the_world(tmp_path):
    s = np.sqrt(0.5)
    path = write_info(tmp_path, [obj(1, "book", 13, (1, 0, 0), (0.2, 0.2, 0.2), quat=(0, 0, s, s))])
    (box,) = read_replica_boxes(path)
    np.testing.assert_allclose(box.center, [0, 1, 0], atol=1e-12)


def test_query_hits_when_centroid_of_selection_is_in_a_box_of_its_label(tmp_path):
    path = write_info(tmp_path, [obj(1, "chair", 20, (0, 0, 0), (1, 1, 1)),
                                 obj(2, "chair", 20, (5, 0, 0), (1, 1, 1)),
                                 obj(3, "lamp", 47, (0, 5, 0), (1, 1, 1))])
    boxes = read_replica_boxes(path)
    means = np.array([[4.9, 0, 0], [5.1, 0.2, 0], [0, 0, 0], [0, 3, 0]])
    chair = selection_centroid(means, np.array([True, True, False, False]))
    lamp = selection_centroid(means, np.array([False, False, True, True]))  # centroid (0, 1.5, 0)
    result = evaluate_loc3d(boxes, {"chair": chair, "lamp": lamp})
    assert result.hits == {"chair": True, "lamp": False}
    assert result.accuracy == pytest.approx(0.5)
    assert selection_centroid(means, np.zeros(4, bool)) is None
    assert evaluate_loc3d(boxes, {"lamp": None}).accuracy == 0.0


def test_quaternion_is_xyzw():
    s = np.sqrt(0.5)
    np.testing.assert_allclose(quat_xyzw_to_matrix([0, 0, s, s]) @ [1, 0, 0], [0, 1, 0], atol=1e-12)


@pytest.mark.skipif(not INFO.exists(), reason=f"Replica info_semantic.json not found at {INFO}")
def test_reads_replica_room0():
    boxes = read_replica_boxes(INFO)
    assert 0 < len(boxes) <= 92
    table = next(b for b in boxes if b.label == "table")
    assert table.contains(table.center)[0]
    for b in boxes:
        np.testing.assert_allclose(b.rotation @ b.rotation.T, np.eye(3), atol=1e-5)
