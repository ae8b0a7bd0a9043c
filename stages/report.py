"""The report a person opens: what the method did to this scene, in pictures and numbers.

`outputs/<scene>/report.html`, self-contained (every image an inline base64 PNG, no external
file, script or style): a header that says plainly whether the 2D features were simulated; the
metrics; per test view a strip GT image | rendering | GT labels | predicted labels | relevancy of
one query, with a colour legend; per-class IoU; the training curves; a train-view strip raw VLM
labels | CRR labels | GT; stage timings (cached or ran, where the runner says); and the ablation
table when there is one. `build_report` is the whole page as a function of the artifacts, so the
ablation driver can regenerate the page with its table, and the removal benchmark (`python -m
bench edit`, in `make bench`) with its pictures, without rerunning the stage.
"""

from __future__ import annotations

import base64
import html
import io
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np

from pipeline.stage import ArtifactView, Context, Inputs, Outputs, StageError
from pipeline.visual import class_colour, labels_to_rgb, palette, png_bytes
from pipeline.config import between, non_negative
from semantic.colours import RELEVANCY_THRESHOLD, relevancy_legend, relevancy_rgb

VERSION = 2
INPUTS = ("ingest", "features", "assign", "splat_rgb", "autoencoder", "splat_semantic", "render", "evaluate")
READS_GROUND_TRUTH = True  # the GT label panels beside the predictions

FURNITURE = ("chair", "sofa", "couch", "table", "bed", "desk", "cabinet", "shelf", "bookshelf",
             "stool", "bench", "nightstand", "dresser", "tv-stand", "counter", "lamp")


@dataclass(frozen=True)
class Params:
    query: str = ""
    """Class whose relevancy the test-view strips show; empty: the first furniture class of the
    vocabulary (else the most common non-structural class in the test views)."""
    max_test_views: int = 6
    """At most this many test views get a strip (evenly spaced)."""
    train_views_shown: int = 2
    """Train views in the raw VLM | CRR | GT strip."""
    panel_width: int = 320
    """Images are stored at most this wide (px): the page stays a few MB even for 1200 px views."""


# -- colours and images ---------------------------------------------------------------------------

def colourise_labels(labels: np.ndarray, num_classes: int) -> np.ndarray:
    """[H, W] class indices (-1 or out of range = unlabelled) -> [H, W, 3] u8 (pipeline.visual's palette)."""
    return labels_to_rgb(labels, num_classes)


def fit_width(image: np.ndarray, width: int, nearest: bool = False) -> np.ndarray:
    import cv2

    h, w = image.shape[:2]
    if w <= width:
        return image
    size = (width, max(1, round(h * width / w)))
    return cv2.resize(image, size, interpolation=cv2.INTER_NEAREST if nearest else cv2.INTER_AREA)


