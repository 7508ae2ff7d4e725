"""Test configuration: the only place (besides entry points) that touches jax.config."""

import os
import shutil
import tempfile

import jax
import pytest

_CACHE = None


def pytest_configure(config):
    """One compilation cache for the test session, shared with the command-line and
    notebook subprocesses (they inherit the environment): many tests compile the same
    tiny-grid programs again (a new environment or trainer is a new closure), and a
    cached executable computes what a fresh compile does. A new folder per session,
    removed at its end, so every run starts cold (CI's time is what a fresh machine
    takes); one set by ``JAX_COMPILATION_CACHE_DIR`` is used and kept instead;
    ``JAXFLOW_TEST_XLA_CACHE=0`` turns it off."""
    global _CACHE
    if os.environ.get("JAXFLOW_TEST_XLA_CACHE") == "0":
        return
    if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
        _CACHE = tempfile.mkdtemp(prefix="jaxflow-tests-xla-")
        os.environ["JAX_COMPILATION_CACHE_DIR"] = _CACHE
    # Cache even quick compiles: the tiny grids compile in well under jax's 1 s floor.
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.2")
    jax.config.update(
        "jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"]
    )
    jax.config.update(
        "jax_persistent_cache_min_compile_time_secs",
        float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]),
    )


def pytest_unconfigure(config):
    if _CACHE is not None:
        shutil.rmtree(_CACHE, ignore_errors=True)


#: The longest test files, longest first (``--durations`` under two workers: the
#: small reproduce study ~300 s, the main job's runs ~300 s, the two-process run and
#: the trainer ~150 s each, ...), started in this order: with two worker processes
#: (pyproject's ``-n 2 --dist loadfile --no-loadscope-reorder``; xdist's default
#: would order files by their number of tests instead) a long file started last
#: leaves one core idle while it runs alone.
LONGEST_FIRST = (
    "test_reproduce.py",
    "test_drag_reduction.py",
    "test_distributed.py",
    "test_trainer.py",
    "test_gradient_runs.py",
    "04_gradient_baseline.ipynb",
    "test_tank_link.py",
    "test_bptt.py",
    "03_rl_results.ipynb",
    "test_bench_gpu.py",
)


def pytest_collection_modifyitems(config, items):
    rank = {name: k for k, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


@pytest.fixture
def x64():
    """Run one test in float64 (for gradient and symmetry checks), then switch back."""
    prev = jax.config.read("jax_enable_x64")
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", prev)
