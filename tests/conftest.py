"""Test configuration: float64 numerics, strict warnings (pyproject), shared fixtures."""

import os
import pathlib
import shutil
import tempfile

# Tests run in several pytest-xdist workers (pyproject addopts): on a GPU each worker must not grab
# most of the device's memory up front.
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

# One on-disk compilation cache per test run, shared by the xdist workers and by the processes the
# tests start (notebook kernels, CLI runs inherit the environment): a function compiled by one worker
# is loaded, not recompiled, by the next one that needs it.
_RUN = os.environ.get("PYTEST_XDIST_TESTRUNUID") or f"pid{os.getpid()}"
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(pathlib.Path(tempfile.gettempdir()) / f"jfusion-tests-jax-{_RUN}"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs", float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))

SHARED = pathlib.Path(os.environ.get("JFUSION_SHARED", pathlib.Path(__file__).resolve().parents[2] / "shared"))
DATA = SHARED / "data"


@pytest.fixture(scope="session")
def shared_data() -> pathlib.Path:
    """``../shared/data`` next to the checkout; tests that need it skip cleanly when it is absent."""
    if not DATA.is_dir():
        pytest.skip("../shared/data is not available")
    return DATA


def pytest_unconfigure(config):
    """The controller (not an xdist worker) removes the run's compilation cache."""
    if not hasattr(config, "workerinput"):
        shutil.rmtree(os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)
