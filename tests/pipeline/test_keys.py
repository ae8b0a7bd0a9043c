"""Keys are pinned: these golden values change only when the key rule (KEY_SCHEME) changes."""

import math

import pytest

from pipeline.keys import (CanonicalError, CodeIndex, canonical_json, code_changes, native_source_hash,
                           source_hash, stage_key)


def test_canonical_json_sorts_keys_and_keeps_float_repr():
    assert canonical_json({"b": 1, "a": [0.1, 2.0, (3, "x")], "c": None, "d": True}) == \
        '{"a":[0.1,2.0,[3,"x"]],"b":1,"c":null,"d":true}'


@pytest.mark.parametrize("bad", [math.nan, math.inf, {1, 2}, object()])
def test_canonical_json_refuses_values_without_a_canonical_form(bad):
    with pytest.raises(CanonicalError):
        canonical_json({"x": bad})


def test_stage_key_golden_value():
    key = stage_key("confidence", 1, {"stages/confidence.py": "0" * 64, "backends/scoring.py": "1" * 64},
                    {"tau1": 0.45}, {"features": "f" * 64}, ["a" * 64], {"numpy": "2.0.0", "zarr": "3.1.0"})
    assert key == GOLDEN_KEY


GOLDEN_KEY = "3a061f7d9b020683fd7f83197c5e1101498b1835269f01f73f3c70d65c23208c"


def test_stage_key_changes_with_each_part():
    base = dict(stage="s", version=1, code={"a.py": "x"}, params={"a": 1}, inputs={"u": "k"}, files=[],
                libraries={"numpy": "2.0"})
    k0 = stage_key(**base)
    for change in [dict(stage="t"), dict(version=2), dict(code={"a.py": "y"}), dict(code={"a.py": "x", "b.py": "z"}),
                   dict(params={"a": 2}), dict(inputs={"u": "j"}), dict(files=["h"]),
                   dict(libraries={"numpy": "2.1"}), dict(libraries={"numpy": "2.0", "torch": "2.13.0"})]:
        assert stage_key(**{**base, **change}) != k0, change
    assert stage_key(**{**base, "params": {"a": 1}}) == k0


def test_native_source_hash_ignores_comments_and_whitespace_not_code_or_strings():
    a = '#include <x.h>\n// header\nint f(int x) {  /* why */ return x + 1; }\nconst char* s = "a // b";\n'
    b = '#include <x.h>\n\nint f(int x) {\n    return x + 1;   // because\n}\nconst char* s = "a // b";\n'
    c = a.replace("x + 1", "x + 2")
    d = a.replace('"a // b"', '"a  // b"')
    assert native_source_hash(a) != native_source_hash(c)
    assert native_source_hash(a) != native_source_hash(d)
    # joining lines differs from splitting them only in line breaks: both fold to the same tokens
    assert native_source_hash(a.replace("/* why */", "/* a\nlonger\nwhy */")) == native_source_hash(a)


def _tree(root, files):
    for rel, text in files.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)


def test_closure_follows_imports_transitively_including_inside_functions(tmp_path):
    _tree(tmp_path, {
        "st/__init__.py": "",
        "st/one.py": "import numpy as np\nfrom lib import helper\ndef run():\n    from lib.deep import f\n    import torch\n",
        "lib/__init__.py": "",
        "lib/helper.py": "from .util import g\n",
        "lib/util.py": "def g():\n    return 1\n",
        "lib/deep.py": "from . import util\nimport cv2\n",
        "lib/unused.py": "x = 1\n",
        "ext/__init__.py": "",
        "ext/native.py": "NATIVE_SOURCES = ('csrc/k.cpp', 'csrc/k.h')\nNATIVE_FLAGS = ('-O3',)\n",
        "ext/csrc/k.cpp": "int k() { return 1; }\n",
        "ext/csrc/k.h": "int k();\n",
        "st/two.py": "import ext.native\n",
    })
    idx = CodeIndex(tmp_path, ("st", "lib", "ext"))
    c = idx.closure("st.one")
    assert sorted(c.code) == ["lib/__init__.py", "lib/deep.py", "lib/helper.py", "lib/util.py",
                              "st/__init__.py", "st/one.py"]
    assert {"numpy", "torch", "cv2"} <= c.third_party
    assert c.libraries({"numpy": "numpy", "cv2": "opencv-python-headless"}, ()) .keys() >= {"numpy"}
    two = idx.closure("st.two")
    assert sorted(two.code) == ["ext/__init__.py", "ext/csrc/k.cpp", "ext/csrc/k.h", "ext/native.py",
                                "ext/native.py#flags", "st/__init__.py", "st/two.py"]


def test_closure_memo_sees_edits_and_names_the_changed_file(tmp_path):
    _tree(tmp_path, {"st/__init__.py": "", "st/one.py": "from lib import a\n", "lib/__init__.py": "",
                     "lib/a.py": "X = 1  # one\n"})
    memo = tmp_path / "memo.json"
    first = CodeIndex(tmp_path, ("st", "lib"), memo)
    old = first.closure("st.one").code
    first.save()
    (tmp_path / "lib/a.py").write_text("X = 1  # a comment only, and longer\n")
    assert CodeIndex(tmp_path, ("st", "lib"), memo).closure("st.one").code == old
    (tmp_path / "lib/a.py").write_text("X = 2\n")
    new = CodeIndex(tmp_path, ("st", "lib"), memo).closure("st.one").code
    assert code_changes(old, new) == ["lib/a.py changed"]
    (tmp_path / "lib/b.py").write_text("Y = 1\n")
    (tmp_path / "lib/a.py").write_text("from lib import b\nX = 2\n")
    newer = CodeIndex(tmp_path, ("st", "lib"), memo).closure("st.one").code
    assert code_changes(new, newer) == ["lib/a.py changed", "lib/b.py added"]


def test_source_hash_ignores_comments_docstrings_and_formatting():
    a = 'def f(x):\n    """Doc."""\n    return x + 1  # why\n'
    b = '# header\ndef f( x ):\n    """Another doc."""\n\n    return (x + 1)\n'
    c = 'def f(x):\n    return x + 2\n'
    assert source_hash(a) == source_hash(b)
    assert source_hash(a) != source_hash(c)
    assert source_hash(a) == "d99a0c310135dc18d3479470e5b7b37f810ca72b1b4096e25c5aae1aa6eb93d8"  # CPython 3.11 AST
