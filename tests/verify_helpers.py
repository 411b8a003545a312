"""The claims of one model, computed once per test process: the three-actuator model's
collection takes ~1.5 min (its co-contraction laws' Lyapunov identities), and two tests read
it (tests/verify/test_models.py, tests/test_models_end_to_end.py).  Those tests carry the
xdist group :data:`GROUP`, so ``make test`` runs them on one worker and it is computed once
there."""

from __future__ import annotations

import pytest

#: The xdist group of the tests that read the three-actuator model's claims.
GROUP = "three_on_one_axis_claims"
mark = pytest.mark.xdist_group(GROUP)


_CACHE: dict = {}


def collected(gains, model):
    """``collect(gains, model=model)`` (claims, tuning report), once per model file's bytes
    and gains in this process.  Read it, never change it."""
    from bellowpair.verify.report import collect

    key = (model.sha256, gains)
    if key not in _CACHE:
        _CACHE[key] = collect(gains, model=model)
    return _CACHE[key]
