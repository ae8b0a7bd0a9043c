"""Benchmark class sets: ScanNet's 20 (as OpenScene evaluates them) and Replica's 51 (as OpenNeRF).

ScanNet: a raw annotation category (or the numeric `id` that ScanNet's `label-filt/` PNGs store)
maps to an NYU40 id through `scannetv2-labels.combined.tsv`; the 20 benchmark classes are the NYU40
ids below, everything else is unlabelled (-1). Names are OpenScene's prompts ("other furniture",
"refrigerator": the tsv's nyu40class spells it "refridgerator").

Replica: OpenNeRF scores 51 of Replica's semantic classes (`valid_class_ids` of its
`datasets/replica.py`), identified by the class ids of Replica's `info_semantic.json`; the other
classes (and the undefined ids -1, -2) are unlabelled.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Iterable, Mapping

import numpy as np

from pipeline.stage import StageError

SCANNET20_NYU40_IDS = (1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 14, 16, 24, 28, 33, 34, 36, 39)
SCANNET20_NAMES = (
    "wall", "floor", "cabinet", "bed", "chair", "sofa", "table", "door", "window", "bookshelf",
    "picture", "counter", "desk", "curtain", "refrigerator", "shower curtain", "toilet", "sink",
    "bathtub", "other furniture",
)

REPLICA51_IDS = (
    3, 7, 8, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 22, 23, 26, 29, 31, 34, 35, 37, 40, 44,
    47, 52, 54, 56, 59, 60, 61, 62, 63, 64, 65, 70, 71, 76, 78, 79, 80, 82, 83, 87, 88, 91, 92, 93,
    95, 97, 98,
)
REPLICA51_NAMES = (
    "basket", "bed", "bench", "bin", "blanket", "blinds", "book", "bottle", "box", "bowl", "camera",
    "cabinet", "candle", "chair", "clock", "cloth", "comforter", "cushion", "ceiling", "desk",
    "desk-organizer", "door", "floor", "indoor-plant", "lamp", "monitor", "nightstand", "panel",
    "picture", "pillar", "pillow", "pipe", "plant-stand", "plate", "pot", "sculpture", "shelf",
    "sofa", "stool", "switch", "table", "tablet", "tissue-paper", "tv-screen", "tv-stand", "vase",
    "vent", "wall", "wall-plug", "window", "rug",
)


class ScanNetLabelMap:
    """`scannetv2-labels.combined.tsv`: raw category / ScanNet id -> NYU40 id -> benchmark index."""

    def __init__(self, tsv_path: Path | str):
        path = Path(tsv_path)
        try:
            with path.open(newline="") as f:
                rows = list(csv.DictReader(f, delimiter="\t"))
        except OSError as e:
            raise StageError(f"{path}: expected ScanNet's scannetv2-labels.combined.tsv ({e})") from None
        if not rows or not {"id", "raw_category", "nyu40id"} <= set(rows[0]):
            raise StageError(f"{path}: expected tab-separated columns id, raw_category, nyu40id")
        self.raw_to_nyu40: dict[str, int] = {}
        self.id_to_nyu40: dict[int, int] = {}
        for row in rows:
            if not row["nyu40id"].strip():
                continue
            nyu40 = int(row["nyu40id"])
            self.raw_to_nyu40[row["raw_category"].strip()] = nyu40
            self.id_to_nyu40[int(row["id"])] = nyu40

    @staticmethod
    def nyu40_to_scannet20(nyu40_ids: np.ndarray) -> np.ndarray:
        """NYU40 ids (any shape) -> index into SCANNET20_NAMES, -1 for the other classes."""
        lut = np.full(41, -1, dtype=np.int16)
        lut[list(SCANNET20_NYU40_IDS)] = np.arange(len(SCANNET20_NYU40_IDS), dtype=np.int16)
        ids = np.asarray(nyu40_ids, dtype=np.int64)
        return np.where((ids >= 0) & (ids <= 40), lut[np.clip(ids, 0, 40)], -1).astype(np.int16)

    def raw_category_to_scannet20(self, categories: Iterable[str]) -> np.ndarray:
        """Raw category names -> [N] benchmark index, -1 where unknown or not a benchmark class."""
        return self.nyu40_to_scannet20(np.array([self.raw_to_nyu40.get(c.strip(), 0) for c in categories]))

    def label_image_to_scannet20(self, label_ids: np.ndarray) -> np.ndarray:
        """A `label-filt/` image of ScanNet ids (0 = unannotated) -> benchmark index per pixel."""
        ids = np.asarray(label_ids, dtype=np.int64)
        size = max(max(self.id_to_nyu40, default=0), int(ids.max(initial=0))) + 1
        lut = np.zeros(size, dtype=np.int64)
        for sid, nyu40 in self.id_to_nyu40.items():
            lut[sid] = nyu40
        return self.nyu40_to_scannet20(lut[np.clip(ids, 0, size - 1)])


def replica_to_replica51(class_ids: np.ndarray) -> np.ndarray:
    """Replica semantic class ids (any shape) -> index into REPLICA51_NAMES, -1 for the others."""
    ids = np.asarray(class_ids, dtype=np.int64)
    lut = np.full(max(REPLICA51_IDS) + 1, -1, dtype=np.int16)
    lut[list(REPLICA51_IDS)] = np.arange(len(REPLICA51_IDS), dtype=np.int16)
    inside = (ids >= 0) & (ids < len(lut))
    return np.where(inside, lut[np.clip(ids, 0, len(lut) - 1)], -1).astype(np.int16)


def replica51_from_names(names: Iterable[str], classes: Mapping[str, int]) -> np.ndarray:
    """Class names -> Replica-51 index, via a name -> Replica id table (e.g. info_semantic.json's)."""
    return replica_to_replica51(np.array([classes.get(n, -1) for n in names]))
