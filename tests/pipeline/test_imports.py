"""What a cached `econsg run` and a query import: the stage graph loads every stage module for its
Params, so a heavy library imported at a stage module's top is paid by every command, cached or
not. Stages import them inside the functions that use them."""

import json
import subprocess
import sys
from pathlib import Path


ROOT = Path(__file__).resolve().parents[2]
HEAVY = ("torch", "cv2", "scipy", "open3d", "pycolmap", "matplotlib", "transformers", "sentence_transformers",
         "sklearn", "zarr")
STILL_HEAVY: tuple[str, ...] = ()  # stage modules allowed a heavy top-level import: none


def imported_after(code: str) -> list[str]:
    probe = f"import json, sys\n{code}\nprint(json.dumps(sorted({{m.split('.')[0] for m in sys.modules}})))"
    res = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout.strip().splitlines()[-1])


def test_cli_and_stage_modules_import_no_heavy_library():
    import econsg

    names = [n for n in econsg.ORDER if n not in STILL_HEAVY]
    mods = imported_after("import pipeline.cli, importlib\n" + "\n".join(f"importlib.import_module('stages.{n}')" for n in names))
    assert not set(mods) & set(HEAVY), sorted(set(mods) & set(HEAVY))


def test_minilm_encoder_does_not_import_sentence_transformers():
    mods = imported_after("from backends.text import MiniLMTextEncoder\nMiniLMTextEncoder().encode(['sofa'])")
    assert "transformers" in mods and "sentence_transformers" not in mods and "sklearn" not in mods


def test_the_one_shot_query_path_imports_neither_torch_nor_transformers():
    mods = imported_after("import pipeline.cli, apps.query, apps.view, semantic.light, backends.minilm_numpy")
    assert not set(mods) & {"torch", "transformers", "viser", "scipy", "cv2"}, sorted(set(mods) & {"torch", "transformers", "viser", "scipy", "cv2"})
