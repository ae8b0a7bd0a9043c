"""`econsg view` on the toy two-class scene: a real viser server on a free port and a real
websocket client speaking viser's wire protocol (what the browser sends and receives), which types
a query into the panel's text box and reads back the splat colours the server sent it."""

import socket
import time

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

import pipeline.api
import semantic.query as query
import semantic.rendering as rendering
from apps import query as query_app
from apps import view as view_app
from apps.viser_client import Client, is_splats, splat_buffer
from tests.apps.test_query_edit import FakeSession, scene  # noqa: F401 - `scene` is the module fixture

pytestmark = pytest.mark.usefixtures("one_thread")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def viewer(scene, monkeypatch, tmp_path):  # noqa: F811
    artifacts, table = scene
    monkeypatch.setattr(rendering, "RENDER_BACKEND", "reference")
    monkeypatch.setattr(query, "encode_texts", lambda texts, name="minilm", checkpoint="": np.stack([table[t] for t in texts]))
    monkeypatch.setattr(pipeline.api, "session", lambda config, overrides=(): FakeSession(artifacts, tmp_path))
    v = view_app.Viewer("demo.yaml", [], "127.0.0.1", free_port())
    assert v.ready.wait(60) and v.load_error is None, v.load_error
    yield v, artifacts, tmp_path
    v.stop()


def test_a_typed_query_recolours_the_splats_the_client_receives_as_econsg_query_selects(viewer):
    v, s, tmp = viewer
    client = Client(v.server.get_port())
    try:
        first = client.wait_for(is_splats)  # the splats arrive on connecting
        n = len(s["splat_semantic"].np("latents"))
        assert splat_buffer(first).shape == (n, 8)
        start = client.send_gui(v.query_box._impl.uuid, "couch")
        sent = splat_buffer(client.settled(is_splats, start))
        assert v.state.query == "couch"
        rgb = np.ascontiguousarray(sent[:, 7]).view(np.uint8).reshape(n, 4)[:, :3]
        from semantic.colours import relevancy_rgb
        assert np.array_equal(rgb, relevancy_rgb(v.state.relevancy))
        # the mask view: what the client draws is the selection, and it is `econsg query`'s
        start = client.send_gui(v.mode._impl.uuid, "mask")
        masked = splat_buffer(client.settled(is_splats, start))
        shown = np.ascontiguousarray(masked[:, 7]).view(np.uint8).reshape(n, 4)[:, 3] > 0

        app = typer.Typer()
        app.callback()(lambda: None)
        query_app.register(app)
        res = CliRunner().invoke(app, ["query", "demo.yaml", "couch", "--ply", str(tmp / "q.ply")])
        assert res.exit_code == 0, res.output
        from gaussians.ply import read_ply
        selected_means = read_ply(tmp / "q.ply")["means"]
        means = s["splat_semantic"].np("means") if "means" in s["splat_semantic"] else s["splat_rgb"].np("means")
        assert shown.sum() == len(selected_means) > 0
        assert np.allclose(np.sort(means[shown], 0), np.sort(selected_means, 0))
        assert (means[shown][:, 0] <= 0).mean() > 0.95  # the sofa is the x <= 0 half
        assert f"{int(shown.sum())} of {n} Gaussians" in v.summary.content
        assert v.state.last_query_ms < 1000
    finally:
        client.close()


