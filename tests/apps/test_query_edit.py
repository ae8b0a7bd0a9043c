"""`econsg query` / `econsg edit` on the toy two-class scene, through the typer commands, with the
pipeline's session replaced by in-memory artifacts and a fixed toy text encoder."""

import numpy as np
import pytest
import torch
import typer
from typer.testing import CliRunner

import pipeline.api
import semantic.query as query
import semantic.rendering as rendering
from apps import edit as edit_app
from apps import query as query_app
from pipeline.stage import Context, Inputs, memory_artifact
from semantic.toy import gaussian_classes, two_class_scene
from stages import autoencoder, fuse, render, splat_semantic


pytestmark = pytest.mark.usefixtures("one_thread")


def toy_text_table(T: np.ndarray) -> dict:
    rng = np.random.default_rng(3)
    unit = lambda v: (v / np.linalg.norm(v)).astype(np.float32)  # noqa: E731
    table = {"sofa": unit(T[0]), "couch": unit(T[0] + 0.3 * rng.normal(size=T.shape[1]) / np.sqrt(T.shape[1])),
             "lamp": unit(T[1])}
    for neg in ("object", "things", "stuff", "texture"):
        table[neg] = unit(T[0] + T[1] + 0.5 * rng.normal(size=T.shape[1]))
    return table


@pytest.fixture(scope="module")
def scene():
    saved_backend, saved_encode = rendering.RENDER_BACKEND, query.encode_texts
    s = two_class_scene(feature_dim=16)
    table = toy_text_table(s["features"].np("text_embeddings"))
    rendering.RENDER_BACKEND = "reference"
    query.encode_texts = lambda texts, name="minilm", checkpoint="": np.stack([table[t] for t in texts])
    try:
        s["fuse"] = memory_artifact("fuse", fuse.run(fuse.Params(), Inputs(s), Context()))
        s["autoencoder"] = memory_artifact("autoencoder", autoencoder.run(autoencoder.Params(epochs=25, min_steps=0), Inputs(s), Context()))
        s["splat_semantic"] = memory_artifact("splat_semantic", splat_semantic.run(splat_semantic.Params(iterations=40, refine_geometry=False), Inputs(s), Context()))
        s["render"] = memory_artifact("render", render.run(render.Params(), Inputs(s), Context()))
    finally:
        rendering.RENDER_BACKEND, query.encode_texts = saved_backend, saved_encode
    return s, table


def qdir(base, text):
    """The one output folder of a query text (its slug, then a hash of text and options)."""
    found = list(base.glob(f"{text}-*"))
    assert len(found) == 1, found
    return found[0]


class FakeSession:
    def __init__(self, artifacts, outputs_dir, missing=()):
        self.artifacts, self.outputs_dir, self.missing = artifacts, outputs_dir, set(missing)
        self.params = {"render": render.Params()}

    def open_latest(self, stage):
        if stage in self.missing:
            raise pipeline.api.RunError(f"stage {stage} has not been run for demo.yaml (run `econsg run demo.yaml --until {stage}`)")
        return self.artifacts[stage]


@pytest.fixture
def cli(scene, monkeypatch, tmp_path):
    artifacts, table = scene
    monkeypatch.setattr(rendering, "RENDER_BACKEND", "reference")
    monkeypatch.setattr(query, "encode_texts", lambda texts, name="minilm", checkpoint="": np.stack([table[t] for t in texts]))
    state = {"missing": ()}
    monkeypatch.setattr(pipeline.api, "session", lambda config, overrides=(): FakeSession(artifacts, tmp_path, state["missing"]))
    app = typer.Typer()
    app.callback()(lambda: None)
    query_app.register(app)
    edit_app.register(app)
    runner = CliRunner()
    return lambda *args, input=None: runner.invoke(app, list(args), input=input), tmp_path, artifacts, state


