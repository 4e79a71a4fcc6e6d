"""TD3 training, PureJaxRL style: `make_train` builds pure `init` and `train_chunk`
functions over a vmapped Brax-API environment (the host loop that drives them is
lehpa_mjx.training; checkpoints are td3/checkpoint.py). One iteration = one step of
every env: exploration action, env step, store the transition with the TRUE next
observation, reset the envs that are done, then K gradient updates.
The env (Brax's `Env`, unbatched): `reset(rng)`, `step(state, action)`, flat `obs`,
`done = 1` on termination or time limit, `info["truncation"] = 1` only on the time limit;
with `privileged_observation_size` > 0, `info["privileged_obs"]` for the critics only
(asymmetric actor-critic, Pinto et al. 2018). Devices: `make_train(env, config, mesh)`
splits the env states and replay data over a one-axis mesh and replicates the rest; the
math is fixed by `TD3Config.data_shards` alone (each shard samples with its own key;
the mesh size divides it), so N devices compute what one computes, up to the order of
floating-point sums.
"""

import dataclasses
import math
from typing import Any, Callable, Mapping, NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from jax.sharding import NamedSharding, PartitionSpec

from lehpa_mjx.infra import config_util, jax_util
from lehpa_mjx.sim import constants
from lehpa_mjx.td3 import losses as td3_losses
from lehpa_mjx.td3 import networks as td3_networks
from lehpa_mjx.td3 import replay


