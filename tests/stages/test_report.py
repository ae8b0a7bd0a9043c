import re
import shutil
import subprocess

import cv2
import numpy as np
import pytest

from pipeline.stage import Context, Inputs, memory_artifact
from pipeline import visual
from stages import evaluate, report
from tests.stages import _eval_scene as scene

ABLATION_MD = "| row | mIoU | mAcc |\n|---|---:|---:|\n| w/o CRR | 41.0 | 60.2 |\n| full | 80.5 | 90.1 |\n"


def full_inputs(**kw) -> Inputs:
    arts = scene.upstream(**kw)
    arts["evaluate"] = memory_artifact("evaluate", evaluate.run(evaluate.Params(), Inputs(arts), Context()))
    return Inputs(arts)


def img_srcs(page: str) -> list[str]:
    return re.findall(r'<img src="([^"]*)"', page)


def test_page_is_self_contained_and_has_every_section():
    page = report.build_report(full_inputs(), ablation_markdown=ABLATION_MD, scene="demo")
    srcs = img_srcs(page)
    # 2 test views x 5 panels + 1 train view x 3 panels (train_views_shown=2 of 2) x 2 + 1 curves figure
    # + the relevancy colour scale
    assert len(srcs) == 2 * 5 + 2 * 3 + 1 + 1
    assert all(s.startswith("data:image/png;base64,") for s in srcs)
    assert not re.search(r'(src|href)="(https?:|file:|//)', page) and "<link" not in page
    for text in ("SIMULATED", "GT image", "rendering", "GT labels", "predicted labels", "relevancy “chair”",
                 "raw VLM labels", "CRR labels", "Per-class IoU", "Stage timings", "Ablation", "w/o CRR"):
        assert text in page, text
    assert "seconds (when its artifact was made)" in page and "<th>this run</th>" not in page
    assert "<th>made on</th>" in page
    assert "89.0 %" in page  # the fake scene's mIoU (see test_evaluate)


def test_real_features_are_not_called_simulated_and_unlabelled_scene_still_renders():
    page = report.build_report(full_inputs(has_labels=False, simulated=False))
    assert "SIMULATED" not in page and "a model ran on these images" in page
    assert "<figcaption>GT labels</figcaption>" not in page
    assert len(img_srcs(page)) == 2 * 4 + 2 * 2 + 1 + 1
    assert "no ground-truth labels" in page


def test_stage_publishes_report_html():
    out = report.run(report.Params(max_test_views=1, train_views_shown=1), full_inputs(), Context(scene="demo"))
    page = out.files["report.html"].decode()
    assert page.startswith("<!DOCTYPE html>") and "econsg report — demo" in page
    assert len(img_srcs(page)) == 5 + 3 + 1 + 1


def test_fixed_palette_and_png_round_trip():
    assert visual.class_colour(0) == (31, 119, 180) and visual.class_colour(-1) == (0, 0, 0)
    assert len({visual.class_colour(i) for i in range(60)}) == 60
    labels = np.array([[0, 1], [2, -1]])
    rgb = report.colourise_labels(labels, 3)
    uri = report.png_data_uri(rgb)
    import base64
    decoded = cv2.imdecode(np.frombuffer(base64.b64decode(uri.split(",", 1)[1]), np.uint8), cv2.IMREAD_COLOR)
    np.testing.assert_array_equal(decoded[..., ::-1], rgb)


def test_query_choice():
    assert report.pick_query(["wall", "floor", "sofa", "chair"], [], "") == 2  # the vocabulary's first furniture class
    assert report.pick_query(["wall", "mug", "vase"], [np.array([[0, 2, 2, 1]])], "") == 2
    assert report.pick_query(["wall", "mug"], [], "MUG") == 1
    with pytest.raises(Exception, match="report.query"):
        report.pick_query(["wall"], [], "dragon")


def test_markdown_table_to_html():
    h = report.markdown_table_to_html("# Ablation\n" + ABLATION_MD)
    assert h.count("<tr>") == 3 and "<th>mIoU</th>" in h and "<td>80.5</td>" in h and "---" not in h


def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable"):
        path = shutil.which(name)
        if path:
            return path
    return None


@pytest.mark.slow
@pytest.mark.skipif(_chromium() is None, reason="no chromium binary on PATH (apt-get install -y chromium)")
def test_report_opens_in_headless_chromium(tmp_path):
    page = report.build_report(full_inputs(), ablation_markdown=ABLATION_MD, scene="demo")
    path = tmp_path / "report.html"
    path.write_text(page, encoding="utf-8")
    flags = [_chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
             "--disable-background-networking", "--disable-component-update", "--disable-sync",
             f"--user-data-dir={tmp_path / 'profile'}"]
    shot = tmp_path / "shot.png"
    subprocess.run(flags + [f"--screenshot={shot}", "--window-size=1200,2000", path.as_uri()],
                   capture_output=True, timeout=120, check=False)
    image = cv2.imread(str(shot), cv2.IMREAD_COLOR)
    assert image is not None, "chromium wrote no screenshot"
    assert image.shape[:2] == (2000, 1200)
    # not blank: many distinct colours and real contrast
    assert image.std() > 20 and len(np.unique(image.reshape(-1, 3), axis=0)) > 50
    dom = subprocess.run(flags + ["--dump-dom", path.as_uri()], capture_output=True, text=True, timeout=120).stdout
    n = len(img_srcs(page))
    assert f'data-images-ok="{n}/{n}"' in dom, re.findall(r'data-images-ok="[^"]*"', dom)


