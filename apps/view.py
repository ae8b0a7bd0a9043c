"""`econsg view CONFIG [--port P] [--host H]`: the fitted scene in a browser, with live queries.

A viser server shows the Gaussians of the fitted scene as splats, the training (grey) and test
(orange) cameras as frusta (click one to fly there), and a panel:
- a query box: the text is embedded once (text encoder, then g), every Gaussian's own latent is
  scored against it in latent space exactly as `econsg query` scores it (`semantic.query`), and the
  splats are recoloured by relevancy on the fixed scale of `semantic.colours`, legend below;
- a mask view: only the selected Gaussians, their bounding box and count; export the selection as
  PLY, remove it or recolour it (`apps.edit.edit_scene`, the code `econsg edit` runs: complete
  selection, the hole filled, the edit cached);
- a label view: every Gaussian coloured by its class over the vocabulary, with the legend;
- a rendered image of the current camera from our own rasteriser (RGB, labels or relevancy).

The splats are on screen before torch is imported: the text encoder, g and the rasteriser load in
a background thread, and the query box says when it is ready.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, List, Optional

import numpy as np
import typer

from semantic.colours import RELEVANCY_THRESHOLD

SH_C0 = 0.28209479177387814
TRAIN_RGB, TEST_RGB = (150, 150, 150), (255, 140, 0)
PANE_HEIGHT = 120  # px of the rendered-image pane (our CPU rasteriser: small and quick)


def quat_to_matrix(wxyz: np.ndarray) -> np.ndarray:  # [N, 4] -> [N, 3, 3]
    q = wxyz / np.maximum(np.linalg.norm(wxyz, axis=-1, keepdims=True), 1e-12)
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], -1).reshape(-1, 3, 3)


def covariances(log_scales: np.ndarray, quats: np.ndarray) -> np.ndarray:  # [N, 3, 3]
    R = quat_to_matrix(np.asarray(quats, np.float64))
    s2 = np.exp(2.0 * np.asarray(log_scales, np.float64))
    return np.einsum("nij,nj,nkj->nik", R, s2, R).astype(np.float32)


def dc_rgb(sh: np.ndarray) -> np.ndarray:  # [N, coeff, 3] -> [N, 3] u8, the view-independent colour
    return np.clip((0.5 + SH_C0 * np.asarray(sh[:, 0], np.float32)) * 255.0 + 0.5, 0, 255).astype(np.uint8)


def sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-np.asarray(x, np.float64)))


def matrix_to_wxyz(R: np.ndarray) -> np.ndarray:
    import viser.transforms as vtf

    return vtf.SO3.from_matrix(R).wxyz


@dataclass
class ViewState:
    """What the viewer shows now; `arrays` is the (possibly edited) scene, rows aligned with
    `latents` and `labels`."""

    arrays: dict
    latents: np.ndarray  # [N, k]
    mode: str = "rgb"  # rgb | relevancy | labels | mask
    query: str = ""
    relevancy: np.ndarray | None = None  # [N] of the current query
    selected: np.ndarray | None = None  # [N] bool of the current query
    cluster: np.ndarray | None = None  # [N] bool, its largest cluster
    labels: np.ndarray | None = None  # [N] class index of every Gaussian
    last_query_ms: float = float("nan")
    history: list = field(default_factory=list)  # (text, ms) of every query answered


class Viewer:
    """The viser server and the scene behind it. `Viewer.open(config)` shows the splats at once and
    loads the query machinery in the background (`ready` is set when it is loaded)."""

    def __init__(self, config: Path, overrides: list[str], host: str = "127.0.0.1", port: int = 8080,
                 threshold: float = RELEVANCY_THRESHOLD, min_opacity: float = 0.1, verbose: bool = False):
        self.config, self.overrides = Path(config), list(overrides)
        self.threshold, self.min_opacity = threshold, min_opacity
        self.max_fraction = 0.5  # an edit of more than this share of the Gaussians is refused (as econsg edit)
        self.editing = False  # an edit runs (its own thread): the edit buttons wait for it
        self.last_edit = None
        self.ready = threading.Event()
        self.load_error: str | None = None
        self.scene = None  # apps.query.LoadedScene, once loaded
        self.score = None
        self._lock = threading.RLock()
        self._render_request = threading.Event()
        self._stop = threading.Event()
        self._open_artifacts()
        import viser

        self.server = viser.ViserServer(host=host, port=port, verbose=verbose)
        self._build_scene()
        self._build_gui()
        self.t_first_frame = time.perf_counter()
        threading.Thread(target=self._load_query_machinery, daemon=True, name="econsg-view-load").start()
        self._renderer = threading.Thread(target=self._render_worker, daemon=True, name="econsg-view-render")
        self._renderer.start()

    # -- loading -----------------------------------------------------------------------------------

    def _open_artifacts(self) -> None:
        """The fitted scene's arrays (numpy only, no torch): a RunError naming the stage to run
        when one is missing."""
        from pipeline.api import session
        from stages.render import scene_arrays

        s = session(self.config, self.overrides)
        self.session = s
        self.ingest = s.open_latest("ingest")
        rgb, sem = s.open_latest("splat_rgb"), s.open_latest("splat_semantic")
        arrays = scene_arrays(rgb, sem)
        latents = np.asarray(sem["latents"][...], np.float32)
        self.state = ViewState(arrays, latents)
        features = s.open_latest("features")
        self.vocabulary = features.strings("class_names") if "class_names" in features else self.ingest.strings("class_names")
        self.num_views = int(self.ingest.attrs["num_views"])
        self.test_views = [int(v) for v in self.ingest.np("test")]

    def _load_query_machinery(self) -> None:
        try:
            import torch

            from apps.query import load_scene

            torch.set_num_threads(1)  # a query's tensors are small; threads only contend with the server
            from semantic.relevancy import argmax_labels

            scene = load_scene(self.config, self.overrides)
            score = scene.scorer()
            score("object")  # loads the text encoder now, not on the first query
            labels = argmax_labels(torch.as_tensor(self.state.latents), scene.vocabulary_field).numpy()
            with self._lock:
                self.scene, self.score = scene, score
                self.state.labels = labels
            self.query_box.disabled = False
            self.status.content = "Ready: type a query and press Enter."
            self.ready.set()
            self._render_request.set()
        except Exception as exc:  # shown in the panel; the splats stay usable
            self.load_error = f"{type(exc).__name__}: {exc}"
            self.status.content = f"Queries unavailable: {self.load_error}"
            self.ready.set()

    # -- scene -------------------------------------------------------------------------------------

    def _build_scene(self) -> None:
        a = self.state.arrays
        c2w = np.asarray(self.ingest["c2w"][...], np.float64)
        self.c2w = c2w
        up = -c2w[:, :3, 1].mean(0)  # OpenCV cameras: y points down in the image
        self.server.scene.set_up_direction(tuple(float(u) for u in up / max(np.linalg.norm(up), 1e-9)))
        self.splats = self.server.scene.add_gaussian_splats(
            "/scene", centers=a["means"], covariances=covariances(a["log_scales"], a["quats"]),
            rgbs=dc_rgb(a["sh"]).astype(np.float32) / 255.0, opacities=sigmoid(a["opacity_logits"])[:, None])
        K = np.asarray(self.ingest["K"][0], np.float64)
        W, H = int(self.ingest.attrs["width"]), int(self.ingest.attrs["height"])
        self.fov_y, self.aspect = 2.0 * float(np.arctan(H / (2.0 * K[1, 1]))), W / H
        extent = float(np.linalg.norm(np.percentile(a["means"], 95, 0) - np.percentile(a["means"], 5, 0)))
        self.frusta = []
        test = set(self.test_views)
        for v in range(self.num_views):
            kind = "test" if v in test else "train"
            frustum = self.server.scene.add_camera_frustum(
                f"/cameras/{kind}/{v:04d}", fov=self.fov_y, aspect=self.aspect, scale=0.03 * extent,
                thickness=1.5, thickness_units="screen",  # thin lines: the room stays visible through them
                color=TEST_RGB if v in test else TRAIN_RGB, wxyz=matrix_to_wxyz(c2w[v, :3, :3]),
                position=c2w[v, :3, 3])
            frustum.on_click(lambda event, v=v: self.jump_to(v, event.client))
            self.frusta.append(frustum)
        self.box = None

        @self.server.on_client_connect
        def _(client) -> None:
            self.jump_to(self.test_views[0] if self.test_views else 0, client)

            @client.camera.on_update
            def _(_camera) -> None:
                self._render_request.set()

    def jump_to(self, view: int, client) -> None:
        """Put `client`'s camera where ingest view `view` was taken."""
        c2w = self.c2w[view]
        with client.atomic():
            client.camera.wxyz = matrix_to_wxyz(c2w[:3, :3])
            client.camera.position = c2w[:3, 3]
            client.camera.fov = self.fov_y
        self.camera_label.content = f"camera: {'test' if view in self.test_views else 'train'} view {view}"
        self._render_request.set()

    # -- panel -------------------------------------------------------------------------------------

    def _build_gui(self) -> None:
        from semantic.colours import relevancy_legend

        gui = self.server.gui
        self.status = gui.add_markdown("Loading the text encoder and the autoencoder g ...")
        self.query_box = gui.add_text("Query", initial_value="", disabled=True,
                                      hint="Free text, e.g. 'a soft couch'; Enter to run")
        self.query_box.on_update(lambda _e: self.run_query(self.query_box.value))
        self.mode = gui.add_dropdown("Colour by", ("rgb", "relevancy", "labels", "mask"), initial_value="rgb")
        self.mode.on_update(lambda _e: self.set_mode(self.mode.value))
        self.summary = gui.add_markdown("No query yet.")
        gui.add_markdown(f"Relevancy, fixed scale 0 → 1 (white tick: selection threshold {self.threshold:g})")
        gui.add_image(relevancy_legend(self.threshold), label="relevancy scale", format="png")
        with gui.add_folder("Selection"):
            self.export_button = gui.add_button("Export selection as PLY", disabled=True)
            self.export_button.on_click(lambda _e: self.export_selection())
            self.remove_button = gui.add_button("Remove selection", disabled=True)
            self.remove_button.on_click(lambda _e: self.edit_selection("remove"))
            self.fill_checkbox = gui.add_checkbox("Fill the hole on remove (inpaint + fine-tune, ~1 min; cached)", True)
            self.colour_picker = gui.add_rgb("Recolour to", (255, 0, 0))
            self.recolour_button = gui.add_button("Recolour selection", disabled=True)
            self.recolour_button.on_click(lambda _e: self.edit_selection("recolor"))
            self.edit_note = gui.add_markdown("")
        with gui.add_folder("Rendered view (our rasteriser)"):
            self.camera_label = gui.add_markdown("camera: free")
            self.pane_mode = gui.add_dropdown("Pane shows", ("rgb", "labels", "relevancy"), initial_value="rgb")
            self.pane_mode.on_update(lambda _e: self._render_request.set())
            self.pane = gui.add_image(np.zeros((PANE_HEIGHT, int(PANE_HEIGHT * self.aspect), 3), np.uint8),
                                      label="rendered", format="jpeg")
        with gui.add_folder("Classes"):
            self.legend = gui.add_html(self._legend_html())

    def _legend_html(self) -> str:
        import html

        from pipeline.visual import class_colour

        rows = "".join(
            f'<div style="display:flex;align-items:center;gap:6px;font-size:12px">'
            f'<span style="display:inline-block;width:12px;height:12px;background:rgb{class_colour(i)}"></span>'
            f"{html.escape(n)}</div>" for i, n in enumerate(self.vocabulary))
        return f'<div style="padding:4px 8px">{rows}</div>'

    # -- queries and views -------------------------------------------------------------------------

    def run_query(self, text: str) -> float | None:
        """Score every Gaussian against `text`, recolour (and select); returns milliseconds taken
        from the text to the recoloured splats handed to viser (None when nothing ran)."""
        import torch

        from semantic.query import check_query, select_gaussians
        from semantic.relevancy import lerf_relevancy

        text = (text or "").strip()
        if not text:
            return None
        if not self.ready.is_set() or self.score is None:
            self.summary.content = "Still loading the text encoder; try again in a moment." if self.load_error is None \
                else f"Queries unavailable: {self.load_error}"
            return None
        t0 = time.perf_counter()
        torch.set_num_threads(1)  # per calling thread (OpenMP): viser's callback threads start at the default
        with self._lock:
            check_query(text)
            q, negs = self.score(text)
            latents = torch.as_tensor(self.state.latents)
            opac = torch.sigmoid(torch.as_tensor(self.state.arrays["opacity_logits"]))
            rel = lerf_relevancy(latents, q[None], negs)[0]
            selected = select_gaussians(latents, q, negs, self.threshold, opac, self.min_opacity)
            self.state.query, self.state.relevancy, self.state.selected = text, rel.numpy(), selected.numpy()
            self.state.cluster = None  # its largest cluster: computed when the mask view needs it
            if self.state.mode not in ("relevancy", "mask"):
                self.state.mode = "relevancy"
                self.mode.value = "relevancy"  # set_mode then sees the mode unchanged and does nothing
            self._recolour()
            ms = (time.perf_counter() - t0) * 1000.0
            self.state.last_query_ms = ms
            self.state.history.append((text, ms))
        n = int(self.state.selected.sum())
        self.summary.content = (f"**{text}**: {n} of {len(self.state.selected)} Gaussians above {self.threshold:g}; "
                                f"{ms:.0f} ms")
        for b in (self.export_button, self.remove_button, self.recolour_button):
            b.disabled = n == 0 or (self.editing and b is not self.export_button)  # one edit at a time
        self._render_request.set()
        return ms

    def set_mode(self, mode: str) -> None:
        with self._lock:
            if mode == self.state.mode:
                return
            self.state.mode = mode
            self._recolour()
        self._render_request.set()

    def colours(self) -> tuple[np.ndarray, np.ndarray]:
        """(rgb [N, 3] u8, opacity [N] in [0, 1]) of every Gaussian in the current mode."""
        from pipeline.visual import palette
        from semantic.colours import relevancy_rgb

        st = self.state
        rgb, opacity = dc_rgb(st.arrays["sh"]), sigmoid(st.arrays["opacity_logits"])
        if st.mode == "relevancy" and st.relevancy is not None:
            rgb = relevancy_rgb(st.relevancy)
        elif st.mode == "labels" and st.labels is not None:
            rgb = palette(len(self.vocabulary))[st.labels]
        elif st.mode == "mask" and st.selected is not None:
            opacity = np.where(st.selected, opacity, 0.0)
        return rgb, opacity

    def _recolour(self) -> None:
        rgb, opacity = self.colours()
        with self.server.atomic():
            self.splats.rgbs = rgb
            self.splats.opacities = opacity[:, None].astype(np.float32)
            self._show_box(self.state.mode == "mask")

    def _show_box(self, show: bool) -> None:
        from semantic.query import bounding_box

        import torch

        from semantic.query import largest_cluster

        if self.box is not None:
            self.box.remove()
            self.box = None
        st = self.state
        if not show or st.selected is None or not st.selected.any():
            return
        if st.cluster is None:
            st.cluster = largest_cluster(torch.as_tensor(st.arrays["means"]), torch.as_tensor(st.selected)).numpy()
            self.summary.content += f" ({int(st.cluster.sum())} in the largest cluster, its box drawn)"
        lo, hi = (np.asarray(b) for b in bounding_box(torch.as_tensor(self.state.arrays["means"]),
                                                      torch.as_tensor(self.state.cluster)))
        self.box = self.server.scene.add_box("/selection_box", color=(255, 255, 255), dimensions=tuple(hi - lo),
                                             wireframe=True, position=tuple((lo + hi) / 2))

    # -- selection: export and edits (the shared code of `econsg edit`) ------------------------------

    def export_selection(self, path: Path | None = None) -> Path | None:
        from apps.query import slug
        from gaussians.ply import export_ply

        st = self.state
        if st.selected is None or not st.selected.any():
            return None
        path = path or self.session.outputs_dir / "selections" / f"{slug(st.query)}.ply"
        path.parent.mkdir(parents=True, exist_ok=True)
        export_ply({**{n: a[st.selected] for n, a in st.arrays.items()}, "latents": st.latents[st.selected]}, path)
        self.edit_note.content = f"wrote {path}"
        return path

    def edit_selection(self, op: str) -> threading.Thread | None:
        """Remove or recolour what the current query describes with `apps.edit.edit_scene`, the code
        `econsg edit` runs (complete selection, hole filled, the edit cached): not a copy of it.
        The edit (a removal with fill takes tens of seconds) runs on its own thread, not viser's
        callback thread and without the viewer's lock, so queries and the pane keep answering;
        the note shows its progress, the edit buttons are disabled until it ends. Returns that
        thread (None when there is nothing to edit or an edit is already running)."""
        from semantic.edit import EditOptions

        with self._lock:
            st = self.state
            if st.selected is None or not st.selected.any() or self.scene is None or self.editing:
                return None
            self.editing = True
            color = tuple(int(c) for c in self.colour_picker.value) if op == "recolor" else None
            options = EditOptions(threshold=self.threshold, min_opacity=self.min_opacity,
                                  fill=bool(self.fill_checkbox.value), max_fraction=self.max_fraction)
            scene, text = self.scene, st.query
        for b in (self.export_button, self.remove_button, self.recolour_button):
            b.disabled = True
        self.edit_note.content = f"{op} {text!r}: working ..."
        worker = threading.Thread(target=self._run_edit, args=(scene, text, op, options, color), daemon=True,
                                  name="econsg-view-edit")
        worker.start()
        return worker

    def _run_edit(self, scene, text: str, op: str, options, color) -> None:
        from apps.edit import EditError, edit_scene
        from apps.query import GEOMETRY

        import torch

        torch.set_num_threads(1)  # as a query: the pane and the queries share the cores
        t0 = time.perf_counter()

        def progress(msg: str) -> None:
            self.edit_note.content = f"{op} {text!r}: {msg} ({time.perf_counter() - t0:.0f} s)"

        try:
            try:
                result = edit_scene(scene, text, op, options, color, score=self.score, log=progress)
            except EditError as exc:
                self.edit_note.content = f"not edited: {exc}"
                return
            except Exception as exc:  # the viewer stays up; the message says what failed
                self.edit_note.content = f"not edited: {type(exc).__name__}: {exc}"
                return
            with self._lock:
                st = self.state
                self.scene = result.apply(self.scene)
                st.arrays = {n: np.asarray(result.arrays[n]) for n in GEOMETRY}
                st.latents = np.asarray(result.arrays["latents"])
                st.labels = self._labels_of(st.latents)
                st.relevancy = st.selected = st.cluster = None
                st.mode = "rgb"
                self.splats.remove()
                a = st.arrays
                self.splats = self.server.scene.add_gaussian_splats(
                    "/scene", centers=a["means"], covariances=covariances(a["log_scales"], a["quats"]),
                    rgbs=dc_rgb(a["sh"]).astype(np.float32) / 255.0, opacities=sigmoid(a["opacity_logits"])[:, None])
                self._show_box(False)
                self.last_edit = result
            self.mode.value = "rgb"  # state.mode is already rgb: no second recolour
            self.edit_note.content = result.summary()
            self._render_request.set()
        finally:
            with self._lock:
                self.editing = False
                enable = self.state.selected is not None and bool(self.state.selected.any())
            for b in (self.export_button, self.remove_button, self.recolour_button):
                b.disabled = not enable

    def _labels_of(self, latents: np.ndarray) -> np.ndarray | None:
        import torch

        from semantic.relevancy import argmax_labels

        if self.scene is None:
            return None
        return argmax_labels(torch.as_tensor(latents), self.scene.vocabulary_field).numpy()

    # -- the rendered-image pane ---------------------------------------------------------------------

    def render_pane(self, c2w: np.ndarray, fov_y: float, aspect: float, what: str) -> np.ndarray:
        """[h, w, 3] u8 of the scene from camera-to-world `c2w` (OpenCV axes) by our rasteriser."""
        import torch

        from pipeline.visual import palette
        from semantic.colours import relevancy_rgb
        from semantic.relevancy import argmax_labels, lerf_relevancy
        from semantic.rendering import Camera, Geometry, render_channels, render_rgb

        h = PANE_HEIGHT
        w = max(int(round(h * aspect)), 1)
        f = h / (2.0 * np.tan(fov_y / 2.0))
        K = torch.tensor([[f, 0, w / 2.0], [0, f, h / 2.0], [0, 0, 1]], dtype=torch.float32)
        cam = Camera(torch.as_tensor(np.linalg.inv(c2w), dtype=torch.float32), K, w, h)
        with self._lock:
            a = {n: torch.as_tensor(v) for n, v in self.state.arrays.items()}
            latents = torch.as_tensor(self.state.latents)
            query = self.score(self.state.query) if self.state.query and self.score else None
        geom = Geometry.from_raw(a["means"], a["log_scales"], a["quats"], a["opacity_logits"])
        with torch.no_grad():
            if what == "rgb" or self.scene is None:
                bg = self.ingest.attrs.get("background")
                img = render_rgb(geom, a["sh"], cam, torch.tensor(bg, dtype=torch.float32) if bg is not None else None)
                return (img.numpy() * 255.0 + 0.5).astype(np.uint8)
            F = render_channels(geom, latents, cam)
            if what == "labels":
                return palette(len(self.vocabulary))[argmax_labels(F, self.scene.vocabulary_field).numpy()]
            if query is None:
                return np.zeros((h, w, 3), np.uint8)
            return relevancy_rgb(lerf_relevancy(F, query[0][None], query[1])[0].numpy())

    def _render_worker(self) -> None:
        while not self._stop.is_set():
            if not self._render_request.wait(0.5):
                continue
            self._render_request.clear()
            clients = list(self.server.get_clients().values())
            if not clients or not self.ready.is_set() or self.load_error:
                continue
            cam = clients[0].camera
            try:
                import viser.transforms as vtf

                c2w = np.eye(4)
                c2w[:3, :3] = vtf.SO3(np.asarray(cam.wxyz)).as_matrix()
                c2w[:3, 3] = cam.position
                self.pane.image = self.render_pane(c2w, float(cam.fov), float(cam.aspect), self.pane_mode.value)
            except Exception as exc:  # a bad frame is reported in the panel, the viewer goes on
                self.camera_label.content = f"render failed: {type(exc).__name__}: {exc}"

    def stop(self) -> None:
        self._stop.set()
        self._renderer.join(timeout=10)
        self.server.stop()


