"""The walking-speed sweep of the paper's section IV, as one compiled, vmapped program
(run in chunks of policy steps, so that a progress bar can follow it).

At each speed the controllers start from the same state (phase 0 = right heel
strike, human and exo in the same pose), run `warmup_cycles` gait cycles, then
are measured over `cycles` cycles: RMS of each HEI component, Eq. (6), from the
HEI at every 2 kHz substep (`info["hei_sq_mean"]` of each policy step). The
window is rounded to whole policy steps (40 ms; under 1 % of 5 cycles). An
early termination anywhere in warm-up or window marks that speed as failed.
The sweep is the nominal condition (lehpa_mjx.robustness runs the others).
Controllers: passive (zero torque, the benchmark), oracle (privileged PD tracking of
the human's joint angles) and the policy under test (obs -> action), in one vmapped
batch over (controller, speed).
"""

import dataclasses
from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from lehpa_mjx.infra import compile_cache, progress as progress_lib
from lehpa_mjx import env as env_lib
from lehpa_mjx.sim import constants

# Policy steps per call of the sweep's compiled chunk (1.2 s of walking): the progress
# bar's grain. The last chunk may run past the window; those steps are dropped.
SWEEP_CHUNK_STEPS = 30


@dataclasses.dataclass
class SweepResult:
    """Host arrays; leading axes: controller (name order of `controllers`), speed."""

    controllers: tuple
    speeds_kmh: tuple
    rms: np.ndarray  # (n_controllers, n_speeds, 11)
    terminated: np.ndarray  # (n_controllers, n_speeds) bool
    phase: np.ndarray  # (n_speeds, n_steps) gait phase at each policy step's end
    measured: np.ndarray  # (n_speeds, n_steps) bool: step inside the measurement window
    hei: np.ndarray  # (n_controllers, n_speeds, n_steps * substeps, 11) HEI at every 2 kHz substep
    grf_n: np.ndarray  # (n_controllers, n_speeds, n_steps * substeps, 2) vertical GRF, right and left exo foot
    substep_phase: np.ndarray  # (n_speeds, n_steps * substeps) gait phase at each substep's start
    exo_angles: np.ndarray  # (n_controllers, n_speeds, n_steps, 4) ACTION_JOINTS, rad
    human_angles: np.ndarray  # (n_speeds, n_steps, 4)
    cycles: int  # gait cycles in each speed's measurement window


def steps_for(period_s: float, cycles: float, policy_dt_s: float) -> int:
    return int(round(cycles * period_s / policy_dt_s))


@dataclasses.dataclass(frozen=True)
class _Plan:
    """Step counts and masks shared by every controller of a sweep."""

    periods: np.ndarray  # (n_speeds,) s
    n_steps: int  # policy steps run at every speed (the slowest speed's warm-up + window)
    measured: np.ndarray  # (n_speeds, n_steps) bool: step inside the measurement window
    alive_window: np.ndarray  # (n_speeds, n_steps) bool: terminations count up to the window's end


def _plan(speeds_kmh, cycles: int, warmup_cycles: int, dt: float, stride_length_m: float) -> _Plan:
    """Speeds walk the wearer's stride: period = stride length / speed."""
    periods = np.array([constants.period_from_speed_kmh(v, stride_length_m) for v in speeds_kmh])
    n_steps = max(steps_for(p, warmup_cycles + cycles, dt) for p in periods)
    start = np.array([steps_for(p, warmup_cycles, dt) for p in periods])
    stop = np.array([steps_for(p, warmup_cycles + cycles, dt) for p in periods])
    step_index = np.arange(1, n_steps + 1)
    measured = (step_index[None] > start[:, None]) & (step_index[None] <= stop[:, None])
    return _Plan(periods, n_steps, measured, step_index[None] <= stop[:, None])


class _StepRecord(NamedTuple):
    """One policy step of a rollout (a leading step axis after the scan)."""

    hei_sq_mean: jax.Array  # (11,) mean over the step's substeps of HEI^2
    hei: jax.Array  # (substeps, 11) every substep's HEI if recorded, else (11,) at the step's end
    grf_n: jax.Array  # (substeps, 2) every substep's vertical GRF per foot if recorded, else (0,)
    termination: jax.Array  # ()
    exo_angles: jax.Array  # (4,) ACTION_JOINTS
    human_angles: jax.Array  # (4,)
    time_s: jax.Array  # ()


