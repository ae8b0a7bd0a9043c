"""`econsg query CONFIG TEXT... [--interactive] [--view N] [--out DIR] [--ply PATH] [--threshold T]`.

The scene and the text encoder load once per process; with `--interactive` the command then reads
one query per line from standard input (a terminal or a pipe) until an empty line or end of input,
so every query after the first costs only its own work (`Querier.answer`). Each text is embedded once by the vocabulary's text encoder and g, then compared with the fitted
field in latent space: relevancy and mask PNGs per chosen view (default: the test views; their
rendered fields come from the `render` artifact, other views are rendered on the spot), and the
Gaussians whose own latent is relevant (count and bounding box printed; `--ply` writes them).
"""

from __future__ import annotations

import os
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, List, Optional

import numpy as np
import typer

from apps.naming import output_folder, slug  # noqa: F401 - slug: what edit imports from here
from gaussians.params import STORED as GEOMETRY
from semantic.colours import RELEVANCY_THRESHOLD


@dataclass
class LoadedScene:
    """The artifacts a query or an edit reads, opened once."""

    session: Any
    ingest: Any
    render: Any | None  # None when `render` has not run
    arrays: dict  # GEOMETRY arrays of the fitted scene
    latents: np.ndarray  # [N, k]
    space: Any  # semantic.query.FieldSpace
    vocabulary_text: np.ndarray  # [C, D] T
    vocabulary_field: Any  # [C, k] tensor, T in the field's space
    edits: tuple = ()  # (op, text, key) of the edits applied to `arrays` (apps.edit.EditResult.apply)

    def scorer(self, negatives: str = "vocabulary"):
        """text -> (query [k], negatives [K', k]) in the field's space; the text encoder loads once.

        "vocabulary": LERF's canonical phrases + the scene classes the text is not
        (`semantic.query.contrast_set`); "canonical": LERF's phrases alone."""
        from semantic.query import contrast_set

        if negatives not in ("vocabulary", "canonical"):
            raise ValueError(f"--negatives: expected 'vocabulary' or 'canonical', got {negatives!r}")
        canonical = self.space.negatives()

        def score(text: str):
            q_text = self.space.text_features([text])
            q = self.space.embed_features(q_text)[0]
            if negatives == "canonical":
                return q, canonical
            return q, contrast_set(q_text[0], self.vocabulary_text, self.vocabulary_field, canonical)
        return score


def load_scene(config: Path, overrides: list[str]) -> LoadedScene:
    """Open ingest, splat_rgb, splat_semantic, autoencoder, features (and render if present);
    a RunError naming the stage to run when one is missing."""
    import torch

    from pipeline.api import RunError, session
    from pipeline.graph import GraphError
    from semantic.query import FieldSpace
    from stages.render import scene_arrays

    s = session(config, overrides)
    ingest, rgb, sem = s.open_latest("ingest"), s.open_latest("splat_rgb"), s.open_latest("splat_semantic")
    full = sem.attrs.get("latent_mode", "autoencoder") in ("full", "lift")
    ae = None if full else s.open_latest("autoencoder")
    features = s.open_latest("features")
    try:
        render = s.open_latest("render")
    except (RunError, GraphError, KeyError):
        render = None
    text_encoder = s.params["render"].text_encoder if "render" in s.params else "auto"
    space = FieldSpace.from_artifacts(sem, ae, features, text_encoder)
    T = features.np("text_embeddings").astype(np.float32)
    vocab_field = space.embed_features(T) if ae is None else torch.as_tensor(ae.np("text_latents").astype(np.float32))
    return LoadedScene(s, ingest, render, scene_arrays(rgb, sem), sem.np("latents").astype(np.float32), space,
                       T, vocab_field)


def view_field(scene: LoadedScene, view: int):  # -> [H, W, k] tensor
    """The rendered field of ingest view `view`: from the render artifact for a test view, else drawn now."""
    import torch

    from semantic.rendering import Camera, Geometry, render_channels

    test = scene.ingest.np("test").tolist()
    if scene.render is not None and view in test:
        return torch.as_tensor(np.asarray(scene.render["latent_maps"][test.index(view)], np.float32))
    a = {n: torch.as_tensor(scene.arrays[n]) for n in GEOMETRY}
    geom = Geometry.from_raw(a["means"], a["log_scales"], a["quats"], a["opacity_logits"])
    with torch.no_grad():
        return render_channels(geom, torch.as_tensor(scene.latents), Camera.from_ingest(scene.ingest, view))


def view_rgb(scene: LoadedScene, view: int) -> np.ndarray:  # [H, W, 3] u8, the picture under the mask
    test = scene.ingest.np("test").tolist()
    if scene.render is not None and view in test:
        return np.asarray(scene.render["rgb"][test.index(view)])
    return np.asarray(scene.ingest["images"][view])


