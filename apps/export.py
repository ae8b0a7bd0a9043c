"""`econsg export CONFIG [--out PATH]`: the fitted Gaussians as a standard 3DGS PLY.

Geometry and colour come from `splat_rgb`; when `splat_semantic` has been run for the same config,
its latents are added as `f_sem_*` properties (and its geometry is used if it refined it), so
common splat viewers still open the file. The writing itself is `gaussians.ply.export_ply`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, List, Optional

import typer

from gaussians.params import STORED as GEOMETRY


def gather_arrays(splat_rgb: Any, splat_semantic: Any | None) -> dict:
    """The arrays export_ply needs, from the artifacts (each an ArtifactView or None)."""
    arrays = {k: splat_rgb.np(k) for k in GEOMETRY}
    if splat_semantic is not None:
        for k in GEOMETRY:
            if k in splat_semantic:
                arrays[k] = splat_semantic.np(k)
        if "latents" in splat_semantic:
            arrays["latents"] = splat_semantic.np("latents")
    return arrays


def export(config: Path, out: Optional[Path] = None, overrides: List[str] | None = None) -> Path:
    from gaussians.ply import export_ply
    from pipeline.api import RunError, session

    s = session(config, overrides or [])
    rgb = s.open_latest("splat_rgb")
    try:
        semantic = s.open_latest("splat_semantic")
    except (RunError, KeyError):  # not run yet, or not in the graph: export colour only
        semantic = None
    return export_ply(gather_arrays(rgb, semantic), out or default_path(s.outputs_dir, overrides or []))


def default_path(outputs_dir: Path, overrides: List[str]) -> Path:
    """outputs/<scene>/scene.ply for the config as written; an export with `--set` overrides (another
    scene) goes to its own folder, outputs/<scene>/exports/scene-<hash of the overrides>/."""
    if not overrides:
        return outputs_dir / "scene.ply"
    from apps.naming import output_folder

    return output_folder(outputs_dir / "exports", "scene", {"set": sorted(overrides)}) / "scene.ply"


def register(app: typer.Typer) -> None:
    @app.command("export")
    def export_command(
        config: Path = typer.Argument(..., help="A scene config, e.g. configs/demo.yaml."),
        out: Optional[Path] = typer.Option(None, "--out", help="PLY path (default outputs/<scene>/scene.ply; with --set, outputs/<scene>/exports/scene-<hash>/scene.ply)."),
        set_: Optional[List[str]] = typer.Option(None, "--set", help="Override a param: stage.param=value."),
    ) -> None:
        """Write the fitted Gaussians (with semantic latents when present) as a 3DGS PLY."""
        from pipeline.api import RunError

        try:
            path = export(config, out, set_ or [])
        except RunError as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(1) from None
        typer.echo(f"wrote {path}")