def register(app: typer.Typer) -> None:
    @app.command("view")
    def view_command(
        config: Path = typer.Argument(..., help="A scene config, e.g. configs/demo.yaml."),
        port: int = typer.Option(8080, "--port", help="Port to listen on."),
        host: str = typer.Option("127.0.0.1", "--host", help="Address to listen on (0.0.0.0: every interface)."),
        threshold: float = typer.Option(RELEVANCY_THRESHOLD, "--threshold", help="Relevancy above which a Gaussian is selected (chosen on the validation scene)."),
        min_opacity: float = typer.Option(0.1, "--min-opacity", help="Ignore Gaussians more transparent than this."),
        set_: Optional[List[str]] = typer.Option(None, "--set", help="Override a param: stage.param=value."),
    ) -> None:
        """Interactive 3D viewer of the fitted scene with live open-vocabulary queries (viser)."""
        import socket

        from pipeline.api import RunError
        from pipeline.graph import GraphError
        from pipeline.stage import StageError

        t0 = time.perf_counter()
        if not 0 < port < 65536:
            typer.echo(f"error: --port: expected 1..65535, got {port}", err=True)
            raise typer.Exit(2)
        with socket.socket() as s:
            try:
                s.bind((host, port))
            except OSError as exc:
                typer.echo(f"error: --port {port} on {host}: {exc.strerror or exc}; pick another with --port", err=True)
                raise typer.Exit(2) from None
        try:
            viewer = Viewer(config, set_ or [], host, port, threshold, min_opacity)
        except (RunError, GraphError, StageError, KeyError) as exc:
            msg = str(exc).strip("'\"")
            typer.echo(f"error: {msg}; fit the scene first: econsg run {config}", err=True)
            raise typer.Exit(1) from None
        shown = "localhost" if host in ("127.0.0.1", "localhost") else host
        typer.echo(f"econsg view: {len(viewer.state.latents)} Gaussians, {viewer.num_views} cameras, ready in "
                   f"{viewer.t_first_frame - t0:.2f} s; open http://{shown}:{port}")
        typer.echo(f"  on a remote machine: ssh -L {port}:localhost:{port} USER@HOST, then open http://localhost:{port}")
        typer.echo("  Ctrl-C stops the server")
        try:
            while True:
                time.sleep(0.5)
        except KeyboardInterrupt:
            typer.echo("\nstopping the viewer")
        finally:
            viewer.stop()