def since_start() -> float:
    """Seconds since this process started (the figure the < 1 s target is about).

    On Linux from /proc (10 ms ticks); psutil's create_time adds the boot time, which /proc/stat
    gives in whole seconds, so it can be up to a second off."""
    try:
        with open("/proc/self/stat") as f:
            start_ticks = int(f.read().rsplit(")", 1)[1].split()[19])  # field 22, starttime
        with open("/proc/uptime") as f:
            return float(f.read().split()[0]) - start_ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, AttributeError):
        import psutil

        return time.time() - psutil.Process().create_time()


def write_pngs(out_dir: Path, view: int, relevancy: np.ndarray, mask: np.ndarray, rgb: np.ndarray) -> list[Path]:
    """relevancy (the fixed [0, 1] turbo scale of report and viewer), mask (white = selected) and
    the mask over the picture (red), through the one PNG writer."""
    from pipeline.visual import save_png
    from semantic.colours import relevancy_rgb

    out_dir.mkdir(parents=True, exist_ok=True)
    overlay = np.asarray(rgb, np.float32).copy()
    overlay[mask] = 0.45 * overlay[mask] + 0.55 * np.array([255, 0, 0], np.float32)
    paths = [out_dir / f"view{view:03d}_{n}.png" for n in ("relevancy", "mask", "overlay")]
    for p, img in zip(paths, (relevancy_rgb(np.clip(relevancy, 0, 1)), mask.astype(np.uint8) * 255,
                              overlay.astype(np.uint8))):
        save_png(img, p)
    return paths


def selection_arrays(scene: LoadedScene, selected: np.ndarray) -> dict:
    return {**{n: scene.arrays[n][selected] for n in GEOMETRY}, "latents": scene.latents[selected]}


class Querier:
    """A loaded scene made ready for queries, once: the text encoder (`scene.scorer`), the
    rendered fields of the chosen views and the Gaussians as tensors. `answer(text, folder)` is the
    per-query work of `econsg query` (embed, score, select, write the PNGs), one-shot or interactive."""

    def __init__(self, scene: LoadedScene, views: list[int], score=None, threshold: float = RELEVANCY_THRESHOLD,
                 min_opacity: float = 0.1):
        import cv2  # noqa: F401 - what `answer` uses, imported here so that a query's time is its own
        import torch
        from scipy import ndimage  # noqa: F401

        self.scene, self.views, self.threshold, self.min_opacity = scene, list(views), threshold, min_opacity
        self.score = score or scene.scorer()  # `scene.scorer(...)`: loads the text encoder, once for every query
        self.session = scene.session
        self.fields = {v: view_field(scene, v) for v in self.views}
        self.latents = torch.as_tensor(scene.latents)
        self.means = torch.as_tensor(scene.arrays["means"])
        self.opacities = torch.sigmoid(torch.as_tensor(scene.arrays["opacity_logits"]))

    def answer(self, text: str, folder: Path, ply: Path | None = None) -> tuple[list[str], float]:
        """(the lines to print, seconds taken) for one query whose PNGs go to `folder`."""
        from semantic.query import answer_query

        t0 = time.perf_counter()
        q, negs = self.score(text)
        ans = answer_query(q, negs, self.latents, self.means, self.opacities, self.fields, self.threshold,
                           self.min_opacity)
        for v in self.views:
            write_pngs(folder, v, ans.relevancy[v].numpy(), ans.masks[v].numpy(), view_rgb(self.scene, v))
        lines = answer_lines(text, ans.selected.numpy(), ans.cluster.numpy(), ans.bbox,
                             {v: float(ans.masks[v].float().mean()) for v in self.views}, self.threshold)
        if ply is not None:
            from gaussians.ply import export_ply
            export_ply(selection_arrays(self.scene, ans.selected.numpy()), ply)
            lines.append(f"wrote {ply}")
        return lines, time.perf_counter() - t0


def answer_lines(text: str, selected: np.ndarray, cluster: np.ndarray, bbox, covered: dict[int, float],
                 threshold: float) -> list[str]:
    box = "none" if bbox is None else " .. ".join("(" + ", ".join(f"{c:.3f}" for c in b) + ")" for b in bbox)
    return [f"{text!r}: {int(selected.sum())} of {len(selected)} Gaussians ({int(cluster.sum())} in its largest "
            f"cluster, bounding box {box}); pixels above {threshold}: "
            + ", ".join(f"view {v} {c:.1%}" for v, c in covered.items())]


