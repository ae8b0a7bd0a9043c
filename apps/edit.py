"""`econsg edit CONFIG --remove TEXT` / `--recolor TEXT --color R,G,B`: scene editing by text.

The Gaussians a query selects (as `econsg query` selects them: their own latent's relevancy above
`--threshold`) are removed, or given a flat colour; the edited scene is written as a 3DGS PLY
(latents kept as `f_sem_*`) and re-rendered for the chosen views (default: the test views).
"""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import numpy as np
import typer

from apps.naming import output_folder
from apps.query import GEOMETRY, load_scene


def render_scene_rgb(arrays: dict, ingest, views: list[int], background=None) -> dict[int, np.ndarray]:
    """views -> [H, W, 3] u8 renders of a (possibly edited) scene."""
    import torch

    from semantic.rendering import Camera, Geometry, render_rgb

    a = {n: torch.as_tensor(np.asarray(arrays[n], np.float32)) for n in GEOMETRY}
    geom = Geometry.from_raw(a["means"], a["log_scales"], a["quats"], a["opacity_logits"])
    bg = torch.tensor(background, dtype=torch.float32) if background is not None else None
    out = {}
    with torch.no_grad():
        for v in views:
            img = render_rgb(geom, a["sh"], Camera.from_ingest(ingest, v), bg)
            out[v] = (img.numpy() * 255.0 + 0.5).astype(np.uint8)
    return out


def register(app: typer.Typer) -> None:
    @app.command("edit")
    def edit_command(
        config: Path = typer.Argument(..., help="A scene config, e.g. configs/demo.yaml."),
        remove: Optional[str] = typer.Option(None, "--remove", help="Remove what this text describes."),
        recolor: Optional[str] = typer.Option(None, "--recolor", help="Recolour what this text describes."),
        color: Optional[str] = typer.Option(None, "--color", help="R,G,B in 0..255 for --recolor, e.g. 255,0,0."),
        view: Optional[List[int]] = typer.Option(None, "--view", help="Views to re-render (repeatable; default: test views)."),
        out: Optional[Path] = typer.Option(None, "--out", help="Folder for edited.ply and PNGs (default outputs/<scene>/edits/<op>_<slug>-<hash of text and options>)."),
        threshold: float = typer.Option(0.5, "--threshold", help="Relevancy above which a Gaussian is selected."),
        min_opacity: float = typer.Option(0.1, "--min-opacity", help="Ignore Gaussians more transparent than this."),
        negatives: str = typer.Option("vocabulary", "--negatives", help="'vocabulary' or 'canonical' (as for query)."),
        set_: Optional[List[str]] = typer.Option(None, "--set", help="Override a param: stage.param=value."),
    ) -> None:
        """Remove or recolour the Gaussians that match a text; write the edited PLY and renders."""
        import cv2
        import torch

        from gaussians.ply import export_ply
        from pipeline.api import RunError
        from pipeline.graph import GraphError
        from pipeline.stage import StageError
        from semantic.query import check_query, parse_color, recolor_gaussians, remove_gaussians, select_gaussians

        def bad(msg: str) -> None:
            typer.echo(f"error: {msg}", err=True)
            raise typer.Exit(2)

        if negatives not in ("vocabulary", "canonical"):
            bad(f"--negatives: expected 'vocabulary' or 'canonical', got {negatives!r}")
        if (remove is None) == (recolor is None):
            bad("give exactly one of --remove TEXT or --recolor TEXT")
        rgb = None
        try:
            text = check_query(remove if remove is not None else recolor)
            if recolor is not None:
                if color is None:
                    bad("--recolor needs --color R,G,B (0..255 each)")
                rgb = parse_color(color)
        except ValueError as exc:
            bad(str(exc))
        try:
            scene = load_scene(config, set_ or [])
            score = scene.scorer(negatives)
        except (RunError, GraphError, StageError) as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(1) from None
        views = list(view) if view else scene.ingest.np("test").tolist()
        n_views = int(scene.ingest.attrs["num_views"])
        if any(v < 0 or v >= n_views for v in views):
            bad(f"--view: expected ingest view indices in 0..{n_views - 1}, got {views}")
        q, negs = score(text)
        selected = select_gaussians(torch.as_tensor(scene.latents), q, negs, threshold,
                                    torch.sigmoid(torch.as_tensor(scene.arrays["opacity_logits"])), min_opacity).numpy()
        arrays = {**scene.arrays, "latents": scene.latents}
        edited = remove_gaussians(arrays, selected) if remove is not None else recolor_gaussians(arrays, selected, rgb)
        op = "remove" if remove is not None else "recolor"
        folder = out or output_folder(scene.session.outputs_dir / "edits", text, {
            "op": op, "color": rgb, "views": views, "threshold": threshold, "min_opacity": min_opacity,
            "negatives": negatives, "set": sorted(set_ or [])}, prefix=f"{op}_")
        folder.mkdir(parents=True, exist_ok=True)
        ply = export_ply(edited, folder / "edited.ply")
        renders = render_scene_rgb(edited, scene.ingest, views, scene.ingest.attrs.get("background"))
        for v, img in renders.items():
            cv2.imwrite(str(folder / f"view{v:03d}.png"), img[..., ::-1])
        typer.echo(f"{op} {text!r}: {int(selected.sum())} of {len(selected)} Gaussians; wrote {ply} and "
                   f"{len(renders)} renders in {folder}")