def test_labels_view_export_and_edits_use_the_shared_code(viewer):
    v, s, tmp = viewer
    from semantic.colours import palette
    v.set_mode("labels")
    rgb, _ = v.colours()
    assert np.array_equal(rgb, palette(len(v.vocabulary))[v.state.labels])
    v.run_query("lamp")
    n_lamp = int(v.state.selected.sum())
    path = v.export_selection(tmp / "lamp.ply")
    from gaussians.ply import read_ply
    assert len(read_ply(path)["means"]) == n_lamp > 0
    n = len(v.state.latents)
    v.fill_checkbox.value = False  # the fill's fine-tune is issue 16's test; here: the shared code path
    v.edit_selection("remove").join(120)
    removed = int(v.last_edit.selected.sum())
    assert removed >= n_lamp  # edit_scene's complete selection holds at least the query's
    assert len(v.state.latents) == len(v.state.arrays["means"]) == n - removed
    assert v.scene.edits[-1][:2] == ("remove", "lamp")  # recorded as econsg edit records it
    v.run_query("lamp")
    assert int(v.state.selected.sum()) < 0.1 * n_lamp  # the lamp is gone
    v.run_query("sofa")
    v.colour_picker.value = (0, 255, 0)
    v.edit_selection("recolor").join(60)  # the lamp gone, the toy scene is all sofa: refused, as econsg edit does
    assert v.edit_note.content.startswith("not edited:") and "more than 50%" in v.edit_note.content
    v.max_fraction = 1.0
    v.run_query("sofa")
    v.edit_selection("recolor").join(60)
    assert not v.edit_note.content.startswith("not edited"), v.edit_note.content
    from apps.view import dc_rgb
    sofa = dc_rgb(v.state.arrays["sh"])[(v.state.arrays["means"][:, 0] <= 0)]
    assert (sofa[:, 1] > 200).mean() > 0.9


def test_an_edit_runs_off_the_gui_thread_and_the_viewer_keeps_answering(viewer, monkeypatch):
    """While an edit is running (held here until released), a query is answered at once, the
    note shows the edit's progress, and the edit buttons wait for it."""
    import threading

    import apps.edit
    v, _, _ = viewer
    release, started = threading.Event(), threading.Event()
    real = apps.edit.edit_scene

    def slow_edit(*args, log=lambda m: None, **kw):
        log("selecting")
        started.set()
        assert release.wait(60)
        return real(*args, log=log, **kw)

    monkeypatch.setattr(apps.edit, "edit_scene", slow_edit)
    v.run_query("lamp")
    v.fill_checkbox.value = False
    worker = v.edit_selection("remove")
    assert started.wait(30) and worker.is_alive()
    assert "remove 'lamp': selecting" in v.edit_note.content
    assert v.remove_button.disabled and v.recolour_button.disabled
    assert v.edit_selection("remove") is None  # one edit at a time
    t0 = time.perf_counter()
    assert v.run_query("sofa") is not None and time.perf_counter() - t0 < 10  # not blocked by the edit
    assert v.remove_button.disabled  # the query does not re-enable an edit while one runs
    release.set()
    worker.join(120)
    assert not worker.is_alive() and v.scene.edits[-1][:2] == ("remove", "lamp")
    assert v.edit_note.content.startswith("remove 'lamp': ")


def test_the_pane_renders_the_current_camera_with_our_rasteriser(viewer):
    v, s, _ = viewer
    view = int(s["ingest"].np("test")[0])
    c2w = np.asarray(s["ingest"].np("c2w")[view], np.float64)
    K = s["ingest"].np("K")[view]
    H, W = int(s["ingest"].attrs["height"]), int(s["ingest"].attrs["width"])
    img = v.render_pane(c2w, 2 * np.arctan(H / (2 * K[1, 1])), W / H, "labels")
    assert img.shape == (view_app.PANE_HEIGHT, round(view_app.PANE_HEIGHT * W / H), 3)
    assert len(np.unique(img.reshape(-1, 3), axis=0)) >= 2  # both classes in view


def test_missing_stage_is_a_clear_error(scene, monkeypatch, tmp_path):  # noqa: F811
    artifacts, _ = scene
    monkeypatch.setattr(pipeline.api, "session",
                        lambda config, overrides=(): FakeSession(artifacts, tmp_path, ("splat_semantic",)))
    app = typer.Typer()
    app.callback()(lambda: None)
    view_app.register(app)
    res = CliRunner().invoke(app, ["view", "demo.yaml", "--port", str(free_port())])
    assert res.exit_code == 1 and "--until splat_semantic" in res.output and "Traceback" not in res.output