class LightQuerier:
    """`Querier` without torch or transformers, for a one-shot query of the test views of a scene
    whose `render` artifact holds the rendered fields and the canonical negatives' latents and whose
    vocabulary was embedded by MiniLM: the text goes through the numpy MiniLM
    (`backends.minilm_numpy`), every other step through `semantic.light`. `open` returns None when
    the scene does not qualify, and the caller takes the torch path."""

    def __init__(self, session, ingest, render, features, autoencoder, latents, arrays, views, negatives,
                 threshold, min_opacity):
        self.session, self.ingest, self.render, self.views = session, ingest, render, list(views)
        self.threshold, self.min_opacity, self.negatives = threshold, min_opacity, negatives
        self.autoencoder, self.latents, self.arrays = autoencoder, latents, arrays
        self.template = str(features.params.get("prompt_template", "{}") or "{}")
        self.vocabulary_text = np.asarray(features["text_embeddings"][...], np.float32)
        self.vocabulary_field = np.asarray(autoencoder["text_latents"][...], np.float32)
        self.canonical = np.asarray(render["canonical_latents"][...], np.float32)
        self.opacities = 1.0 / (1.0 + np.exp(-arrays["opacity_logits"].astype(np.float64)))
        test = ingest.np("test").tolist()
        self.fields = {v: np.asarray(render["latent_maps"][test.index(v)], np.float32) for v in self.views}
        self.rgb = {v: np.asarray(render["rgb"][test.index(v)]) for v in self.views}

    @classmethod
    def open(cls, config: Path, overrides: list[str], views: list[int] | None, negatives: str, threshold: float,
             min_opacity: float) -> "LightQuerier | None":
        from pipeline.api import session
        from semantic.text import CANONICAL_NEGATIVES
        from stages.render import scene_arrays

        s = session(config, overrides)
        features, sem = s.open_latest("features"), s.open_latest("splat_semantic")
        if str(features.attrs.get("text_encoder", "")) != "minilm" or sem.attrs.get("latent_mode", "autoencoder") == "full":
            return None
        if s.params.get("render") is not None and getattr(s.params["render"], "text_encoder", "auto") not in ("auto", "minilm"):
            return None
        try:
            render = s.open_latest("render")
        except Exception:  # not rendered (or stale): the torch path renders what it needs
            return None
        if "canonical_latents" not in render or list(render.attrs.get("canonical_negatives", [])) != list(CANONICAL_NEGATIVES):
            return None
        ingest = s.open_latest("ingest")
        test = ingest.np("test").tolist()
        views = list(views) if views else test
        if any(v not in test for v in views):
            return None
        arrays = scene_arrays(s.open_latest("splat_rgb"), sem)
        return cls(s, ingest, render, features, s.open_latest("autoencoder"), np.asarray(sem["latents"][...], np.float32),
                   arrays, views, negatives, threshold, min_opacity)

    def answer(self, text: str, folder: Path, ply: Path | None = None) -> tuple[list[str], float]:
        from backends.minilm_numpy import load_numpy_minilm
        from semantic import light

        t0 = time.perf_counter()
        q_text = load_numpy_minilm().encode([self.template.replace("{}", text)])
        q = light.encode_g(self.autoencoder, q_text)[0]
        negs = self.canonical if self.negatives == "canonical" else \
            light.contrast_set(q_text[0], self.vocabulary_text, self.vocabulary_field, self.canonical)
        selected = light.select_gaussians(self.latents, q, negs, self.threshold, self.opacities, self.min_opacity)
        cluster = light.largest_cluster(self.arrays["means"], selected)
        covered = {}
        for v in self.views:
            rel = light.lerf_relevancy(self.fields[v], q[None], negs)[0]
            mask = rel > self.threshold
            covered[v] = float(mask.mean())
            write_pngs(folder, v, rel, mask, self.rgb[v])
        lines = answer_lines(text, selected, cluster, light.bounding_box(self.arrays["means"], cluster), covered,
                             self.threshold)
        if ply is not None:
            from gaussians.ply import export_ply
            export_ply({**{n: self.arrays[n][selected] for n in GEOMETRY}, "latents": self.latents[selected]}, ply)
            lines.append(f"wrote {ply}")
        return lines, time.perf_counter() - t0


def read_queries(stream, prompt: bool):
    """Query texts from `stream`, one per line, until an empty line or the end of input; a line of
    only blanks is reported and skipped. `prompt`: write "query> " to stderr before each line."""
    while True:
        if prompt:
            typer.echo("query> ", nl=False, err=True)
        line = stream.readline()
        if not line or line in ("\n", "\r\n"):
            if prompt and not line:
                typer.echo("", err=True)  # end of input: leave the terminal on a fresh line
            return
        text = line.strip()
        if not text:
            typer.echo("skipped a blank query (an empty line ends)", err=True)
            continue
        yield text