def test_query_selects_the_sofa_gaussians_and_writes_masks(cli):
    invoke, tmp, s, _ = cli
    res = invoke("query", "demo.yaml", "couch", "--ply", str(tmp / "couch.ply"))
    assert res.exit_code == 0, res.output
    cls = gaussian_classes(s)
    from gaussians.ply import read_ply
    sel = read_ply(tmp / "couch.ply")["means"]
    assert len(sel) >= 0.9 * (cls == 0).sum()
    assert (sel[:, 0] <= 0).mean() > 0.95  # the sofa is the x <= 0 half
    assert f"{len(sel)} of 221 Gaussians" in res.output
    import cv2
    for v in s["ingest"].np("test"):
        mask = cv2.imread(str(qdir(tmp / "queries", "couch") / f"view{v:03d}_mask.png"), cv2.IMREAD_GRAYSCALE) > 0
        gt = s["ingest"].np("labels")[v]
        assert mask[gt == 0].mean() > 0.9 and mask[gt == 1].mean() < 0.05
        assert (qdir(tmp / "queries", "couch") / f"view{v:03d}_relevancy.png").is_file()


def test_query_of_a_train_view_renders_it_and_several_texts_share_one_load(cli):
    invoke, tmp, s, _ = cli
    res = invoke("query", "demo.yaml", "sofa", "lamp", "--view", "0")
    assert res.exit_code == 0, res.output
    import cv2
    gt = s["ingest"].np("labels")[0]
    lamp = cv2.imread(str(qdir(tmp / "queries", "lamp") / "view000_mask.png"), cv2.IMREAD_GRAYSCALE) > 0
    assert lamp[gt == 1].mean() > 0.9 and lamp[gt == 0].mean() < 0.05


def test_interactive_query_answers_piped_lines_with_one_load(cli, monkeypatch):
    """Two queries, a blank line (skipped) between them, then an empty line that ends the session."""
    invoke, tmp, s, _ = cli
    loads = []
    real_load = query_app.load_scene
    monkeypatch.setattr(query_app, "load_scene", lambda *a, **k: loads.append(a) or real_load(*a, **k))
    res = invoke("query", "demo.yaml", "--interactive", input="sofa\n   \nlamp\n\ncouch\n")
    assert res.exit_code == 0, res.output
    assert len(loads) == 1
    assert "'sofa': " in res.output and "'lamp': " in res.output and "'couch'" not in res.output
    assert res.output.count("answered in") == 2 and "skipped a blank query" in res.output
    assert "2 interactive queries" in res.output
    for text in ("sofa", "lamp"):
        for v in s["ingest"].np("test"):
            for kind in ("relevancy", "mask", "overlay"):
                assert (qdir(tmp / "queries", text) / f"view{v:03d}_{kind}.png").is_file()
    assert not list((tmp / "queries").glob("couch*"))
    import cv2
    gt = s["ingest"].np("labels")[int(s["ingest"].np("test")[0])]
    lamp = cv2.imread(str(qdir(tmp / "queries", "lamp") / f"view{int(s['ingest'].np('test')[0]):03d}_mask.png"),
                      cv2.IMREAD_GRAYSCALE) > 0
    assert lamp[gt == 1].mean() > 0.9 and lamp[gt == 0].mean() < 0.05


def test_interactive_query_after_command_line_texts_ends_at_end_of_input(cli):
    invoke, tmp, *_ = cli
    res = invoke("query", "demo.yaml", "sofa", "-i", "--out", str(tmp / "q"), input="couch")
    assert res.exit_code == 0, res.output
    assert res.output.count("answered in") == 2
    assert qdir(tmp / "q", "sofa").is_dir() and qdir(tmp / "q", "couch").is_dir()


@pytest.mark.parametrize("args, code, text", [
    (("query", "demo.yaml", "  "), 2, "empty"),
    (("query", "demo.yaml"), 2, "--interactive"),
    (("query", "demo.yaml", "sofa", "-i", "--ply", "x.ply"), 2, "--ply"),
    (("query", "demo.yaml", "sofa", "--view", "99"), 2, "--view 99"),
    (("edit", "demo.yaml", "--recolor", "sofa", "--color", "300,0,0"), 2, "0..255"),
    (("edit", "demo.yaml", "--recolor", "sofa", "--color", "red"), 2, "R,G,B"),
    (("edit", "demo.yaml", "--recolor", "sofa"), 2, "--color"),
    (("edit", "demo.yaml"), 2, "exactly one"),
])
def test_bad_input_is_a_clear_error(cli, args, code, text):
    invoke, *_ = cli
    res = invoke(*args)
    assert res.exit_code == code
    assert text in res.output


def test_missing_stage_names_the_stage_to_run(cli):
    invoke, _, _, state = cli
    state["missing"] = ("splat_semantic",)
    res = invoke("query", "demo.yaml", "sofa")
    assert res.exit_code == 1 and "--until splat_semantic" in res.output


