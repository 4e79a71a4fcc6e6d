"""`ExoEnv`, the E2EDRL environment (docs/design.md, The control problem) with Brax's API:
`reset(rng)`, `step(state, action)`, the step built from named stages (`_get_targets`,
`_substeps`, `_get_obs`, `_reward_hei`, `_get_done`, `_get_metrics`, `_get_info`).
No auto-reset: lehpa_mjx.td3 resets done envs itself, keeping the true last observation.
The env counts its own steps in `pipeline_state.step` (`info["steps"]` is Brax's
EpisodeWrapper's, which adds to it).
"""

import math
from typing import Any, NamedTuple, Optional, cast

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
from brax.envs import base as brax_base

from lehpa_mjx.env import rewards, sensors
from lehpa_mjx.env.config import EnvConfig
from lehpa_mjx.infra import jax_util
from lehpa_mjx.sim import constants, gait, physics, randomize, subject as subject_lib

# Exo qpos/qvel indices of the 14 observed signals' angles: pitch, then the 6 joints.
PITCH_INDEX = 2
# Human reference angles (gait.JOINT_NAMES) of the 4 powered joints (ACTION_JOINTS).
HUMAN_ANGLE_INDEX = np.array([gait.JOINT_NAMES.index(j) for j in constants.ACTION_JOINTS])


@flax.struct.dataclass
class EnvPipelineState:
    """What evolves besides the Brax State's obs/reward/done (`State.pipeline_state`)."""

    physics: physics.PhysicsState
    previous_target: jax.Array  # (4,) the last step's theta_d, where the ramp starts, rad (ACTION_JOINTS)
    filtered_target: jax.Array  # (4,) the target the PD tracked last (the low-pass state), rad
    step: jax.Array  # () int32, policy steps since reset
    # With domain randomisation only (else None): the episode's draw, the sensors'
    # drifting offsets (25,) and noise key, and the target before `previous_target`
    # (where a late action's previous ramp started).
    variation: Optional[randomize.Variation] = None
    sensor_offset: Optional[jax.Array] = None
    sensor_rng: Optional[jax.Array] = None
    target_before_previous: Optional[jax.Array] = None


_METRIC_KEYS = (
    "termination",
    "nonfinite",
    "exo_pitch_rad",
    "back_vertical_gap_m",
    "joint_error_rad",
    "max_abs_torque_nm",
    "hei_abs_mean",
)


class _Substeps(NamedTuple):
    """A policy step's substeps (ExoEnv._substeps): the state at its end and what they kept."""

    physics: physics.PhysicsState
    filtered_target: jax.Array  # (4,) the low-pass filter's state after the last substep, rad
    max_torque: jax.Array  # () the largest |joint torque| applied, N m
    hei_sum: jax.Array  # (11,) the substeps' HEI summed (reward_hei "mean"; else zeros)
    hei_sq_sum: jax.Array  # (11,) their HEI^2 summed
    forces: Any  # record_substep_hei: (HEI (n, 11), each exo foot's vertical GRF (n, 2)); else None
    physics_substeps: Any  # record_substep_physics: (states, SubstepInfo, torques (n, 4)); else None
    signals: Any  # (n, 25) the true signals at each substep's start, with an observation latency; else None


_f32 = lambda x: x.astype(jnp.float32)


