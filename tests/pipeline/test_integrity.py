"""Damaged artifacts: detected by status / verify, never read, moved aside and recomputed."""

import json
import os
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from pipeline import integrity
from pipeline.cli import app
from pipeline.runner import Session

from toy import make_package

runner = CliRunner()
EXPECTED_TOTAL = (0 + 1 + 2) * 2.0 * 6


@pytest.fixture
def toy(tmp_path, monkeypatch):
    pkg = make_package(tmp_path / "pkgs")
    cfg = tmp_path / "toy.yaml"
    cfg.write_text("name: toy\nscene:\n  n: 3\n")
    monkeypatch.setenv("ECONSG_STAGES", pkg)
    monkeypatch.setenv("ECONSG_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("ECONSG_OUTPUTS", str(tmp_path / "outputs"))
    Session(cfg).run()
    return dict(cfg=cfg, root=tmp_path)


def artifact(toy, stage: str) -> Path:
    s = Session(toy["cfg"])
    return s.store.artifact_path(stage, s.plan[stage].key)


# one chunk file and one array-metadata file per toy stage
CHUNK = {"ingest": "values/c/0", "double": "frames/c/1/0/0", "total": "total/c/0"}
ARRAY = {"ingest": "values", "double": "frames", "total": "total"}


def delete(path: Path) -> None:
    path.unlink()


def truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def corrupt_json(path: Path) -> None:
    path.write_text("{ this is not json")


def same_size_garbage(path: Path) -> None:
    path.write_bytes(b"#" * path.stat().st_size)


def flip(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x40
    path.write_bytes(bytes(data))


CHEAP_DAMAGES = [("chunk", delete, "missing"), ("chunk", truncate, "truncated"),
                 ("meta", corrupt_json, "metadata zarr.json"), ("meta", same_size_garbage, "does not parse"),
                 ("root", corrupt_json, "<root>"), ("manifest", delete, "no manifest.json")]


def target(toy, stage, where) -> Path:
    art = artifact(toy, stage)
    return art / {"chunk": CHUNK[stage], "meta": f"{ARRAY[stage]}/zarr.json", "root": "zarr.json",
                  "manifest": "manifest.json"}[where]


def check_healed(toy, stage):
    s = Session(toy["cfg"])
    assert [st.state for st in s.status()] == ["fresh"] * 3
    assert s.open_latest("total").attrs["total"] == pytest.approx(EXPECTED_TOTAL)
    assert s.open_latest("double").np("frames")[1].tolist() == [[2.0] * 3] * 2
    assert s.open_latest("ingest").np("values").tolist() == [0.0, 1.0, 2.0]
    aside = list(artifact(toy, stage).parent.glob(f".damaged-{s.plan[stage].key}-*.zarr"))
    assert len(aside) == 1  # kept, not deleted
    r = runner.invoke(app, ["verify", str(toy["cfg"])])
    assert r.exit_code == 0 and "3 artifacts checked, 0 damaged" in r.stdout


def test_manifest_lists_every_file_with_size_and_crc(toy):
    art = artifact(toy, "double")
    manifest = json.loads((art / "manifest.json").read_text())
    on_disk = {str(p.relative_to(art)) for p in art.rglob("*") if p.is_file()} - {"manifest.json"}
    assert set(manifest["files"]) == on_disk
    size, crc = manifest["files"]["frames/c/2/0/0"]
    data = (art / "frames/c/2/0/0").read_bytes()
    assert size == len(data) and crc == integrity.checksum(data)
    assert integrity.check(art, deep=True) == []


@pytest.mark.parametrize("stage", ["ingest", "double", "total"])
@pytest.mark.parametrize("where,damage,what", CHEAP_DAMAGES, ids=[f"{w}-{d.__name__}" for w, d, _ in CHEAP_DAMAGES])
def test_cheap_damage_is_shown_by_status_and_healed_by_run(toy, stage, where, damage, what):
    damage(target(toy, stage, where))
    r = runner.invoke(app, ["status", str(toy["cfg"])])
    assert r.exit_code == 0, r.output
    line = next(l for l in r.stdout.splitlines() if l.split() and l.split()[0] == stage)
    assert "damaged" in line and what in line, r.stdout
    if where in ("chunk", "meta"):
        assert ARRAY[stage] in line
    r = runner.invoke(app, ["show", str(toy["cfg"]), stage])
    assert r.exit_code == 1 and "damaged" in r.output and "Traceback" not in r.output
    r = runner.invoke(app, ["run", str(toy["cfg"])])
    assert r.exit_code == 0, r.output
    assert f"{stage}: artifact" in r.output and "is damaged" in r.output and "moved aside" in r.output
    ran = [l.split()[0] for l in r.stdout.splitlines() if l.split()[1:2] == ["ran"]]
    assert ran == [stage]  # the key is the same, so its descendants stay cached
    check_healed(toy, stage)


@pytest.mark.parametrize("stage", ["ingest", "double", "total"])
def test_flipped_byte_is_found_by_verify_which_names_array_and_chunk(toy, stage):
    flip(target(toy, stage, "chunk"))
    assert [st.state for st in Session(toy["cfg"]).status()] == ["fresh"] * 3  # sizes are right
    r = runner.invoke(app, ["verify", str(toy["cfg"]), stage, "--report-only"])
    assert r.exit_code == 1
    chunk = CHUNK[stage].split("/c/")[1].replace("/", ",")
    assert f"{ARRAY[stage]} (chunk {chunk} checksum mismatch)" in r.stdout
    r = runner.invoke(app, ["verify"])  # the whole cache
    assert r.exit_code == 1 and "1 damaged" in r.stdout and "moved aside" in r.stdout
    r = runner.invoke(app, ["run", str(toy["cfg"])])
    assert r.exit_code == 0, r.output
    check_healed(toy, stage)


def test_a_stage_reading_a_flipped_chunk_heals_its_input_and_runs_again(toy):
    flip(target(toy, "ingest", "chunk"))
    r = runner.invoke(app, ["run", str(toy["cfg"]), "--force", "double"])
    assert r.exit_code == 0, r.output
    assert "double: reading ingest failed" in r.output and "moved aside" in r.output
    check_healed(toy, "ingest")


def test_only_recomputes_a_damaged_input(toy):
    delete(target(toy, "ingest", "chunk"))
    r = runner.invoke(app, ["run", str(toy["cfg"]), "--only", "double", "--force", "double"])
    assert r.exit_code == 0, r.output
    assert "ingest: artifact" in r.output and "moved aside" in r.output
    check_healed(toy, "ingest")


def test_damage_in_a_published_file_is_healed_when_republished(toy):
    art = artifact(toy, "total")
    chunk = next(p for p in (art / "published__metrics.json" / "c").rglob("*") if p.is_file())
    flip(chunk)
    (toy["root"] / "outputs" / "toy" / "metrics.json").unlink()
    r = runner.invoke(app, ["run", str(toy["cfg"])])
    assert r.exit_code == 0, r.output
    assert "moved aside" in r.output
    assert json.loads((toy["root"] / "outputs" / "toy" / "metrics.json").read_text()) == {"total": EXPECTED_TOTAL}


def test_gc_deletes_damaged_copies(toy):
    delete(target(toy, "ingest", "chunk"))
    runner.invoke(app, ["run", str(toy["cfg"])])
    r = runner.invoke(app, ["gc"])
    assert r.exit_code == 0 and ".damaged-" in r.stdout
    assert not list(artifact(toy, "ingest").parent.glob(".damaged-*"))


def test_store_files_checks_an_artifact_through_a_zarr_store(toy):
    """The manifest logic runs on any zarr store: here a LocalStore, as an object store would."""
    from zarr.storage import LocalStore

    art = artifact(toy, "double")
    files = integrity.StoreFiles(LocalStore(str(art.parent)), prefix=art.name)
    assert set(files.sizes()) == set(integrity.LocalFiles(art).sizes())
    assert integrity.check(files, deep=True) == []
    flip(art / CHUNK["double"])
    assert [str(d) for d in integrity.check(files, deep=True)] == ["frames (chunk 1,0,0 checksum mismatch)"]
