"""Shared test set-up."""

import os

import jax
import pytest

# Headless rendering (tests/test_render.py): mujoco picks its GL backend when it is
# first imported, which any test module may do first.
os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture
def key_reuse_checks():
    """JAX's key-reuse checker on for the test (docs/contributing.md); a module opts in with
    `pytestmark = pytest.mark.usefixtures("key_reuse_checks")`."""
    with jax.debug_key_reuse(True):
        yield


@pytest.fixture
def no_key_reuse_checks():
    """The checker off, globally (the loop traces in its compile threads): vmap over seeds
    turns td3's lax.conds into selects that run both branches on the same key and keep
    one, which the checker reports as reuse though no kept result used a key twice."""
    was_on = jax.config.jax_debug_key_reuse
    jax.config.update("jax_debug_key_reuse", False)
    yield
    jax.config.update("jax_debug_key_reuse", was_on)