class ExoEnv(brax_base.Env):
    """The coupled human-exoskeleton walking task (module docstring); unbatched."""

    def __init__(
        self,
        config: EnvConfig = EnvConfig(),
        model: Optional[physics.CoupledModel] = None,
        wearer_pool: Optional[randomize.WearerPool] = None,
    ):
        """`wearer_pool`: the bodies that randomisation draws from (default: drawn from
        `config.randomization`'s ranges; its wearer 0 is the nominal one)."""
        if not isinstance(config, EnvConfig):
            raise TypeError(f"config must be an EnvConfig, got {type(config).__name__}")
        self.config = config
        self.subject = subject_lib.load(config.subject)
        self.model = model if model is not None else subject_lib.coupled_model(self.subject)
        if config.randomization is None and wearer_pool is not None:
            raise ValueError("a wearer_pool needs EnvConfig.randomization (use RandomizationConfig() for the defaults)")
        self.wearer_pool = None
        self._given_wearer_pool = wearer_pool is not None
        if config.randomization is not None:
            self.wearer_pool = wearer_pool or randomize.WearerPool.draw(
                config.randomization, self.model.exo_design, self.model.config
            )
        self.delta = rewards.load_delta(config.delta, config.delta_file or self.subject.delta_path)  # (11,)
        # Periods walk the default wearer's speeds on this model's stride.
        self.period_scale = float(self.model.wearer.stride_length_m / constants.DEFAULT_STRIDE_LENGTH_M)
        self.obs_scale = sensors.observation_scale(self.delta)  # (25,)
        self.joint_dof = np.asarray(self.model.actuator_dof)  # (4,) exo qpos = qvel indices
        self.torque_limit = np.minimum(config.torque_limit_nm, np.asarray(self.model.actuator_limit)).astype(np.float32)
        dt = self.model.dt
        self.filter_alpha = (
            float(1.0 - math.exp(-2.0 * math.pi * config.filter_cutoff_hz * dt)) if config.filter_cutoff_hz > 0 else 1.0
        )

    def program_key(self) -> Optional[str]:
        """What this env's traced programs depend on besides the code (lehpa_mjx.infra.compile_cache):
        its config, model and Delta; None where a wearer pool was given (not keyed)."""
        if self._given_wearer_pool:
            return None
        return repr((self.config, self.model.fingerprint(), np.asarray(self.delta).tolist()))

    # --- Brax API ---------------------------------------------------------------
    @property
    def observation_size(self) -> int:
        return len(self.config.observation_names)

    @property
    def privileged_observation_size(self) -> int:
        """Length of info["privileged_obs"] (EnvConfig.privileged_critic); 0 without it."""
        if not self.config.privileged_critic:
            return 0
        n = randomize.N_OBS + 2 * gait.NUM_JOINTS
        if self.wearer_pool is not None:
            n += jax.eval_shape(
                self._variation_features, randomize.nominal(self.model), jnp.zeros(randomize.N_OBS)
            ).shape[0]
        return n

    @property
    def mirror_indices(self) -> tuple[tuple[int, ...], tuple[int, ...]]:
        """(observation, action) index permutations of the left-right mirror image
        (td3.networks.Mirror): right and left legs swapped, trunk and back unchanged."""
        return constants.mirror_index(self.config.observation_names), constants.MIRROR_ACTION_INDEX

    @property
    def action_size(self) -> int:
        return len(constants.ACTION_JOINTS)

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def dt(self) -> float:
        return self.config.policy_dt_s

    def reset(self, rng: jax.Array) -> brax_base.State:
        """A fresh episode at a uniform random phase and period (with randomisation: a
        new draw, and a uniform speed over `speed_range_kmh` on the drawn wearer)."""
        cfg = self.config
        if self.wearer_pool is None:
            k_phase, k_period = jax.random.split(rng)
            phase0 = jax.random.uniform(k_phase, ())
            period = jax.random.uniform(k_period, (), minval=cfg.period_min_s, maxval=cfg.period_max_s)
            return self.reset_to(phase0, period * self.period_scale if self.period_scale != 1.0 else period)
        k_phase, k_speed, k_draw, k_sensor = jax.random.split(rng, 4)
        phase0 = jax.random.uniform(k_phase, ())
        speed_lo, speed_hi = cfg.speed_range_kmh
        speed = jax.random.uniform(k_speed, (), minval=speed_lo, maxval=speed_hi)
        variation, period = randomize.sample(  # randomization is set whenever wearer_pool is
            cast(randomize.RandomizationConfig, cfg.randomization), k_draw, self.model, self.wearer_pool, speed
        )
        return self.reset_to(phase0, period, variation, k_sensor)

    def model_for(self, variation: Optional[randomize.Variation]) -> physics.CoupledModel:
        """The episode's CoupledModel: the nominal one, or its draw (`randomize.apply`)."""
        if self.wearer_pool is None:
            return self.model
        if variation is None:
            variation = randomize.nominal(self.model)
        return randomize.apply(self.model, self.wearer_pool, variation)

    def reset_to(
        self, phase0, period_s, variation: Optional[randomize.Variation] = None, sensor_rng: Optional[jax.Array] = None
    ) -> brax_base.State:
        """A fresh episode at a given phase (cycles) and period (s); with randomisation,
        of a given draw (default `randomize.nominal`) and sensor-noise key (default key 0)."""
        if self.wearer_pool is None and variation is not None:
            raise ValueError("reset_to: a variation needs EnvConfig.randomization")
        model = self.model_for(variation)
        phys = model.reset(phase0, period_s)
        hei, gap = model.hei_and_back_gap(phys)
        angles = phys.exo_qpos[self.joint_dof]
        extra: dict[str, Any]  # EnvPipelineState's randomisation fields, if any
        if self.wearer_pool is None:
            obs, extra = self._scaled(sensors.true_observation(phys, hei)), {}
        else:
            variation = randomize.nominal(self.model) if variation is None else variation
            sensor_rng = jax.random.PRNGKey(0) if sensor_rng is None else sensor_rng
            sensor_rng, k_noise = jax.random.split(sensor_rng)
            obs = self._scaled(
                sensors.reported(sensors.true_observation(phys, hei), variation, variation.obs_offset, k_noise)
            )
            extra = dict(
                variation=variation,
                sensor_offset=variation.obs_offset,
                sensor_rng=sensor_rng,
                target_before_previous=angles,
            )
        obs = self._stacked(obs, jnp.tile(obs, self.config.observation_history), jnp.zeros(self.action_size))
        pipeline = EnvPipelineState(
            physics=phys, previous_target=angles, filtered_target=angles, step=jnp.zeros((), jnp.int32), **extra
        )
        zero = jnp.zeros((), jnp.float32)
        metrics = {k: zero for k in _METRIC_KEYS}
        metrics.update(self._state_metrics(model, phys, hei, gap))
        info = {"truncation": zero, "hei_sq_mean": hei**2}
        if self.config.privileged_critic:
            info["privileged_obs"] = self._privileged(
                model, phys, hei, extra.get("variation"), extra.get("sensor_offset")
            )
        n = self.config.substeps_per_step
        if self.config.record_substep_hei:  # the same pytree as `step`'s
            info["hei_substeps"] = jnp.broadcast_to(hei, (n, hei.shape[0]))
            info["grf_substeps"] = jnp.zeros((n, 2), jnp.float32)
        if self.config.record_substep_physics:
            info["physics_substeps"] = jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), phys)
            shapes = jax.eval_shape(model.substep, phys, jnp.zeros(self.action_size))[1]
            info["substep_info"] = jax.tree.map(lambda x: jnp.zeros((n,) + x.shape, x.dtype), shapes)
            info["substep_torque_nm"] = jnp.zeros((n, self.action_size), jnp.float32)
        return brax_base.State(pipeline_state=pipeline, obs=obs, reward=zero, done=zero, metrics=metrics, info=info)

    def step(self, state: brax_base.State, action: jax.Array) -> brax_base.State:
        """One policy step: the targets of its 80 substeps, the substeps (PD on the target, or
        zero torque), then the observation, reward, termination, metrics and info at its end."""
        ps = state.pipeline_state
        model = self.model_for(ps.variation)
        increment, target, applied = self._get_targets(ps, action)
        run = self._substeps(model, ps, applied)
        phys = run.physics
        hei, gap = model.hei_and_back_gap(phys)
        obs, extra = self._get_obs(phys, hei, run.signals, ps, state.obs, increment)
        reward_hei = self._reward_hei(hei, run)
        finite = jnp.all(jnp.isfinite(obs)) & jnp.all(jnp.isfinite(reward_hei)) & jax_util.all_finite(phys)
        steps = ps.step + 1
        terminated, truncated = self._get_done(phys, gap, finite, steps)
        r = jnp.where(finite, rewards.reward(reward_hei, self.delta), 0.0)
        obs = jnp.where(finite, obs, 0.0)
        return state.replace(
            pipeline_state=EnvPipelineState(
                physics=phys, previous_target=target, filtered_target=run.filtered_target, step=steps, **extra
            ),
            obs=obs,
            reward=_f32(r),
            done=_f32(terminated | truncated),
            metrics=self._get_metrics(state.metrics, model, run, hei, gap, finite, terminated),
            info=self._get_info(state.info, model, run, hei, extra, finite, truncated),
        )

    # --- the stages of a step -------------------------------------------------------------
    def _get_targets(self, ps, action):
        """(increment (4,), the step's joint target (4,) = increment + exo joint angle, the PD
        target of each substep (n, 4)): the ramp from the previous target or the target held,
        `action_latency_substeps` late (randomised only), rad."""
        cfg = self.config
        randomized = self.wearer_pool is not None
        action = jnp.asarray(action, jnp.float32)
        if cfg.normalized_actions:
            action = action * constants.ACTION_SCALE_RAD
        increment = jnp.clip(action, -constants.ACTION_SCALE_RAD, constants.ACTION_SCALE_RAD)
        target = ps.physics.exo_qpos[self.joint_dof] + increment  # (4,) rad
        ramp = cfg.target_interpolation == "ramp"
        start = ps.previous_target if ramp else target
        latency = ps.variation.action_latency_substeps if randomized else 0
        previous_start = ps.target_before_previous if randomized and ramp else ps.previous_target
        applied = delayed_targets(previous_start, ps.previous_target, start, target, cfg.substeps_per_step, latency)
        return increment, target, applied

    def _low_level(self, phys, filtered, applied_target, limit) -> tuple[jax.Array, jax.Array]:
        """(the filter's new state, joint torques (4,) N m) of one substep: the target's low-pass
        filter and the PD law of Eq. (2), clipped; zero torque in passive mode."""
        cfg = self.config
        if cfg.control == "passive":
            return filtered, jnp.zeros(self.action_size)
        filtered = filtered + self.filter_alpha * (applied_target - filtered)
        theta, theta_dot = phys.exo_qpos[self.joint_dof], phys.exo_qvel[self.joint_dof]
        torque = jnp.clip(cfg.pd_p_nm_per_rad * (filtered - theta) - cfg.pd_d_nms_per_rad * theta_dot, -limit, limit)
        return filtered, torque

    def _substeps(self, model: physics.CoupledModel, ps: EnvPipelineState, applied) -> "_Substeps":
        """The step's substeps (a lax.scan over the PD targets `applied` (n, 4))."""
        cfg = self.config
        limit = jnp.asarray(self.torque_limit)
        # (cfg.randomization is set whenever the env has a wearer pool: __init__)
        record_obs = self.wearer_pool is not None and cfg.randomization.obs_latency_s[1] > 0  # type: ignore[union-attr]

        def substep(carry, applied_target):
            phys, filtered, max_torque, hei_sum, hei_sq_sum = carry
            before = phys
            filtered, torque = self._low_level(phys, filtered, applied_target, limit)
            phys, info = model.substep(phys, torque)
            max_torque = jnp.maximum(max_torque, jnp.max(jnp.abs(torque)))
            hei_sum = hei_sum + info.hei if cfg.reward_hei == "mean" else hei_sum
            recorded = (
                (info.hei, model.foot_totals(info.contact_normal_n)) if cfg.record_substep_hei else None,
                (phys, info, torque) if cfg.record_substep_physics else None,
                sensors.true_observation(before, info.hei) if record_obs else None,
            )
            return (phys, filtered, max_torque, hei_sum, hei_sq_sum + info.hei**2), recorded

        n_hei = len(constants.HEI_COMPONENTS)
        carry0 = (ps.physics, ps.filtered_target, jnp.zeros(()), jnp.zeros(n_hei), jnp.zeros(n_hei))
        carry, (forces, physics_substeps, signals) = jax.lax.scan(substep, carry0, applied)
        return _Substeps(*carry, forces, physics_substeps, signals)

    def _get_obs(self, phys, hei, substep_signals, ps, earlier_obs, increment):
        """(observation, EnvPipelineState's randomisation fields): the signals at the step's
        end (with randomisation: `obs_latency_substeps` ago, as the sensors report them, their
        offsets drifting), scaled if asked, stacked with the earlier observation."""
        cfg = self.config
        extra = {}
        if self.wearer_pool is not None:
            true_obs = sensors.true_observation(phys, hei)
            if (
                substep_signals is not None
            ):  # the signals `obs_latency_substeps` ago: the start of substep n - k (0-based)
                signals = jnp.concatenate([substep_signals, true_obs[None]])  # (n + 1, 25)
                true_obs = signals[cfg.substeps_per_step - ps.variation.obs_latency_substeps]
            sensor_rng, k_drift, k_noise = jax.random.split(ps.sensor_rng, 3)
            v = ps.variation
            drift = v.obs_drift_std * math.sqrt(cfg.policy_dt_s) * jax.random.normal(k_drift, (randomize.N_OBS,))
            offset = jnp.clip(ps.sensor_offset + drift, -v.obs_offset_max, v.obs_offset_max)
            obs = self._scaled(sensors.reported(true_obs, v, offset, k_noise))
            extra = dict(
                variation=v, sensor_offset=offset, sensor_rng=sensor_rng, target_before_previous=ps.previous_target
            )
        else:
            obs = self._scaled(sensors.true_observation(phys, hei))
        return self._stacked(obs, earlier_obs, increment), extra

    def _reward_hei(self, hei, run: "_Substeps") -> jax.Array:
        """The HEI of the reward (EnvConfig.reward_hei): at the step's end, or the mean or RMS
        over its substeps."""
        n = self.config.substeps_per_step
        return {
            "end": lambda: hei,
            "mean": lambda: run.hei_sum / n,
            "rms": lambda: jnp.sqrt(run.hei_sq_sum / n),
        }[self.config.reward_hei]()

    def _get_done(self, phys, gap, finite, steps) -> tuple[jax.Array, jax.Array]:
        """(terminated: the exo fell, the back strap stretched too far or a value is not
        finite; truncated: the time limit, where the env owns it)."""
        cfg = self.config
        pitch = phys.exo_qpos[PITCH_INDEX]
        terminated = (
            (jnp.abs(pitch) > constants.MAX_ABS_EXO_PITCH_RAD)
            | (jnp.abs(gap) > constants.MAX_BACK_VERTICAL_GAP_M)
            | ~finite
        )
        truncated = (steps >= cfg.horizon_steps) & ~terminated if cfg.time_limit else jnp.zeros((), bool)
        return terminated, truncated

    def _get_metrics(self, carried: dict, model, run: "_Substeps", hei, gap, finite, terminated) -> dict:
        """The step's metrics over the `carried` ones of its input state: a key the env does not
        write (e.g. the `reward` of Brax's EvalWrapper) passes through, as Brax's own envs keep it,
        so that the state's tree stays the same from step to step."""
        metrics = dict(self._state_metrics(model, run.physics, hei, gap))
        metrics = {k: jnp.where(finite, v, 0.0) for k, v in metrics.items()}
        metrics.update(termination=_f32(terminated), nonfinite=_f32(~finite), max_abs_torque_nm=_f32(run.max_torque))
        return {**carried, **metrics}

    def _get_info(self, info, model, run: "_Substeps", hei, extra, finite, truncated) -> dict:
        """Brax's info: the truncation, the substeps' mean HEI^2 and what the config asks to record."""
        cfg = self.config
        info = dict(info)
        info["truncation"] = _f32(truncated)
        # Mean over the 2 kHz substeps of HEI^2: the RMS of Eq. (6) without aliasing.
        info["hei_sq_mean"] = jnp.where(finite, run.hei_sq_sum / cfg.substeps_per_step, 0.0)
        if cfg.privileged_critic:
            privileged = self._privileged(model, run.physics, hei, extra.get("variation"), extra.get("sensor_offset"))
            info["privileged_obs"] = jnp.where(finite, privileged, 0.0)
        if cfg.record_substep_hei:
            info["hei_substeps"] = jnp.where(finite, run.forces[0], 0.0)
            info["grf_substeps"] = jnp.where(finite, run.forces[1], 0.0)
        if cfg.record_substep_physics:
            info["physics_substeps"], info["substep_info"], info["substep_torque_nm"] = run.physics_substeps
        return info

    # --- the observation, metrics and info -----------------------------------------------------------------------
    def _privileged(self, model, phys, hei, variation, sensor_offset):
        """info["privileged_obs"] (EnvConfig.privileged_critic): the 25 true signals (over
        observation_scale), the wearer's 7 joint angles less the exo's (over
        ANGLE_ERROR_SCALE_RAD) and the wearer's rates, then the draw's features."""
        signals = sensors.true_observation(phys, hei)  # (25,): 7 (angle, rate) pairs (JOINT_NAMES), HEI
        human_angles, human_rates, _ = model.human_joint_motion(phys.time_s, phys.period_s, phys.phase0)
        parts = [
            signals / self.obs_scale,
            (human_angles - signals[0 : 2 * gait.NUM_JOINTS : 2]) / sensors.ANGLE_ERROR_SCALE_RAD,
            human_rates / sensors.RATE_SCALE_RAD_PER_S,
        ]
        if variation is not None:
            parts.append(self._variation_features(variation, sensor_offset))
        return jnp.concatenate(parts).astype(jnp.float32)

    def _variation_features(self, variation, sensor_offset):
        config = cast(randomize.RandomizationConfig, self.config.randomization)
        return randomize.privileged_features(
            config, cast(randomize.WearerPool, self.wearer_pool), variation, sensor_offset
        )

    def _stacked(self, signals, earlier_obs, increment):
        cfg = self.config
        return sensors.stacked(signals, earlier_obs, increment, cfg.observation_history, cfg.observe_previous_action)

    def _scaled(self, obs):
        return obs / self.obs_scale if self.config.scale_observations else obs

    def human_angles(self, pipeline_state: EnvPipelineState) -> jax.Array:
        """The wearer's 7 joint angles (gait.JOINT_NAMES) now, of its own (varied) gait."""
        return self.model_for(pipeline_state.variation).human_angles(pipeline_state.physics)

    def _state_metrics(self, model, phys, hei, gap):
        error = model.human_angles(phys)[HUMAN_ANGLE_INDEX] - phys.exo_qpos[self.joint_dof]
        return {
            "exo_pitch_rad": phys.exo_qpos[PITCH_INDEX],
            "back_vertical_gap_m": gap,
            "joint_error_rad": jnp.mean(jnp.abs(error)),
            "hei_abs_mean": jnp.mean(jnp.abs(hei)),
        }

    # --- built-in policies --------------------------------------------------------------
    def passive_policy(self, state: brax_base.State) -> jax.Array:
        """Zero increments (with control="passive": zero torque, the benchmark)."""
        return jnp.zeros(state.obs.shape[:-1] + (self.action_size,), jnp.float32)

    def oracle_policy(self, state: brax_base.State) -> jax.Array:
        """Privileged PD tracking: increment = clip(human angle at t + lookahead - exo angle).

        The human's true joint angles (model.human_angles) are not observable; this
        is a physics check and a reference, not a learnable policy. Batched states
        are fine (vmapped inside).
        """

        def one(ps):
            phys = ps.physics
            ahead = phys.replace(time_s=phys.time_s + self.config.oracle_lookahead_s)
            human = self.model_for(ps.variation).human_angles(ahead)[HUMAN_ANGLE_INDEX]
            increment = jnp.clip(
                human - phys.exo_qpos[self.joint_dof], -constants.ACTION_SCALE_RAD, constants.ACTION_SCALE_RAD
            )
            return increment / constants.ACTION_SCALE_RAD if self.config.normalized_actions else increment

        ps = state.pipeline_state
        for _ in range(ps.physics.time_s.ndim):
            one = jax.vmap(one)
        return one(ps)


def delayed_targets(previous_start, previous_target, start, target, n: int, latency_substeps) -> jax.Array:
    """The PD target at the end of each of a step's n substeps, (n, 4), when the command
    arrives `latency_substeps` (0..n) late: substep i (1..n) takes the interpolation at
    fraction (i - k) / n of this step's way from `start` to `target`, or, where that is
    <= 0, of the previous step's way from `previous_start` to `previous_target`. With
    k = 0 it is this step's interpolation; a later k shifts the whole signal by k substeps."""
    fraction = (jnp.arange(1, n + 1) - latency_substeps).astype(jnp.float32)[:, None] / n  # (n, 1)
    now = start + fraction * (target - start)
    before = previous_start + (fraction + 1.0) * (previous_target - previous_start)
    return jnp.where(fraction > 0, now, before)
