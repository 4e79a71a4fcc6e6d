"""lehpa_mjx.bench.profile: a stage is timed inside its loop (not dropped, not hoisted),
and the loop body's kernels are counted from the optimized HLO."""

import jax
import jax.numpy as jnp
import numpy as np

from lehpa_mjx.bench import profile as bench_profile


def _loop(unroll):
    w = jnp.asarray(np.random.default_rng(0).normal(size=(8, 8)), jnp.float32)
    body = lambda c, _: (jnp.tanh(w @ c), None)
    return jax.jit(lambda x: jax.lax.scan(body, x, None, length=6, unroll=unroll)[0]).lower(jnp.ones(8)).compile()


def test_kernels_of_the_loop_body_are_counted_per_copy():
    once, thrice = (bench_profile.loop_body_kernels(_loop(k).as_text()) for k in (1, 3))
    assert once["total"] >= 1
    assert thrice["total"] >= 3 * once["total"] - 2  # three copies of the body (a remainder may fuse)


def test_held_inputs_stay_inside_the_loop():
    """The integrate stage solves with a matrix held fixed: without its feedback XLA would
    move the Cholesky factorisation out of the loop and leave a few kernels in it."""
    out = bench_profile.profile(num_envs=2, substeps=3, repeats=1, stages=("human", "integrate"), unrolls=())
    rows = {r["program"]: r for r in out["results"]}
    assert set(rows) == {"human", "integrate"}
    for row in rows.values():
        assert row["us_per_substep"] > 0 and row["kernels_per_substep"]["total"] >= 5, row
