import numpy as np
import typer
from typer.testing import CliRunner

from apps import export as export_app
from gaussians.ply import read_ply
from pipeline.stage import Outputs, memory_artifact


def artifacts(n: int = 6, with_geometry: bool = False):
    rng = np.random.default_rng(0)
    rgb = Outputs()
    rgb.add("means", rng.normal(size=(n, 3)).astype(np.float32), ("gaussian", "xyz"))
    rgb.add("log_scales", rng.normal(size=(n, 3)).astype(np.float32), ("gaussian", "xyz"))
    rgb.add("quats", np.tile(np.float32([1, 0, 0, 0]), (n, 1)), ("gaussian", "wxyz"))
    rgb.add("opacity_logits", rng.normal(size=n).astype(np.float32), ("gaussian",))
    rgb.add("sh", rng.normal(size=(n, 16, 3)).astype(np.float32), ("gaussian", "coeff", "rgb"))
    rgb.add("loss", np.zeros(4, np.float32), ("iteration",))
    sem = Outputs()
    sem.add("latents", rng.normal(size=(n, 6)).astype(np.float32), ("gaussian", "latent"))
    if with_geometry:
        sem.add("means", np.zeros((n, 3), np.float32), ("gaussian", "xyz"))
    return memory_artifact("splat_rgb", rgb), memory_artifact("splat_semantic", sem)


def test_export_writes_colour_and_latents(tmp_path):
    from gaussians.ply import export_ply

    rgb, sem = artifacts()
    path = export_ply(export_app.gather_arrays(rgb, sem), tmp_path / "scene.ply")
    back = read_ply(path)
    for k in ("means", "log_scales", "quats", "opacity_logits", "sh"):
        np.testing.assert_array_equal(back[k], rgb.np(k))
    np.testing.assert_array_equal(back["latents"], sem.np("latents"))


def test_semantic_geometry_wins_and_colour_only_works():
    rgb, sem = artifacts(with_geometry=True)
    arrays = export_app.gather_arrays(rgb, sem)
    assert not arrays["means"].any() and "latents" in arrays
    assert "latents" not in export_app.gather_arrays(rgb, None)


def test_register_adds_the_command():
    app = typer.Typer()
    export_app.register(app)

    @app.command()
    def other() -> None:  # a second command so typer keeps subcommand names
        pass

    result = CliRunner().invoke(app, ["export", "--help"])
    assert result.exit_code == 0 and "--out" in result.output