def _step_record(env, s) -> _StepRecord:
    """What the sweep keeps of the policy step that ended in env state `s`."""
    phys = s.pipeline_state.physics
    recorded = "hei_substeps" in s.info
    return _StepRecord(
        s.info["hei_sq_mean"],
        s.info["hei_substeps"] if recorded else s.obs[len(constants.EXO_SIGNALS) : len(constants.OBSERVATION_NAMES)],
        s.info["grf_substeps"] if recorded else jnp.zeros((0,)),
        s.metrics["termination"],
        phys.exo_qpos[env.joint_dof],
        env.human_angles(s.pipeline_state)[env_lib.HUMAN_ANGLE_INDEX],
        phys.time_s,
    )


def rollout(env, action_fn, state, n_steps: int) -> tuple:
    """(final state, _StepRecord with a leading step axis) of `n_steps` policy steps."""

    def body(s, _):
        s = env.step(s, action_fn(s))
        return s, _step_record(env, s)

    return jax.lax.scan(body, state, None, length=n_steps)


def _sweep_config(env_config, control, record_substep_hei):
    """The sweep's env: the nominal condition (no randomisation: exact, instant sensors,
    the default wearer and gait; lehpa_mjx.robustness runs the others), no time limit."""
    return dataclasses.replace(
        env_config, control=control, time_limit=False, randomization=None, record_substep_hei=record_substep_hei
    )


def _pd_env(env_config, model=None, record_substep_hei=False):
    return env_lib.ExoEnv(_sweep_config(env_config, "pd", record_substep_hei), model)


def _passive_env(env_config, model, record_substep_hei=False):
    """Passive mode on the same model as the PD controllers' env."""
    return env_lib.ExoEnv(_sweep_config(env_config, "passive", record_substep_hei), model)


def _start_states(env, plan: _Plan):
    """Phase 0 (right heel strike) at each speed's period: (n_speeds,) env states."""
    return jax.vmap(env.reset_to)(jnp.zeros(len(plan.periods)), jnp.asarray(plan.periods, jnp.float32))


def _rms_in_window(hei_sq, measured):
    """Eq. (6) over the window from per-step mean squares (..., n_steps, 11) and the
    window's mask (..., n_steps)."""
    window = measured[..., None]
    return ((hei_sq * window).sum(axis=-2) / window.sum(axis=-2)) ** 0.5  # numpy or jnp


def run_sweep(
    policy_fn: Optional[Callable],
    env_config: env_lib.EnvConfig = env_lib.EnvConfig(),
    speeds_kmh=constants.EVAL_SPEEDS_KMH,
    cycles: int = constants.EVAL_CYCLES,
    warmup_cycles: int = 1,
    model=None,
    progress: bool = False,
    policy_key: Optional[str] = None,
) -> SweepResult:
    """Passive, oracle and (if given) `policy_fn(obs (n_obs,)) -> action (4,)` at each speed;
    `progress`: a compile line and a bar over the policy steps (on stderr); `policy_key`:
    names policy_fn and all it closes over (an export manifest's hash), so that the sweep's
    traced program is kept (lehpa_mjx.infra.compile_cache) as passive/oracle's is."""
    pd_env = _pd_env(env_config, model, record_substep_hei=True)
    passive_env = _passive_env(env_config, pd_env.model, record_substep_hei=True)
    plan = _plan(speeds_kmh, cycles, warmup_cycles, pd_env.dt, pd_env.model.wearer.stride_length_m)

    names = ["passive", "oracle"] + (["policy"] if policy_fn is not None else [])
    n_pd = len(names) - 1
    use_oracle = jnp.asarray(np.arange(n_pd) == 0)  # (n_pd,) first PD controller is the oracle

    def pd_action(state, is_oracle):
        oracle = pd_env.oracle_policy(state)
        if policy_fn is None:
            return oracle
        return jnp.where(is_oracle, oracle, jnp.asarray(policy_fn(state.obs), jnp.float32))

    def start():
        pd_states = _start_states(pd_env, plan)  # (speed,)
        pd_states = jax.tree.map(lambda x: jnp.broadcast_to(x, (n_pd,) + x.shape), pd_states)
        return pd_states, _start_states(passive_env, plan)

    def advance(states):  # SWEEP_CHUNK_STEPS policy steps of every controller at every speed
        pd_states, passive_states = states
        pd_states, pd_out = jax.vmap(
            lambda flag, st: jax.vmap(lambda s: rollout(pd_env, lambda x: pd_action(x, flag), s, SWEEP_CHUNK_STEPS))(st)
        )(use_oracle, pd_states)
        passive_states, passive_out = jax.vmap(
            lambda s: rollout(passive_env, passive_env.passive_policy, s, SWEEP_CHUNK_STEPS)
        )(passive_states)
        return (pd_states, passive_states), jax.tree.map(
            lambda a, b: jnp.concatenate([a[None], b]), passive_out, pd_out
        )

    # A policy_fn is any callable: its sweep is kept traced only under the caller's policy_key.
    key = None
    env_keys = (pd_env.program_key(), passive_env.program_key())
    if (policy_fn is None or policy_key is not None) and None not in env_keys:
        key = repr((*env_keys, tuple(speeds_kmh), cycles, warmup_cycles, policy_key))
    what = f"the sweep ({len(plan.periods)} speeds x {len(names)} controllers, {cycles} cycles each)"
    _, out = progress_lib.run_chunked(
        advance,
        compile_cache.trace(start, name="sweep_start", key=key).compile()(),
        plan.n_steps,
        SWEEP_CHUNK_STEPS,
        what=what,
        unit="step",
        label="sweep",
        axis=2,
        enabled=progress,
        cache_key=key,
    )
    rms = _rms_in_window(out.hei_sq_mean, plan.measured)
    terminated = ((out.termination > 0) & plan.alive_window[None]).any(axis=2)
    time_s = out.time_s[0]
    phase = (time_s / plan.periods[:, None]) % 1.0
    substeps = out.hei.shape[3]  # (controller, speed, step, substep, 11)
    step_start = time_s - pd_env.dt  # time at the start of each policy step
    substep_time = step_start[..., None] + pd_env.model.dt * np.arange(substeps)
    substep_phase = (substep_time / plan.periods[:, None, None]).reshape(len(plan.periods), -1) % 1.0
    per_substep = lambda x: x.reshape(x.shape[0], x.shape[1], -1, x.shape[-1])
    return SweepResult(
        tuple(names),
        tuple(speeds_kmh),
        rms,
        terminated,
        phase,
        plan.measured,
        per_substep(out.hei),
        per_substep(out.grf_n),
        substep_phase,
        out.exo_angles,
        out.human_angles[0],
        cycles,
    )


