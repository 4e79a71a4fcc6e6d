"""Circular replay buffer as a pytree (cf. rejax src/rejax/buffers.py).

The capacity is the leading dimension of the stored arrays (static); the insert
index and the fill level are jnp scalars, so the buffer lives inside jit and
inside the checkpointed train state with no Python-side counters.
"""

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Transition:
    """One transition per leading index; `next_obs` is the TRUE next observation."""

    obs: jax.Array  # (..., obs_size)
    action: jax.Array  # (..., action_size)
    reward: jax.Array  # (...,)
    next_obs: jax.Array  # (..., obs_size)
    terminated: jax.Array  # (...,) 1.0 on termination only, never on truncation


@struct.dataclass
class ReplayBuffer:
    data: Transition  # every leaf (capacity, ...)
    insert_index: jax.Array  # () int32, slot the next transition goes to
    size: jax.Array  # () int32, filled slots, <= capacity

    @property
    def capacity(self) -> int:
        return self.data.reward.shape[0]

    @classmethod
    def create(cls, capacity: int, observation_size: int, action_size: int) -> "ReplayBuffer":
        """An empty float32 buffer of `capacity` transitions."""
        f32 = jnp.float32
        data = Transition(
            obs=jnp.zeros((capacity, observation_size), f32),
            action=jnp.zeros((capacity, action_size), f32),
            reward=jnp.zeros((capacity,), f32),
            next_obs=jnp.zeros((capacity, observation_size), f32),
            terminated=jnp.zeros((capacity,), f32),
        )
        zero = jnp.zeros((), jnp.int32)
        return cls(data=data, insert_index=zero, size=zero)

    def insert(self, batch: Transition) -> "ReplayBuffer":
        """Writes a batch (leading dim n <= capacity), overwriting the oldest slots."""
        n = batch.reward.shape[0]
        if n > self.capacity:
            raise ValueError(f"batch of {n} transitions exceeds buffer capacity {self.capacity}")
        slots = (self.insert_index + jnp.arange(n, dtype=jnp.int32)) % self.capacity
        data = jax.tree.map(
            lambda stored, new: stored.at[slots].set(new.astype(stored.dtype)), self.data, batch
        )
        return self.replace(
            data=data,
            insert_index=(self.insert_index + n) % self.capacity,
            size=jnp.minimum(self.size + n, self.capacity),
        )

    def sample(self, rng: jax.Array, batch_size: int) -> Transition:
        """Uniform sample with replacement over the filled slots (needs size > 0)."""
        slots = jax.random.randint(rng, (batch_size,), 0, self.size)
        return jax.tree.map(lambda stored: stored[slots], self.data)
