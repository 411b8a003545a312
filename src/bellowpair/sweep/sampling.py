"""The points of a sweep: every combination of the axes' lists (grid), or a seeded Latin
hypercube over their ranges (random).

A point is its index ``i`` in ``0 .. points - 1`` and one value per axis.  Both samplings
give point ``i`` without drawing the others (a chunk of a sweep on a worker computes only
its own points, and the same seed gives the same points on any scheduler):

- grid: ``i`` in mixed radix over the axes' lengths, the last axis fastest;
- random: a Latin hypercube.  Axis ``k``'s ``points`` strata are visited in a seeded
  permutation ``pi_k``; point ``i`` lies in stratum ``pi_k(i)`` at a seeded uniform offset
  ``u_ik`` within it: ``low + (pi_k(i) + u_ik) / points * (high - low)``.  A choice axis
  takes choice ``floor(pi_k(i) * n_choices / points)``: each choice on an equal share of
  the points.  The permutations and offsets come from
  ``numpy.random.default_rng([seed, k])`` (one stream per axis, so adding an axis keeps the
  others' values).
"""

from __future__ import annotations

import numpy as np

__all__ = ["point_values", "chunk_points"]


def _lhs_axis(spec, k: int):
    rng = np.random.default_rng([spec.seed, k])
    perm = rng.permutation(spec.points)
    offset = rng.random(spec.points)
    return perm, offset


def point_values(spec, indices) -> dict:
    """``{axis name: array of the points' values}`` for the points ``indices`` (ints in
    ``0 .. spec.points - 1``): floats for a number axis, strings for a choice axis."""
    idx = np.asarray(indices, dtype=np.int64)
    if idx.size and (idx.min() < 0 or idx.max() >= spec.points):
        raise IndexError(f"point indices must be in [0, {spec.points}), got "
                         f"[{idx.min()}, {idx.max()}]")
    out = {}
    if spec.sampling == "grid":
        rest = idx.copy()
        for axis in reversed(spec.axes):
            n = len(axis.values)
            pick = rest % n
            rest = rest // n
            values = np.array(axis.values, dtype=float if axis.numeric else object)
            out[axis.name] = values[pick]
        return {a.name: out[a.name] for a in spec.axes}
    for k, axis in enumerate(spec.axes):
        perm, offset = _lhs_axis(spec, k)
        stratum = perm[idx]
        if axis.numeric:
            low, high = axis.values
            out[axis.name] = low + (stratum + offset[idx]) / spec.points * (high - low)
        else:
            choices = np.array(axis.values, dtype=object)
            out[axis.name] = choices[(stratum * len(choices)) // spec.points]
    return out


def chunk_points(spec, chunk: int) -> np.ndarray:
    """The point indices of chunk ``chunk`` (``chunk_size`` consecutive indices; the last
    chunk may be shorter)."""
    lo = chunk * spec.chunk_size
    if not 0 <= lo < spec.points:
        raise IndexError(f"chunk {chunk} is not one of the spec's {spec.n_chunks} chunks")
    return np.arange(lo, min(lo + spec.chunk_size, spec.points), dtype=np.int64)
