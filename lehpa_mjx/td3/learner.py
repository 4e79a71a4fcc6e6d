"""TD3 training, PureJaxRL style: `make_train` builds pure `init` and `train_chunk`
functions over a vmapped Brax-API environment; `run_training` is the host loop
(progress bar, CSV log, orbax checkpoints, Ctrl-C and NaN handling).

One iteration = one step of every env: exploration action, env step, store the
transition with the TRUE next observation, reset the envs that are done (select
between the stepped and a fresh state), then K gradient updates.

The environment contract (Brax `brax.envs.base.Env`, unbatched; it is vmapped here):
`reset(rng) -> State`, `step(state, action) -> State`, flat `obs` of
`observation_size`, `done = 1` on termination or time limit, and
`info["truncation"] = 1` only on the time limit (absent: never truncates). `reset`
and `step` must return states of the same pytree structure and dtypes.

Devices: `make_train(env, config, mesh)` runs on the devices of a one-axis
`jax.sharding.Mesh` (default: a mesh of one device, the same code). The env
states and the replay data are split over the mesh on their leading axis;
parameters, optimiser states, normaliser, counters and key are replicated. The
math is fixed by `TD3Config.data_shards` alone: the envs and the buffer form that
many groups, each sampled with its own key (replay.py), and the mesh size must
divide it; so N devices compute what one device computes with the same config,
up to the order of floating-point sums. The loss is a mean over the whole batch,
so XLA all-reduces the gradients (and the normaliser's statistics) across devices.
"""

import csv
import dataclasses
import json
import math
import pathlib
import re
import sys
import time
from typing import Any, Callable, Mapping, NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp
import tqdm
from flax import struct
from jax.sharding import NamedSharding, PartitionSpec

from lehpa_mjx import config_util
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
                f"TD3Config.buffer_capacity ({self.buffer_capacity})")
        for name in ("num_envs", "batch_size", "buffer_capacity"):
            if getattr(self, name) % self.data_shards:
                raise ValueError(
                    f"TD3Config.{name} ({getattr(self, name)}) must be divisible by "
                    f"TD3Config.data_shards ({self.data_shards})")

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> "TD3Config":
        """A config from a mapping; an optional "preset" key names the base in PRESETS."""
        if not isinstance(values, Mapping):
            raise ValueError(f"TD3Config.from_dict needs a mapping, got {type(values).__name__}")
        values = dict(values)
        preset = values.pop("preset", None)
        if preset is not None and preset not in PRESETS:
            raise ValueError(f"TD3Config preset {preset!r} unknown; presets: {sorted(PRESETS)}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(
                f"unknown TD3Config key(s) {unknown}; valid keys: {sorted(known)} and 'preset'")
        base = PRESETS[preset] if preset is not None else cls()
        return dataclasses.replace(base, **values)

    def to_dict(self) -> dict:
        """JSON-ready dict (tuples as lists); `from_dict(to_dict())` round-trips."""
        return {k: list(v) if isinstance(v, tuple) else v
                for k, v in dataclasses.asdict(self).items()}


def _positive(v):
    return v > 0


_RULES = {  # field: (type, check, what a valid value is)
    "num_envs": (int, _positive, "an int >= 1"),
    "batch_size": (int, _positive, "an int >= 1"),
    "buffer_capacity": (int, _positive, "an int >= 1"),
    "actor_learning_rate": (float, lambda v: 0 < v < math.inf, "a finite float > 0"),
    "critic_learning_rate": (float, lambda v: 0 < v < math.inf, "a finite float > 0"),
    "gamma": (float, lambda v: 0 <= v < 1, "a float in [0, 1)"),
    "tau": (float, lambda v: 0 < v <= 1, "a float in (0, 1]"),
    "policy_delay": (int, _positive, "an int >= 1"),
    "target_noise": (float, lambda v: 0 <= v < math.inf, "a finite float >= 0"),
    "target_noise_clip": (float, lambda v: 0 <= v < math.inf, "a finite float >= 0"),
    "exploration_noise": (float, lambda v: 0 <= v < math.inf, "a finite float >= 0"),
    "grad_updates_per_step": (int, _positive, "an int >= 1"),
    "warmup_steps": (int, lambda v: v >= 0, "an int >= 0"),
    "actor_hidden": (tuple, lambda v: len(v) > 0 and min(v) > 0, "a non-empty tuple of ints >= 1"),
    "critic_hidden": (tuple, lambda v: len(v) > 0 and min(v) > 0, "a non-empty tuple of ints >= 1"),
    "action_scale": (float, lambda v: 0 < v < math.inf, "a finite float > 0"),
    "normalize_observations": (bool, lambda v: True, "a bool"),
    "mirror_actor": (bool, lambda v: True, "a bool"),
    "data_shards": (int, _positive, "an int >= 1"),
    "seed": (int, lambda v: v >= 0, "an int >= 0"),
}

