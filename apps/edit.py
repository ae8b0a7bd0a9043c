"""`econsg edit CONFIG --remove TEXT` / `--recolor TEXT --color R,G,B`: scene editing by text.

`edit_scene(scene, text, op, options)` is the one entry point, for this command and the viewer's
remove / recolour buttons. The object is selected completely (`semantic.edit.select_object`: its
own latents, its footprint in the training views' masks, its 3D cluster); a removal then fills the
revealed hole (`semantic.edit.fill_removed`: inpaint in 2D, seed, short fine-tune), a recolour
gives the selection a flat colour. The edited scene is an artifact of the cache, keyed like a
stage's (text, op and options are its params; the keys of the artifacts it reads its inputs;
the source of the code it runs), under `cache/<scene>/edit/<key>.zarr`: the same edit a second
time is read back, not recomputed. The command writes the edited scene as a 3DGS PLY (latents as
`f_sem_*`) and renders the chosen views (default: the test views); on the synthetic room it also
renders the room without the object (ground truth, for the pictures and PSNR only).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, List, Optional

import numpy as np
import typer

from apps.naming import output_folder
from apps.query import GEOMETRY, LoadedScene, load_scene, slug

EDIT_VERSION = 1
EDIT_STAGE = "edit"  # the folder of edit artifacts in the cache, beside the stages'
OPS = ("remove", "recolor")
# first-party modules an edit runs, when the session has no code index: their source is part of the key
EDIT_SOURCES = ("apps/edit.py", "semantic/edit.py", "semantic/field.py", "semantic/query.py",
                "gaussians/train.py", "gaussians/model.py", "gaussians/densify.py", "gaussians/losses.py")
EDIT_INPUTS = ("ingest", "splat_rgb", "splat_semantic", "autoencoder", "features", "assign")


class EditError(ValueError):
    """Bad input to an edit (a text that selects nothing or most of the scene, a bad option)."""


@dataclass
class EditResult:
    op: str
    text: str
    arrays: dict  # the edited scene: GEOMETRY + latents
    selected: np.ndarray  # [N] bool over the scene edited
    counts: dict = field(default_factory=dict)  # Gaussians added by each selection rule, filling figures
    key: str = ""  # the cache key ("" without a cache)
    cached: bool = False  # read back from the cache
    noop: bool = False  # nothing to do (the object was already removed)
    seconds: float = 0.0

    def apply(self, scene: LoadedScene) -> LoadedScene:
        """The scene after this edit (for a viewer that chains edits)."""
        if self.noop:
            return scene
        return dataclasses.replace(scene, arrays={n: self.arrays[n] for n in GEOMETRY}, latents=self.arrays["latents"],
                                   edits=tuple(scene.edits) + ((self.op, self.text, self.key),))

    def summary(self) -> str:
        if self.noop:
            return f"{self.op} {self.text!r}: already removed, nothing to do"
        c = self.counts
        rules = (f"latent {c.get('latent', 0)} + footprint {c.get('footprint', 0)} + cluster {c.get('cluster', 0)}"
                 f" ({c.get('strays_dropped', 0)} strays dropped"
                 + (f"; {c['bridged']} joined through Gaussians the field labels it" if c.get("bridged") else "") + ")")
        fill = ""
        if "seeded" in c:
            grown = f" ({c['residue_by_colour']} of them beside its cells, by colour)" if c.get("residue_by_colour") else ""
            if c.get("residue_box"):
                grown += f" ({c['residue_box']} of them in its box beyond its cells)"
            if c.get("residue_kept_with_others"):
                grown += f" ({c['residue_kept_with_others']} more left with another object they join)"
            fill = (f"; {c['hidden_dropped']} never-seen Gaussians behind it and {c.get('residue_dropped', 0)} left in "
                    f"its cells off the surfaces{grown} dropped, {c['hole_pixels']} hole pixels "
                    f"inpainted, {c['seeded']} Gaussians seeded, {c['refitted']} refitted")
            if c.get("bridged_on_surfaces_kept"):
                fill += f"; {c['bridged_on_surfaces_kept']} of those joined lie on a surface and stay"
        how = "cached" if self.cached else f"{self.seconds:.1f} s"
        return f"{self.op} {self.text!r}: {int(self.selected.sum())} of {len(self.selected)} Gaussians ({rules}){fill} [{how}]"


def edit_folder(session: Any, op: str, text: str, out: Path | None = None, options: dict | None = None) -> Path:
    """Where an edit's files go (the one place): `--out` as given, else
    outputs/<scene>/edits/<op>_<slug>-<hash of text and options> (apps.naming: never another edit's)."""
    if out is not None:
        return Path(out)
    return output_folder(Path(session.outputs_dir) / "edits", text, {"op": op, **(options or {})}, prefix=f"{op}_")


def _edit_key(scene: LoadedScene, text: str, op: str, options, color) -> str | None:
    """The cache key of an edit, or None when the session has no plan (no cache)."""
    plan = getattr(scene.session, "plan", None)
    if plan is None or getattr(scene.session, "store", None) is None:
        return None
    from pipeline.keys import canonical_json, file_source_hash, sha256_text, stage_key

    graph = getattr(scene.session, "graph", None)
    if graph is not None and hasattr(graph, "code_index"):  # every first-party file an edit runs, as for a stage
        source = graph.code_index().closure(__name__).code
    else:
        root = Path(__file__).resolve().parent.parent
        source = sha256_text(canonical_json([file_source_hash(root / p) for p in EDIT_SOURCES]))
    inputs = {s: plan[s].key for s in EDIT_INPUTS if s in plan}
    inputs["edits"] = canonical_json([e[2] for e in scene.edits])
    params = {"op": op, "text": text, "color": list(color) if color is not None else None,
              **dataclasses.asdict(options)}
    return stage_key(EDIT_STAGE, EDIT_VERSION, source, params, inputs)


def _read_cached(scene: LoadedScene, key: str, op: str, text: str) -> EditResult | None:
    store = scene.session.store
    if not store.exists(EDIT_STAGE, key):
        return None
    art = store.open(EDIT_STAGE, key)
    arrays = {n: art.np(n) for n in GEOMETRY + ("latents",)}
    return EditResult(op, text, arrays, art.np("selected"), dict(art.attrs.get("counts", {})), key, cached=True,
                      seconds=float(art.attrs.get("seconds", 0.0)))


def _write_cached(scene: LoadedScene, result: EditResult, options, color) -> None:
    from pipeline.stage import Outputs

    out = Outputs()
    dims = {"means": ("gaussian", "xyz"), "log_scales": ("gaussian", "xyz"), "quats": ("gaussian", "wxyz"),
            "opacity_logits": ("gaussian",), "sh": ("gaussian", "coeff", "rgb")}
    for n in GEOMETRY:
        out.add(n, np.asarray(result.arrays[n], np.float32), dims[n])
    out.add("latents", result.arrays["latents"], ("gaussian", "latent"))
    out.add("selected", result.selected, ("input_gaussian",))
    attrs = {"stage": EDIT_STAGE, "key": result.key, "version": EDIT_VERSION, "op": result.op, "text": result.text,
             "options": dataclasses.asdict(options), "color": list(color) if color is not None else None,
             "counts": result.counts, "seconds": round(result.seconds, 3), "edits": [list(e) for e in scene.edits]}
    store = scene.session.store
    store.write(EDIT_STAGE, result.key, out, attrs)
    store.set_latest(EDIT_STAGE, result.key, variant=f"{result.op}_{slug(result.text)}")


def _nearest_class(scene: LoadedScene, text: str) -> int:
    """The vocabulary class whose text embedding is closest to the text's."""
    q = np.asarray(scene.space.text_features([text]), np.float64)[0]
    T = np.asarray(scene.vocabulary_text, np.float64)
    sims = (T / np.linalg.norm(T, axis=1, keepdims=True)) @ (q / max(np.linalg.norm(q), 1e-12))
    return int(np.argmax(sims))


def edit_scene(scene: LoadedScene, text: str, op: str, options=None, color: tuple[int, int, int] | None = None,
               score: Callable | None = None, log: Callable[[str], None] = lambda msg: None) -> EditResult:
    """Remove (`op` 'remove') or recolour ('recolor', with `color` R,G,B 0..255) what `text`
    describes. `score`: `scene.scorer(options.negatives)` when already loaded. Raises EditError for
    a text that selects nothing or more than `options.max_fraction` of the Gaussians."""
    import torch

    from semantic.edit import EditOptions, check_options, fill_removed, select_object
    from semantic.query import check_query, recolor_gaussians, relevancy_map, select_gaussians
    from semantic.rendering import Camera, Geometry, render_channels

    options = options or EditOptions()
    t0 = time.perf_counter()
    try:
        text = check_query(text)
        check_options(options)
    except ValueError as exc:
        raise EditError(str(exc)) from None
    if op not in OPS:
        raise EditError(f"op: expected 'remove' or 'recolor', got {op!r}")
    if op == "recolor" and color is None:
        raise EditError("--recolor needs --color R,G,B (0..255 each)")
    if op == "remove" and any(e[0] == "remove" and e[1] == text for e in scene.edits):
        n = len(scene.latents)
        return EditResult(op, text, {**scene.arrays, "latents": scene.latents}, np.zeros(n, bool), noop=True)
    key = _edit_key(scene, text, op, options, color)
    if key is not None:
        hit = _read_cached(scene, key, op, text)
        if hit is not None:
            return hit

    score = score or scene.scorer(options.negatives)
    q, negs = score(text)
    ingest = scene.ingest
    train = [int(v) for v in ingest.np("train")]
    a = {n: torch.as_tensor(np.asarray(scene.arrays[n], np.float32)) for n in GEOMETRY}
    geom = Geometry.from_raw(a["means"], a["log_scales"], a["quats"], a["opacity_logits"])
    latents = torch.as_tensor(np.asarray(scene.latents, np.float32))
    latent_sel = select_gaussians(latents, q, negs, options.threshold, geom.opacities, options.min_opacity).numpy()
    cameras = [Camera.from_ingest(ingest, v) for v in train]
    ds = max(1, options.vote_downsample)
    small = [Camera.from_ingest(ingest, v, ds) for v in train]  # the votes need no full resolution
    masks = []
    if not options.footprint:  # the vote still gives each Gaussian's seen weight, for rule 3 and the fill
        if options.cluster or (options.fill and op == "remove"):
            masks = [(cam, torch.zeros(cam.height, cam.width, dtype=torch.bool)) for cam in small]
    elif options.masks == "crr":
        cls = _nearest_class(scene, text)
        labels = scene.session.open_latest("assign")["labels"]
        masks = [(cam, torch.as_tensor(np.asarray(labels[v])[::ds, ::ds] == cls)) for cam, v in zip(small, train)]
    else:
        with torch.no_grad():
            for cam in small:
                masks.append((cam, relevancy_map(render_channels(geom, latents, cam), q, negs) > options.threshold))
    log(f"selecting: footprint vote over {len(train)} training views")
    from semantic.relevancy import argmax_labels

    labels = argmax_labels(latents, scene.vocabulary_field).numpy()
    object_class = _nearest_class(scene, text)
    selection = select_object(geom, latent_sel, masks, options, labelled=labels == object_class)
    n, count = len(latents), int(selection.selected.sum())
    if count == 0:
        raise EditError(f"--{op} {text!r}: selects 0 of {n} Gaussians; nothing in the scene matches it "
                        f"(try another text or a lower --threshold than {options.threshold})")
    if count > options.max_fraction * n:
        raise EditError(f"--{op} {text!r}: selects {count} of {n} Gaussians ({count / n:.0%}), more than "
                        f"{options.max_fraction:.0%} of the scene; give a more specific text or a higher --threshold")
    arrays = {**{k: np.asarray(v, np.float32) for k, v in scene.arrays.items()}, "latents": np.asarray(scene.latents, np.float32)}
    counts = dict(selection.counts)
    if op == "recolor":
        edited = recolor_gaussians(arrays, selection.selected, color)
    elif not options.fill:
        edited = {k: v[~selection.selected] for k, v in arrays.items()}
    else:
        log(f"selected {count} Gaussians; filling the hole ({options.iterations}-step fine-tune)")
        bg = ingest.attrs.get("background")
        images = np.stack([np.asarray(ingest["images"][v]) for v in train])
        filled = fill_removed(arrays, selection, cameras, images,
                              torch.tensor(bg, dtype=torch.float32) if bg is not None else None, options, log,
                              labels=labels, object_class=object_class)
        edited = filled.arrays
        counts.update(filled.counts)
    result = EditResult(op, text, edited, selection.selected, counts, key or "", seconds=time.perf_counter() - t0)
    if key is not None:
        _write_cached(scene, result, options, color)
    return result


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


def truth_without(scene: LoadedScene, class_name: str, views: list[int]) -> dict[int, np.ndarray] | None:
    """The synthetic room rendered without every part of `class_name`, at ingest views `views`
    (ground truth of a removal: for pictures and PSNR only, never for selecting); None when the
    scene is not the synthetic room."""
    if scene.ingest.attrs.get("format") != "synthetic" or "ingest" not in getattr(scene.session, "params", {}):
        return None
    from readers.common import scaled_size, select_frames
    from readers.synthetic import CLASS_NAMES, RoomOptions, generate

    if class_name not in CLASS_NAMES:
        return None
    p = scene.session.params["ingest"]
    h, w = scaled_size(p.synthetic.height, p.synthetic.width, p.downscale)
    frames = select_frames(p.synthetic.num_views, p)
    options = dataclasses.replace(p.synthetic, width=w, height=h, novel_views=0)
    room = generate(options, views=[frames[v] for v in views], omit_classes=(class_name,))
    return {v: room.images[i] for i, v in enumerate(views)}


def removal_scores(scene: LoadedScene, edited: dict, class_name: str, views: list[int],
                   truth: dict[int, np.ndarray], before: dict | None = None) -> dict[str, float]:
    """PSNR against the room without the object, inside the revealed region (the object's pixels in
    the views, by the ground-truth labels: evaluation only) and outside it, pooled over `views`;
    `before`: the scene unedited, for the outside figure to compare with."""
    from semantic.edit import psnr

    cls = [str(c) for c in scene.ingest.strings("class_names")].index(class_name)
    bg = scene.ingest.attrs.get("background")
    region = {v: np.asarray(scene.ingest["labels"][v]) == cls for v in views}
    got = render_scene_rgb(edited, scene.ingest, views, bg)
    stack = lambda d: np.stack([d[v] for v in views])  # noqa: E731
    R, T, G = stack(region), stack(truth), stack(got)
    out = {"hole_psnr_db": psnr(G, T, R), "outside_psnr_db": psnr(G, T, ~R), "region_pixels": int(R.sum())}
    if before is not None:
        B = stack(render_scene_rgb(before, scene.ingest, views, bg))
        out["unedited_outside_psnr_db"] = psnr(B, T, ~R)
    return out


def write_pictures(folder: Path, views: list[int], renders: dict[str, dict[int, np.ndarray]]) -> list[Path]:
    """One PNG per view and kind (`view003_<kind>.png`) and a strip of them side by side."""
    from pipeline.visual import save_png

    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for v in views:
        row = []
        for kind, imgs in renders.items():
            p = folder / f"view{v:03d}_{kind}.png"
            save_png(imgs[v], p)
            paths.append(p)
            row.append(imgs[v])
        if len(row) > 1:
            p = folder / f"view{v:03d}_compare.png"
            save_png(np.concatenate(row, 1), p)
            paths.append(p)
    return paths


KIND_TITLES = {"scene": "before", "removed": "removed (no fill)", "filled": "filled", "edited": "edited",
               "truth": "truth (room without it)"}


def view_scores(renders: dict[str, dict[int, np.ndarray]], regions: dict[int, np.ndarray],
                kinds=("scene", "removed", "filled")) -> dict[int, dict[str, tuple[float, float]]]:
    """view -> kind -> (PSNR inside the region, outside it) against renders['truth']: the page's table."""
    from semantic.edit import psnr

    truth = renders["truth"]
    return {v: {k: (psnr(renders[k][v], truth[v], regions[v]), psnr(renders[k][v], truth[v], ~regions[v]))
                for k in kinds if k in renders} for v in regions}


def write_index(folder: Path, title: str, views: list[int], kinds: list[str], lines: list[str] = (),
                scores: dict[int, dict[str, tuple[float, float]]] | None = None) -> Path:
    """`folder/index.html`: one self-contained page (no script, no outside file but the PNGs beside
    it, `view###_<kind>.png` as `write_pictures` writes them) with a row of pictures per view and,
    given `scores` (view -> kind -> (inside, outside) PSNR), the PSNR table. Written atomically."""
    import html
    import os

    e = html.escape
    head = "".join(f"<th>{e(KIND_TITLES.get(k, k))}</th>" for k in kinds)
    rows = []
    for v in views:
        cells = "".join(f'<td><img src="view{v:03d}_{k}.png" alt="view {v} {e(k)}"></td>' for k in kinds)
        rows.append(f"<tr><th>view {v}</th>{cells}</tr>")
    table = ""
    if scores:
        skinds = [k for k in kinds if any(k in scores[v] for v in scores)]
        sh = "".join(f"<th>{e(KIND_TITLES.get(k, k))}<br>inside</th><th>outside</th>" for k in skinds)
        srows = []
        for v in views:
            if v not in scores:
                continue
            f = lambda x: "&ndash;" if x != x else f"{x:.2f}"  # noqa: E731 - nan: the object is not in the view
            c = "".join(f"<td>{f(scores[v][k][0])}</td><td>{f(scores[v][k][1])}</td>" if k in scores[v]
                        else "<td></td><td></td>" for k in skinds)
            srows.append(f"<tr><th>view {v}</th>{c}</tr>")
        table = ("<h2>PSNR against the truth (dB), inside the object's region and outside it</h2>"
                 f"<table class=n><tr><th></th>{sh}</tr>{''.join(srows)}</table>")
    notes = "".join(f"<p>{e(line)}</p>" for line in lines)
    page = (f"<!doctype html><html><head><meta charset=utf-8><title>{e(title)}</title><style>"
            "body{font-family:sans-serif;margin:16px}td,th{padding:2px 6px;text-align:center}"
            "img{max-width:320px;image-rendering:pixelated}table.n td{font-variant-numeric:tabular-nums}"
            f"</style></head><body><h1>{e(title)}</h1>{notes}{table}<h2>Views</h2>"
            f"<table><tr><th></th>{head}</tr>{''.join(rows)}</table></body></html>\n")
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "index.html"
    tmp = path.with_name(f".index.html.{os.getpid()}.tmp")
    tmp.write_text(page, encoding="utf-8")
    os.replace(tmp, path)
    return path


def register(app: typer.Typer) -> None:
    @app.command("edit")
    def edit_command(
        config: Path = typer.Argument(..., help="A scene config, e.g. configs/demo.yaml."),
        remove: Optional[str] = typer.Option(None, "--remove", help="Remove what this text describes."),
        recolor: Optional[str] = typer.Option(None, "--recolor", help="Recolour what this text describes."),
        color: Optional[str] = typer.Option(None, "--color", help="R,G,B in 0..255 for --recolor, e.g. 255,0,0."),
        view: Optional[List[int]] = typer.Option(None, "--view", help="Views to re-render (repeatable; default: test views)."),
        out: Optional[Path] = typer.Option(None, "--out", help="Folder for edited.ply and PNGs (default outputs/<scene>/edits/<op>_<slug>-<hash of text and options>)."),
        threshold: float = typer.Option(0.5, "--threshold", help="Relevancy above which a Gaussian / pixel is selected."),
        min_opacity: float = typer.Option(0.1, "--min-opacity", help="Ignore Gaussians more transparent than this."),
        negatives: str = typer.Option("vocabulary", "--negatives", help="'vocabulary' or 'canonical' (as for query)."),
        masks: str = typer.Option("field", "--masks", help="2D masks of the footprint vote: 'field' (rendered relevancy) or 'crr' (assign's labels)."),
        fill: bool = typer.Option(True, "--fill/--no-fill", help="Inpaint and fine-tune the revealed hole (--no-fill: remove only)."),
        iterations: int = typer.Option(300, "--iterations", help="Fine-tune steps of the fill."),
        max_fraction: float = typer.Option(0.5, "--max-fraction", help="Refuse a selection of more than this fraction of the Gaussians."),
        set_: Optional[List[str]] = typer.Option(None, "--set", help="Override a param: stage.param=value."),
        option: Optional[List[str]] = typer.Option(
            None, "--option", help="Set one switch of the selection or the fill, name=value (repeatable), e.g. "
            "camera_side_planes=false: an EditOptions field (semantic/edit.py; README, Object removal)."),
    ) -> None:
        """Remove or recolour what a text describes; write the edited PLY and renders."""
        from gaussians.ply import export_ply
        from pipeline.api import RunError
        from pipeline.graph import GraphError
        from pipeline.stage import StageError
        from semantic.edit import EditOptions, check_options, parse_options
        from semantic.query import check_query, parse_color

        def bad(msg: str, code: int = 2) -> None:
            typer.echo(f"error: {msg}", err=True)
            raise typer.Exit(code)

        if negatives not in ("vocabulary", "canonical"):
            bad(f"--negatives: expected 'vocabulary' or 'canonical', got {negatives!r}")
        if masks not in ("field", "crr"):
            bad(f"--masks: expected 'field' or 'crr', got {masks!r}")
        if iterations < 0:
            bad(f"--iterations: expected a count >= 0, got {iterations}")
        if not 0.0 < max_fraction <= 1.0:
            bad(f"--max-fraction: expected a fraction in (0, 1], got {max_fraction}")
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
        op = "remove" if remove is not None else "recolor"
        flagged = {"threshold": "--threshold", "min_opacity": "--min-opacity", "negatives": "--negatives",
                   "masks": "--masks", "fill": "--fill/--no-fill", "iterations": "--iterations",
                   "max_fraction": "--max-fraction"}
        try:
            extra = parse_options(option or [], "--option")
        except ValueError as exc:
            bad(str(exc))
        for name in extra:
            if name in flagged:
                bad(f"--option: {name} has its own flag, {flagged[name]}")
        options = EditOptions(threshold=threshold, min_opacity=min_opacity, negatives=negatives, masks=masks,
                              fill=fill, iterations=iterations, max_fraction=max_fraction, **extra)
        try:
            check_options(options)
        except ValueError as exc:
            bad(str(exc))
        try:
            scene = load_scene(config, set_ or [])
        except (RunError, GraphError, StageError) as exc:
            bad(str(exc), 1)
        views = list(view) if view else scene.ingest.np("test").tolist()
        n_views = int(scene.ingest.attrs["num_views"])
        if any(v < 0 or v >= n_views for v in views):
            bad(f"--view: expected ingest view indices in 0..{n_views - 1}, got {views}")
        try:
            result = edit_scene(scene, text, op, options, rgb, log=typer.echo)
        except EditError as exc:
            bad(str(exc), 1)
        except (RunError, GraphError, StageError) as exc:
            bad(str(exc), 1)
        folder = edit_folder(scene.session, op, text, out, {**dataclasses.asdict(options), "color": rgb,
                                                          "views": views, "set": sorted(set_ or [])})
        folder.mkdir(parents=True, exist_ok=True)
        ply = export_ply(result.arrays, folder / "edited.ply")
        bg = scene.ingest.attrs.get("background")
        renders = {"scene": render_scene_rgb(scene.arrays, scene.ingest, views, bg)}
        scores = None
        if op == "remove" and not result.noop:
            if options.fill:  # the same selection dropped without the fill, to show what the fill adds
                removed = {k: np.asarray(v)[~result.selected] for k, v in
                           {**scene.arrays, "latents": scene.latents}.items()}
                renders["removed"] = render_scene_rgb(removed, scene.ingest, views, bg)
            renders["filled" if options.fill else "removed"] = render_scene_rgb(result.arrays, scene.ingest, views, bg)
            names = [str(c) for c in scene.ingest.strings("class_names")]
            cls = _nearest_class(scene, text)
            truth = truth_without(scene, names[cls], views) if scene.ingest.attrs.get("format") == "synthetic" else None
            if truth is not None:  # ground truth for the pictures and the PSNR table only
                renders["truth"] = truth
                if "labels" in scene.ingest:
                    scores = view_scores(renders, {v: np.asarray(scene.ingest["labels"][v]) == cls for v in views})
        else:
            renders["edited"] = render_scene_rgb(result.arrays, scene.ingest, views, bg)
        write_pictures(folder, views, renders)
        page = write_index(folder, f"{op} {text!r}", views, list(renders), [result.summary()], scores)
        typer.echo(result.summary())
        typer.echo(f"wrote {ply} and {len(views)} views' PNGs ({', '.join(renders)}) in {folder}")
        typer.echo(f"pictures: {page}")
