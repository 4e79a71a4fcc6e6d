"""Shared test set-up."""

from lehpa_mjx.infra import runtime

# As every command does, before any test module imports jax or mujoco: quiet libraries,
# headless rendering (tests/test_render.py) and the compilation cache.
runtime.configure()

import jax  # noqa: E402
import pytest  # noqa: E402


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