PRESETS = {
    # SPEC section 6: 25 -> 512 -> 512 -> 4 actor, 512/512 critics.
    "paper": TD3Config(actor_hidden=(512, 512), critic_hidden=(512, 512)),
    # A few seconds on a CPU: plumbing checks, not learning.
    "smoke": TD3Config(num_envs=8, batch_size=32, buffer_capacity=4096, warmup_steps=64,
                       actor_hidden=(32, 32), critic_hidden=(32, 32)),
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


_ACC_KEYS = ("episodes", "return_sum", "length_sum", "terminations", "reward_sum",
             "critic_loss_sum", "q_sum", "critic_updates", "actor_loss_sum", "actor_updates")


def make_networks_for(observation_size: int, action_size: int, config: TD3Config,
                      mirror: Optional[tuple[Sequence[int], Sequence[int]]] = None) -> td3_networks.TD3Networks:
    """The config's networks; `mirror` (the env's `mirror_indices`) is used only, and
    needed, with `config.mirror_actor`."""
    if config.mirror_actor and mirror is None:
        raise ValueError("TD3Config.mirror_actor needs an env with a left-right mirror "
                         "(its mirror_indices)")
    return td3_networks.make_networks(
        observation_size, action_size, config.action_scale, config.actor_hidden,
        config.critic_hidden, config.normalize_observations,
        mirror if config.mirror_actor else None)


def _as_key(rng):
    """Accepts typed keys and raw uint32 PRNGKey arrays."""
    if jnp.issubdtype(rng.dtype, jax.dtypes.prng_key):
        return rng
    return jax.random.wrap_key_data(rng)


def _all_finite(tree) -> jax.Array:
    leaves = [x for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.inexact)]
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))


DATA_AXIS = "data"  # the axis of make_mesh's meshes


def make_mesh(num_devices: int = 1) -> jax.sharding.Mesh:
    """A one-axis mesh over the first `num_devices` devices of the default backend."""
    devices = jax.devices()
    if not 1 <= num_devices <= len(devices):
        raise ValueError(f"{num_devices} devices asked for; the {jax.default_backend()} backend "
                         f"has {len(devices)}")
    return jax.sharding.Mesh(np.asarray(devices[:num_devices]), (DATA_AXIS,))


