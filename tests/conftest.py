"""Shared fixtures. Taichi is initialised once per test session: ``ti.init`` wipes every
allocation, so no test may call it again."""

import pathlib

import numpy as np
import pytest

RENDERS = pathlib.Path(__file__).parent / "renders"


@pytest.fixture(scope="session")
def ti_cpu():
    """The Taichi runtime on the CPU, shared by the whole session."""
    import taichi_garment as tg

    tg.ensure_init("cpu")
    return tg


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


@pytest.fixture(scope="session")
def renders_dir():
    RENDERS.mkdir(parents=True, exist_ok=True)
    return RENDERS
