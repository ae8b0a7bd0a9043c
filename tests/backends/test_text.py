import numpy as np
import pytest

from backends.text import CLIPTextEncoder, MiniLMTextEncoder, check_vocabulary, prompts_for
from pipeline.stage import StageError
from tests.backends._tiny_models import tiny_clip


def test_minilm_is_the_real_model_offline():
    enc = MiniLMTextEncoder()
    e = enc.encode(["chair", "armchair", "ceiling"])
    assert e.shape == (3, 384) and e.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(e, axis=1), 1.0, atol=1e-5)
    # A real sentence encoder knows an armchair is closer to a chair than a ceiling is.
    assert e[0] @ e[1] > e[0] @ e[2] + 0.1
    np.testing.assert_allclose(enc.encode(["chair"])[0], e[0], atol=1e-5)


def test_minilm_matches_sentence_transformers():
    """The transformers + mean-pooling path gives sentence-transformers' embeddings of the model:
    more than one batch, padding, a text past the 256-token limit, accents, empty-ish text."""
    st = pytest.importorskip("sentence_transformers")
    enc = MiniLMTextEncoder()
    texts = ["sofa", "a soft couch", "object", "things", "stuff", "texture", "the wooden table next to the window",
             "Ünïcödé café naïve", "x " * 400, "a", "?"] + [f"a photo of a {w} number {i}" for i, w in
                                                       enumerate(["chair", "lamp", "bed", "door", "wall"] * 7)]
    ref = st.SentenceTransformer(str(enc.model_dir), device="cpu", local_files_only=True).encode(
        texts, normalize_embeddings=True, convert_to_numpy=True, show_progress_bar=False)
    got = enc.encode(texts)
    assert got.shape == ref.shape == (len(texts), 384) and got.dtype == np.float32
    np.testing.assert_allclose(got, ref, atol=1e-6, rtol=0)
    np.testing.assert_allclose(enc.encode(["sofa"]), ref[:1], atol=1e-6, rtol=0)


@pytest.mark.parametrize("names, match", [([], "empty vocabulary"), (["wall", " "], "class 1 has an empty name"),
                                          (["wall", "door", "Wall"], "duplicate class name")])
def test_bad_vocabulary(names, match):
    with pytest.raises(StageError, match=match):
        check_vocabulary(names, "features.vocabulary")


def test_prompt_template():
    assert prompts_for(["sofa"], "a photo of a {}") == ["a photo of a sofa"]
    with pytest.raises(StageError, match="prompt_template"):
        prompts_for(["sofa"], "a photo")


def test_clip_text_tower_of_a_tiny_checkpoint(tmp_path):
    ckpt = tiny_clip(tmp_path / "clip")
    enc = CLIPTextEncoder(ckpt)
    e = enc.encode(["wall", "door", "wall"])
    assert e.shape == (3, 16)
    np.testing.assert_allclose(np.linalg.norm(e, axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(e[0], e[2], atol=1e-6)
    assert abs(float(e[0] @ e[1])) < 0.999
