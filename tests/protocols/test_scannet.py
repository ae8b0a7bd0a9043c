from pathlib import Path

import numpy as np
import pytest

from protocols.scannet import (REPLICA51_IDS, REPLICA51_NAMES, SCANNET20_NAMES, ScanNetLabelMap,
                               replica_to_replica51)

TSV = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "meta" / "scannetv2-labels.combined.tsv"
INFO = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "replica" / "room0" / "info_semantic.json"


def test_tiny_tsv_maps_raw_and_ids(tmp_path):
    tsv = tmp_path / "labels.tsv"
    tsv.write_text("id\traw_category\tcategory\tnyu40id\n1\twall\twall\t1\n2\tchair\tchair\t5\n"
                   "3\tbooks\tbook\t23\n4\tkitchen cabinet\tcabinet\t3\n")
    m = ScanNetLabelMap(tsv)
    np.testing.assert_array_equal(m.raw_category_to_scannet20(["chair", "books", "wall", "nope"]), [4, -1, 0, -1])
    np.testing.assert_array_equal(m.label_image_to_scannet20(np.array([[0, 1], [4, 3]])), [[-1, 0], [2, -1]])


@pytest.mark.skipif(not TSV.exists(), reason=f"ScanNet label map not found at {TSV}")
def test_real_tsv_gives_the_20_openscene_classes():
    m = ScanNetLabelMap(TSV)
    idx = m.raw_category_to_scannet20(["refrigerator", "shower curtain", "bookshelf", "pillow", "bathtub"])
    assert [SCANNET20_NAMES[i] if i >= 0 else None for i in idx] == [
        "refrigerator", "shower curtain", "bookshelf", None, "bathtub"]
    assert len(SCANNET20_NAMES) == 20


@pytest.mark.skipif(not INFO.exists(), reason=f"Replica info_semantic.json not found at {INFO}")
def test_replica51_names_match_replica_class_ids():
    import json
    names = {c["id"]: c["name"] for c in json.loads(INFO.read_text())["classes"]}
    assert len(REPLICA51_IDS) == 51
    assert [names[i] for i in REPLICA51_IDS] == list(REPLICA51_NAMES)


def test_replica_ids_outside_the_51_are_unlabelled():
    np.testing.assert_array_equal(replica_to_replica51(np.array([3, 98, 1, -1, 500, 80])), [0, 50, -1, -1, -1, 40])
