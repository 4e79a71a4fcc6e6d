"""The rollouts a video shows: a controller and passive mode from the same start, every
0.5 ms substep's physics state and forces kept (EnvConfig.record_substep_physics), and the
running lambda (Eq. (9)) of the controller against passive mode."""

import dataclasses
from typing import Any, Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np

from lehpa_mjx import env as env_lib
from lehpa_mjx.eval import metrics
from lehpa_mjx.sim import constants, physics

# By name too: in Trajectory the field `physics` hides the module from the type checker.
from lehpa_mjx.sim.physics import SubstepInfo


@dataclasses.dataclass(frozen=True)
class Trajectory:
    """One controller's rollout, host arrays, one row per substep k (time k dt)."""

    name: str
    physics: physics.PhysicsState  # leading axis n + 1: the reset state, then after each substep
    info: SubstepInfo  # leading axis n: the forces that acted from state k to k + 1
    terminated: np.ndarray  # (n + 1,) bool: an early termination happened at or before k


def _rollout(env: env_lib.ExoEnv, action_fn: Callable, period_s: float, n_steps: int):
    """From right heel strike: substep states and infos, termination per policy step."""
    state = env.reset_to(0.0, period_s)

    def body(s, _):
        s = env.step(s, action_fn(s))
        return s, (s.info["physics_substeps"], s.info["substep_info"], s.metrics["termination"])

    _, (phys, info, term) = jax.lax.scan(body, state, None, length=n_steps)
    flat = lambda x: x.reshape((-1,) + x.shape[2:])
    phys = jax.tree.map(
        lambda first, rest: jnp.concatenate([first[None], flat(rest)]), state.pipeline_state.physics, phys
    )
    return phys, jax.tree.map(flat, info), term


def simulate(
    policy: str,
    policy_fn: Optional[Callable],
    env_config: env_lib.EnvConfig,
    period_s: float,
    n_substeps: int,
    model: Optional[physics.CoupledModel] = None,
):
    """(controller Trajectory, passive Trajectory, the controller's env) over at least
    `n_substeps`, both from the same start, in one jitted program.

    policy: "passive", "oracle" or "policy" (then `policy_fn(obs (n_obs,)) -> action (4,)`)."""
    record: dict[str, Any] = dict(time_limit=False, record_substep_physics=True)
    pd_env = env_lib.ExoEnv(dataclasses.replace(env_config, control="pd", **record), model)
    passive_env = env_lib.ExoEnv(dataclasses.replace(env_config, control="passive", **record), pd_env.model)
    substeps = env_config.substeps_per_step
    n_steps = -(-n_substeps // substeps)
    action_fn: Callable
    if policy == "oracle":
        action_fn = pd_env.oracle_policy
    elif policy == "policy":
        action_fn = lambda s: jnp.asarray(policy_fn(s.obs), jnp.float32)  # type: ignore[misc]  # given with "policy"
    elif policy != "passive":
        raise ValueError(f"policy={policy!r}; choose 'passive', 'oracle' or 'policy'")

    @jax.jit
    def run():
        passive = _rollout(passive_env, passive_env.passive_policy, period_s, n_steps)
        if policy == "passive":
            return passive, passive
        return _rollout(pd_env, action_fn, period_s, n_steps), passive

    def trajectory(name, out):
        phys, info, term = jax.tree.map(np.asarray, out)
        ended = np.concatenate([[False], np.repeat(np.cumsum(term) > 0, substeps)])
        return Trajectory(name, phys, info, ended)

    ours, passive = run()
    env = passive_env if policy == "passive" else pd_env
    return trajectory(policy, ours), trajectory("passive", passive), env


def running_global_ratio(hei, hei_passive, start: int, at) -> np.ndarray:
    """Running lambda at substeps `at` (>= start): Eq. (9) (left = right, Eq. (10)) of
    RMS(hei[start:k+1]) / RMS(hei_passive[start:k+1]) per component; nan where undefined."""
    at = np.asarray(at)
    cum = lambda h: np.cumsum(np.asarray(h[start:], np.float64) ** 2, axis=0)[at - start]
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.sqrt(cum(hei) / cum(hei_passive))  # (n_frames, 11); the 1 / n cancels
        lam = metrics.global_ratio(dict(zip(constants.HEI_COMPONENTS, ratio.T)))
    return np.where(np.isfinite(lam), lam, np.nan)