def _state_sharding(abstract: TrainState, mesh: jax.sharding.Mesh) -> TrainState:
    """Env states and replay data split over the mesh on their leading axis; all else replicated."""
    replicated = NamedSharding(mesh, PartitionSpec())
    split = NamedSharding(mesh, PartitionSpec(mesh.axis_names[0]))
    sharding = jax.tree.map(lambda _: replicated, abstract)
    return sharding.replace(
        buffer=sharding.buffer.replace(data=jax.tree.map(lambda _: split, abstract.buffer.data)),
        env_state=jax.tree.map(lambda _: split, abstract.env_state),
        episode_return=split, episode_length=split)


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
            f"{mesh.size} devices: num_envs, batch_size and buffer_capacity are split over them")
    obs_size, action_size = env.observation_size, env.action_size
    if not isinstance(obs_size, int):
        raise ValueError(f"env.observation_size must be an int (flat obs), got {obs_size!r}")
    networks = make_networks_for(obs_size, action_size, config, getattr(env, "mirror_indices", None))
    losses = td3_losses.make_losses(
        networks, gamma=config.gamma, tau=config.tau, target_noise=config.target_noise,
        target_noise_clip=config.target_noise_clip)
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
            actor_params=actor_params, critic_params=critic_params,
            target_actor_params=jax.tree.map(jnp.copy, actor_params),
            target_critic_params=jax.tree.map(jnp.copy, critic_params),
            actor_opt_state=actor_opt.init(actor_params),
            critic_opt_state=critic_opt.init(critic_params),
            grad_updates=jnp.zeros((), jnp.int32))
        return TrainState(
            learner=learner, normalizer=td3_networks.normalizer_init(obs_size),
            buffer=replay.ReplayBuffer.create(config.buffer_capacity, obs_size, action_size,
                                              config.data_shards),
            env_state=reset_envs(jax.random.split(k_env, n)),
            episode_return=jnp.zeros((n,), jnp.float32),
            episode_length=jnp.zeros((n,), jnp.int32),
            iteration=jnp.zeros((), jnp.int32), rng=rng)

    def gradient_step(learner: LearnerState, normalizer, buffer, rng):
        """One critic update; actor and targets too on every policy_delay-th."""
        k_sample, k_noise = jax.random.split(rng)
        batch = buffer.sample(k_sample, config.batch_size)
        (critic_loss, aux), grads = jax.value_and_grad(losses.critic_loss, has_aux=True)(
            learner.critic_params, learner.target_actor_params, learner.target_critic_params,
            normalizer, batch, k_noise)
        updates, critic_opt_state = critic_opt.update(
            grads, learner.critic_opt_state, learner.critic_params)
        critic_params = optax.apply_updates(learner.critic_params, updates)
        grad_updates = learner.grad_updates + 1
        update_actor = grad_updates % config.policy_delay == 0

        def actor_and_targets(operand):
            actor_params, actor_opt_state, target_actor, target_critic = operand
            actor_loss, grads = jax.value_and_grad(losses.actor_loss)(
                actor_params, critic_params, normalizer, batch)
            updates, actor_opt_state = actor_opt.update(grads, actor_opt_state, actor_params)
            actor_params = optax.apply_updates(actor_params, updates)
            return (actor_params, actor_opt_state, losses.polyak(target_actor, actor_params),
                    losses.polyak(target_critic, critic_params)), actor_loss

        (actor_params, actor_opt_state, target_actor, target_critic), actor_loss = jax.lax.cond(
            update_actor, actor_and_targets, lambda operand: (operand, jnp.float32(0.0)),
            (learner.actor_params, learner.actor_opt_state, learner.target_actor_params,
             learner.target_critic_params))
        learner = LearnerState(
            actor_params=actor_params, critic_params=critic_params,
            target_actor_params=target_actor, target_critic_params=target_critic,
            actor_opt_state=actor_opt_state, critic_opt_state=critic_opt_state,
            grad_updates=grad_updates)
        stats = {"critic_loss_sum": critic_loss, "q_sum": aux["q_mean"],
                 "critic_updates": jnp.float32(1.0), "actor_loss_sum": actor_loss,
                 "actor_updates": update_actor.astype(jnp.float32)}
        return learner, stats

    def learn(learner, normalizer, buffer, iteration, rng):
        """K gradient steps after the warmup, none before."""
        def run(learner):
            learner, stats = jax.lax.scan(
                lambda lrn, key: gradient_step(lrn, normalizer, buffer, key),
                learner, jax.random.split(rng, config.grad_updates_per_step))
            return learner, jax.tree.map(jnp.sum, stats)

        def skip(learner):
            return learner, {k: jnp.float32(0.0) for k in
                             ("critic_loss_sum", "q_sum", "critic_updates", "actor_loss_sum",
                              "actor_updates")}

        return jax.lax.cond(iteration >= warmup_iterations, run, skip, learner)

    def explore(actor_params, normalizer, obs, iteration, rng):
        """Uniform random actions during warmup, then pi(s) + Gaussian noise, clipped."""
        k_noise, k_uniform = jax.random.split(rng)
        action = networks.policy(actor_params, normalizer, obs)
        noise = config.exploration_noise * a_max * jax.random.normal(k_noise, action.shape)
        noisy = jnp.clip(action + noise, -a_max, a_max)
        uniform = jax.random.uniform(k_uniform, action.shape, minval=-a_max, maxval=a_max)
        return jnp.where(iteration < warmup_iterations, uniform, noisy)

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
        buffer = ts.buffer.insert(replay.Transition(
            obs=obs, action=action, reward=reward, next_obs=stepped.obs, terminated=terminated))

        finished = done > 0.5
        episode_return = ts.episode_return + reward
        episode_length = ts.episode_length + 1
        env_state = jax.lax.cond(
            jnp.any(finished),
            lambda: _where_done(finished, reset_envs(jax.random.split(k_reset, n)), stepped),
            lambda: stepped)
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
            learner=learner, normalizer=normalizer, buffer=buffer, env_state=env_state,
            episode_return=jnp.where(finished, 0.0, episode_return),
            episode_length=jnp.where(finished, 0, episode_length),
            iteration=ts.iteration + 1, rng=rng)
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
            "nonfinite": ~(_all_finite((ts.learner, ts.normalizer)) & _all_finite(acc)),
        }
        return ts, metrics

    sharding = _state_sharding(jax.eval_shape(init, jax.random.key(0)), mesh)
    replicated = NamedSharding(mesh, PartitionSpec())
    return TD3(init=jax.jit(init, out_shardings=sharding),
               train_chunk=jax.jit(train_chunk, static_argnums=1, donate_argnums=0,
                                   in_shardings=(sharding,), out_shardings=(sharding, replicated)),
               init_fn=init, chunk_fn=train_chunk)