def test_edit_removes_the_lamp(cli):
    invoke, tmp, s, _ = cli
    res = invoke("edit", "demo.yaml", "--remove", "lamp", "--no-fill", "--out", str(tmp / "e"))
    assert res.exit_code == 0, res.output
    from gaussians.ply import read_ply
    kept = read_ply(tmp / "e" / "edited.ply")
    cls = gaussian_classes(s)
    assert len(kept["means"]) <= (cls == 0).sum() + 5 and (kept["means"][:, 0] <= 0).all()
    assert kept["latents"].shape[1] == 6
    import cv2
    v = int(s["ingest"].np("test")[0])
    img = cv2.imread(str(tmp / "e" / f"view{v:03d}_removed.png"))[..., ::-1]
    gt = s["ingest"].np("labels")[v]
    assert img[gt == 1].mean() < 30  # lamp gone: black background there
    assert img[gt == 0][:, 0].mean() > 150  # the red sofa stays
    # the page of pictures: its path printed, every test view's before / removed pictures listed and present
    page = tmp / "e" / "index.html"
    assert f"pictures: {page}" in res.output
    text = page.read_text()
    for t in s["ingest"].np("test").tolist():
        for kind in ("scene", "removed"):
            assert f'src="view{t:03d}_{kind}.png"' in text and (tmp / "e" / f"view{t:03d}_{kind}.png").is_file()
    assert "<script" not in text and "http" not in text  # self-contained: nothing fetched from elsewhere


def test_index_page_lists_views_and_the_psnr_table(tmp_path):
    regions = {3: np.zeros((4, 5), bool), 7: np.zeros((4, 5), bool)}
    for r in regions.values():
        r[1:3, 1:3] = True
    truth = {v: np.full((4, 5, 3), 100, np.uint8) for v in regions}
    filled = {v: t.copy() for v, t in truth.items()}
    filled[3][1, 1] = 110  # one wrong pixel inside the region of view 3: finite PSNR there, inf elsewhere
    renders = {"scene": {v: np.zeros((4, 5, 3), np.uint8) for v in regions}, "filled": filled, "truth": truth}
    scores = edit_app.view_scores(renders, regions)
    assert scores[3]["filled"][0] == pytest.approx(-10 * np.log10(((10 / 255) ** 2) / 4))
    assert scores[7]["filled"][0] == float("inf") and scores[3]["scene"][0] < 10
    page = edit_app.write_index(tmp_path / "x", "remove 'sofa'", [3, 7], list(renders), ["a note <b>"], scores)
    text = page.read_text()
    assert text.count("<img ") == 6 and 'src="view007_truth.png"' in text and "a note &lt;b&gt;" in text
    assert f"{scores[3]['filled'][0]:.2f}" in text and f"{scores[3]['scene'][1]:.2f}" in text


def test_edit_recolors_the_sofa(cli):
    invoke, tmp, s, _ = cli
    res = invoke("edit", "demo.yaml", "--recolor", "sofa", "--color", "0,255,0", "--max-fraction", "0.6", "--out", str(tmp / "r"))
    assert res.exit_code == 0, res.output
    import cv2
    v = int(s["ingest"].np("test")[0])
    img = cv2.imread(str(tmp / "r" / f"view{v:03d}_edited.png"))[..., ::-1].astype(float)
    gt = s["ingest"].np("labels")[v]
    inner = gt.copy()
    inner[:, :3] = -1; inner[:, -3:] = -1; inner[:3] = -1; inner[-3:] = -1
    sofa = img[(inner == 0)]
    assert sofa[:, 1].mean() > 180 and sofa[:, 0].mean() < 60
    lamp = img[(inner == 1)]
    assert lamp[:, 2].mean() > 150  # lamp still blue


