"""Circular replay buffer as a pytree (cf. rejax src/rejax/buffers.py).

The capacity is the leading dimension of the stored arrays (static); the insert
index and the fill level are jnp scalars, so the buffer lives inside jit and
inside the checkpointed train state with no Python-side counters.

With `shards` > 1 the capacity is split into that many equal blocks, one per
data shard: block s takes the s-th of `shards` equal parts of every inserted
batch (the s-th group of envs) and is sampled with its own key, so when the
stored arrays are split over devices on their leading axis (td3.learner with a
mesh) inserts and samples never leave a device. All blocks fill at the same
rate, so one insert index and fill level serve them all.
"""

from typing import Optional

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
    # The critic's privileged inputs at obs and next_obs (env.privileged_observation_size);
    # None without them.
    privileged: Optional[jax.Array] = None  # (..., privileged_size)
    next_privileged: Optional[jax.Array] = None  # (..., privileged_size)


@struct.dataclass
class ReplayBuffer:
    data: Transition  # every leaf (capacity, ...), `shards` blocks of shard_capacity
    insert_index: jax.Array  # () int32, slot (within each block) the next transition goes to
    size: jax.Array  # () int32, filled slots per block, <= shard_capacity
    shards: int = struct.field(pytree_node=False, default=1)

    @property
    def capacity(self) -> int:
        return self.data.reward.shape[0]

    @property
    def shard_capacity(self) -> int:
        return self.capacity // self.shards

    @classmethod
    def create(
        cls, capacity: int, observation_size: int, action_size: int, shards: int = 1, privileged_size: int = 0
    ) -> "ReplayBuffer":
        """An empty float32 buffer of `capacity` transitions in `shards` equal blocks."""
        if capacity % shards:
            raise ValueError(f"buffer capacity {capacity} is not divisible by {shards} shards")
        f32 = jnp.float32
        data = Transition(
            obs=jnp.zeros((capacity, observation_size), f32),
            action=jnp.zeros((capacity, action_size), f32),
            reward=jnp.zeros((capacity,), f32),
            next_obs=jnp.zeros((capacity, observation_size), f32),
            terminated=jnp.zeros((capacity,), f32),
            privileged=jnp.zeros((capacity, privileged_size), f32) if privileged_size else None,
            next_privileged=jnp.zeros((capacity, privileged_size), f32) if privileged_size else None,
        )
        zero = jnp.zeros((), jnp.int32)
        return cls(data=data, insert_index=zero, size=zero, shards=shards)

    def _blocks(self, x: jax.Array) -> jax.Array:
        """(shards * m, ...) -> (shards, m, ...): one row per shard."""
        return x.reshape((self.shards, -1) + x.shape[1:])

    def insert(self, batch: Transition) -> "ReplayBuffer":
        """Writes a batch (leading dim n <= capacity), overwriting the oldest slots; the
        s-th of `shards` equal parts of the batch goes to block s."""
        n = batch.reward.shape[0]
        if n > self.capacity:
            raise ValueError(f"batch of {n} transitions exceeds buffer capacity {self.capacity}")
        if n % self.shards:
            raise ValueError(f"batch of {n} transitions is not divisible by {self.shards} shards")
        per_shard, block = n // self.shards, self.shard_capacity
        slots = (self.insert_index + jnp.arange(per_shard, dtype=jnp.int32)) % block

        def put(stored, new):
            blocks = self._blocks(stored).at[:, slots].set(self._blocks(new.astype(stored.dtype)))
            return blocks.reshape(stored.shape)

        return self.replace(  # type: ignore[attr-defined]  # added by struct.dataclass
            data=jax.tree.map(put, self.data, batch),
            insert_index=(self.insert_index + per_shard) % block,
            size=jnp.minimum(self.size + per_shard, block),
        )

    def sample(self, rng: jax.Array, batch_size: int) -> Transition:
        """Uniform sample with replacement over the filled slots (needs size > 0):
        batch_size / shards from each block with its own key, concatenated in block order."""
        if batch_size % self.shards:
            raise ValueError(f"batch of {batch_size} is not divisible by {self.shards} shards")
        # One block samples with rng itself: the same draws as before there were shards.
        keys = jax.random.split(rng, self.shards) if self.shards > 1 else rng[None]
        slots = jax.vmap(lambda key: jax.random.randint(key, (batch_size // self.shards,), 0, self.size))(
            keys
        )  # (shards, batch / shards)

        def take(stored):
            # Per block (a batched gather), so XLA keeps each device's gather local; one
            # gather over the split axis would become masked gathers and an all-reduce.
            picked = jax.vmap(lambda block, i: block[i])(self._blocks(stored), slots)
            return picked.reshape((batch_size,) + stored.shape[1:])

        return jax.tree.map(take, self.data)
