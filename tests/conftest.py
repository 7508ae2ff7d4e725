"""Test configuration: the only place (besides entry points) that touches jax.config."""

import jax
import pytest


@pytest.fixture
def x64():
    """Run one test in float64 (for gradient and symmetry checks), then switch back."""
    prev = jax.config.read("jax_enable_x64")
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", prev)
