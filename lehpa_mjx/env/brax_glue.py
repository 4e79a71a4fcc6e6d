"""Brax's agents on this env: `brax_training_env` (normalised actions, Brax's own time
limit) and `wrap_for_brax` (vmapped, auto-reset), and a shim that lets Brax 0.14's agents
run on jax 0.10 (`install_brax_jax_compat`)."""

import dataclasses
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.wrappers import training as brax_training

from lehpa_mjx.env.config import EnvConfig
from lehpa_mjx.env.env import ExoEnv
from lehpa_mjx.sim import physics


def _device_put_replicated(x, devices):
    """jax.device_put_replicated (removed from jax >= 0.10): a leading device axis,
    sharded over `devices` (the in-line definition of chex#440)."""
    mesh = jax.sharding.Mesh(np.asarray(devices), ("devices",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("devices"))
    return jax.tree.map(lambda a: jax.device_put(jnp.stack([jnp.asarray(a)] * len(devices)), sharding), x)


def install_brax_jax_compat() -> None:
    """Brax 0.14's agents (ppo, sac, apg) call jax.device_put_replicated, which
    jax 0.10 removed; define it (only where it is missing) so they run unchanged."""
    try:
        jax.device_put_replicated  # noqa: B018
    except AttributeError:
        jax.device_put_replicated = _device_put_replicated


def brax_training_env(config: EnvConfig = EnvConfig(), model: Optional[physics.CoupledModel] = None):
    """(env, episode_length) for Brax agents: `normalized_actions` on and the env's own
    time limit off, so that Brax's EpisodeWrapper (episode_length = the horizon in
    policy steps) sets `truncation = 1` at the limit rather than seeing the env's
    done there as a termination. Pass both to e.g. `brax.training.agents.ppo.train`.
    Also installs `install_brax_jax_compat`."""
    install_brax_jax_compat()
    config = dataclasses.replace(config, normalized_actions=True, time_limit=False)
    return ExoEnv(config, model), config.horizon_steps


def wrap_for_brax(env: ExoEnv, episode_length: Optional[int] = None):
    """`brax.envs.wrappers.training.wrap` with action_repeat=1 (vmapped, auto-reset)."""
    if env.config.time_limit:
        raise ValueError("wrap_for_brax needs EnvConfig.time_limit=False (see brax_training_env)")
    return brax_training.wrap(env, episode_length=episode_length or env.config.horizon_steps, action_repeat=1)
