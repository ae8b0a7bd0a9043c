"""Atomic writes from many threads of one process (Dask clients, in-process workers, viewer
callbacks): no shared temporary file, no lost rename, no leftovers; stale-temporary cleanup still
reads the writer's pid."""

import os
import subprocess
import sys
import threading

from pipeline.atomic import pid_of, token, write_atomic
from pipeline.store import Store


def test_threads_writing_one_file_never_collide(tmp_path):
    target = tmp_path / "published.json"
    errors, barrier = [], threading.Barrier(6)

    def writer(i):
        barrier.wait()
        try:
            for j in range(150):
                write_atomic(target, f"{i}-{j}")
        except BaseException as exc:  # reported below
            errors.append(exc)

    threads = [threading.Thread(target=writer, args=(i,)) for i in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors[:3]
    assert target.read_text().endswith("-149")
    assert [p.name for p in tmp_path.iterdir()] == ["published.json"]  # no temporary left behind


def test_a_failed_write_leaves_neither_file_nor_temporary(tmp_path):
    target = tmp_path / "x.bin"
    try:
        write_atomic(target, object())  # not bytes or text
    except TypeError:
        pass
    assert list(tmp_path.iterdir()) == []


def test_stale_temporaries_of_dead_writers_go_and_live_ones_stay(tmp_path):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True, check=True).stdout.strip()
    stage = tmp_path / "scene" / "stage"
    stage.mkdir(parents=True)
    mine = stage / f".tmp-abc-{token()}.zarr"
    gone = stage / f".tmp-abc-{dead}.0123456789.zarr"
    old_form = stage / f".tmp-abc-{dead}.zarr"  # a pid-only name from before
    for p in (mine, gone, old_form):
        p.mkdir()
    removed = Store(tmp_path, "scene").clean_stale_temporaries()
    assert sorted(removed) == sorted([gone, old_form])
    assert mine.exists()
    assert pid_of(token()) == os.getpid() and pid_of("nonsense") == -1
