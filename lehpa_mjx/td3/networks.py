"""TD3 networks (docs/design.md, The learner) and the running observation normaliser.

Actor: obs -> h ReLU -> h ReLU -> action_size tanh, times `action_scale`.
Critic (each of two): state -> h ReLU -> h (linear); action -> h (linear);
sum -> ReLU -> 1. The two critics are one `nn.vmap`-ed module whose parameters
carry a leading axis of size 2. Observations pass the normaliser before either
network, so raw observations go into the replay buffer.

With a `Mirror` (an env's left-right symmetry) the policy is mirror-equivariant by
construction: pi(s) = (f(s) + M_a f(M_s s)) / 2, one actor f applied to the state
and to its mirror image, so neither leg can learn a control the other lacks.
"""

import dataclasses
import functools
from typing import NamedTuple, Optional, Sequence, cast

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct


NUM_CRITICS = 2
NORMALIZED_OBS_CLIP = 10.0  # |normalised obs| is clipped to this
NORMALIZER_STD_MIN = 1e-6

# Full float32 matmuls: TF32 on GPUs hurts RL (mujoco_playground#86).
_dense = functools.partial(nn.Dense, precision=jax.lax.Precision.HIGHEST)


# --- observation normaliser --------------------------------------------------
@struct.dataclass
class NormalizerState:
    """Running mean and variance of observations (Chan et al. parallel update)."""

    count: jax.Array  # () float32, observations seen
    mean: jax.Array  # (obs_size,)
    summed_sq_dev: jax.Array  # (obs_size,), sum of squared deviations from the mean


def normalizer_init(observation_size: int) -> NormalizerState:
    """An empty normaliser; it is the identity until it has seen two observations."""
    zeros = jnp.zeros((observation_size,), jnp.float32)
    return NormalizerState(count=jnp.zeros((), jnp.float32), mean=zeros, summed_sq_dev=zeros)


def normalizer_update(state: NormalizerState, obs: jax.Array) -> NormalizerState:
    """Merges a batch of observations (batch, obs_size) into the running statistics."""
    obs = obs.reshape(-1, state.mean.shape[-1]).astype(jnp.float32)
    batch_count = jnp.float32(obs.shape[0])
    batch_mean = jnp.mean(obs, axis=0)
    batch_sq_dev = jnp.sum(jnp.square(obs - batch_mean), axis=0)
    count = state.count + batch_count
    delta = batch_mean - state.mean
    mean = state.mean + delta * batch_count / count
    summed_sq_dev = state.summed_sq_dev + batch_sq_dev + jnp.square(delta) * state.count * batch_count / count
    return NormalizerState(count=count, mean=mean, summed_sq_dev=summed_sq_dev)


def mean_and_std(state: NormalizerState) -> tuple[jax.Array, jax.Array]:
    """The mean and std that `normalize` applies: 0 and 1 before two samples."""
    var = jnp.where(state.count > 1.0, state.summed_sq_dev / jnp.maximum(state.count, 1.0), 1.0)
    std = jnp.maximum(jnp.sqrt(var), NORMALIZER_STD_MIN)
    mean = jnp.where(state.count > 1.0, state.mean, 0.0)
    return mean, std


def normalize(state: NormalizerState, obs: jax.Array) -> jax.Array:
    """(obs - mean) / std, clipped to +-NORMALIZED_OBS_CLIP; identity before two samples."""
    mean, std = mean_and_std(state)
    return jnp.clip((obs - mean) / std, -NORMALIZED_OBS_CLIP, NORMALIZED_OBS_CLIP)


class Mirror(NamedTuple):
    """A left-right symmetry: obs[..., observation_index] and action[..., action_index] are
    the mirror images of obs and action (index permutations that are their own inverse)."""

    observation_index: tuple[int, ...]
    action_index: tuple[int, ...]


def check_mirror(mirror: Mirror, observation_size: int, action_size: int) -> None:
    """ValueError unless both indices are self-inverse permutations of the right sizes."""
    for name, index, size in (
        ("observation_index", mirror.observation_index, observation_size),
        ("action_index", mirror.action_index, action_size),
    ):
        ints = all(isinstance(i, int) and not isinstance(i, bool) for i in index)
        if not (ints and sorted(index) == list(range(size)) and [index[i] for i in index] == list(range(size))):
            raise ValueError(f"Mirror.{name} must be a self-inverse permutation of range({size}), got {list(index)}")


# --- flax modules --------------------------------------------------------------
class Actor(nn.Module):
    """Deterministic policy: hidden ReLU layers, then tanh scaled to +-action_scale."""

    hidden: Sequence[int]
    action_size: int
    action_scale: float

    @nn.compact
    def __call__(self, obs):  # (batch, obs_size) -> (batch, action_size)
        x = obs
        for i, width in enumerate(self.hidden):
            x = nn.relu(_dense(width, name=f"hidden_{i}")(x))
        return self.action_scale * jnp.tanh(_dense(self.action_size, name="out")(x))


