"""The E2EDRL environment (docs/design.md, The control problem) with Brax's API: `reset(rng)`, `step(state, action)`.

One policy step (25 Hz) is `substeps_per_step` (80) physics substeps at 2 kHz: the 25
observed signals (constants.OBSERVATION_NAMES, SI units, at the step's end), 4 angle
increments as the action (the joint target is increment + exo joint angle), the
target's filter and the joint PD law every substep (Eq. (2)), the reward of Eq. (3)-(4),
early termination, and the time limit as a truncation (`done = 1` for both,
`info["truncation"] = 1` only for the time limit). The modules: config (`EnvConfig`, every
choice), rewards (Eq. (3)-(4), Delta), sensors (the observation), env (`ExoEnv`; built-in
policies `passive_policy`, zero increments, and `oracle_policy`, the wearer's true angle
`oracle_lookahead_s` ahead) and brax_glue (Brax's agents on it, `brax_training_env`).
"""

from lehpa_mjx.env.brax_glue import brax_training_env, install_brax_jax_compat, wrap_for_brax
from lehpa_mjx.env.config import (
    CONTROL_MODES,
    DELTA_KINDS,
    REWARD_HEI_MODES,
    TARGET_INTERPOLATIONS,
    EnvConfig,
    recorded_env_dict,
)
from lehpa_mjx.env.env import HUMAN_ANGLE_INDEX, PITCH_INDEX, EnvPipelineState, ExoEnv, delayed_targets
from lehpa_mjx.env.rewards import load_delta, local_rewards, reward
from lehpa_mjx.env.sensors import ANGLE_ERROR_SCALE_RAD, ANGLE_SCALE_RAD, RATE_SCALE_RAD_PER_S, observation_scale

__all__ = [
    "ANGLE_ERROR_SCALE_RAD",
    "ANGLE_SCALE_RAD",
    "CONTROL_MODES",
    "DELTA_KINDS",
    "HUMAN_ANGLE_INDEX",
    "PITCH_INDEX",
    "RATE_SCALE_RAD_PER_S",
    "REWARD_HEI_MODES",
    "TARGET_INTERPOLATIONS",
    "EnvConfig",
    "EnvPipelineState",
    "ExoEnv",
    "brax_training_env",
    "delayed_targets",
    "install_brax_jax_compat",
    "load_delta",
    "local_rewards",
    "observation_scale",
    "recorded_env_dict",
    "reward",
    "wrap_for_brax",
]