# --- checkpoints and policy export -----------------------------------------------
def _checkpoint_manager(directory: pathlib.Path, max_to_keep: int) -> ocp.CheckpointManager:
    options = ocp.CheckpointManagerOptions(
        max_to_keep=max_to_keep, create=True, enable_async_checkpointing=False)
    return ocp.CheckpointManager(directory.absolute(), options=options)


def _abstract_state(env, config: TD3Config, mesh: Optional[jax.sharding.Mesh] = None):
    """Shapes, dtypes and shardings of the TrainState: orbax restores onto them."""
    return jax.eval_shape(make_train(env, config, mesh).init, jax.random.key(config.seed))


class CheckpointError(ValueError):
    """A checkpoint that orbax cannot restore: corrupt or partial files."""


_REQUIRED_FILES = ("default/_METADATA", "default/manifest.ocdbt")  # of checkpoints/<step>/
_JSON_FILES = ("default/_METADATA", "_CHECKPOINT_METADATA", "default/_sharding",
               "default/array_metadatas/process_0")


def _bad_file(step_dir: pathlib.Path, err: BaseException) -> pathlib.Path:
    """The file of checkpoints/<step>/ that a failed restore points at: the one tensorstore
    names, else a missing or unparsable metadata file, else the step folder itself."""
    named = [pathlib.Path(m) for m in re.findall(r'local file "([^"]+)"', str(err))]
    named = [f for f in named if f.is_relative_to(step_dir.absolute()) and not f.is_dir()]
    if named:
        return named[-1]
    for name in _REQUIRED_FILES:
        if not (step_dir / name).is_file():
            return step_dir / name
    for name in _JSON_FILES:
        try:
            if (step_dir / name).is_file():
                json.loads((step_dir / name).read_text())
        except ValueError:
            return step_dir / name
    if isinstance(err, (KeyError, TypeError, ValueError)) and "tensorstore" not in str(err):
        return step_dir / "default" / "_METADATA"  # orbax read a tree it could not map
    return step_dir


