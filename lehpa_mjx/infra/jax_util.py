"""Small helpers on JAX pytrees that the env and the learner share."""

import jax
import jax.numpy as jnp


def all_finite(tree) -> jax.Array:
    """True where every float leaf of `tree` is finite (a scalar bool array, jittable)."""
    leaves = [x for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.inexact)]
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))