# --- configuration -------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class TD3Config:
    """TD3 hyper-parameters; validated on construction (ValueError names the field)."""

    num_envs: int = 256
    batch_size: int = 256
    buffer_capacity: int = 1_000_000  # transitions
    actor_learning_rate: float = 3e-4
    critic_learning_rate: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.005  # Polyak rate of the target networks
    policy_delay: int = 2  # actor and targets updated every policy_delay-th critic update
    target_noise: float = 0.2  # target smoothing std, fraction of action_scale
    target_noise_clip: float = 0.5  # fraction of action_scale
    exploration_noise: float = 0.1  # Gaussian exploration std, fraction of action_scale
    grad_updates_per_step: int = 1  # K gradient updates per iteration (one step of all envs)
    warmup_steps: int = 10_000  # env transitions (all envs) with uniform random actions, no updates
    actor_hidden: tuple[int, ...] = (512, 512)
    critic_hidden: tuple[int, ...] = (512, 512)
    action_scale: float = constants.ACTION_SCALE_RAD  # a_max, actions in [-a_max, a_max]
    normalize_observations: bool = True
    # True: pi(s) = (f(s) + M f(M s)) / 2 with the env's left-right mirror M (networks.py):
    # the legs share one control law, and no seed can learn a lopsided one.
    mirror_actor: bool = False
    data_shards: int = 1  # env groups and replay blocks, each sampled with its own key
    seed: int = 0

    def __post_init__(self):
        config_util.check_fields(self, _RULES)
        if self.num_envs > self.buffer_capacity:
            raise ValueError(
                f"TD3Config.num_envs ({self.num_envs}) must not exceed "
                f"TD3Config.buffer_capacity ({self.buffer_capacity})"
            )
        for name in ("num_envs", "batch_size", "buffer_capacity"):
            if getattr(self, name) % self.data_shards:
                raise ValueError(
                    f"TD3Config.{name} ({getattr(self, name)}) must be divisible by "
                    f"TD3Config.data_shards ({self.data_shards})"
                )

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> "TD3Config":
        """The defaults are the paper's learner (docs/design.md, The learner); named variants are the JSON
        configs of experiments/configs."""
        return config_util.strict_from_dict(cls, values)

    def to_dict(self) -> dict:
        """JSON-ready dict (tuples as lists); `from_dict(to_dict())` round-trips."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}


def _positive(v):
    return v > 0


_RULES = {  # field: (check, what a valid value is); the types are the fields' own
    "num_envs": (_positive, "an int >= 1"),
    "batch_size": (_positive, "an int >= 1"),
    "buffer_capacity": (_positive, "an int >= 1"),
    "actor_learning_rate": (lambda v: 0 < v < math.inf, "a finite float > 0"),
    "critic_learning_rate": (lambda v: 0 < v < math.inf, "a finite float > 0"),
    "gamma": (lambda v: 0 <= v < 1, "a float in [0, 1)"),
    "tau": (lambda v: 0 < v <= 1, "a float in (0, 1]"),
    "policy_delay": (_positive, "an int >= 1"),
    "target_noise": (lambda v: 0 <= v < math.inf, "a finite float >= 0"),
    "target_noise_clip": (lambda v: 0 <= v < math.inf, "a finite float >= 0"),
    "exploration_noise": (lambda v: 0 <= v < math.inf, "a finite float >= 0"),
    "grad_updates_per_step": (_positive, "an int >= 1"),
    "warmup_steps": (lambda v: v >= 0, "an int >= 0"),
    "actor_hidden": (lambda v: len(v) > 0 and min(v) > 0, "a non-empty tuple of ints >= 1"),
    "critic_hidden": (lambda v: len(v) > 0 and min(v) > 0, "a non-empty tuple of ints >= 1"),
    "action_scale": (lambda v: 0 < v < math.inf, "a finite float > 0"),
    "data_shards": (_positive, "an int >= 1"),
    "seed": (lambda v: v >= 0, "an int >= 0"),
}


# --- state -------------------------------------------------------------------------
@struct.dataclass
class LearnerState:
    """Everything gradient updates change."""

    actor_params: Any
    critic_params: Any  # leaves with a leading axis of 2 (twin critics)
    target_actor_params: Any
    target_critic_params: Any
    actor_opt_state: Any
    critic_opt_state: Any
    grad_updates: jax.Array  # () int32, critic updates so far


@struct.dataclass
class TrainState:
    learner: LearnerState
    normalizer: td3_networks.NormalizerState
    buffer: replay.ReplayBuffer
    env_state: Any  # the env's State, every leaf (num_envs, ...)
    episode_return: jax.Array  # (num_envs,) return of the running episode so far
    episode_length: jax.Array  # (num_envs,) int32 steps of the running episode so far
    iteration: jax.Array  # () int32, iterations done; env steps = iteration * num_envs
    rng: jax.Array  # typed key


class TD3(NamedTuple):
    init: Callable  # (rng) -> TrainState, jitted, sharded over the mesh
    train_chunk: Callable  # (TrainState, num_iterations) -> (TrainState, metrics), jitted, donates
    init_fn: Callable  # the same two, not jitted: to vmap over seeds or wrap otherwise
    chunk_fn: Callable
    state_sharding: TrainState  # the NamedSharding of each leaf of one (unvmapped) TrainState


_ACC_KEYS = (
    "episodes",
    "return_sum",
    "length_sum",
    "terminations",
    "reward_sum",
    "critic_loss_sum",
    "q_sum",
    "critic_updates",
    "actor_loss_sum",
    "actor_updates",
)


def make_networks_for(
    observation_size: int,
    action_size: int,
    config: TD3Config,
    mirror: Optional[tuple[Sequence[int], Sequence[int]]] = None,
    privileged_size: int = 0,
) -> td3_networks.TD3Networks:
    """The config's networks; `mirror` (the env's `mirror_indices`) is used only, and
    needed, with `config.mirror_actor`; `privileged_size`: the critics' privileged inputs."""
    if config.mirror_actor and mirror is None:
        raise ValueError("TD3Config.mirror_actor needs an env with a left-right mirror (its mirror_indices)")
    return td3_networks.make_networks(
        observation_size,
        action_size,
        config.action_scale,
        config.actor_hidden,
        config.critic_hidden,
        config.normalize_observations,
        mirror if config.mirror_actor else None,
        privileged_size,
    )


def _as_key(rng):
    """Accepts typed keys and raw uint32 PRNGKey arrays."""
    if jnp.issubdtype(rng.dtype, jax.dtypes.prng_key):
        return rng
    return jax.random.wrap_key_data(rng)


