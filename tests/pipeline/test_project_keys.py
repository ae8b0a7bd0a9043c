"""The caching rule on the project itself: which stages an edit makes stale (issue 10's targets).

Each case copies the project's code into a temporary folder, computes every stage's key for the
demo config there (in a fresh process, as `econsg status` would), edits one file, and computes
them again.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

KEYS = """
import json
from pipeline.runner import Session
s = Session("configs/demo.yaml", cache=__import__("pathlib").Path("cache"))
print(json.dumps({n: p.key for n, p in s.plan.items()}))
"""


@pytest.fixture(scope="module")
def project(tmp_path_factory) -> Path:
    dst = tmp_path_factory.mktemp("project") / "econsg"
    shutil.copytree(ROOT, dst, ignore=shutil.ignore_patterns(
        ".venv", ".git", "cache", "outputs", "build", "tests", "__pycache__", "*.egg-info", "docs"))
    return dst


def keys(project: Path) -> dict[str, str]:
    env = {**os.environ, "PYTHONPATH": str(project), "ECONSG_STAGES": "econsg"}
    res = subprocess.run([sys.executable, "-c", KEYS], cwd=project, env=env, capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout.strip().splitlines()[-1])


def descendants(names: str | tuple[str, ...]) -> set[str]:
    """The stages and those that read them with the demo's params (depth reads the dataset's
    depth there, so the CRR chain does not descend from splat_rgb)."""
    from pipeline.runner import Session

    session = Session(ROOT / "configs/demo.yaml", cache=ROOT / "cache")
    names = (names,) if isinstance(names, str) else names
    return {x for n in names for x in (n, *session.descendants(n))}


def stale_after(project: Path, rel: str, old: str, new: str) -> set[str]:
    path = project / rel
    text = path.read_text()
    assert old in text, f"{rel} no longer holds {old!r}: update this test"
    before = keys(project)
    try:
        path.write_text(text.replace(old, new, 1))
        after = keys(project)
    finally:
        path.write_text(text)
    return {n for n in before if before[n] != after[n]}


CASES = [
    # (file, a numeric constant, its edit, the stage whose descendants must go stale)
    ("gaussians/train.py", "eps=1e-15", "eps=1e-14", "splat_rgb"),
    ("gaussians/config.py", "lr_means_init: float = 1.6e-4", "lr_means_init: float = 1.7e-4", "splat_rgb"),
    ("backends/vlm_simulated.py", "confusion_top_k: int = 3", "confusion_top_k: int = 4", "features"),
    # depth's code holds the rasteriser too (its 'render' source), so it goes stale as well
    ("raster/csrc/rasterize.cpp", "constexpr int TILE = 16;", "constexpr int TILE = 16 + 0;", ("splat_rgb", "depth")),
]


@pytest.mark.parametrize("rel, old, new, first", CASES, ids=[c[0] for c in CASES])
def test_a_code_edit_makes_exactly_its_users_and_their_descendants_stale(project, rel, old, new, first):
    stale = stale_after(project, rel, old, new)
    assert stale == descendants(first), sorted(stale ^ descendants(first))
    assert not stale & {"ingest", "sfm"}
    if first == "splat_rgb":  # the CRR chain and the autoencoder read the capture's depth, not the fit
        assert not stale & {"depth", "features", "backproject", "vote", "prompt", "assign", "fuse", "autoencoder"}


@pytest.mark.parametrize("rel", [c[0] for c in CASES])
def test_a_comment_only_edit_makes_nothing_stale(project, rel):
    path = project / rel
    text = path.read_text()
    marker = "// a note for the reader\n" if rel.endswith(".cpp") else "# a note for the reader\n"
    lines = text.splitlines(keepends=True)
    # after the first line (a docstring or include), so the file's meaning cannot change
    edited = lines[0] + marker + "".join(lines[1:])
    before = keys(project)
    try:
        path.write_text(edited + ("\n" if not edited.endswith("\n") else ""))
        assert keys(project) == before
    finally:
        path.write_text(text)


def test_the_rasteriser_sources_reach_every_stage_that_rasterises():
    from pipeline.graph import Graph

    g = Graph.load("econsg")
    users = {n for n in g.names if "raster/csrc/rasterize.cpp" in g.closure(n).code}
    assert {"splat_rgb", "depth", "splat_semantic", "render"} <= users
    assert not users & {"ingest", "sfm", "features", "confidence"}


def test_readme_graph_is_the_graph_that_runs():
    from pipeline.graph import Graph

    text = (ROOT / "README.md").read_text()
    block = text.split("<!-- dag:begin -->", 1)[1].split("<!-- dag:end -->", 1)[0].strip()
    assert block == Graph.load("econsg").markdown(), "README's graph is stale: paste `econsg dag --markdown`"
