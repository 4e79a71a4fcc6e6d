"""The reward of Eq. (3)-(4): each interface's local reward of its HEI components against
their Delta (Table 3's, or the measured one of this model, `load_delta`), weighted."""

import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from lehpa_mjx.env import config as config_lib
from lehpa_mjx.sim import constants


def load_delta(kind: str = "measured", path=None) -> np.ndarray:
    """Delta_ij (11,), constants.HEI_COMPONENTS order: "paper" (Table 3) or "measured"
    (`delta_measured` of models/delta_measured.json or of the JSON at `path`, 0.9 x the
    passive maximum of this model)."""
    if kind == "paper":
        return np.asarray(constants.PAPER_DELTA, np.float32)
    if kind != "measured":
        raise ValueError(f"delta={kind!r}; choose one of {config_lib.DELTA_KINDS}")
    path = pathlib.Path(path) if path else constants.DELTA_MEASURED_JSON
    hint = (
        f"`python -m lehpa_mjx.sim.passive --out DIR` writes DIR/{constants.DELTA_MEASURED_JSON.name} "
        f"(copy it to {constants.DELTA_MEASURED_JSON.parent}), or use delta='paper'"
    )
    if not path.is_file():
        raise FileNotFoundError(f"measured Delta: {path} not found; {hint}")
    try:
        measured = json.loads(path.read_text())["delta_measured"]
        values = np.asarray([float(measured[c]) for c in constants.HEI_COMPONENTS], np.float32)
    except (ValueError, KeyError, TypeError) as err:
        raise ValueError(
            f"measured Delta: {path} has no valid `delta_measured` with the 11 components "
            f"{constants.HEI_COMPONENTS} ({type(err).__name__}: {err}); {hint}"
        ) from err
    if not np.all(np.isfinite(values) & (values > 0)):
        raise ValueError(
            f"measured Delta: {path} `delta_measured` must be finite and > 0, "
            f"got {dict(zip(constants.HEI_COMPONENTS, values.tolist()))}"
        )
    return values


# Interface i of each HEI component j (Table 1), for the per-interface sums.
_INTERFACE_OF_COMPONENT = np.zeros(len(constants.HEI_COMPONENTS), np.int32)
for _i, _components in enumerate(constants.REWARD_COMPONENTS):
    _INTERFACE_OF_COMPONENT[list(_components)] = _i


def local_rewards(hei, delta) -> jax.Array:
    """r_i = exp(-sum_j k_ij (F_ij / Delta_ij)^2), Eq. (4); (..., 11) -> (..., 5)."""
    k = jnp.asarray(constants.REWARD_EXPONENT_WEIGHTS, jnp.float32)
    exponent = k * jnp.square(hei / jnp.asarray(delta, jnp.float32))  # (..., 11)
    one_hot = jnp.asarray(np.eye(len(constants.REWARD_WEIGHTS), dtype=np.float32)[_INTERFACE_OF_COMPONENT])
    return jnp.exp(-exponent @ one_hot)


def reward(hei, delta) -> jax.Array:
    """r = sum_i w_i r_i, Eq. (3); (..., 11) -> (...)."""
    return local_rewards(hei, delta) @ jnp.asarray(constants.REWARD_WEIGHTS, jnp.float32)