def _window_result(out: _StepRecord, measured, alive_window):
    """(RMS (..., 11) Eq. (6), terminated (...)) of a lean sweep's records (..., n_steps)
    and the window's masks (n_steps,) or (n_speeds, n_steps)."""
    terminated = jnp.any((out.termination > 0) & alive_window, axis=-1)
    return _rms_in_window(out.hei_sq_mean, measured), terminated


class SpeedInputs(NamedTuple):
    """What sets one speed of the sweep apart: the arguments of `make_policy_speed`'s
    function (host arrays; a leading speed axis in `make_policy_speed`'s result)."""

    period_s: np.ndarray  # () float32
    measured: np.ndarray  # (n_steps,) bool: policy step inside the measurement window
    alive_window: np.ndarray  # (n_steps,) bool: terminations count up to the window's end


def make_policy_speed(
    policy_apply: Callable,
    env_config: env_lib.EnvConfig = env_lib.EnvConfig(),
    speeds_kmh=constants.EVAL_SPEEDS_KMH,
    cycles: int = constants.EVAL_CYCLES,
    warmup_cycles: int = 1,
    model=None,
) -> tuple[Callable, SpeedInputs]:
    """One speed of `make_policy_sweep`, the speed an argument: `(speed(params, period_s,
    measured, alive_window) -> (rms (11,), terminated ()), inputs)`, with `inputs` the
    SpeedInputs of every speed stacked (n_speeds, ...). Every speed runs the slowest one's
    steps, as the sweep does, so one compile serves all five, and they can run side by
    side on separate threads of a CPU (the evaluations beside training, lehpa_mjx.training.evaluation)."""
    pd_env, plan, inputs = _speed_plan(env_config, speeds_kmh, cycles, warmup_cycles, model)

    def speed(params, period_s, measured, alive_window):
        start = pd_env.reset_to(jnp.zeros(()), period_s)
        out = rollout(pd_env, lambda s: policy_apply(params, s.obs), start, plan.n_steps)[1]
        return _window_result(out, measured, alive_window)

    return speed, inputs


def _speed_plan(env_config, speeds_kmh, cycles: int, warmup_cycles: int, model):
    """(the PD controllers' env, the sweep's _Plan, every speed's SpeedInputs stacked)."""
    pd_env = _pd_env(env_config, model)
    plan = _plan(speeds_kmh, cycles, warmup_cycles, pd_env.dt, pd_env.model.wearer.stride_length_m)
    return pd_env, plan, SpeedInputs(plan.periods.astype(np.float32), plan.measured, plan.alive_window)