def test_texts_with_one_slug_and_options_get_their_own_folders(cli):
    """'Sofa!' and 'sofa?' slugify alike, and a query at another threshold is another query: none
    overwrites another's PNGs; the same query again reuses its folder."""
    import json

    invoke, tmp, s, _ = cli
    calls = [("sofa", "--threshold", "0.5"), ("sofa", "--threshold", "0.9"), ("sofa", "--threshold", "0.5")]
    folders = []
    for args in calls:
        res = invoke("query", "demo.yaml", *args, "--view", "0")
        assert res.exit_code == 0, res.output
        folders.append(res.output.split("PNGs in ")[1].split(";")[0])
    assert folders[0] == folders[2] and folders[0] != folders[1]
    assert all(f.split("/")[-1].startswith("sofa-") for f in folders)
    for f, threshold in zip(folders[:2], (0.5, 0.9)):
        req = json.loads((tmp / "queries" / f.split("/")[-1] / "request.json").read_text())
        assert req["text"] == "sofa" and req["options"]["threshold"] == threshold
    m_lo = (tmp / "queries" / folders[0].split("/")[-1] / "view000_mask.png").read_bytes()
    m_hi = (tmp / "queries" / folders[1].split("/")[-1] / "view000_mask.png").read_bytes()
    assert m_lo != m_hi  # each kept its own result


def test_output_folder_separates_texts_of_one_slug(tmp_path):
    from apps.naming import output_folder, slug

    assert slug("Sofa!") == slug("sofa?") == "sofa"
    a = output_folder(tmp_path, "Sofa!", {"threshold": 0.5})
    b = output_folder(tmp_path, "sofa?", {"threshold": 0.5})
    c = output_folder(tmp_path, "Sofa!", {"threshold": 0.6})
    assert len({a, b, c}) == 3 and all(p.name.startswith("sofa-") for p in (a, b, c))
    assert output_folder(tmp_path, "Sofa!", {"threshold": 0.5}) == a
    # a folder another request holds (a short-hash collision, forged here) is never reused
    (a / "request.json").write_text('{"text": "someone else", "options": {}}')
    d = output_folder(tmp_path, "Sofa!", {"threshold": 0.5})
    assert d != a and d.name == "sofa-" + __import__("apps.naming").naming.request_hash("Sofa!", {"threshold": 0.5})


def test_edits_of_one_slug_get_their_own_folders(cli):
    invoke, tmp, s, _ = cli
    outs = []
    for args in (("--recolor", "sofa", "--color", "0,255,0"), ("--recolor", "sofa", "--color", "255,0,0"),
                 ("--remove", "sofa")):
        # the toy sofa is 53 % of the toy scene's Gaussians
        res = invoke("edit", "demo.yaml", *args, "--view", "0", "--no-fill", "--max-fraction", "0.6")
        assert res.exit_code == 0, res.output
        outs.append(res.output.rsplit(" in ", 1)[1].strip())
    assert len(set(outs)) == 3
    assert sorted(p.name.split("-")[0] for p in (tmp / "edits").iterdir()) == ["recolor_sofa", "recolor_sofa", "remove_sofa"]

# --- complete selection, filling, cache, bad input (apps.edit.edit_scene, semantic.edit) -------

def _loaded(cli):
    from apps.query import load_scene
    return load_scene("demo.yaml", [])


def _sofa_latent(scene):
    q, negs = scene.scorer()("sofa")
    return q


