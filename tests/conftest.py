"""Shared fixtures. Taichi is initialised once per test session: ``ti.init`` wipes every
allocation, so no test may call it again."""

import os
import pathlib

import numpy as np
import pytest

RENDERS = pathlib.Path(__file__).parent / "renders"
ROOT = pathlib.Path(__file__).resolve().parents[1]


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


@pytest.fixture(scope="session")
def checkout_env():
    """Environment for a script run in a subprocess that imports this checkout's package,
    whatever else the interpreter has installed (a script's sys.path starts at its own
    folder, not at the working directory as with -m)."""
    return {**os.environ, "PYTHONPATH": os.pathsep.join(
        p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p)}
