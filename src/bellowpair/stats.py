"""The one percentile of the package: every "p50" and "p99" that a log, a summary or the
bench reports is :func:`percentile` of the same definition.

The definition is NumPy's default (``method="linear"``): the ``q``-th percentile of ``n``
sorted values is the linear interpolation between the values at ranks ``floor(h)`` and
``ceil(h)``, ``h = (n - 1) q / 100``.  It is exact at the ends (p0 is the minimum, p100 the
maximum) and, unlike a nearest rank, does not jump between neighbours as samples arrive.
"""

from __future__ import annotations

import numpy as np

__all__ = ["percentile", "percentiles"]


def percentile(values, q: float) -> float | None:
    """The ``q``-th percentile (``q`` in [0, 100]) of ``values``; ``None`` when there are none.

    Non-finite values are refused (``ValueError``): a timing or an error that is NaN is a bug
    upstream, not a sample.
    """
    out = percentiles(values, (q,))
    return None if out is None else out[0]


def percentiles(values, qs) -> tuple | None:
    """:func:`percentile` for several ``qs`` at once, as a tuple of floats."""
    a = np.asarray(list(values) if not isinstance(values, np.ndarray) else values, dtype=float)
    if a.size == 0:
        return None
    if not np.all(np.isfinite(a)):
        raise ValueError("percentile of non-finite values")
    q = np.asarray(qs, dtype=float)
    if np.any((q < 0) | (q > 100)) or not np.all(np.isfinite(q)):
        raise ValueError(f"percentile q = {qs!r} is not allowed: expected values in [0, 100]")
    return tuple(float(v) for v in np.percentile(a, q))
