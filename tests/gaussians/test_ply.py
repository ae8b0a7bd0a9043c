import numpy as np
import pytest
from plyfile import PlyData

from gaussians.ply import export_ply, read_ply, write_ply


def random_gaussians(n: int, degree: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4)).astype(np.float32)
    return {
        "means": rng.normal(size=(n, 3)).astype(np.float32),
        "log_scales": rng.normal(-3, 1, (n, 3)).astype(np.float32),
        "quats": q / np.linalg.norm(q, axis=1, keepdims=True),
        "opacity_logits": rng.normal(size=n).astype(np.float32),
        "sh": rng.normal(size=(n, (degree + 1) ** 2, 3)).astype(np.float32),
    }


@pytest.mark.parametrize("degree", [0, 1, 3])
def test_round_trip_is_exact(tmp_path, degree):
    g = random_gaussians(57, degree)
    back = read_ply(write_ply(tmp_path / "s.ply", **g))
    assert set(back) == set(g)
    for k in g:
        assert back[k].dtype == np.float32
        np.testing.assert_array_equal(back[k], g[k], err_msg=k)


def test_standard_layout_and_semantic_extras(tmp_path):
    g = random_gaussians(5, 3)
    lat = np.arange(30, dtype=np.float32).reshape(5, 6)
    path = export_ply({**g, "latents": lat, "loss": np.zeros(3)}, tmp_path / "out" / "scene.ply")
    ply = PlyData.read(str(path))
    names = [p.name for p in ply["vertex"].properties]
    want = (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
            + [f"f_rest_{i}" for i in range(45)] + ["opacity", "scale_0", "scale_1", "scale_2"]
            + [f"rot_{i}" for i in range(4)] + [f"f_sem_{i}" for i in range(6)])
    assert names == want
    assert ply.elements[0].name == "vertex" and not ply.text
    v = ply["vertex"].data
    # f_rest is channel-major: 15 red coefficients, then 15 green, then 15 blue
    np.testing.assert_array_equal(v["f_rest_0"], g["sh"][:, 1, 0])
    np.testing.assert_array_equal(v["f_rest_14"], g["sh"][:, 15, 0])
    np.testing.assert_array_equal(v["f_rest_15"], g["sh"][:, 1, 1])
    np.testing.assert_array_equal(v["f_rest_44"], g["sh"][:, 15, 2])
    np.testing.assert_array_equal(read_ply(path)["latents"], lat)


def test_bad_arrays_and_files_are_named(tmp_path):
    g = random_gaussians(4, 1)
    with pytest.raises(ValueError, match="quats"):
        write_ply(tmp_path / "a.ply", **{**g, "quats": g["quats"][:, :3]})
    with pytest.raises(ValueError, match="missing"):
        export_ply({"means": g["means"]}, tmp_path / "b.ply")
    with pytest.raises(FileNotFoundError, match="nope.ply"):
        read_ply(tmp_path / "nope.ply")
