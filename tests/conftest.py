"""Shared test set-up."""

import os

import jax
import pytest

# Headless rendering (tests/test_render.py): mujoco picks its GL backend when it is
# first imported, which any test module may do first.
os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture
def key_reuse_checks():
    """JAX's key-reuse checker on for the test (STYLE.md); a module opts in with
    `pytestmark = pytest.mark.usefixtures("key_reuse_checks")`."""
    with jax.debug_key_reuse(True):
        yield