def _restore(manager: ocp.CheckpointManager, step: int, abstract) -> TrainState:
    """manager.restore(step), or CheckpointError naming the step and the file."""
    try:
        return manager.restore(step, args=ocp.args.StandardRestore(abstract))
    except Exception as err:  # noqa: BLE001 (orbax and tensorstore raise many kinds)
        step_dir = pathlib.Path(manager.directory) / str(step)
        raise CheckpointError(f"checkpoint {step} is corrupt or partial: "
                              f"{_bad_file(step_dir, err)}: {_reason(err)}") from err


def _reason(err: BaseException) -> str:
    """One line of a restore error; of tensorstore's long chains, the status and last clause."""
    text = str(err).split(" [tensorstore_spec")[0].strip()
    if 'local file "' in text:  # 'DATA_LOSS: Error opening ... of local file "...": <what>'
        code, tail = text.split(":", 1)[0], text.rsplit('": ', 1)
        return f"{code}: {tail[1]}" if len(tail) == 2 else code
    return f"{type(err).__name__}: {(text.splitlines() or [''])[0][:200]}"


def restore_checkpoint(manager: ocp.CheckpointManager, abstract, step: Optional[int] = None,
                       set_aside: bool = False) -> tuple[TrainState, int]:
    """(state, step) of checkpoint `step`, or of the newest one that restores.

    A checkpoint that does not restore is CheckpointError where `step` names it; else one
    line on stderr names it and the next older is tried. `set_aside` (a resume, which
    saves again): the unreadable checkpoints and those newer than `step` are renamed
    <step>.corrupt or <step>.rolled_back, since orbax saves no step below its latest.
    """
    directory = pathlib.Path(manager.directory)
    steps = sorted(manager.all_steps(), reverse=True)
    if step is not None and step not in steps:
        raise FileNotFoundError(f"no checkpoint of step {step} in {directory}; saved steps: "
                                f"{sorted(steps)}")
    failed = []
    for candidate in ([step] if step is not None else steps):
        try:
            state = _restore(manager, candidate, abstract)
        except CheckpointError as err:
            if step is not None:
                raise
            print(f"warning: {err}; trying an older checkpoint", file=sys.stderr, flush=True)
            failed.append(candidate)
            continue
        newer = [s for s in steps if s > candidate and s not in failed]
        if set_aside:
            for s in failed + newer:
                suffix = "corrupt" if s in failed else "rolled_back"
                target = directory / f"{s}.{suffix}"
                while target.exists():
                    target = target.with_name(target.name + "_")
                (directory / str(s)).rename(target)
                print(f"moved checkpoint {s} to {target}", file=sys.stderr, flush=True)
            manager.reload()
        if failed:
            print(f"{'resuming from' if set_aside else 'using'} checkpoint {candidate}, the newest "
                  f"intact one in {directory}", file=sys.stderr, flush=True)
        return state, candidate
    if not steps:
        raise FileNotFoundError(f"no checkpoint in {directory}")
    raise CheckpointError(f"no intact checkpoint in {directory}: steps {sorted(failed)} are all "
                          f"corrupt or partial (see the lines above)")


def load_checkpoint(run_dir, env, config: TD3Config, step: Optional[int] = None,
                    mesh: Optional[jax.sharding.Mesh] = None) -> TrainState:
    """The train state saved at env step `step` (default: the newest that restores) of
    `run_dir`, sharded over `mesh` as make_train(env, config, mesh) shards it."""
    with _checkpoint_manager(pathlib.Path(run_dir) / "checkpoints", 1) as manager:
        return restore_checkpoint(manager, _abstract_state(env, config, mesh), step)[0]


def export_policy(path, train_state: TrainState) -> None:
    """Saves what the deterministic policy needs: actor parameters and normaliser."""
    tree = {"actor_params": train_state.learner.actor_params,
            "normalizer": train_state.normalizer}
    with ocp.Checkpointer(ocp.StandardCheckpointHandler()) as checkpointer:
        checkpointer.save(pathlib.Path(path).absolute(), args=ocp.args.StandardSave(tree),
                          force=True)


