import dataclasses

import numpy as np

from pipeline.stage import Context, Inputs, Outputs, memory_artifact
from stages import confidence


def _features(conf: np.ndarray):
    out = Outputs()
    out.add("confidence", conf, ("view", "fy", "fx"))
    return memory_artifact("features", out)


def test_tau1_threshold_and_fraction():
    conf = np.array([[[0.10, 0.45, 0.46], [0.90, 0.44, 0.99]]], np.float32)  # [1, 2, 3]
    out = confidence.run(confidence.Params(), Inputs({"features": _features(conf)}), Context())
    np.testing.assert_array_equal(out.arrays["confident"].data[0], [[False, False, True], [True, False, True]])
    assert out.attrs["fraction_confident"] == 0.5
    assert out.attrs["tau1"] == 0.45


def test_disabled_keeps_every_pixel():
    conf = np.full((2, 3, 4), 0.1, np.float32)
    p = dataclasses.replace(confidence.Params(), enabled=False)
    out = confidence.run(p, Inputs({"features": _features(conf)}), Context())
    assert out.arrays["confident"].data.all() and out.attrs["fraction_confident"] == 1.0
