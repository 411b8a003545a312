"""Shared fixtures.  Tests run against the project's editable install (make install): the
package from src/bellowpair/ with its subpackages mapped from model/, codegen/ and
firmware_host/, and the extension compiled from generated/ -- what users get."""

from pathlib import Path

import numpy as np
import pytest

from bellowpair.model import GAIN_PRESETS, Envelope, PhysicalParams

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def repo() -> Path:
    return REPO


@pytest.fixture(scope="session")
def phys() -> PhysicalParams:
    return PhysicalParams()


@pytest.fixture(scope="session")
def sim_gains():
    return GAIN_PRESETS["simulation"]


@pytest.fixture(scope="session")
def envelope(phys) -> Envelope:
    return Envelope.from_params(phys)


@pytest.fixture
def rng():
    return np.random.default_rng(20261212)
