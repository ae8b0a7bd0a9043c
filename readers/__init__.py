"""Dataset readers: one module per on-disk format, each with `index(path, options, log)` (the
frames and files it will read) and `load(index, options, progress) -> Scene` (our conventions).
The synthetic room is generated, not read: `readers.synthetic.generate`."""

from readers import colmap, replica, scannet, transforms
from readers.common import ReadOptions, Scene, SceneIndex

FILE_READERS = {"replica": replica, "scannet": scannet, "colmap": colmap, "transforms": transforms}
"""Formats read from disk, by the name `scene.format` uses."""

FORMATS = ("synthetic",) + tuple(FILE_READERS)

__all__ = ["FILE_READERS", "FORMATS", "ReadOptions", "Scene", "SceneIndex"]
