"""sweep.sampling: a grid's every combination once, a seeded Latin hypercube, any point
computed without the others."""

import itertools

import numpy as np
import pytest

from bellowpair.sweep.sampling import chunk_points, point_values
from bellowpair.sweep.spec import load_spec


def _spec(tmp_path, text):
    path = tmp_path / "spec.toml"
    path.write_text(text)
    return load_spec(path)


GRID = ('[sweep]\nsampling = "grid"\nchunk_size = 5\n[axes]\nk_p = [1.0, 2.0, 4.0]\n'
        'force = ["F1", "F3"]\nm_factor = [0.9, 1.0, 1.1, 1.2]\n')
RANDOM = ('[sweep]\nsampling = "random"\npoints = {n}\nseed = {seed}\nchunk_size = 7\n'
          '[axes]\nk_p = [0.5, 8.0]\nalpha = [1.0, 25.0]\nforce = ["F1", "F2", "F3"]\n')


def test_a_grid_is_every_combination_once_the_last_axis_fastest(tmp_path):
    s = _spec(tmp_path, GRID)
    v = point_values(s, range(s.points))
    got = list(zip(v["k_p"], v["force"], v["m_factor"]))
    expected = list(itertools.product((1.0, 2.0, 4.0), ("F1", "F3"), (0.9, 1.0, 1.1, 1.2)))
    assert got == expected


def test_the_latin_hypercube_puts_one_point_in_every_stratum_of_every_axis(tmp_path):
    n = 500
    s = _spec(tmp_path, RANDOM.format(n=n, seed=3))
    v = point_values(s, range(n))
    for name, (low, high) in (("k_p", (0.5, 8.0)), ("alpha", (1.0, 25.0))):
        x = v[name]
        assert np.all((x >= low) & (x < high))
        strata = np.floor((x - low) / (high - low) * n).astype(int)
        assert sorted(strata) == list(range(n))
    counts = {c: int(np.sum(v["force"] == c)) for c in ("F1", "F2", "F3")}
    assert max(counts.values()) - min(counts.values()) <= 1
    # Not the same permutation on every axis (independent streams).
    assert not np.array_equal(np.argsort(v["k_p"]), np.argsort(v["alpha"]))


def test_the_same_seed_the_same_points_any_chunking(tmp_path):
    a = _spec(tmp_path, RANDOM.format(n=100, seed=1))
    b = _spec(tmp_path, RANDOM.format(n=100, seed=2))
    full = point_values(a, range(100))
    again = point_values(a, range(100))
    assert all(np.array_equal(full[k], again[k]) for k in full)
    assert not np.array_equal(full["k_p"], point_values(b, range(100))["k_p"])
    pieces = [point_values(a, chunk_points(a, c)) for c in range(a.n_chunks)]
    for name in full:
        assert np.array_equal(np.concatenate([p[name] for p in pieces]), full[name])


def test_chunks_cover_the_points_once(tmp_path):
    s = _spec(tmp_path, GRID)
    chunks = [chunk_points(s, c) for c in range(s.n_chunks)]
    assert s.n_chunks == 5 and [len(c) for c in chunks] == [5, 5, 5, 5, 4]
    assert np.array_equal(np.concatenate(chunks), np.arange(s.points))
    with pytest.raises(IndexError):
        chunk_points(s, 5)
    with pytest.raises(IndexError):
        point_values(s, [s.points])