class Critic(nn.Module):
    """One Q network of the paper: the action joins the state branch at its last layer."""

    hidden: Sequence[int]

    @nn.compact
    def __call__(self, obs, action):  # (batch, obs_size), (batch, action_size) -> (batch,)
        x = obs
        for i, width in enumerate(self.hidden[:-1]):
            x = nn.relu(_dense(width, name=f"state_{i}")(x))
        x = _dense(self.hidden[-1], name=f"state_{len(self.hidden) - 1}")(x)  # linear
        x = x + _dense(self.hidden[-1], name="action")(action)  # linear
        return _dense(1, name="out")(nn.relu(x))[..., 0]


class TwinCritic(nn.Module):
    """Two independent critics; parameters have a leading axis of size NUM_CRITICS."""

    hidden: Sequence[int]

    @nn.compact
    def __call__(self, obs, action):  # -> (NUM_CRITICS, batch)
        critics = nn.vmap(
            Critic,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=0,
            axis_size=NUM_CRITICS,
        )
        return critics(self.hidden, name="critics")(obs, action)


# --- the pair, with the normaliser applied to inputs ---------------------------
@dataclasses.dataclass(frozen=True)
class TD3Networks:
    """Actor and twin critic with pure apply functions taking the normaliser state."""

    observation_size: int
    action_size: int
    action_scale: float
    actor_hidden: tuple[int, ...]
    critic_hidden: tuple[int, ...]
    normalize_observations: bool = True
    mirror: Optional[Mirror] = None  # set: the mirror-equivariant policy (module docstring)
    # > 0: an asymmetric critic, Q(normalised obs ++ privileged, a); the privileged inputs
    # (env.EnvConfig.privileged_critic) come scaled to O(1) and pass no normaliser.
    privileged_size: int = 0

    @property
    def actor(self) -> Actor:
        return Actor(self.actor_hidden, self.action_size, self.action_scale)

    @property
    def critic(self) -> TwinCritic:
        return TwinCritic(self.critic_hidden)

    def init_actor(self, rng: jax.Array):
        return self.actor.init(rng, jnp.zeros((1, self.observation_size), jnp.float32))

    def init_critic(self, rng: jax.Array):
        obs = jnp.zeros((1, self.observation_size + self.privileged_size), jnp.float32)
        action = jnp.zeros((1, self.action_size), jnp.float32)
        return self.critic.init(rng, obs, action)

    def _inputs(self, normalizer: NormalizerState, obs: jax.Array) -> jax.Array:
        return normalize(normalizer, obs) if self.normalize_observations else obs

    def policy(self, actor_params, normalizer: NormalizerState, obs: jax.Array) -> jax.Array:
        """Deterministic action in [-action_scale, action_scale]; (batch, action_size)."""
        # cast: without `mutable`, apply returns the output alone (not with the variables).
        action = cast(jax.Array, self.actor.apply(actor_params, self._inputs(normalizer, obs)))
        if self.mirror is None:
            return action
        obs_index, action_index = (jnp.asarray(i) for i in self.mirror)
        mirrored = cast(jax.Array, self.actor.apply(actor_params, self._inputs(normalizer, obs[..., obs_index])))
        return 0.5 * (action + mirrored[..., action_index])

    def q(self, critic_params, normalizer: NormalizerState, obs, action, privileged=None) -> jax.Array:
        """Both critics' values; (NUM_CRITICS, batch). `privileged` (batch, privileged_size)
        is needed, and used, only where privileged_size > 0."""
        inputs = self._inputs(normalizer, obs)
        if self.privileged_size:
            if privileged is None:
                raise ValueError(f"this critic takes {self.privileged_size} privileged inputs; none given")
            inputs = jnp.concatenate([inputs, privileged], axis=-1)
        return cast(jax.Array, self.critic.apply(critic_params, inputs, action))


def make_networks(
    observation_size: int,
    action_size: int,
    action_scale: float,
    actor_hidden: Sequence[int] = (512, 512),
    critic_hidden: Sequence[int] = (512, 512),
    normalize_observations: bool = True,
    mirror: Optional[tuple[Sequence[int], Sequence[int]]] = None,  # a Mirror or its two indices
    privileged_size: int = 0,
) -> TD3Networks:
    """Networks of the given widths (the paper's are 512/512); `mirror`: see TD3Networks."""
    if not actor_hidden or not critic_hidden:
        raise ValueError("actor_hidden and critic_hidden need at least one width")
    if mirror is not None:
        mirror = Mirror(*(tuple(int(i) for i in index) for index in mirror))
        check_mirror(mirror, observation_size, action_size)
    return TD3Networks(
        observation_size=int(observation_size),
        action_size=int(action_size),
        action_scale=float(action_scale),
        actor_hidden=tuple(int(w) for w in actor_hidden),
        critic_hidden=tuple(int(w) for w in critic_hidden),
        normalize_observations=bool(normalize_observations),
        mirror=mirror,
        privileged_size=int(privileged_size),
    )
