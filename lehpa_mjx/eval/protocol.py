"""The walking-speed sweep of the paper's section IV, as one jitted, vmapped program.

At each speed the controllers start from the same state (phase 0 = right heel
strike, human and exo in the same pose), run `warmup_cycles` gait cycles, then
are measured over `cycles` cycles: RMS of each HEI component, Eq. (6), from the
HEI at every 2 kHz substep (`info["hei_sq_mean"]` of each policy step). The
window is rounded to whole policy steps (40 ms; under 1 % of 5 cycles). An
early termination anywhere in warm-up or window marks that speed as failed.

Controllers: passive (zero torque, the benchmark), oracle (privileged PD
tracking of the human's joint angles) and the policy under test (obs -> action).
The PD controllers share one vmapped batch over (controller, speed); passive
runs beside them in the same program.
"""

import dataclasses
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np

from lehpa_mjx import constants, env as env_lib


@dataclasses.dataclass
class SweepResult:
    """Host arrays; leading axes: controller (name order of `controllers`), speed."""

    controllers: tuple
    speeds_kmh: tuple
    rms: np.ndarray  # (n_controllers, n_speeds, 11)
    terminated: np.ndarray  # (n_controllers, n_speeds) bool
    phase: np.ndarray  # (n_speeds, n_steps) gait phase at each policy step's end
    measured: np.ndarray  # (n_speeds, n_steps) bool: step inside the measurement window
    hei: np.ndarray  # (n_controllers, n_speeds, n_steps, 11) HEI at each policy step's end
    exo_angles: np.ndarray  # (n_controllers, n_speeds, n_steps, 4) ACTION_JOINTS, rad
    human_angles: np.ndarray  # (n_speeds, n_steps, 4)


def steps_for(period_s: float, cycles: float, policy_dt_s: float) -> int:
    return int(round(cycles * period_s / policy_dt_s))


def run_sweep(policy_fn: Optional[Callable], env_config: env_lib.EnvConfig = env_lib.EnvConfig(),
              speeds_kmh=constants.EVAL_SPEEDS_KMH, cycles: int = constants.EVAL_CYCLES,
              warmup_cycles: int = 1, model=None) -> SweepResult:
    """Passive, oracle and (if given) `policy_fn(obs (25,)) -> action (4,)` at each speed."""
    pd_env = env_lib.ExoEnv(dataclasses.replace(env_config, control="pd", time_limit=False), model)
    passive_env = env_lib.ExoEnv(dataclasses.replace(env_config, control="passive", time_limit=False),
                                 pd_env.model)
    dt = pd_env.dt
    periods = np.array([constants.period_from_speed_kmh(v) for v in speeds_kmh])
    n_steps = max(steps_for(p, warmup_cycles + cycles, dt) for p in periods)
    start = np.array([steps_for(p, warmup_cycles, dt) for p in periods])
    stop = np.array([steps_for(p, warmup_cycles + cycles, dt) for p in periods])
    step_index = np.arange(1, n_steps + 1)
    measured = (step_index[None] > start[:, None]) & (step_index[None] <= stop[:, None])
    alive_window = step_index[None] <= stop[:, None]  # terminations count up to the window's end

    names = ["passive", "oracle"] + (["policy"] if policy_fn is not None else [])
    n_pd = len(names) - 1
    use_oracle = jnp.asarray(np.arange(n_pd) == 0)  # (n_pd,) first PD controller is the oracle

    def pd_action(state, is_oracle):
        oracle = pd_env.oracle_policy(state)
        if policy_fn is None:
            return oracle
        return jnp.where(is_oracle, oracle, jnp.asarray(policy_fn(state.obs), jnp.float32))

    def rollout(env, action_fn, state):
        def body(s, _):
            s = env.step(s, action_fn(s))
            joints = s.pipeline_state.physics.exo_qpos[env.joint_dof]
            human = env.model.human_angles(s.pipeline_state.physics)[env_lib.HUMAN_ANGLE_INDEX]
            return s, (s.info["hei_sq_mean"], s.obs[-len(constants.HEI_COMPONENTS):],
                       s.metrics["termination"], joints, human, s.pipeline_state.physics.time_s)
        return jax.lax.scan(body, state, None, length=n_steps)[1]

    @jax.jit
    def sweep():
        phase0 = jnp.zeros(len(periods))
        per = jnp.asarray(periods, jnp.float32)
        pd_states = jax.vmap(pd_env.reset_to)(phase0, per)  # (speed,)
        pd_states = jax.tree.map(lambda x: jnp.broadcast_to(x, (n_pd,) + x.shape), pd_states)
        pd_out = jax.vmap(lambda flag, states: jax.vmap(
            lambda s: rollout(pd_env, lambda st: pd_action(st, flag), s))(states))(use_oracle, pd_states)
        passive_states = jax.vmap(passive_env.reset_to)(phase0, per)
        passive_out = jax.vmap(lambda s: rollout(passive_env, passive_env.passive_policy, s))(passive_states)
        return jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), passive_out, pd_out)

    hei_sq, hei, term, joints, human, time_s = jax.tree.map(np.asarray, sweep())
    window = measured[None, :, :, None]
    rms = np.sqrt((hei_sq * window).sum(axis=2) / window.sum(axis=2))
    terminated = ((term > 0) & alive_window[None]).any(axis=2)
    phase = (time_s[0] / periods[:, None]) % 1.0
    return SweepResult(tuple(names), tuple(speeds_kmh), rms, terminated, phase, measured,
                       hei, joints, human[0])


def nominal_speed_index(speeds_kmh) -> int:
    """The speed closest to the self-selected 4 km/h of the paper (for the cycle figures)."""
    return int(np.argmin(np.abs(np.asarray(speeds_kmh) - 4.0)))


def fold_cycle(result: SweepResult, speed_index: int, values: np.ndarray):
    """Measured samples of one speed, sorted by gait phase: (phase (n,), values (n, ...))."""
    mask = result.measured[speed_index]
    order = np.argsort(result.phase[speed_index][mask])
    return result.phase[speed_index][mask][order], values[mask][order]