def register(app: typer.Typer) -> None:
    @app.command("query")
    def query_command(
        config: Path = typer.Argument(..., help="A scene config, e.g. configs/demo.yaml."),
        texts: Optional[List[str]] = typer.Argument(None, help="One or more free-text queries, e.g. \"a soft couch\" (optional with --interactive)."),
        interactive: bool = typer.Option(False, "--interactive", "-i", help="After the texts given (if any), read one query per line from standard input (a terminal or a pipe), loading the scene and text encoder once; an empty line or the end of input ends."),
        view: Optional[List[int]] = typer.Option(None, "--view", help="Ingest view index (repeatable; default: the test views)."),
        out: Optional[Path] = typer.Option(None, "--out", help="PNG folder (default outputs/<scene>/queries/<slug>-<hash of text and options>; with several queries, one such sub-folder per text)."),
        ply: Optional[Path] = typer.Option(None, "--ply", help="Write the selected Gaussians to this PLY (one query only)."),
        threshold: float = typer.Option(RELEVANCY_THRESHOLD, "--threshold", help="Relevancy above which a pixel / Gaussian matches (chosen on the validation scene)."),
        min_opacity: float = typer.Option(0.1, "--min-opacity", help="Ignore Gaussians more transparent than this."),
        negatives: str = typer.Option("vocabulary", "--negatives", help="'vocabulary': LERF's canonical phrases + the scene classes the text is not; 'canonical': LERF's alone."),
        set_: Optional[List[str]] = typer.Option(None, "--set", help="Override a param: stage.param=value."),
    ) -> None:
        """Open-vocabulary query of a fitted scene: relevancy/mask PNGs and the matching Gaussians."""
        t_start = time.perf_counter()
        from pipeline.api import RunError
        from pipeline.graph import GraphError
        from pipeline.stage import StageError
        from semantic.light import check_query

        texts = list(texts or [])
        if not texts and not interactive:
            typer.echo("error: give one or more query TEXTs, or --interactive to read them from standard input", err=True)
            raise typer.Exit(2)
        try:
            texts = [check_query(t) for t in texts]
        except ValueError as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2) from None
        if negatives not in ("vocabulary", "canonical"):
            typer.echo(f"error: --negatives: expected 'vocabulary' or 'canonical', got {negatives!r}", err=True)
            raise typer.Exit(2)
        if ply is not None and (len(texts) != 1 or interactive):
            typer.echo("error: --ply writes one selection; give exactly one query text (and no --interactive)", err=True)
            raise typer.Exit(2)
        try:
            # one-shot queries of the test views skip torch; several, interactive or other views load it
            querier = LightQuerier.open(config, set_ or [], view, negatives, threshold, min_opacity) \
                if len(texts) == 1 and not interactive and os.environ.get("ECONSG_QUERY_TORCH") != "1" else None
            if querier is None:
                scene = load_scene(config, set_ or [])
                score = scene.scorer(negatives)  # loads the text encoder, once for every query
                all_views = list(range(int(scene.ingest.attrs["num_views"])))
                views = list(view) if view else scene.ingest.np("test").tolist()
                bad = [v for v in views if v not in all_views]
                if bad:
                    typer.echo(f"error: --view {bad[0]}: expected an ingest view index in 0..{len(all_views) - 1}", err=True)
                    raise typer.Exit(2)
                querier = Querier(scene, views, score, threshold, min_opacity)
        except (RunError, GraphError, StageError) as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(1) from None
        t_ready = time.perf_counter()
        base = out or querier.session.outputs_dir / "queries"
        one_folder = out is not None and len(texts) == 1 and not interactive

        def answer(text: str) -> float:
            options = {"views": querier.views, "threshold": threshold, "min_opacity": min_opacity,
                       "negatives": negatives, "set": sorted(set_ or [])}
            folder = base if one_folder else output_folder(base, text, options)
            lines, seconds = querier.answer(text, folder, ply)
            for line in lines:
                typer.echo(line)
            typer.echo(f"PNGs in {folder}; answered in {seconds:.3f} s (process up {since_start():.2f} s, of which "
                       f"{t_ready - t_start:.2f} s opening the scene and loading the text encoder)")
            return seconds

        for text in texts:
            answer(text)
        if not interactive:
            return
        typer.echo(f"ready: scene and text encoder loaded in {t_ready - t_start:.2f} s (process up {since_start():.2f} s); "
                   "one query per line, an empty line or end of input ends", err=True)
        seconds = []
        try:
            for text in read_queries(sys.stdin, prompt=sys.stdin.isatty()):
                seconds.append(answer(text))
        except KeyboardInterrupt:
            typer.echo("", err=True)
        if seconds:
            typer.echo(f"{len(seconds)} interactive {'query' if len(seconds) == 1 else 'queries'}, median "
                       f"{statistics.median(seconds):.3f} s each", err=True)
