"""The chunked runner behind the progress bars: same result as one long run, phase lines."""

import jax.numpy as jnp
import numpy as np
import pytest

from lehpa_mjx.infra import progress


def _counter(chunk):
    """state: next integer (2 rows); out: the chunk's integers, (2, chunk)."""

    def advance(state):
        values = state[:, None] + jnp.arange(chunk)[None]
        return state + chunk, {"values": values}

    return advance


def test_chunks_join_to_the_whole_run_cut_to_the_total(capsys):
    start = jnp.array([0, 100])
    state, out = progress.run_chunked(
        _counter(4), start, total=10, chunk=4, what="the counter", unit="step", axis=1, enabled=True
    )
    np.testing.assert_array_equal(out["values"], np.stack([np.arange(10), 100 + np.arange(10)]))
    np.testing.assert_array_equal(state, [12, 112])  # the last chunk ran past the total
    err = capsys.readouterr().err
    assert "compiling the counter..." in err and "compiled the counter in" in err


def test_quiet_when_disabled_and_bad_sizes_are_refused(capsys):
    _, out = progress.run_chunked(
        _counter(5), jnp.array([0, 0]), total=5, chunk=5, what="x", unit="step", axis=1, enabled=False
    )
    assert out["values"].shape == (2, 5)
    assert capsys.readouterr().err == ""
    with pytest.raises(ValueError, match="total=0"):
        progress.run_chunked(_counter(1), jnp.array([0, 0]), total=0, chunk=1, what="x", unit="step")
