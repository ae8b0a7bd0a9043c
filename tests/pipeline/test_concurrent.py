"""Stages side by side (`Session.run(jobs=N)`, `econsg run -j N`) and params that drop an edge
(`inputs_for`), on a diamond ingest -> (left, right) -> join."""

import builtins
import os
import signal
import threading

import numpy as np
import pytest

from pipeline.runner import RunError, Session
from pipeline.stage import InputError

from toy import make_diamond


@pytest.fixture
def diamond(tmp_path, monkeypatch):
    pkg = make_diamond(tmp_path / "pkgs")
    monkeypatch.setenv("ECONSG_STAGES", pkg)
    monkeypatch.setenv("ECONSG_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("ECONSG_OUTPUTS", str(tmp_path / "outputs"))

    def config(text: str = "") -> str:
        cfg = tmp_path / "diamond.yaml"
        cfg.write_text("name: diamond\nscene: {n: 4}\n" + text)
        return cfg

    return config


def test_independent_stages_run_side_by_side(diamond):
    # each side waits until the other has started: only a concurrent run lets both pass
    cfg = diamond("left: {wait_s: 20}\nright: {wait_s: 20}\n")
    result = Session(cfg).run(jobs=2)
    assert result.ran == ["ingest", "left", "right", "join"]  # the table keeps graph order
    assert np.array_equal(Session(cfg).open_latest("join").np("values"), np.arange(4) * 5)


def test_one_at_a_time_they_cannot_both_pass(diamond):
    cfg = diamond("left: {wait_s: 0.3}\nright: {wait_s: 0.3}\n")
    with pytest.raises(RunError, match="left: right did not start"):
        Session(cfg).run(jobs=1)


def test_a_failure_stops_new_starts_lets_the_running_finish_and_names_the_stage(diamond):
    cfg = diamond("left: {wait_s: 20}\nright: {wait_s: 20, fail: true}\n")
    with pytest.raises(RunError, match="right.fail: asked to fail") as info:
        Session(cfg).run(jobs=2)
    actions = {r.name: r.action for r in info.value.results}
    assert actions == {"ingest": "ran", "left": "ran", "right": "failed"}  # join never started
    s = Session(cfg)
    assert [st.state for st in s.status()] == ["fresh", "fresh", "missing", "missing"]


def test_interrupting_a_concurrent_run_stops_the_running_stages_and_writes_nothing_of_them(diamond):
    cfg = diamond("left: {steps: 600}\nright: {steps: 600}\n")  # 30 s each, unless interrupted
    events = builtins.__dict__.setdefault("_toy_diamond_events", {})
    events["left"] = threading.Event()

    def interrupt():  # Ctrl-C as the terminal sends it: a real SIGINT to this process
        if events["left"].wait(300):  # a bound for a stage that never starts, not a timing of the test
            os.kill(os.getpid(), signal.SIGINT)

    # Python's own handler, whatever this process inherited or an earlier test left (the suite
    # launched in the background by `.ci/run` failed this test twice with `_thread.interrupt_main`,
    # which only simulates a signal; the cause was not pinned down)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        threading.Thread(target=interrupt, daemon=True).start()
        with pytest.raises(KeyboardInterrupt):
            Session(cfg).run(jobs=2)
    finally:
        signal.signal(signal.SIGINT, previous)
    states = {st.name: st.state for st in Session(cfg).status()}
    # had the interruption not reached them, both would have run on to the end and been cached
    assert states == {"ingest": "fresh", "left": "missing", "right": "missing", "join": "missing"}
    quick = ["left.steps=2", "right.steps=2"]
    assert Session(cfg, quick).run(jobs=2).ran == ["left", "right", "join"]  # the cache is consistent


def test_a_dropped_edge_leaves_the_key_and_the_graph_and_fences_the_read(diamond):
    cfg = diamond("join: {use_right: false}\n")
    base = Session(cfg)
    assert base.plan["join"].inputs == ("left",)
    assert base.ancestors("join") == ["ingest", "left"]
    assert "join" not in base.descendants("right")
    other = Session(cfg, ["right.fail=true"])
    assert other.plan["right"].key != base.plan["right"].key
    assert other.plan["join"].key == base.plan["join"].key  # the right side is not read
    assert Session(cfg).run(until="join", jobs=2).ran == ["ingest", "left", "join"]
    both = Session(diamond(""))
    assert both.plan["join"].inputs == ("left", "right") and both.plan["join"].key != base.plan["join"].key


def test_reading_a_dropped_input_is_an_error_naming_both_stages(diamond, tmp_path):
    import importlib
    import os

    cfg = diamond("join: {use_right: false}\n")
    module = importlib.import_module(f"{os.environ['ECONSG_STAGES']}.join")
    s = Session(cfg)
    s.run(until="left")
    inputs = s._open_inputs("join")
    assert "right" not in inputs and "left" in inputs
    with pytest.raises(InputError, match="stage join read stage 'right'.*declares left"):
        module.run(module.Params(use_right=True), inputs, None)


def test_inputs_for_must_name_declared_inputs(diamond, tmp_path):
    import os

    src = tmp_path / "pkgs" / os.environ["ECONSG_STAGES"] / "join.py"
    src.write_text(src.read_text().replace('("left",)', '("left", "ingest")'))
    with pytest.raises(RunError, match=r"inputs_for\(\) returned \['ingest'\], which are not in its INPUTS"):
        Session(diamond("join: {use_right: false}\n"))


def test_a_failed_scene_does_not_cancel_the_next_one_on_the_same_display(diamond):
    from pipeline.progress import ProgressUI

    ui = ProgressUI(enabled=False)
    bad = diamond("left: {fail: true}\nright: {steps: 2}\n")
    with pytest.raises(RunError, match="left.fail"):
        Session(bad).run(jobs=1, ui=ui)
    good = diamond("right: {steps: 2}\n")
    assert Session(good).run(jobs=2, ui=ui).ran == ["left", "right", "join"]
