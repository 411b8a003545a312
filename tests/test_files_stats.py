"""bellowpair.files (the atomic write) and bellowpair.stats (the percentile)."""

import os

import numpy as np
import pytest

from bellowpair.files import sha256_file, write_atomic
from bellowpair.stats import percentile, percentiles


def test_write_atomic_replaces_whole_and_leaves_no_temporary(tmp_path):
    target = tmp_path / "sub" / "table.json"
    write_atomic(target, "first\n")
    write_atomic(target, "second\n")
    assert target.read_text() == "second\n"
    assert sorted(os.listdir(target.parent)) == ["table.json"]
    write_atomic(target, b"\x00\x01")
    assert target.read_bytes() == b"\x00\x01"
    assert len(sha256_file(target)) == 64


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    target = tmp_path / "t.json"
    write_atomic(target, "old")

    def boom(*a):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError, match="disk full"):
        write_atomic(target, "new")
    assert target.read_text() == "old"
    assert os.listdir(tmp_path) == ["t.json"]


@pytest.mark.parametrize("n", [1, 2, 7, 100, 101])
def test_percentile_is_numpys_linear_definition(n):
    rng = np.random.default_rng(n)
    values = rng.exponential(size=n)
    for q in (0, 10, 50, 90, 99, 100):
        assert percentile(list(values), q) == pytest.approx(float(np.percentile(values, q)),
                                                             rel=0, abs=0)
    assert percentile(values, 0) == values.min() and percentile(values, 100) == values.max()


def test_percentile_interpolates_between_ranks_not_nearest():
    # Nearest rank would give 2.0 or 3.0; the linear definition gives 2.5.
    assert percentile([1.0, 2.0, 3.0, 4.0], 50) == 2.5
    assert percentiles([1.0, 2.0, 3.0, 4.0], (50, 100)) == (2.5, 4.0)


def test_percentile_of_nothing_is_none_and_bad_input_is_refused():
    assert percentile([], 50) is None
    with pytest.raises(ValueError, match="non-finite"):
        percentile([1.0, float("nan")], 50)
    with pytest.raises(ValueError, match=r"\[0, 100\]"):
        percentile([1.0], 101)


def test_read_json_is_strict_and_names_what_it_read(tmp_path):
    from bellowpair.files import read_json
    from bellowpair.model.errors import ParameterError

    good = tmp_path / "good.json"
    good.write_text('{"a": [1, 2.5]}')
    assert read_json(good, "table", ParameterError) == {"a": [1, 2.5]}
    cases = {"nan.json": ('{"a": NaN}', "NaN is not a number a table may hold"),
             "bad.json": ("{", "valid JSON"),
             "latin.json": (b"\xff\xfe", "a readable UTF-8 file")}
    for name, (content, message) in cases.items():
        path = tmp_path / name
        (path.write_bytes if isinstance(content, bytes) else path.write_text)(content)
        with pytest.raises(ParameterError, match=message) as info:
            read_json(path, "table", ParameterError)
        assert str(info.value).startswith(f"table = '{path}'")
    with pytest.raises(ParameterError, match="a readable UTF-8 file"):
        read_json(tmp_path / "missing.json", "table", ParameterError)
