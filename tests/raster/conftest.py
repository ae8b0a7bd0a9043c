"""Lets the raster tests import their scene builders (raster_scenes.py) beside them."""

import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
