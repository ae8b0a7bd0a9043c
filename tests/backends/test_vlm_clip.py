import json

import numpy as np
import pytest
import torch

from backends.text import load_clip
from backends.vlm_clip import MaskCLIPFeatures
from pipeline.stage import StageError
from tests.backends._tiny_models import tiny_clip


def test_dense_features_are_the_value_path_of_the_last_layer(tmp_path):
    ckpt = tiny_clip(tmp_path / "clip")
    ext = MaskCLIPFeatures(str(ckpt), short_side=32)
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (32, 48, 3)).astype(np.uint8)
    f = ext(image, (4, 6))  # the patch grid itself: 32 / 8 x 48 / 8
    assert f.shape == (4, 6, 16)
    np.testing.assert_allclose(np.linalg.norm(f, axis=-1), 1.0, atol=1e-5)
    # Reference: hidden states entering the last layer, v_proj -> out_proj -> post LN -> projection.
    model, _, _, _ = load_clip(str(ckpt))
    with torch.inference_mode():
        hs = model.vision_model(pixel_values=ext._input(image), interpolate_pos_encoding=True,
                                output_hidden_states=True).hidden_states[-2]
        last = model.vision_model.encoder.layers[-1]
        ref = model.visual_projection(model.vision_model.post_layernorm(
            last.self_attn.out_proj(last.self_attn.v_proj(last.layer_norm1(hs)))))[0, 1:]
    ref = torch.nn.functional.normalize(ref, dim=-1).reshape(4, 6, 16).numpy()
    np.testing.assert_allclose(f, ref, atol=1e-5)
    # Patches differ: the features are dense, not the global token copied.
    assert np.abs(f[0, 0] - f[3, 5]).max() > 1e-3


def test_missing_checkpoint_names_the_key(tmp_path):
    with pytest.raises(StageError, match="features.checkpoint"):
        MaskCLIPFeatures(str(tmp_path / "nope"))
    with pytest.raises(StageError, match="features.checkpoint.*--set"):
        MaskCLIPFeatures("")


def test_checkpoint_of_another_architecture(tmp_path):
    (tmp_path / "bert").mkdir()
    (tmp_path / "bert" / "config.json").write_text(json.dumps({"model_type": "bert"}))
    with pytest.raises(StageError, match="holds a 'bert' model; expected a 'clip'"):
        MaskCLIPFeatures(str(tmp_path / "bert"))
