"""What the policy observes: the 25 sensed signals (constants.OBSERVATION_NAMES, SI units),
what the sensors report of them under randomisation (offset, drift and white noise, the
HEI's in part proportional to |F|), the fixed scales of `EnvConfig.scale_observations`,
and the observation of several steps and the previous action (`stacked`)."""

import jax
import jax.numpy as jnp
import numpy as np

from lehpa_mjx.sim import constants, physics, randomize

# Fixed observation scales (`EnvConfig.scale_observations`): typical magnitudes in
# walking, so that scaled signals are O(1). Angles 0.5 rad, rates 5 rad/s; HEI by
# their Delta (the passive maximum's order of magnitude).
ANGLE_SCALE_RAD = 0.5
RATE_SCALE_RAD_PER_S = 5.0
# The privileged wearer-against-exo angle error's scale: the exo lags the wearer by a few degrees.
ANGLE_ERROR_SCALE_RAD = 0.1


def observation_scale(delta) -> np.ndarray:
    """Fixed scales of the 25 observations (`scale_observations`): obs / scale is O(1)."""
    exo = np.tile([ANGLE_SCALE_RAD, RATE_SCALE_RAD_PER_S], 7)
    return np.concatenate([exo, np.asarray(delta)]).astype(np.float32)


def true_observation(phys: physics.PhysicsState, hei) -> jax.Array:
    """The 25 signals as they are (SI units, unscaled): the exo's 7 (angle, rate) pairs, then the HEI."""
    return jnp.concatenate([physics.exo_joint_state(phys), hei]).astype(jnp.float32)


def reported(true_obs, variation: randomize.Variation, offset, rng) -> jax.Array:
    """What the sensors report (randomize's sensor model), unscaled: offset plus white noise,
    the HEI's in part proportional to |F|."""
    n_exo = randomize.N_OBS - len(constants.HEI_COMPONENTS)
    relative = jnp.concatenate([jnp.zeros(n_exo), variation.hei_noise_fraction * jnp.abs(true_obs[n_exo:])])
    std = variation.obs_noise_std + relative
    return true_obs + offset + std * jax.random.normal(rng, true_obs.shape)


def stacked(signals, earlier_obs, increment, observation_history: int, observe_previous_action: bool) -> jax.Array:
    """The observation (EnvConfig.observation_names) from this step's 25 signals, the
    observation before it (its newest frames become this one's older ones) and the
    action (rad) applied in the step."""
    parts = [signals]
    if observation_history > 1:
        parts.append(earlier_obs[: signals.shape[0] * (observation_history - 1)])
    if observe_previous_action:
        parts.append(increment)
    return jnp.concatenate(parts) if len(parts) > 1 else signals
