"""The actor and its normaliser flattened into policy.bin's tensors, in BIN_ORDER, and the
layout that the manifest records (`PolicyLayout`: shapes, layers, action scale,
observations, mirror) from a training config alone."""

import re
from typing import Any, Mapping, NamedTuple, Optional, Union

import jax
import jax.numpy as jnp
import numpy as np

from lehpa_mjx import env as env_lib
from lehpa_mjx.sim import constants
from lehpa_mjx.td3 import networks as td3_networks
from lehpa_mjx.td3 import learner as td3_learner


NO_CLIP = float(np.finfo(np.float32).max)  # obs_clip of a policy without a normaliser


BIN_ORDER = "obs_mean, obs_std, obs_clip, then per layer in order: <layer>/kernel, <layer>/bias"


def _layer_names(params: Mapping[str, Any]) -> list[str]:
    hidden = sorted((k for k in params if re.fullmatch(r"hidden_\d+", k)), key=lambda k: int(k.split("_")[1]))
    if "out" not in params or set(params) != set(hidden) | {"out"}:
        raise ValueError(f"actor parameters must be hidden_<i> and out layers, got {sorted(params)}")
    return hidden + ["out"]


class PolicyLayout(NamedTuple):
    """Everything of an exported policy but the numbers in policy.bin."""

    shapes: list  # [(tensor name, shape)] in BIN_ORDER
    layers: list  # the manifest's layer objects
    action_scale_rad: float
    observation_names: tuple
    observation_units: tuple
    mirror: Optional[dict]  # {"observation_index", "action_index"}: the mirrored forward pass


def policy_layout(td3_config: td3_learner.TD3Config, env_config: Optional[Mapping[str, Any]] = None) -> PolicyLayout:
    """The PolicyLayout that a training config gives."""
    env_config = dict(env_config or {})
    obs_names, obs_units = constants.observation_layout(
        int(env_config.get("observation_history", 1)), bool(env_config.get("observe_previous_action", False))
    )
    mirror = (
        {
            "observation_index": list(constants.mirror_index(obs_names)),
            "action_index": list(constants.MIRROR_ACTION_INDEX),
        }
        if td3_config.mirror_actor
        else None
    )
    widths = [len(obs_names), *td3_config.actor_hidden, len(constants.ACTION_JOINTS)]
    names = [f"hidden_{i}" for i in range(len(td3_config.actor_hidden))] + ["out"]
    shapes: list[tuple[str, tuple[int, ...]]] = [
        ("obs_mean", (widths[0],)),
        ("obs_std", (widths[0],)),
        ("obs_clip", (1,)),
    ]
    layers = []
    for i, name in enumerate(names):
        shapes += [(f"{name}/kernel", (widths[i], widths[i + 1])), (f"{name}/bias", (widths[i + 1],))]
        layers.append(
            {
                "name": name,
                "kernel": f"{name}/kernel",
                "bias": f"{name}/bias",
                "in": widths[i],
                "out": widths[i + 1],
                "activation": "tanh" if name == "out" else "relu",
            }
        )
    # Network output times td3.action_scale is the env's action; with normalized_actions
    # the env multiplies that by pi/10 (env.py), so the exported action is in rad.
    action_scale = td3_config.action_scale * (
        constants.ACTION_SCALE_RAD if env_config.get("normalized_actions", False) else 1.0
    )
    return PolicyLayout(shapes, layers, float(action_scale), obs_names, obs_units, mirror)


def flatten_policy(
    actor_params, normalizer, td3_config: td3_learner.TD3Config, env_config: Optional[Mapping[str, Any]] = None
):
    """(tensors [(name, float32 array)] in BIN_ORDER, PolicyLayout).

    The normaliser is reduced to what it applies (td3.networks.normalize):
    obs_mean, obs_std, obs_clip. Without one it is the identity (0, 1, NO_CLIP), or
    the env's fixed scales where the run used `env.scale_observations`.
    """
    env_config = dict(env_config or {})
    params = actor_params["params"] if "params" in actor_params else actor_params
    names = _layer_names(params)
    layout = policy_layout(td3_config, env_config)
    obs_size = len(layout.observation_names)
    action_size = len(constants.ACTION_JOINTS)
    widths = [np.shape(params[n]["kernel"])[1] for n in names]
    in_size = np.shape(params[names[0]]["kernel"])[0]
    if in_size != obs_size or widths[-1] != action_size:
        raise ValueError(
            f"actor maps {in_size} -> {widths[-1]}; the exoskeleton policy of this "
            f"config maps {obs_size} observations to {action_size} actions"
        )
    if tuple(widths[:-1]) != tuple(td3_config.actor_hidden):
        raise ValueError(
            f"actor widths {widths[:-1]} differ from the config's actor_hidden "
            f"{list(td3_config.actor_hidden)}: wrong config.json?"
        )
    if env_config.get("scale_observations", False) and td3_config.normalize_observations:
        raise ValueError("config has env.scale_observations and td3.normalize_observations on")

    mean: Union[jax.Array, np.ndarray]  # jnp from the normaliser, else numpy
    std: Union[jax.Array, np.ndarray]
    if td3_config.normalize_observations:
        state = td3_networks.NormalizerState(
            count=jnp.asarray(normalizer["count"], jnp.float32),
            mean=jnp.asarray(normalizer["mean"], jnp.float32),
            summed_sq_dev=jnp.asarray(normalizer["summed_sq_dev"], jnp.float32),
        )
        mean, std = td3_networks.mean_and_std(state)  # what td3_networks.normalize applies
        clip = td3_networks.NORMALIZED_OBS_CLIP
    elif env_config.get("scale_observations", False):
        delta = env_lib.load_delta(env_config.get("delta", "measured"), env_config.get("delta_file") or None)
        mean, std, clip = np.zeros(obs_size), env_lib.observation_scale(delta), NO_CLIP
    else:
        mean, std, clip = np.zeros(obs_size), np.ones(obs_size), NO_CLIP
    f32 = lambda x: np.ascontiguousarray(np.asarray(x, np.float32))  # noqa: E731
    tensors = [("obs_mean", f32(mean)), ("obs_std", f32(std)), ("obs_clip", f32(clip))]  # (1,)
    for name in names:
        tensors += [(f"{name}/kernel", f32(params[name]["kernel"])), (f"{name}/bias", f32(params[name]["bias"]))]
    for (name, value), (_, shape) in zip(tensors, layout.shapes, strict=True):
        if value.shape != shape:
            raise ValueError(f"{name} has shape {value.shape}, the config gives {shape}")
        if not np.all(np.isfinite(value)):
            raise ValueError(f"non-finite values in {name}: refusing to export")
    return tensors, layout