def resize_to(image: np.ndarray, shape: tuple[int, int], nearest: bool) -> np.ndarray:
    import cv2

    if image.shape[:2] == tuple(shape):
        return image
    return cv2.resize(image, (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST if nearest else cv2.INTER_AREA)


def png_data_uri(rgb: np.ndarray) -> str:
    """An [H, W, 3] (or [H, W]) u8 image as a data: URI of a PNG."""
    return "data:image/png;base64," + base64.b64encode(png_bytes(rgb)).decode("ascii")


def figure_data_uri(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


# -- html pieces ----------------------------------------------------------------------------------

def esc(value: Any) -> str:
    return html.escape(str(value), quote=True)


def img_tag(uri: str, alt: str, caption: str = "") -> str:
    cap = f"<figcaption>{esc(caption)}</figcaption>" if caption else ""
    return f'<figure><img src="{uri}" alt="{esc(alt)}">{cap}</figure>'


def table(headers: Sequence[str], rows: Sequence[Sequence[Any]], raw: bool = False) -> str:
    """An HTML table; cells are escaped unless `raw` (for cells that are already HTML)."""
    cell = (lambda v: str(v)) if raw else esc
    head = "".join(f"<th>{esc(h)}</th>" for h in headers)
    body = "".join("<tr>" + "".join(f"<td>{cell(v)}</td>" for v in row) + "</tr>" for row in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def swatch(index: int) -> str:
    r, g, b = class_colour(index)
    return f'<span class="swatch" style="background:rgb({r},{g},{b})"></span>'


def legend(names: Sequence[str], indices: Sequence[int]) -> str:
    items = "".join(f'<span class="legend-item">{swatch(i)}{esc(names[i])}</span>' for i in indices)
    return f'<div class="legend">{items}<span class="legend-item">{swatch(-1)}unlabelled</span></div>'


def markdown_table_to_html(markdown: str) -> str:
    """The pipe tables of a markdown text as HTML tables; other lines as paragraphs."""
    parts, rows = [], []

    def flush():
        if rows:
            parts.append(table(rows[0], rows[1:]))
            rows.clear()

    for line in markdown.splitlines():
        s = line.strip()
        if s.startswith("|"):
            cells = [c.strip() for c in s.strip("|").split("|")]
            if all(set(c) <= set("-: ") and c for c in cells):
                continue  # the header separator
            rows.append(cells)
        else:
            flush()
            if s:
                parts.append(f"<p>{esc(s.lstrip('#').strip())}</p>")
    flush()
    return "\n".join(parts)


def fmt_ratio(v: Any) -> str:
    return "—" if v is None else f"{100.0 * float(v):.1f} %"


# -- sections -------------------------------------------------------------------------------------

def simulated_notice(features: ArtifactView | None) -> str:
    if features is None:
        return '<p class="notice">No features artifact: where the 2D features came from is unknown.</p>'
    backend = features.attrs.get("backend", "?")
    if features.attrs.get("simulated"):
        return (
            '<div class="notice simulated"><strong>The 2D VLM features of this run were SIMULATED.</strong> '
            f"Backend <code>{esc(backend)}</code>: no vision-language model ran. Per-pixel features were "
            "built from the ground-truth labels' class embeddings and then corrupted on purpose, with a "
            "fixed seed, in the ways real VLM features fail: blurred boundaries at feature resolution, "
            "whole regions confused with another class per view, missing regions and noise. What the "
            "numbers below measure is how well the method (CRR, the 3D latent space, the semantic "
            "Gaussians) repairs those corruptions and carries labels to unseen views — <em>not</em> how "
            "well OpenSeg, LSeg or CLIP would segment these images.</div>")
    if backend == "precomputed":
        source = str(features.attrs.get("precomputed_source") or "")
        said = (f"made by <strong>{esc(source)}</strong>, as the config states (<code>features.precomputed_source</code>)"
                if source else "made by a model the config does not name (set <code>features.precomputed_source</code>); "
                               "this page cannot tell whether they came from a real VLM or were simulated elsewhere")
        return f'<div class="notice">2D features read from precomputed files, {said}.</div>'
    return (f'<div class="notice">2D features from the <code>{esc(backend)}</code> backend: a model '
            "ran on these images (not simulated).</div>")


def metrics_section(evaluate: ArtifactView | None) -> str:
    if evaluate is None:
        return "<p>No evaluation artifact.</p>"
    a = evaluate.attrs
    rows = [
        ["mIoU (test views)", fmt_ratio(a.get("miou"))],
        ["mAcc (test views)", fmt_ratio(a.get("macc"))],
        ["PSNR (test views)", "—" if a.get("psnr") is None else f"{float(a['psnr']):.2f} dB"],
        ["mIoU 2D, raw VLM labels (train views)", fmt_ratio(a.get("miou_2d_raw"))],
        ["mIoU 2D, CRR labels (train views)", fmt_ratio(a.get("miou_2d_crr"))],
        ["Gaussians", a.get("num_gaussians", "—")],
        ["latent dimension d", a.get("latent_dim", "—")],
    ]
    if a.get("render_ms") is not None:
        rows.append(["render time per test view", f"{float(a['render_ms']):.1f} ms"])
    absent = a.get("metrics_absent") or {}
    note = ""
    if absent:
        note = "<p>Not measured: " + "; ".join(f"{esc(k)} ({esc(v)})" for k, v in sorted(absent.items())) + ".</p>"
    return table(["metric", "value"], rows) + note


def field_targets_note(splat_semantic: ArtifactView | None) -> str:
    """Which labels the semantic field's CE was fitted to (a departure from the paper when on)."""
    if splat_semantic is None:
        return ""
    agree = splat_semantic.attrs.get("consensus_agreement")
    if agree is None:
        return "<p>Semantic field: CE against each train view's own CRR labels (as in the paper).</p>"
    return ("<p>Semantic field: CE against <strong>multi-view consensus labels</strong> (the CRR labels voted "
            f"onto the Gaussians and rendered back; {100 * float(agree):.1f}% of labelled train pixels keep "
            "their CRR label), not each view's own CRR labels as in the paper "
            "(<code>splat_semantic.consensus_labels</code>).</p>")


def class_iou_section(evaluate: ArtifactView | None) -> str:
    if evaluate is None or "class_iou" not in evaluate:
        return "<p>No per-class scores (the scene has no ground-truth labels).</p>"
    names = evaluate.strings("class_names")
    iou = evaluate.np("class_iou")
    acc = evaluate.np("class_acc") if "class_acc" in evaluate else np.full(len(iou), np.nan)
    conf = evaluate.np("confusion") if "confusion" in evaluate else None
    rows = []
    for c, name in enumerate(names):
        if not np.isfinite(iou[c]):
            continue
        pixels = int(conf[c].sum()) if conf is not None else ""
        rows.append([f"{swatch(c)}{esc(name)}", f"{100 * iou[c]:.1f}", f"{100 * acc[c]:.1f}", pixels])
    return table(["class", "IoU %", "accuracy %", "GT pixels"], rows, raw=True)


def pick_query(vocabulary: Sequence[str], test_labels: Sequence[np.ndarray], wanted: str) -> int:
    """Index into the vocabulary of the class whose relevancy is shown."""
    keys = [v.lower().strip() for v in vocabulary]
    if wanted:
        if wanted.lower().strip() not in keys:
            raise StageError(f"report.query: {wanted!r} is not in the vocabulary {list(vocabulary)}")
        return keys.index(wanted.lower().strip())
    for i, k in enumerate(keys):
        if k in FURNITURE:
            return i
    counts = np.zeros(len(vocabulary), dtype=np.int64)
    for lab in test_labels:
        lab = np.asarray(lab, dtype=np.int64)
        counts += np.bincount(lab[(lab >= 0) & (lab < len(vocabulary))], minlength=len(vocabulary))
    for structural in ("wall", "floor", "ceiling"):
        if structural in keys:
            counts[keys.index(structural)] = -1
    return int(np.argmax(counts)) if counts.max() > 0 else 0


def vocabulary_colours(gt_names: Sequence[str], vocab: Sequence[str]) -> np.ndarray:
    """[K] colour index of each vocabulary class: its GT class's where the names agree (so GT and
    predictions share colours), else a colour after the GT's."""
    gt_index = {n.lower().strip(): i for i, n in enumerate(gt_names)}
    return np.array([gt_index.get(n.lower().strip(), len(gt_names) + i) for i, n in enumerate(vocab)], dtype=np.int64)


def to_colour_index(labels: np.ndarray, lookup: np.ndarray) -> np.ndarray:
    """Vocabulary labels [H, W] -> colour indices, -1 where unlabelled or out of range."""
    lab = np.asarray(labels, dtype=np.int64)
    valid = (lab >= 0) & (lab < len(lookup))
    return np.where(valid, lookup[np.clip(lab, 0, max(len(lookup) - 1, 0))], -1)


def spaced(items: Sequence[int], k: int) -> list[int]:
    if len(items) <= k:
        return list(items)
    return [items[i] for i in np.linspace(0, len(items) - 1, k).round().astype(int)]


def novel_view_section(inputs: Mapping[str, ArtifactView], params: Params) -> str:
    ingest, render = inputs.get("ingest"), inputs.get("render")
    if ingest is None or render is None:
        return "<p>No rendering of the test views.</p>"
    gt_names = ingest.strings("class_names")
    features = inputs.get("features")
    vocab = features.strings("class_names") if features is not None and "class_names" in features else gt_names
    test = [int(v) for v in ingest.np("test")]
    has_labels = bool(ingest.attrs.get("has_labels", True))
    shown = spaced(list(range(len(test))), params.max_test_views)
    query = pick_query(vocab, [render["labels"][t] for t in shown], params.query) if "labels" in render else 0
    vocab_to_colour = vocabulary_colours(gt_names, vocab)
    num_colours = len(gt_names) + len(vocab)
    strips, present = [], set()
    for t in shown:
        view = test[t]
        pw = params.panel_width
        panels = []
        image = np.asarray(ingest["images"][view])
        panels.append(img_tag(png_data_uri(fit_width(image, pw)), f"GT image, view {view}", "GT image"))
        shape = image.shape[:2]
        if "rgb" in render:
            rgb = resize_to(np.asarray(render["rgb"][t]), shape, nearest=False)
            panels.append(img_tag(png_data_uri(fit_width(rgb, pw)), f"rendering, view {view}", "rendering"))
        if has_labels:
            gt = np.asarray(ingest["labels"][view])
            present.update(int(c) for c in np.unique(gt) if c >= 0)
            panels.append(img_tag(png_data_uri(fit_width(colourise_labels(gt, num_colours), pw, True)),
                                  f"GT labels, view {view}", "GT labels"))
        if "labels" in render:
            pred_c = to_colour_index(np.asarray(render["labels"][t]), vocab_to_colour)
            present.update(int(c) for c in np.unique(pred_c) if c >= 0)
            pred_img = resize_to(colourise_labels(pred_c, num_colours), shape, nearest=True)
            panels.append(img_tag(png_data_uri(fit_width(pred_img, pw, True)), f"predicted labels, view {view}",
                                  "predicted labels"))
        if "relevancy" in render:
            rel = np.asarray(render["relevancy"][t, query], dtype=np.float32)
            rel_img = resize_to(relevancy_rgb(rel), shape, nearest=False)
            panels.append(img_tag(png_data_uri(fit_width(rel_img, pw)), f"relevancy of {vocab[query]}, view {view}",
                                  f"relevancy “{vocab[query]}” (max {float(rel.max()):.2f})"))
        strips.append(f'<div class="strip"><h3>test view {view}</h3><div class="panels">{"".join(panels)}</div></div>')
    names = list(gt_names) + [f"{n} (not in GT)" for n in vocab]
    negatives = ("LERF's canonical phrases and the vocabulary's other classes"
                 if render.attrs.get("relevancy_negatives", "canonical") == "vocabulary" else "LERF's canonical phrases")
    evaluate = inputs.get("evaluate")
    threshold = float(evaluate.params.get("relevancy_threshold", RELEVANCY_THRESHOLD)) if evaluate is not None \
        else RELEVANCY_THRESHOLD
    head = (f"<p>Relevancy query: <strong>{esc(vocab[query])}</strong> (LERF relevancy against {negatives}; "
            f"one fixed turbo scale from 0 to 1 in every view, as in <code>econsg view</code>; the white tick "
            f"is the selection threshold {threshold:g}):</p>"
            + img_tag(png_data_uri(relevancy_legend(threshold, 320, 24)), "relevancy colour scale", "0 → 1"))
    return head + legend(names, sorted(present)) + "".join(strips)


def scene_3d_section(inputs: Mapping[str, ArtifactView]) -> str:
    """The fitted Gaussians in 3D, coloured by the class of their own latent (render's
    `gaussian_labels`), in the same colours as the label panels; opens offline (gaussians/webview.py)."""
    from gaussians.webview import scene_html, scene_payload
    from stages.render import scene_arrays

    ingest, render, rgb, sem = (inputs.get(n) for n in ("ingest", "render", "splat_rgb", "splat_semantic"))
    if ingest is None or render is None or rgb is None or sem is None or "gaussian_labels" not in render:
        return "<p>No 3D view: the scene's Gaussians or their labels are missing (run render).</p>"
    gt_names = ingest.strings("class_names")
    features = inputs.get("features")
    vocab = features.strings("class_names") if features is not None and "class_names" in features else gt_names
    a = scene_arrays(rgb, sem)
    opacity = 1.0 / (1.0 + np.exp(-a["opacity_logits"].astype(np.float64)))
    keep = opacity > 0.1  # near-transparent Gaussians draw nothing
    radii = np.exp(a["log_scales"].astype(np.float64).max(1))  # 1 sigma: discs overlap less than splats blend
    lookup = vocabulary_colours(gt_names, vocab)
    colours = palette(len(gt_names) + len(vocab))[lookup]
    c2w = np.asarray(ingest["c2w"][...], np.float64)
    K = np.asarray(ingest["K"][0], np.float64)
    W, H = int(ingest.attrs["width"]), int(ingest.attrs["height"])
    test = set(int(v) for v in ingest.np("test"))
    order = sorted(range(len(c2w)), key=lambda v: (v not in test, v))  # test views first
    names = [f"{'test' if v in test else 'train'} view {v}" for v in order]
    payload = scene_payload(a["means"][keep], radii[keep], render.np("gaussian_labels")[keep], vocab, colours,
                            c2w[order], 2.0 * float(np.arctan(H / (2.0 * K[1, 1]))), W / H, names)
    return (f"<p>{payload['n']} of {len(keep)} Gaussians (opacity above 0.1), each coloured by the class of its own "
            "latent in latent space; no server needed.</p>" + scene_html(payload))


def train_view_section(inputs: Mapping[str, ArtifactView], params: Params) -> str:
    ingest, features, assign = inputs.get("ingest"), inputs.get("features"), inputs.get("assign")
    if ingest is None or features is None or assign is None or "labels" not in features:
        return "<p>No CRR artifacts to show.</p>"
    gt_names = ingest.strings("class_names")
    vocab = features.strings("class_names") if "class_names" in features else gt_names
    lookup = vocabulary_colours(gt_names, vocab)
    num = len(gt_names) + len(vocab)
    train = [int(v) for v in ingest.np("train")]
    has_labels = bool(ingest.attrs.get("has_labels", True))
    strips = []
    for view in spaced(train, params.train_views_shown):
        shape = tuple(ingest["images"].shape[1:3])
        pw = params.panel_width
        raw_c = to_colour_index(np.asarray(features["labels"][view]), lookup)
        crr_c = to_colour_index(np.asarray(assign["labels"][view]), lookup)
        raw = resize_to(colourise_labels(raw_c, num), shape, nearest=True)
        crr = resize_to(colourise_labels(crr_c, num), shape, nearest=True)
        panels = [img_tag(png_data_uri(fit_width(raw, pw, True)), f"raw VLM labels, view {view}", "raw VLM labels"),
                  img_tag(png_data_uri(fit_width(crr, pw, True)), f"CRR labels, view {view}", "CRR labels")]
        if has_labels:
            gt = colourise_labels(np.asarray(ingest["labels"][view]), num)
            panels.append(img_tag(png_data_uri(fit_width(gt, pw, True)), f"GT labels, view {view}", "GT labels"))
        strips.append(f'<div class="strip"><h3>train view {view}</h3><div class="panels">{"".join(panels)}</div></div>')
    names = list(gt_names) + [f"{n} (not in GT)" for n in vocab]
    return legend(names, sorted(set(lookup.tolist()))) + "".join(strips)


def curves_section(inputs: Mapping[str, ArtifactView]) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    series = []
    for stage, title in (("splat_rgb", "splat_rgb: colour loss"), ("splat_semantic", "splat_semantic: semantic loss")):
        art = inputs.get(stage)
        if art is not None and "loss" in art and art["loss"].shape[0] > 0:
            series.append((title, np.asarray(art["loss"][...], dtype=np.float64)))
    ae = inputs.get("autoencoder")
    if ae is not None and "loss" in ae and ae["loss"].shape[0] > 0:
        series.append(("autoencoder: loss per epoch", np.asarray(ae["loss"][...], dtype=np.float64)))
    if not series:
        return "<p>No training curves recorded.</p>"
    fig, axes = plt.subplots(1, len(series), figsize=(4.2 * len(series), 3.0), squeeze=False)
    for ax, (title, y) in zip(axes[0], series):
        ax.plot(np.arange(1, len(y) + 1), y, lw=1.2)
        if np.all(y > 0) and y.max() / max(y.min(), 1e-12) > 20:
            ax.set_yscale("log")
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("iteration" if "epoch" not in title else "epoch")
        ax.grid(alpha=0.3)
    uri = figure_data_uri(fig)
    plt.close(fig)
    return img_tag(uri, "training curves")


def timings_section(inputs: Mapping[str, ArtifactView]) -> str:
    """Recorded duration and peak memory of every upstream artifact (their provenance, in graph
    order), not of this run: the page is keyed by its inputs, and a cached stage costs nothing."""
    if hasattr(inputs, "provenance"):
        provenance = inputs.provenance()
    else:
        provenance = {n: a.attrs for n, a in inputs.items()}
    rows, total = [], 0.0
    for name, a in provenance.items():
        d = a.get("duration_s")
        total += float(d or 0.0)
        made_on = " ".join(str(v) for v in (a.get("device"), a.get("cpu")) if v) or "—"
        rows.append([name, "—" if d is None else f"{float(d):.2f}",
                     "—" if a.get("peak_rss_gb") is None else f"{float(a['peak_rss_gb']):.2f}", made_on])
    rows.append(["total", f"{total:.2f}", "", ""])
    return (table(["stage", "seconds (when its artifact was made)", "peak memory GB", "made on"], rows)
            + "<p>Seconds are the recorded duration of the run that produced each artifact; a cached stage "
              "cost nothing on a later run. \"Made on\": the device and the CPU's vector level; the same code "
              "gives other last bits with AVX-512 than with AVX2.</p>" + timeline_svg(provenance))


def timeline_svg(provenance: Mapping[str, Mapping[str, Any]], width: int = 760) -> str:
    """The stages of the run that made the latest of them, as bars on one time axis (stages that ran
    side by side overlap); '' when fewer than two stages of that run are recorded."""
    timed = [(n, float(a["started_unix"]), float(a["duration_s"]), a.get("run_id") or "")
             for n, a in provenance.items() if a.get("started_unix") is not None and a.get("duration_s") is not None]
    last = max(timed, key=lambda b: b[1])[3] if timed else ""
    bars = [b[:3] for b in timed if b[3] == last]
    if len(bars) < 2 or not last:
        return ""
    t0 = min(b[1] for b in bars)
    span = max(b[1] + b[2] for b in bars) - t0 or 1.0
    left, row = 110, 16
    scale = (width - left - 10) / span
    height = row * len(bars) + 30
    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" role="img" '
             f'aria-label="stage time line">']
    for i, (name, start, dur) in enumerate(bars):
        y, x = 4 + i * row, left + (start - t0) * scale
        r, g, b = class_colour(i)
        parts.append(f'<text x="{left - 6}" y="{y + 11}" font-size="11" text-anchor="end">{esc(name)}</text>'
                     f'<rect x="{x:.1f}" y="{y}" width="{max(dur * scale, 1.0):.1f}" height="{row - 4}" '
                     f'fill="rgb({r},{g},{b})"><title>{esc(name)}: {start - t0:.1f} s + {dur:.1f} s</title></rect>')
    step = next(s for s in (1, 2, 5, 10, 20, 30, 60, 120, 300, 600, 1800, 3600, 1e9) if span / s <= 8)
    for k in range(int(span // step) + 1):
        x = left + k * step * scale
        parts.append(f'<line x1="{x:.1f}" y1="{height - 24}" x2="{x:.1f}" y2="{height - 20}" stroke="#555"/>'
                     f'<text x="{x:.1f}" y="{height - 8}" font-size="10" text-anchor="middle">{k * step:g} s</text>')
    parts.append(f'<line x1="{left}" y1="{height - 24}" x2="{width - 10}" y2="{height - 24}" stroke="#555"/></svg>')
    return ("<h3>Time line of the run that made them</h3>" + "".join(parts)
            + f"<p>{len(bars)} stages of one run, {span:.1f} s from the first start to the last end; "
              "overlapping bars ran side by side (<code>econsg run -j</code>).</p>")


CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:24px;color:#222;max-width:1800px}
h1{margin-bottom:4px} h2{border-bottom:1px solid #ddd;padding-bottom:4px;margin-top:32px}
.notice{padding:10px 14px;border-radius:6px;background:#eef4fb;border:1px solid #b8d0ea;margin:12px 0}
.notice.simulated{background:#fff4e0;border-color:#f0b95a}
table{border-collapse:collapse;margin:8px 0} th,td{border:1px solid #ccc;padding:4px 10px;text-align:left}
th{background:#f3f3f3} .panels{display:flex;flex-wrap:wrap;gap:8px}
figure{margin:0} figure img{display:block;width:210px;image-rendering:pixelated;border:1px solid #ccc}
figcaption{font-size:12px;color:#555;max-width:210px} .strip h3{font-size:14px;margin:14px 0 4px}
.legend{display:flex;flex-wrap:wrap;gap:10px;margin:8px 0;font-size:13px}
.swatch{display:inline-block;width:12px;height:12px;margin-right:4px;border:1px solid #888;vertical-align:middle}
.curves img{width:auto;max-width:100%} .scene3d .controls{font-size:13px;margin:4px 0}
.scene3d .info{color:#666} .legend3d{font-size:13px;margin:4px 0} #image-check{font-size:12px;color:#777}
"""

# Marks, once the page has loaded, how many images decoded: for a person (the footer) and for
# headless checks (`data-images-ok` on <body>).
CHECK_SCRIPT = """
window.addEventListener('load', function () {
  var imgs = Array.prototype.slice.call(document.images);
  var ok = imgs.filter(function (im) { return im.complete && im.naturalWidth > 0; }).length;
  document.body.setAttribute('data-images-ok', ok + '/' + imgs.length);
  var el = document.getElementById('image-check');
  if (el) { el.textContent = 'images decoded: ' + ok + ' of ' + imgs.length; }
});
"""


REMOVAL_PANELS = ("scene", "removed", "filled", "truth")


def removal_section(removals: Sequence[Mapping[str, Any]], width: int) -> str:
    """Object removal as `python -m bench edit` measured it: a table of the figures, then per object
    one test view as scene | today's removal (the relevant Gaussians dropped) | the removal with
    fill | the room rendered without the object. Each row: `object`, `view`, `hole_before_db`,
    `hole_after_db`, `outside_drop_db`, `seconds`, `images` (REMOVAL_PANELS -> [H, W, 3] u8)."""
    head = ("<p>Measured by <code>python -m bench edit</code> against the synthetic room rendered without "
            "each object (ground truth, for these figures and pictures only): PSNR inside the object's "
            "region of the test views, before (its relevant Gaussians dropped) and after the fill, and the "
            "outside drop (unedited minus edited outside the region; the target is 0.1 dB at most).</p>")
    rows = [(esc(r["object"]), f"{r['hole_before_db']:.2f}", f"<strong>{r['hole_after_db']:.2f}</strong>",
             f"{r['outside_drop_db']:+.3f}", f"{r['seconds']:.1f}") for r in removals]
    out = [head, table(("object", "hole PSNR before (dB)", "after (dB)", "outside drop (dB)", "seconds"), rows, raw=True)]
    for r in removals:
        panels = [img_tag(png_data_uri(fit_width(np.asarray(r["images"][k]), width)),
                          f"{k}, remove {r['object']}, view {r['view']}", k)
                  for k in REMOVAL_PANELS if k in r["images"]]
        out.append(f'<div class="strip"><h3>remove “{esc(r["object"])}”, test view {r["view"]}</h3>'
                   f'<div class="panels">{"".join(panels)}</div></div>')
    return "".join(out)


def build_report(inputs: Mapping[str, ArtifactView], params: Params = Params(),
                 ablation_markdown: str | None = None, scene: str = "",
                 removals: Sequence[Mapping[str, Any]] | None = None) -> str:
    """The whole report page as HTML text, from the artifacts (any subset of INPUTS).

    ablation_markdown: the ablation table (markdown) to include, when the ablation driver has one.
    removals: the removal benchmark's rows (`removal_section`), when it has run on this scene.
    """
    ingest = inputs.get("ingest")
    scene = scene or (ingest.attrs.get("scene", "") if ingest is not None else "")
    title = f"econsg report — {scene}" if scene else "econsg report"
    summary = ""
    if ingest is not None:
        a = ingest.attrs
        summary = (f"<p>{esc(a.get('format', '?'))} scene, {esc(a.get('num_views', '?'))} views of "
                   f"{esc(a.get('width', '?'))} × {esc(a.get('height', '?'))} px: "
                   f"{len(ingest.np('train'))} train, {len(ingest.np('test'))} test (novel) views.</p>")
    sections = [
        f"<h1>{esc(title)}</h1>", summary, simulated_notice(inputs.get("features")),
        "<h2>Metrics</h2>", metrics_section(inputs.get("evaluate")), field_targets_note(inputs.get("splat_semantic")),
        "<h2>Test views: GT | rendering | GT labels | prediction | relevancy</h2>", novel_view_section(inputs, params),
        "<h2>The scene in 3D, coloured by labels</h2>", scene_3d_section(inputs),
        "<h2>Per-class IoU (test views)</h2>", class_iou_section(inputs.get("evaluate")),
        "<h2>CRR on train views: raw VLM labels | CRR labels | GT</h2>", train_view_section(inputs, params),
        '<h2>Training curves</h2><div class="curves">', curves_section(inputs), "</div>",
        "<h2>Stage timings</h2>", timings_section(inputs),
    ]
    if ablation_markdown:
        sections += ["<h2>Ablation</h2>", markdown_table_to_html(ablation_markdown)]
    if removals:
        sections += ["<h2>Object removal: scene | removed | filled | truth</h2>",
                     removal_section(removals, params.panel_width)]
    sections.append('<p id="image-check">images not checked (scripts disabled)</p>')
    body = "\n".join(s for s in sections if s)
    return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8"><title>{esc(title)}</title>'
            f"<style>{CSS}</style></head>\n<body>\n{body}\n<script>{CHECK_SCRIPT}</script>\n</body></html>\n")


def run(params: Params, inputs: Inputs, ctx: Context) -> Outputs:
    if params.max_test_views < 1 or params.train_views_shown < 0 or params.panel_width < 16:
        raise StageError("report: expected max_test_views >= 1, train_views_shown >= 0, panel_width >= 16")
    out = Outputs()
    out.files["report.html"] = build_report(inputs, params, scene=ctx.scene).encode("utf-8")
    return out


# Checked when the config loads (pipeline/config.py), before any stage runs.
RANGES = {"max_test_views": between(1), "train_views_shown": non_negative(), "panel_width": between(16)}