def test_the_fields_label_targets_are_named():
    assert report.field_targets_note(None) == ""
    on = memory_artifact("splat_semantic", _attrs_only({"consensus_agreement": 0.952}))
    off = memory_artifact("splat_semantic", _attrs_only({"consensus_agreement": None}))
    assert "multi-view consensus labels" in report.field_targets_note(on) and "95.2%" in report.field_targets_note(on)
    assert "as in the paper" in report.field_targets_note(off)


def _attrs_only(attrs):
    from pipeline.stage import Outputs

    out = Outputs()
    out.attrs.update(attrs)
    return out


@pytest.mark.skipif(_chromium() is None, reason="no chromium binary on PATH (apt-get install -y chromium)")
def test_the_3d_view_draws_offline_in_headless_chromium_without_console_errors(tmp_path):
    page = report.build_report(full_inputs(), scene="demo")
    assert "The scene in 3D" in page and 'data-status="loading"' in page
    path = tmp_path / "report.html"
    path.write_text(page, encoding="utf-8")
    flags = [_chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
             "--disable-quic", "--no-first-run", "--disable-component-update", "--disable-sync",
             "--enable-logging=stderr", "--v=0", f"--user-data-dir={tmp_path / 'profile'}"]
    res = subprocess.run(flags + ["--virtual-time-budget=3000", "--dump-dom", path.as_uri()],
                         capture_output=True, text=True, timeout=120)
    status = re.findall(r'class="scene3d" data-status="([^"]*)"', res.stdout)
    assert status and status[0].startswith("drawn "), (status, res.stderr[-2000:])
    drawn, total = (int(x) for x in re.findall(r"drawn (\d+) of (\d+)", status[0])[0])
    assert total == 50 and drawn > 25  # the cameras look at the cloud
    console = [line for line in res.stderr.splitlines() if "CONSOLE" in line or "Uncaught" in line]
    assert not console, console


def test_time_line_draws_the_stages_of_the_latest_run_side_by_side():
    from stages.report import timeline_svg

    prov = {
        "ingest": {"started_unix": 1000.0, "duration_s": 2.0, "run_id": "old"},  # cached from an older run
        "splat_rgb": {"started_unix": 5000.0, "duration_s": 60.0, "run_id": "new"},
        "features": {"started_unix": 5000.5, "duration_s": 4.0, "run_id": "new"},
        "autoencoder": {"started_unix": 5010.0, "duration_s": 20.0, "run_id": "new"},
        "evaluate": {"duration_s": 1.0},  # made before start times were recorded
    }
    svg = timeline_svg(prov)
    assert svg.count("<rect") == 3 and ">ingest<" not in svg and ">evaluate<" not in svg
    assert "3 stages of one run, 60.0 s" in svg
    assert "features: 0.5 s + 4.0 s" in svg and "autoencoder: 10.0 s + 20.0 s" in svg
    assert timeline_svg({"ingest": prov["ingest"]}) == ""  # one stage: nothing to draw


def test_removal_section_shows_each_object_as_four_pictures_and_its_figures():
    rng = np.random.default_rng(0)
    removals = [{"object": obj, "view": v, "hole_before_db": 5.0 + i, "hole_after_db": 20.25 + i,
                 "outside_drop_db": -0.125 + i, "seconds": 30.0,
                 "images": {k: rng.integers(0, 255, (12, 16, 3), dtype=np.uint8) for k in report.REMOVAL_PANELS}}
                for i, (obj, v) in enumerate((("sofa", 3), ("bed <b>", 7)))]
    plain = report.build_report(full_inputs(), scene="demo")
    page = report.build_report(full_inputs(), scene="demo", removals=removals)
    assert "Object removal" not in plain and "Object removal" in page
    assert len(img_srcs(page)) == len(img_srcs(plain)) + 2 * 4  # scene | removed | filled | truth per object
    assert "<strong>20.25</strong>" in page and "+0.875" in page and "−0.125" not in page and "-0.125" in page
    assert "remove “sofa”, test view 3" in page and "bed &lt;b&gt;" in page and "bed <b>" not in page
    # each strip's panels in the order scene | removed | filled | truth
    strip = page.split("remove “sofa”, test view 3")[1].split("</div></div>")[0]
    assert [m for m in re.findall(r'alt="(\w+), remove', strip)] == list(report.REMOVAL_PANELS)


def test_the_removal_benchmark_rewrites_the_report_whole_or_not_at_all(tmp_path):
    from types import SimpleNamespace

    from bench.edit import write_report

    arts = scene.upstream()
    arts["evaluate"] = memory_artifact("evaluate", evaluate.run(evaluate.Params(), Inputs(arts), Context()))

    class Session:
        def __init__(self, missing=()):
            self.params, self.scene, self.outputs_dir, self.missing = {"report": report.Params()}, "demo", tmp_path, missing

        def stage_inputs(self, stage):  # pipeline.runner.Session's: the report stage's inputs
            assert stage == "report"
            if self.missing:
                raise RuntimeError(f"stage {self.missing[0]} has not been run")
            return Inputs(arts)

    removals = [{"object": "sofa", "view": 3, "hole_before_db": 5.0, "hole_after_db": 20.0, "outside_drop_db": -0.1,
                 "seconds": 1.0, "images": {k: np.zeros((8, 8, 3), np.uint8) for k in report.REMOVAL_PANELS}}]
    said = []
    assert write_report(SimpleNamespace(session=Session(missing=("render",))), removals, said.append) is None
    assert not (tmp_path / "report.html").exists() and "render has not been run" in said[-1] and "for this fit" in said[-1]
    path = write_report(SimpleNamespace(session=Session()), removals, said.append)
    page = path.read_text()
    assert path == tmp_path / "report.html" and "Object removal" in page and "remove “sofa”, test view 3" in page
    assert "Per-class IoU" in page and not list(tmp_path.glob("*.tmp"))