def make_policy_sweep(
    policy_apply: Callable,
    env_config: env_lib.EnvConfig = env_lib.EnvConfig(),
    speeds_kmh=constants.EVAL_SPEEDS_KMH,
    cycles: int = constants.EVAL_CYCLES,
    warmup_cycles: int = 1,
    model=None,
) -> Callable:
    """The policy part of `run_sweep` as a pure function of the policy's parameters, for
    evaluations during training (one compile; vmap it over seeds):
    `sweep(params) -> (rms (n_speeds, 11), terminated (n_speeds,) bool)` of
    `policy_apply(params, obs (n_obs,)) -> action (4,)`. Divide by the passive RMS of
    `make_baseline_sweep` (or `run_sweep(None).rms[0]`: the same starts) for Eq. (7)."""
    speed, inputs = make_policy_speed(policy_apply, env_config, speeds_kmh, cycles, warmup_cycles, model)

    def sweep(params):
        return jax.vmap(lambda *one: speed(params, *one))(*(jnp.asarray(x) for x in inputs))

    return sweep


class Baseline(NamedTuple):
    """Passive mode and the oracle on the sweep (host or device arrays)."""

    passive_rms: Any  # (n_speeds, 11) Eq. (6)
    oracle_rms: Any  # (n_speeds, 11)
    oracle_terminated: Any  # (n_speeds,) bool


def make_baseline_speed(
    env_config: env_lib.EnvConfig = env_lib.EnvConfig(),
    speeds_kmh=constants.EVAL_SPEEDS_KMH,
    cycles: int = constants.EVAL_CYCLES,
    warmup_cycles: int = 1,
    model=None,
) -> tuple[Callable, SpeedInputs]:
    """One speed of `make_baseline_sweep`, as `make_policy_speed` is of the policy's:
    `(speed(period_s, measured, alive_window) -> Baseline of that speed, inputs)`."""
    pd_env, plan, inputs = _speed_plan(env_config, speeds_kmh, cycles, warmup_cycles, model)
    passive_env = _passive_env(env_config, pd_env.model)

    def speed(period_s, measured, alive_window) -> Baseline:
        def body(states, _):
            passive, oracle = states
            passive = passive_env.step(passive, passive_env.passive_policy(passive))
            oracle = pd_env.step(oracle, pd_env.oracle_policy(oracle))
            return (passive, oracle), (_step_record(passive_env, passive), _step_record(pd_env, oracle))

        starts = (passive_env.reset_to(jnp.zeros(()), period_s), pd_env.reset_to(jnp.zeros(()), period_s))
        _, (passive_out, oracle_out) = jax.lax.scan(body, starts, None, length=plan.n_steps)
        passive_rms, _ = _window_result(passive_out, measured, alive_window)
        oracle_rms, oracle_terminated = _window_result(oracle_out, measured, alive_window)
        return Baseline(passive_rms, oracle_rms, oracle_terminated)

    return speed, inputs


def make_baseline_sweep(
    env_config: env_lib.EnvConfig = env_lib.EnvConfig(),
    speeds_kmh=constants.EVAL_SPEEDS_KMH,
    cycles: int = constants.EVAL_CYCLES,
    warmup_cycles: int = 1,
    model=None,
) -> Callable[[], Baseline]:
    """The passive and oracle part of `run_sweep` as one pure function of nothing, for the
    ratios of evaluations during training: RMS and terminations only (no per-substep
    records, one scan on the device instead of run_sweep's host-driven chunks), passive and
    oracle stepped side by side in the same loop, so that its run takes one controller's
    time on an accelerator."""
    speed, inputs = make_baseline_speed(env_config, speeds_kmh, cycles, warmup_cycles, model)
    return lambda: jax.vmap(speed)(*(jnp.asarray(x) for x in inputs))


def nominal_speed_index(speeds_kmh) -> int:
    """The speed closest to the self-selected 4 km/h of the paper (for the cycle figures)."""
    return int(np.argmin(np.abs(np.asarray(speeds_kmh) - 4.0)))


def fold_cycle(result: SweepResult, speed_index: int, values: np.ndarray):
    """The last measured gait cycle of one speed, sorted by gait phase:
    (phase (n,), values (n, ...)). `values` has one row per policy step, or one per
    substep (as `result.hei`)."""
    mask = result.measured[speed_index]
    phase = result.phase[speed_index]
    if len(values) != len(mask):  # per substep: each step's substeps share its window flag
        mask = np.repeat(mask, len(values) // len(mask))
        phase = result.substep_phase[speed_index]
    window = np.flatnonzero(mask)
    per_cycle = int(round(len(window) / result.cycles))
    last = window[-per_cycle:]
    order = np.argsort(phase[last])
    return phase[last][order], values[last][order]
