"""Keys are pinned: these golden values change only when the key rule (KEY_SCHEME) changes."""

import math

import pytest

from pipeline.keys import CanonicalError, canonical_json, source_hash, stage_key


def test_canonical_json_sorts_keys_and_keeps_float_repr():
    assert canonical_json({"b": 1, "a": [0.1, 2.0, (3, "x")], "c": None, "d": True}) == \
        '{"a":[0.1,2.0,[3,"x"]],"b":1,"c":null,"d":true}'


@pytest.mark.parametrize("bad", [math.nan, math.inf, {1, 2}, object()])
def test_canonical_json_refuses_values_without_a_canonical_form(bad):
    with pytest.raises(CanonicalError):
        canonical_json({"x": bad})


def test_stage_key_golden_value():
    key = stage_key("confidence", 1, "0" * 64, {"tau1": 0.45}, {"features": "f" * 64}, ["a" * 64])
    assert key == "a771a976f495a3ee5b5ed58940c8e67cf5ccaa9c4350cb2a31ccaa49c9ebdbf7"


def test_stage_key_changes_with_each_part():
    base = dict(stage="s", version=1, source="x", params={"a": 1}, inputs={"u": "k"}, files=[])
    k0 = stage_key(**base)
    for change in [dict(stage="t"), dict(version=2), dict(source="y"), dict(params={"a": 2}),
                   dict(inputs={"u": "j"}), dict(files=["h"])]:
        assert stage_key(**{**base, **change}) != k0, change
    assert stage_key(**{**base, "params": {"a": 1}}) == k0


def test_source_hash_ignores_comments_docstrings_and_formatting():
    a = 'def f(x):\n    """Doc."""\n    return x + 1  # why\n'
    b = '# header\ndef f( x ):\n    """Another doc."""\n\n    return (x + 1)\n'
    c = 'def f(x):\n    return x + 2\n'
    assert source_hash(a) == source_hash(b)
    assert source_hash(a) != source_hash(c)
    assert source_hash(a) == "d99a0c310135dc18d3479470e5b7b37f810ca72b1b4096e25c5aae1aa6eb93d8"  # CPython 3.11 AST
