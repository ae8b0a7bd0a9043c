import numpy as np
import pytest
import torch

from pipeline.stage import Context, Inputs, StageError, memory_artifact
from semantic.autoencoder import LatentAutoencoder
from semantic.toy import two_class_scene
from stages import autoencoder, fuse


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def scene():
    s = two_class_scene(feature_dim=16)
    s["fuse"] = memory_artifact("fuse", fuse.run(fuse.Params(), Inputs(s), Context()))
    return s


def latent_accuracy(z, tz, y):
    pred = (torch.nn.functional.normalize(torch.as_tensor(z), dim=-1)
            @ torch.nn.functional.normalize(torch.as_tensor(tz), dim=-1).T).argmax(1).numpy()
    keep = y >= 0
    return (pred[keep] == y[keep]).mean()


@pytest.mark.parametrize("mode", ["3d", "2d"])
def test_outputs_separate_the_classes_in_latent_space(scene, mode):
    out = autoencoder.run(autoencoder.Params(epochs=25, min_steps=0, mode=mode, max_samples=400), Inputs(scene), Context())
    a = memory_artifact("autoencoder", out)
    z, tz, fz = a.np("point_latents"), a.np("text_latents"), a.np("feature_latents")
    assert z.shape == (221, 6) and tz.shape == (2, 6) and fz.shape == (2, 6)
    observed = scene["fuse"].np("observed")
    y = np.where(observed, scene["fuse"].np("labels"), -1)
    assert latent_accuracy(z, tz, y) == 1.0
    assert latent_accuracy(fz, tz, np.array([0, 1])) == 1.0
    assert a.attrs["encoder_dims"] == [16, 256, 128, 64, 32, 6]
    assert a.attrs["decoder_dims"] == [6, 16, 32, 64, 128, 256, 256, 16]
    assert a.attrs["mode"] == mode
    # the stored weights are the model that made the latents
    model = LatentAutoencoder.from_arrays(a)
    M = scene["fuse"].np("features")
    assert np.allclose(model.encode(torch.from_numpy(M)).detach().numpy(), z, atol=1e-5)
    if mode == "2d":
        assert a.attrs["num_train_rows"] == 400
    else:
        assert a.attrs["num_train_rows"] == int(observed.sum())


def test_assign_rows_join_the_training_set(scene):
    out = autoencoder.run(autoencoder.Params(epochs=1, min_steps=0, include_assign_rows=True), Inputs(scene), Context())
    assert out.attrs["num_train_rows"] == int(scene["fuse"].np("observed").sum()) + 2


@pytest.mark.parametrize("bad, match", [(dict(latent_dim=5), "latent_dim"), (dict(mode="xyz"), "mode")])
def test_bad_params_are_clear_errors(scene, bad, match):
    with pytest.raises(StageError, match=f"autoencoder.{match}"):
        autoencoder.run(autoencoder.Params(epochs=1, min_steps=0, **bad), Inputs(scene), Context())


def test_epochs_are_raised_to_reach_min_steps():
    # ~1000 SfM points (a 128x96 study scene): 2 batches an epoch, 40 epochs would be 80 steps
    assert autoencoder.epochs_for(1000, 40, 512, 1000) == 500
    assert autoencoder.epochs_for(24576, 40, 512, 1000) == 40  # 48 batches x 40 epochs already enough
    assert autoencoder.epochs_for(1000, 40, 512, 0) == 40
    assert autoencoder.epochs_for(512, 3, 512, 7) == 7


def test_stage_trains_for_at_least_min_steps(scene):
    out = autoencoder.run(autoencoder.Params(epochs=2, min_steps=30, batch_size=64), Inputs(scene), Context())
    rows = out.attrs["num_train_rows"]
    per_epoch = -(-rows // 64)
    assert out.attrs["epochs"] == -(-30 // per_epoch) and out.attrs["adam_steps"] >= 30
    assert len(memory_artifact("autoencoder", out).np("loss")) == out.attrs["epochs"]


def test_the_stage_trains_on_its_own_thread_count_whatever_the_caller_has(scene):
    """The weights come from `threads` alone: a caller on 2 threads and one on 1 thread (a worker
    thread of the runner) get the same bytes, and each caller's count is restored."""
    import threading

    params = autoencoder.Params(epochs=3, min_steps=0, batch_size=64, threads=1)
    got = {}

    def train(name, caller_threads):
        torch.set_num_threads(caller_threads)
        out = autoencoder.run(params, Inputs(scene), Context())
        got[name] = ({k: np.asarray(a.data) for k, a in out.arrays.items()}, torch.get_num_threads())

    train("main", 2)
    t = threading.Thread(target=train, args=("worker", 1))
    t.start()
    t.join()
    torch.set_num_threads(1)
    assert got["main"][1] == 2 and got["worker"][1] == 1
    for name, a in got["main"][0].items():
        assert np.array_equal(a, got["worker"][0][name]), name