def load_policy(path, config: TD3Config, observation_size: int, action_size: int,
                mirror: Optional[td3_networks.Mirror] = None):
    """Returns (policy, params): jitted `policy(params, obs) -> action`, no noise."""
    networks = make_networks_for(observation_size, action_size, config, mirror)
    abstract = jax.eval_shape(lambda: {
        "actor_params": networks.init_actor(jax.random.key(0)),
        "normalizer": td3_networks.normalizer_init(observation_size)})
    with ocp.Checkpointer(ocp.StandardCheckpointHandler()) as checkpointer:
        params = checkpointer.restore(pathlib.Path(path).absolute(),
                                      args=ocp.args.StandardRestore(abstract))

    @jax.jit
    def policy(params, obs):
        return networks.policy(params["actor_params"], params["normalizer"], obs)

    return policy, params


# --- host loop ----------------------------------------------------------------------
LOG_COLUMNS = ("env_steps", "iteration", "grad_updates", "wall_time_s", "steps_per_s",
               "episodes", "episode_return", "episode_length", "termination_rate",
               "reward_mean", "critic_loss", "actor_loss", "q_mean")


class CsvLog:
    """CSV log flushed per row. With `keep_until_env_steps` (a resume), the rows of an
    existing file up to that env step are kept and later ones dropped; else a fresh file."""

    def __init__(self, path: pathlib.Path, columns, keep_until_env_steps: Optional[int] = None):
        self.path, self.columns = path, list(columns)
        rows = []
        if path.exists() and keep_until_env_steps is not None:
            with path.open(newline="") as f:
                rows = [r for r in csv.DictReader(f)
                        if int(float(r["env_steps"])) <= keep_until_env_steps]
        self.file = path.open("w", newline="")
        self.writer = csv.DictWriter(self.file, self.columns, extrasaction="ignore")
        self.writer.writeheader()
        self.writer.writerows(rows)
        self.file.flush()

    def write(self, row: Mapping[str, Any]) -> None:
        """One row; a non-finite number (a mean over no finished episode) is left empty."""
        self.writer.writerow({k: "" if isinstance(v, (float, np.floating)) and not math.isfinite(v) else v
                              for k, v in row.items()})
        self.file.flush()

    def close(self) -> None:
        self.file.close()


def _write_config(run_dir: pathlib.Path, config: TD3Config, resume: bool,
                  config_file: str = "config.json") -> None:
    path = run_dir / config_file
    if resume and path.exists():
        saved = TD3Config.from_dict(json.loads(path.read_text()))
        if saved != config:
            raise ValueError(f"resume with a config different from {path}: {saved} vs {config}")
    path.write_text(json.dumps(config.to_dict(), indent=2) + "\n")