DATA_AXIS = "data"  # the axis of make_mesh's meshes


def make_mesh(num_devices: int = 1) -> jax.sharding.Mesh:
    """A one-axis mesh over the first `num_devices` devices of the default backend."""
    devices = jax.devices()
    if not 1 <= num_devices <= len(devices):
        raise ValueError(f"{num_devices} devices asked for; the {jax.default_backend()} backend has {len(devices)}")
    return jax.sharding.Mesh(np.asarray(devices[:num_devices]), (DATA_AXIS,))


def state_sharding(abstract: TrainState, mesh: jax.sharding.Mesh) -> TrainState:
    """Env states and replay data split over the mesh on their leading axis; all else replicated."""
    replicated = NamedSharding(mesh, PartitionSpec())
    split = NamedSharding(mesh, PartitionSpec(mesh.axis_names[0]))
    sharding = jax.tree.map(lambda _: replicated, abstract)
    return sharding.replace(
        buffer=sharding.buffer.replace(data=jax.tree.map(lambda _: split, abstract.buffer.data)),
        env_state=jax.tree.map(lambda _: split, abstract.env_state),
        episode_return=split,
        episode_length=split,
    )


def _where_done(done, fresh, stepped):
    """Per env, the fresh state where done else the stepped one."""

    def pick(a, b):
        return jnp.where(done.reshape(done.shape + (1,) * (a.ndim - 1)), a, b)

    return jax.tree.map(pick, fresh, stepped)


