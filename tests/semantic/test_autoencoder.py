import numpy as np
import pytest
import torch

from semantic.autoencoder import LatentAutoencoder, autoencoder_loss, encode_numpy, train_autoencoder


pytestmark = pytest.mark.usefixtures("one_thread")


def toy_clusters(num_classes=4, dim=48, per_class=60, noise=0.35, seed=0):
    rng = np.random.default_rng(seed)
    T = rng.normal(size=(num_classes, dim)).astype(np.float32)
    T /= np.linalg.norm(T, axis=1, keepdims=True)
    y = np.repeat(np.arange(num_classes), per_class)
    f = T[y] + noise * rng.normal(size=(len(y), dim)).astype(np.float32) / np.sqrt(dim)
    return (f / np.linalg.norm(f, axis=1, keepdims=True)).astype(np.float32), y, T


@pytest.mark.parametrize("d", [3, 6, 16, 32])
def test_layer_dims_follow_the_paper(d):
    m = LatentAutoencoder(feature_dim=384, latent_dim=d)
    assert [(l.in_features, l.out_features) for l in m.encoder] == [(384, 256), (256, 128), (128, 64), (64, 32), (32, d)]
    assert [(l.in_features, l.out_features) for l in m.decoder] == [
        (d, 16), (16, 32), (32, 64), (64, 128), (128, 256), (256, 256), (256, 384)]


def test_arrays_round_trip_is_exact():
    m = LatentAutoencoder(20, 6)
    x = torch.randn(5, 20)
    back = LatentAutoencoder.from_arrays(m.to_arrays())
    assert torch.equal(m.encode(x), back.encode(x))
    assert torch.equal(m.decode(m.encode(x)), back.decode(back.encode(x)))


def test_training_reconstructs_and_keeps_classes_separable():
    f, y, T = toy_clusters()
    model, history = train_autoencoder(f, y, T, latent_dim=6, epochs=40, batch_size=64, lr=2e-3, seed=0)
    assert history[-1] < 0.5 * history[0]
    with torch.no_grad():
        z, o = model(torch.from_numpy(f))
        tz = model.encode(torch.from_numpy(T))
    cos = torch.nn.functional.cosine_similarity(o, torch.from_numpy(f), dim=-1)
    assert cos.mean() > 0.85
    latent_pred = (torch.nn.functional.normalize(z, dim=-1) @ torch.nn.functional.normalize(tz, dim=-1).T).argmax(1)
    assert (latent_pred.numpy() == y).mean() > 0.97
    decoded_pred = (torch.nn.functional.normalize(o, dim=-1) @ torch.from_numpy(T).T).argmax(1)
    assert (decoded_pred.numpy() == y).mean() > 0.97
    assert np.allclose(encode_numpy(model, f.astype(np.float16), chunk=7), z.numpy(), atol=1e-2)


def test_training_is_seeded():
    f, y, T = toy_clusters(per_class=10)
    a, ha = train_autoencoder(f, y, T, epochs=3, seed=5)
    b, hb = train_autoencoder(f, y, T, epochs=3, seed=5)
    assert ha == hb
    assert torch.equal(a.encode(torch.from_numpy(f)), b.encode(torch.from_numpy(f)))


def test_foreach_adam_gives_the_per_tensor_adams_weights(monkeypatch):
    """train_autoencoder's foreach Adam is torch's per-tensor CPU Adam, bit for bit (the stage's
    arrays did not change when it switched)."""
    f, y, T = toy_clusters(per_class=30)
    fast, h_fast = train_autoencoder(f, y, T, epochs=6, batch_size=32, seed=2)
    adam = torch.optim.Adam
    monkeypatch.setattr(torch.optim, "Adam", lambda params, lr, foreach=None: adam(params, lr=lr, foreach=False))
    slow, h_slow = train_autoencoder(f, y, T, epochs=6, batch_size=32, seed=2)
    assert h_fast == h_slow
    for name, a in fast.to_arrays().items():
        assert np.array_equal(a, slow.to_arrays()[name]), name


def test_unlabelled_rows_only_feed_the_reconstruction():
    f, y, T = toy_clusters(per_class=5)
    m = LatentAutoencoder(f.shape[1], 6)
    _, parts = autoencoder_loss(m, torch.from_numpy(f), torch.full((len(f),), -1), torch.from_numpy(T), 0.1)
    assert parts["ce_decoded"] == 0.0 and parts["ce_latent"] == 0.0 and parts["l2"] > 0.0