def run_training(
    env,
    config: TD3Config,
    run_dir,
    total_env_steps: int,
    chunk_iterations: int = 100,
    *,
    checkpoint_every_chunks: int = 10,
    max_checkpoints: int = 3,
    eval_fn: Optional[Callable[[TrainState], Mapping[str, float]]] = None,
    eval_every_chunks: int = 10,
    log_fn: Optional[Callable[[dict, TrainState], None]] = None,
    resume: bool = False,
    resume_step: Optional[int] = None,
    progress: bool = True,
    config_file: str = "config.json",
    mesh: Optional[jax.sharding.Mesh] = None,
) -> TrainState:
    """Trains until `total_env_steps` (rounded up to whole chunks); returns the final state.

    Writes run_dir/config.json (the TD3Config; `config_file` renames it, e.g. when the
    caller keeps its own config.json there), log.csv (one row per chunk), eval.csv (if eval_fn),
    checkpoints/<env_steps>/ (orbax, the full TrainState) and policy/ (export_policy).
    `resume=True` continues exactly from the latest checkpoint (or starts fresh if none);
    from `resume_step` if given, else from the newest that restores (restore_checkpoint;
    unreadable and newer checkpoints are set aside, with one line on stderr each).
    Checkpoints and evals fall every `checkpoint_every_chunks` / `eval_every_chunks`
    chunks counted from the run's start, resumed or not. Ctrl-C saves a checkpoint and
    re-raises; a non-finite state stops with FloatingPointError without checkpointing it.
    `mesh`: the devices (make_train); a run may resume on another number of devices, as
    the math is fixed by the config.
    """
    run_dir = pathlib.Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    manager = _checkpoint_manager(run_dir / "checkpoints", max_checkpoints)
    if manager.latest_step() is not None and not resume:
        manager.close()
        raise ValueError(f"{run_dir} has checkpoints: pass resume=True or use a fresh run_dir")
    _write_config(run_dir, config, resume, config_file)
    td3 = make_train(env, config, mesh)
    if resume_step is not None and not resume:
        manager.close()
        raise ValueError("resume_step needs resume=True")
    if manager.latest_step() is not None or resume_step is not None:
        try:
            ts, _ = restore_checkpoint(manager, _abstract_state(env, config, mesh), resume_step,
                                       set_aside=True)
        except BaseException:
            manager.close()
            raise
    else:
        ts = td3.init(jax.random.key(config.seed))
    env_steps = start_env_steps = int(ts.iteration) * config.num_envs

    def save(ts):
        if any(x.is_deleted() for x in jax.tree.leaves(ts)):
            return  # donated to a chunk that did not finish: the last checkpoint stands
        if not bool(jax.device_get(_all_finite((ts.learner, ts.normalizer)))):
            return
        step = int(ts.iteration) * config.num_envs
        if step not in manager.all_steps():
            manager.save(step, args=ocp.args.StandardSave(ts))

    log = CsvLog(run_dir / "log.csv", LOG_COLUMNS, keep_until_env_steps=start_env_steps)
    eval_log = None
    bar = tqdm.tqdm(total=total_env_steps, initial=env_steps, unit="step", dynamic_ncols=True,
                    disable=not progress)
    # Chunks counted from the run's start, so that a resumed run keeps the checkpoint and
    # eval cadence of an uninterrupted one (a Ctrl-C checkpoint may fall between).
    chunk = int(ts.iteration) // chunk_iterations
    if start_env_steps:
        bar.write(f"resumed at env step {start_env_steps}: log.csv kept up to that step, "
                  f"later rows (if any) dropped")
    try:
        while env_steps < total_env_steps:
            start = time.perf_counter()
            ts, metrics = td3.train_chunk(ts, chunk_iterations)
            metrics = {k: v.item() for k, v in jax.device_get(metrics).items()}
            wall_time_s = time.perf_counter() - start
            if metrics.pop("nonfinite"):
                raise FloatingPointError(
                    f"non-finite parameters or metrics in the chunk ending at env step "
                    f"{int(metrics['iteration']) * config.num_envs}: {metrics}; last good "
                    f"checkpoint: {manager.latest_step()} in {run_dir / 'checkpoints'}")
            chunk += 1
            env_steps = int(metrics["iteration"]) * config.num_envs
            row = {"env_steps": env_steps, "wall_time_s": wall_time_s,
                   "steps_per_s": chunk_iterations * config.num_envs / wall_time_s, **metrics}
            log.write(row)
            bar.set_postfix(ret=f"{row['episode_return']:.3g}", len=f"{row['episode_length']:.3g}",
                            term=f"{row['termination_rate']:.2f}",
                            closs=f"{row['critic_loss']:.3g}", sps=f"{row['steps_per_s']:.0f}",
                            refresh=False)
            bar.update(chunk_iterations * config.num_envs)
            if log_fn is not None:
                log_fn(row, ts)
            if eval_fn is not None and chunk % eval_every_chunks == 0:
                result = {"env_steps": env_steps, **eval_fn(ts)}
                if eval_log is None:
                    eval_log = CsvLog(run_dir / "eval.csv", result, start_env_steps)
                eval_log.write(result)
            if chunk % checkpoint_every_chunks == 0:
                save(ts)
        save(ts)
        export_policy(run_dir / "policy", ts)
    except KeyboardInterrupt:
        save(ts)
        bar.write(f"interrupted: checkpoint {manager.latest_step()} in {run_dir / 'checkpoints'}")
        raise
    finally:
        bar.close()
        log.close()
        if eval_log is not None:
            eval_log.close()
        manager.close()
    return ts
