"""CRR step a (paper §4.2 a): keep the pixels whose VLM confidence exceeds tau1.

R <- SelectConfident(F2D > tau1), with confidence = max softmax(cos(F2D, T) / temperature) as
the features stage computed it. Only R is lifted to 3D in step b, so low-confidence pixels —
blurred boundaries, noise — cannot pollute the multi-view average.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.stage import Context, Inputs, Outputs, StageError
from pipeline.config import unit

VERSION = 1
INPUTS = ("features",)


@dataclass(frozen=True)
class Params:
    tau1: float = 0.45
    """Confidence threshold of step a (paper: tau1 = 0.45)."""
    enabled: bool = True
    """False = the 'w/o step a' ablation of Table 5: every pixel counts as confident."""


def run(params: Params, inputs: Inputs, ctx: Context) -> Outputs:
    if not 0.0 <= params.tau1 <= 1.0:
        raise StageError(f"confidence.tau1: expected a probability in [0, 1], got {params.tau1}")
    conf = inputs["features"]["confidence"]  # [N, fh, fw] f32, read per frame
    N = int(conf.shape[0])
    confident = np.empty(tuple(conf.shape), dtype=bool)
    for v in ctx.progress(range(N), total=N, desc="confidence"):
        c = np.asarray(conf[v])
        confident[v] = (c > params.tau1) if params.enabled else np.ones_like(c, dtype=bool)
    out = Outputs()
    out.add("confident", confident, ("view", "fy", "fx"))
    out.attrs.update(tau1=float(params.tau1), enabled=bool(params.enabled),
                     fraction_confident=float(confident.mean()) if confident.size else 0.0)
    return out


# Checked when the config loads (pipeline/config.py), before any stage runs.
RANGES = {"tau1": unit()}