def test_footprint_vote_recovers_gaussians_whose_latent_misses(cli):
    """Lamp Gaussians given the sofa's latent are missed by rule 1 and found by their footprint in
    the CRR masks (rule 2); no sofa Gaussian is taken."""
    from semantic.edit import EditOptions
    *_, s, _ = cli
    scene = _loaded(cli)
    cls = gaussian_classes(s)
    lamp = np.flatnonzero(cls == 1)
    broken = lamp[::4]
    latents = scene.latents.copy()
    latents[broken] = latents[np.flatnonzero(cls == 0)[len(cls) // 4]]
    scene.latents = latents
    res = edit_app.edit_scene(scene, "lamp", "remove", EditOptions(max_fraction=0.9, masks="crr", fill=False))
    assert res.selected[broken].all()
    assert res.selected[cls == 1].mean() > 0.97 and not res.selected[cls == 0].any()
    assert res.counts["footprint"] >= len(broken)
    assert res.counts["total"] == int(res.selected.sum())
    latent_only = edit_app.edit_scene(scene, "lamp", "remove", EditOptions(max_fraction=0.9, masks="crr", fill=False, footprint=False))
    assert not latent_only.selected[broken].any()  # the rule that found them is rule 2
    assert latent_only.counts["footprint"] == 0


def test_cluster_adds_unseen_gaussians_inside_the_object(cli):
    """Gaussians hidden behind the lamp (no training view sees them) belong to its 3D cluster."""
    from semantic.edit import EditOptions
    *_, s, _ = cli
    scene = _loaded(cli)
    cls = gaussian_classes(s)
    lamp = np.flatnonzero(cls == 1)[::7]
    extra = {n: np.asarray(a)[lamp].copy() for n, a in scene.arrays.items()}
    extra["means"][:, 2] += 0.02  # just behind the opaque lamp plane, in its cells
    extra["log_scales"][:] = np.log(0.01)
    extra["opacity_logits"][:] = -6.0  # faint and behind an opaque plane: no view sees them
    scene.arrays = {n: np.concatenate([scene.arrays[n], extra[n]]) for n in scene.arrays}
    scene.latents = np.concatenate([scene.latents, np.zeros((len(lamp), scene.latents.shape[1]), np.float32)])
    res = edit_app.edit_scene(scene, "lamp", "remove", EditOptions(max_fraction=0.9, masks="crr", fill=False))
    hidden = np.arange(len(cls), len(cls) + len(lamp))
    assert res.selected[hidden].mean() > 0.9
    assert res.counts["cluster"] >= 0.9 * len(lamp)
    off = edit_app.edit_scene(scene, "lamp", "remove", EditOptions(max_fraction=0.9, masks="crr", fill=False, cluster=False))
    assert not off.selected[hidden].any()


def test_fill_inpaints_the_hole_and_freezes_the_rest(cli):
    from semantic.edit import EditOptions
    *_, s, _ = cli
    scene = _loaded(cli)
    cls = gaussian_classes(s)
    plain = edit_app.edit_scene(scene, "lamp", "remove", EditOptions(max_fraction=0.9, fill=False))
    res = edit_app.edit_scene(scene, "lamp", "remove", EditOptions(max_fraction=0.9, iterations=30, max_new=300))
    assert res.counts["seeded"] > 50 and res.counts["hole_pixels"] > 0
    n_rest = int((~res.selected).sum()) - res.counts["hidden_dropped"] - res.counts["residue_dropped"]
    assert len(res.arrays["means"]) == n_rest + res.counts["seeded"]
    assert res.arrays["latents"].shape == (len(res.arrays["means"]), scene.latents.shape[1])
    # frozen Gaussians exactly as they were; seeded ones moved by the fine-tune
    keep = ~res.selected
    for n in ("means", "sh", "opacity_logits"):
        frozen = np.asarray(scene.arrays[n])[keep][:n_rest]
        got = res.arrays[n][:n_rest]
        same = np.all(np.isclose(frozen, got, atol=0, rtol=0).reshape(len(got), -1), axis=1)
        assert same.mean() > 0.5
    v = int(s["ingest"].np("test")[0])
    gt = s["ingest"].np("labels")[v]
    before = edit_app.render_scene_rgb(plain.arrays, s["ingest"], [v])[v]
    after = edit_app.render_scene_rgb(res.arrays, s["ingest"], [v])[v]
    inner = (gt == 1)
    inner[:, -4:] = False
    assert before[inner].mean() < 30  # removal alone leaves the dark hole
    assert after[inner].mean() > 60  # the fill paints it from what surrounds it
    sofa = gt == 0
    assert np.abs(after[sofa].astype(int) - before[sofa].astype(int)).mean() < 12


def test_diffuse_fill_leaves_the_seeds_view_independent(cli):
    from semantic.edit import EditOptions
    import dataclasses

    scene = _loaded(cli)
    sh = np.asarray(scene.arrays["sh"], np.float32)  # the toy scene's degree 0, given degree 1's bands at zero
    sh1 = np.concatenate([sh[:, :1], np.zeros((len(sh), 3, sh.shape[2]), np.float32)], 1)
    scene = dataclasses.replace(scene, arrays={**scene.arrays, "sh": sh1})
    out = {}
    for diffuse in (False, True):
        res = edit_app.edit_scene(scene, "lamp", "remove", EditOptions(max_fraction=0.9, iterations=30, max_new=300,
                                                                        diffuse_fill=diffuse))
        seeds = slice(len(res.arrays["means"]) - res.counts["seeded"], None)
        assert res.counts["seeded"] > 50
        out[diffuse] = np.abs(res.arrays["sh"][seeds, 1:]).max(), np.abs(np.diff(res.arrays["sh"][seeds, 0], axis=0)).max()
    assert out[True][0] == 0.0 and out[False][0] > 0  # the higher bands: fitted, or left at zero
    assert out[True][1] > 0  # the base colour is fitted either way


class _Planned:
    def __init__(self, key):
        self.key = key


def test_edit_is_cached_and_removing_twice_is_a_no_op(cli, tmp_path):
    from pipeline.store import Store
    from semantic.edit import EditOptions
    scene = _loaded(cli)
    scene.session.store = Store(tmp_path / "cache", "toy")
    scene.session.plan = {n: _Planned(f"{n}-key") for n in edit_app.EDIT_INPUTS}
    opts = EditOptions(max_fraction=0.9, iterations=10, max_new=100)
    first = edit_app.edit_scene(scene, "lamp", "remove", opts)
    assert not first.cached and first.key and scene.session.store.exists("edit", first.key)
    second = edit_app.edit_scene(scene, "lamp", "remove", opts)
    assert second.cached and second.key == first.key
    for n in first.arrays:
        np.testing.assert_array_equal(first.arrays[n], second.arrays[n])
    assert second.counts == first.counts
    other = edit_app.edit_scene(scene, "lamp", "remove", EditOptions(max_fraction=0.9, iterations=11, max_new=100))
    assert other.key != first.key  # options are part of the key
    edited = first.apply(scene)
    again = edit_app.edit_scene(edited, "lamp", "remove", opts)
    assert again.noop and "already removed" in again.summary()
    assert len(edited.latents) == len(first.arrays["latents"])


@pytest.mark.parametrize("args, text", [
    (("--remove", "lamp", "--threshold", "0.999"), "selects 0 of 221 Gaussians"),
    (("--remove", "lamp", "--threshold", "0.0"), "of 221 Gaussians ("),
    (("--remove", "lamp", "--masks", "gt"), "--masks"),
])
def test_edit_selecting_nothing_or_most_of_the_scene_is_a_clear_error(cli, args, text):
    invoke, tmp, *_ = cli
    res = invoke("edit", "demo.yaml", *args, "--out", str(tmp / "bad"))
    assert res.exit_code in (1, 2) and text in res.output, res.output
    assert "Traceback" not in res.output
    if "selects" in text:
        assert res.exit_code == 1
        assert not (tmp / "bad" / "edited.ply").exists()


def test_bench_edit_option_overrides_are_typed_and_bad_ones_are_clear_errors():
    from bench.edit import option_overrides

    assert option_overrides("") == {}
    assert option_overrides("residue=false, flat_seeds=1,max_new=12,threshold=0.25") == {
        "residue": False, "flat_seeds": True, "max_new": 12, "threshold": 0.25}
    for bad, word in (("nope=1", "nope"), ("residue", "residue"), ("residue=maybe", "true or false"),
                      ("max_new=lots", "int")):
        with pytest.raises(ValueError, match=word):
            option_overrides(bad)


def test_bench_edit_fit_seeds_parse_and_bad_ones_are_clear_errors():
    from bench.edit import fit_seeds, seed_overrides

    assert fit_seeds("") is None and fit_seeds(" , ") is None
    assert fit_seeds("0, 2,1") == [0, 2, 1]
    assert seed_overrides(2, []) == ["splat_rgb.train.seed=2"]
    assert seed_overrides(None, []) == []
    for bad, word in (("0,x", "'x'"), ("-1", "'-1'"), ("1.5", "'1.5'"), ("1,1", "twice")):
        with pytest.raises(ValueError, match=word):
            fit_seeds(bad)


def test_bench_edit_scene_overrides_come_before_the_fit_seed_and_bad_ones_are_clear_errors(monkeypatch):
    from bench.edit import scene_overrides, seed_overrides

    monkeypatch.setenv("ECONSG_BENCH_EDIT_SET", "scene.synthetic.seed=101, splat_rgb.train.iterations=50")
    assert scene_overrides() == ["scene.synthetic.seed=101", "splat_rgb.train.iterations=50"]
    assert seed_overrides(3) == ["scene.synthetic.seed=101", "splat_rgb.train.iterations=50", "splat_rgb.train.seed=3"]
    assert seed_overrides(None) == ["scene.synthetic.seed=101", "splat_rgb.train.iterations=50"]
    assert scene_overrides("") == [] and scene_overrides(" , ") == []
    for bad in ("seed=1", "scene.synthetic.seed", "=1"):
        with pytest.raises(ValueError, match="ECONSG_BENCH_EDIT_SET"):
            scene_overrides(bad)


def test_bench_edit_seed_rows_are_means_over_fits_and_the_worst_outside_of_any():
    from bench.edit import figures, seed_figures

    def row(after, outside_drop, seconds, before=5.0):
        return {"before_hole_db": before, "after_hole_db": after, "before_outside_db": 30.0,
                "after_outside_db": 30.0 - outside_drop, "unedited_outside_db": 30.0, "seconds": seconds,
                "cpu_s": seconds / 2, "oracle_db": 18.0, "after_vs_shadowed_db": 11.0, "shadowed_truth_db": 12.0}

    per_seed = {0: {"sofa": row(18.0, -0.2, 10.0), "bed": row(20.0, 0.0, 12.0)},
                1: {"sofa": row(19.0, 0.05, 30.0), "bed": row(17.0, 0.75, 11.0)}}
    got = {n: v for n, v, _ in seed_figures(per_seed)}
    one = {n: v for n, v, _ in figures(per_seed[1])}
    assert one["edit_hole_psnr_db"] == pytest.approx(18.0) and one["edit_outside_psnr_drop_db"] == pytest.approx(0.4)
    assert got["edit_hole_psnr_db"] == pytest.approx((19.0 + 18.0) / 2)  # the mean of the seeds' means
    assert got["edit_hole_psnr_min_db"] == pytest.approx(18.0)
    assert got["edit_seed0_hole_psnr_db"] == pytest.approx(19.0) and got["edit_seed1_hole_psnr_db"] == pytest.approx(18.0)
    assert got["edit_bed_hole_after_db"] == pytest.approx(18.5)
    assert got["edit_hole_psnr_gain_db"] == pytest.approx(18.5 - 5.0)
    # the mean outside passes, one removal of one fit does not: the worst is over every seed and object
    assert got["edit_outside_psnr_drop_db"] == pytest.approx((-0.1 + 0.4) / 2)
    assert got["edit_outside_drop_worst_db"] == pytest.approx(0.75)
    assert got["edit_seed0_outside_drop_worst_db"] == pytest.approx(0.0)
    assert got["edit_seed1_bed_outside_drop_db"] == pytest.approx(0.75) and got["edit_seed0_sofa_hole_after_db"] == 18.0
    assert got["edit_bed_outside_drop_db"] == pytest.approx(0.375)
    assert got["edit_remove_s"] == 30.0 and got["edit_remove_cpu_s"] == 15.0  # the slowest of all, not a mean
    assert got["edit_fit_seeds"] == 2
    with pytest.raises(ValueError, match="different objects"):
        seed_figures({0: per_seed[0], 1: {"sofa": per_seed[1]["sofa"]}})


def test_edit_option_sets_a_switch_of_the_removal(cli):
    invoke, tmp, *_ = cli
    plain = invoke("edit", "demo.yaml", "--remove", "lamp", "--iterations", "0", "--out", str(tmp / "o1"))
    few = invoke("edit", "demo.yaml", "--remove", "lamp", "--iterations", "0", "--option", "max_new=8",
                 "--option", "camera_side_planes=false", "--out", str(tmp / "o2"))
    assert plain.exit_code == 0 and few.exit_code == 0, plain.output + few.output
    seeded = [int(r.output.split(" Gaussians seeded")[0].rsplit(" ", 1)[1]) for r in (plain, few)]
    assert seeded[0] > 8 >= seeded[1] > 0  # at most max_new seeds: 2 in each of the 4 training views



@pytest.mark.parametrize("option, text", [
    ("nope=1", "--option: expected name=value with an EditOptions field, got 'nope=1'"),
    ("camera_side_planes", "expected name=value"),
    ("residue=maybe", "residue expects true or false"),
    ("max_planes=many", "max_planes expects a int"),
    ("max_planes=0", "max_planes"),
    ("threshold=0.2", "--option: threshold has its own flag, --threshold"),
])
def test_edit_bad_option_is_a_clear_error(cli, option, text):
    invoke, tmp, *_ = cli
    res = invoke("edit", "demo.yaml", "--remove", "lamp", "--option", option, "--out", str(tmp / "bad"))
    assert res.exit_code == 2 and text in res.output, res.output
    assert "Traceback" not in res.output and not (tmp / "bad").exists()