def make_train(env, config: TD3Config, mesh: Optional[jax.sharding.Mesh] = None) -> TD3:
    """Pure TD3 `init` and `train_chunk` for a Brax-API env, jitted over the devices of
    a one-axis `mesh` (default: make_mesh(1)); see the module docstring."""
    if not isinstance(config, TD3Config):
        raise TypeError(f"config must be a TD3Config, got {type(config).__name__}")
    mesh = make_mesh(1) if mesh is None else mesh
    if len(mesh.axis_names) != 1:
        raise ValueError(f"the mesh must have one axis, got {mesh.axis_names}")
    if config.data_shards % mesh.size:
        raise ValueError(
            f"TD3Config.data_shards ({config.data_shards}) must be a multiple of the mesh's "
            f"{mesh.size} devices: num_envs, batch_size and buffer_capacity are split over them"
        )
    obs_size, action_size = env.observation_size, env.action_size
    if not isinstance(obs_size, int):
        raise ValueError(f"env.observation_size must be an int (flat obs), got {obs_size!r}")
    privileged_size = int(getattr(env, "privileged_observation_size", 0))
    networks = make_networks_for(obs_size, action_size, config, getattr(env, "mirror_indices", None), privileged_size)
    losses = td3_losses.make_losses(
        networks,
        gamma=config.gamma,
        tau=config.tau,
        target_noise=config.target_noise,
        target_noise_clip=config.target_noise_clip,
    )
    actor_opt = optax.adam(config.actor_learning_rate)
    critic_opt = optax.adam(config.critic_learning_rate)
    n, a_max = config.num_envs, config.action_scale
    warmup_iterations = -(-config.warmup_steps // n)  # ceil
    reset_envs, step_envs = jax.vmap(env.reset), jax.vmap(env.step)

    def init(rng) -> TrainState:
        rng, k_actor, k_critic, k_env = jax.random.split(_as_key(rng), 4)
        actor_params = networks.init_actor(k_actor)
        critic_params = networks.init_critic(k_critic)
        learner = LearnerState(
            actor_params=actor_params,
            critic_params=critic_params,
            target_actor_params=jax.tree.map(jnp.copy, actor_params),
            target_critic_params=jax.tree.map(jnp.copy, critic_params),
            actor_opt_state=actor_opt.init(actor_params),
            critic_opt_state=critic_opt.init(critic_params),
            grad_updates=jnp.zeros((), jnp.int32),
        )
        return TrainState(
            learner=learner,
            normalizer=td3_networks.normalizer_init(obs_size),
            buffer=replay.ReplayBuffer.create(
                config.buffer_capacity, obs_size, action_size, config.data_shards, privileged_size
            ),
            env_state=reset_envs(jax.random.split(k_env, n)),
            episode_return=jnp.zeros((n,), jnp.float32),
            episode_length=jnp.zeros((n,), jnp.int32),
            iteration=jnp.zeros((), jnp.int32),
            rng=rng,
        )

    def gradient_step(learner: LearnerState, normalizer, buffer, rng):
        """One critic update; actor and targets too on every policy_delay-th."""
        k_sample, k_noise = jax.random.split(rng)
        batch = buffer.sample(k_sample, config.batch_size)
        (critic_loss, aux), grads = jax.value_and_grad(losses.critic_loss, has_aux=True)(
            learner.critic_params, learner.target_actor_params, learner.target_critic_params, normalizer, batch, k_noise
        )
        updates, critic_opt_state = critic_opt.update(grads, learner.critic_opt_state, learner.critic_params)
        critic_params = optax.apply_updates(learner.critic_params, updates)
        grad_updates = learner.grad_updates + 1
        update_actor = grad_updates % config.policy_delay == 0

        def actor_and_targets(operand):
            actor_params, actor_opt_state, target_actor, target_critic = operand
            actor_loss, grads = jax.value_and_grad(losses.actor_loss)(actor_params, critic_params, normalizer, batch)
            updates, actor_opt_state = actor_opt.update(grads, actor_opt_state, actor_params)
            actor_params = optax.apply_updates(actor_params, updates)
            return (
                actor_params,
                actor_opt_state,
                losses.polyak(target_actor, actor_params),
                losses.polyak(target_critic, critic_params),
            ), actor_loss

        (actor_params, actor_opt_state, target_actor, target_critic), actor_loss = jax.lax.cond(
            update_actor,
            actor_and_targets,
            lambda operand: (operand, jnp.float32(0.0)),
            (learner.actor_params, learner.actor_opt_state, learner.target_actor_params, learner.target_critic_params),
        )
        learner = LearnerState(
            actor_params=actor_params,
            critic_params=critic_params,
            target_actor_params=target_actor,
            target_critic_params=target_critic,
            actor_opt_state=actor_opt_state,
            critic_opt_state=critic_opt_state,
            grad_updates=grad_updates,
        )
        stats = {
            "critic_loss_sum": critic_loss,
            "q_sum": aux["q_mean"],
            "critic_updates": jnp.float32(1.0),
            "actor_loss_sum": actor_loss,
            "actor_updates": update_actor.astype(jnp.float32),
        }
        return learner, stats

    def learn(learner, normalizer, buffer, iteration, rng):
        """K gradient steps after the warmup, none before."""

        def run(learner):
            learner, stats = jax.lax.scan(
                lambda lrn, key: gradient_step(lrn, normalizer, buffer, key),
                learner,
                jax.random.split(rng, config.grad_updates_per_step),
            )
            return learner, jax.tree.map(jnp.sum, stats)

        def skip(learner):
            return learner, {
                k: jnp.float32(0.0)
                for k in ("critic_loss_sum", "q_sum", "critic_updates", "actor_loss_sum", "actor_updates")
            }

        return jax.lax.cond(iteration >= warmup_iterations, run, skip, learner)

    def explore(actor_params, normalizer, obs, iteration, rng):
        """Uniform random actions during warmup, then pi(s) + Gaussian noise, clipped."""
        k_noise, k_uniform = jax.random.split(rng)
        action = networks.policy(actor_params, normalizer, obs)
        noise = config.exploration_noise * a_max * jax.random.normal(k_noise, action.shape)
        noisy = jnp.clip(action + noise, -a_max, a_max)
        uniform = jax.random.uniform(k_uniform, action.shape, minval=-a_max, maxval=a_max)
        return jnp.where(iteration < warmup_iterations, uniform, noisy)

    def privileged_of(env_state):  # (n, privileged_size); None without
        return env_state.info["privileged_obs"] if privileged_size else None

    def iteration_step(carry, _):
        ts, acc = carry
        rng, k_act, k_reset, k_learn = jax.random.split(ts.rng, 4)
        obs = ts.env_state.obs  # (n, obs_size)
        normalizer = ts.normalizer
        if config.normalize_observations:
            normalizer = td3_networks.normalizer_update(normalizer, obs)
        action = explore(ts.learner.actor_params, normalizer, obs, ts.iteration, k_act)
        stepped = step_envs(ts.env_state, action)
        reward = stepped.reward.astype(jnp.float32)
        done = stepped.done.astype(jnp.float32)
        truncation = stepped.info.get("truncation", jnp.zeros_like(done)).astype(jnp.float32)
        terminated = done * (1.0 - truncation)
        buffer = ts.buffer.insert(
            replay.Transition(
                obs=obs,
                action=action,
                reward=reward,
                next_obs=stepped.obs,
                terminated=terminated,
                privileged=privileged_of(ts.env_state),
                next_privileged=privileged_of(stepped),
            )
        )

        finished = done > 0.5
        episode_return = ts.episode_return + reward
        episode_length = ts.episode_length + 1
        env_state = jax.lax.cond(
            jnp.any(finished),
            lambda: _where_done(finished, reset_envs(jax.random.split(k_reset, n)), stepped),
            lambda: stepped,
        )
        learner, learn_stats = learn(ts.learner, normalizer, buffer, ts.iteration, k_learn)

        acc = dict(acc)
        acc["episodes"] += jnp.sum(finished.astype(jnp.float32))
        acc["return_sum"] += jnp.sum(jnp.where(finished, episode_return, 0.0))
        acc["length_sum"] += jnp.sum(jnp.where(finished, episode_length, 0)).astype(jnp.float32)
        acc["terminations"] += jnp.sum(terminated)
        acc["reward_sum"] += jnp.sum(reward)
        for k, v in learn_stats.items():
            acc[k] += v
        ts = TrainState(
            learner=learner,
            normalizer=normalizer,
            buffer=buffer,
            env_state=env_state,
            episode_return=jnp.where(finished, 0.0, episode_return),
            episode_length=jnp.where(finished, 0, episode_length),
            iteration=ts.iteration + 1,
            rng=rng,
        )
        return (ts, acc), None

    def train_chunk(ts: TrainState, num_iterations: int):
        acc = {k: jnp.float32(0.0) for k in _ACC_KEYS}
        (ts, acc), _ = jax.lax.scan(iteration_step, (ts, acc), None, length=num_iterations)

        def mean(total, count):
            return jnp.where(count > 0, total / jnp.maximum(count, 1.0), jnp.nan)

        metrics = {
            "episodes": acc["episodes"],
            "episode_return": mean(acc["return_sum"], acc["episodes"]),
            "episode_length": mean(acc["length_sum"], acc["episodes"]),
            "termination_rate": mean(acc["terminations"], acc["episodes"]),
            "reward_mean": acc["reward_sum"] / (num_iterations * n),
            "critic_loss": mean(acc["critic_loss_sum"], acc["critic_updates"]),
            "actor_loss": mean(acc["actor_loss_sum"], acc["actor_updates"]),
            "q_mean": mean(acc["q_sum"], acc["critic_updates"]),
            "grad_updates": ts.learner.grad_updates,
            "iteration": ts.iteration,
            # Sums are finite iff every term was: catches NaN rewards, losses, parameters.
            "nonfinite": ~(jax_util.all_finite((ts.learner, ts.normalizer)) & jax_util.all_finite(acc)),
        }
        return ts, metrics

    sharding = state_sharding(jax.eval_shape(init, jax.random.key(0)), mesh)
    replicated = NamedSharding(mesh, PartitionSpec())
    return TD3(
        init=jax.jit(init, out_shardings=sharding),
        train_chunk=jax.jit(
            train_chunk,
            static_argnums=1,
            donate_argnums=0,
            in_shardings=(sharding,),
            out_shardings=(sharding, replicated),
        ),
        init_fn=init,
        chunk_fn=train_chunk,
        state_sharding=sharding,
    )
