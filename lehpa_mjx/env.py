"""The E2EDRL environment (docs/design.md, The control problem) with Brax's API: `reset(rng)`, `step(state, action)`.

One policy step (25 Hz) is `substeps_per_step` (80) physics substeps at 2 kHz: the 25
observed signals (constants.OBSERVATION_NAMES, SI units, at the step's end), 4 angle
increments as the action (the joint target is increment + exo joint angle), the
target's filter and the joint PD law every substep (Eq. (2)), the reward of Eq. (3)-(4),
early termination, and the time limit as a truncation (`done = 1` for both,
`info["truncation"] = 1` only for the time limit). `EnvConfig` holds every choice.
No auto-reset: lehpa_mjx.td3 resets done envs itself, keeping the true last observation;
Brax agents wrap the env (`brax_training_env`). The env counts its own steps in
`pipeline_state.step` (`info["steps"]` is Brax's EpisodeWrapper's, which adds to it).
Built-in policies: `passive_policy` (zero increments; zero torque with
`control="passive"`) and `oracle_policy` (the wearer's true angle `oracle_lookahead_s` ahead).
"""

import dataclasses
import json
import math
import pathlib
from typing import Any, Mapping, Optional, cast

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
from brax.envs import base as brax_base
from brax.envs.wrappers import training as brax_training

from lehpa_mjx.infra import config_util, jax_util
from lehpa_mjx.sim import constants, gait, physics, randomize, subject as subject_lib

CONTROL_MODES = ("pd", "passive")
DELTA_KINDS = ("measured", "paper")
TARGET_INTERPOLATIONS = ("ramp", "hold")
REWARD_HEI_MODES = ("end", "mean", "rms")

# Exo qpos/qvel indices of the 14 observed signals' angles: pitch, then the 6 joints.
PITCH_INDEX = 2
# Human reference angles (gait.JOINT_NAMES) of the 4 powered joints (ACTION_JOINTS).
HUMAN_ANGLE_INDEX = np.array([gait.JOINT_NAMES.index(j) for j in constants.ACTION_JOINTS])

# Fixed observation scales (`EnvConfig.scale_observations`): typical magnitudes in
# walking, so that scaled signals are O(1). Angles 0.5 rad, rates 5 rad/s; HEI by
# their Delta (the passive maximum's order of magnitude).
ANGLE_SCALE_RAD = 0.5
RATE_SCALE_RAD_PER_S = 5.0
# The privileged wearer-against-exo angle error's scale: the exo lags the wearer by a few degrees.
ANGLE_ERROR_SCALE_RAD = 0.1


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Choices of the control problem; defaults in code, validated on construction.

    PD defaults, chosen on this model (docs/modelling-choices.md): the exo joints'
    effective inertias are about 0.05 kg m^2 (knee) to 0.3 kg m^2 (hip), so with
    P = 400 N m/rad and D = 2 N m s/rad the explicit 2 kHz terms stay tiny (D dt / I
    <= 0.02, P dt^2 / I <= 0.004; stability needs < 2 and < 4). P sets the largest
    torque a target can ask for, P pi/10 = 126 N m, so a low P cannot carry the loaded
    stance leg; D brakes the wearer's own motion (Eq. (2) damps the absolute rate), so
    it stays small. The ramp of the target (`target_interpolation`) keeps the 25 Hz
    step train of a held target out of the torque and the HEI.
    """

    control: str = "pd"  # "pd" (Eq. (2)) or "passive" (zero torque, passive mode)
    pd_p_nm_per_rad: float = 400.0  # P of Eq. (2)
    pd_d_nms_per_rad: float = 2.0  # D of Eq. (2)
    torque_limit_nm: float = 100.0  # |tau| clip, on top of the model's actuator limits
    target_interpolation: str = "ramp"  # "ramp" (previous -> new target over a step) or "hold"
    filter_cutoff_hz: float = 0.0  # first-order low-pass after the interpolation; 0 = none
    delta: str = "measured"  # "measured" (models/delta_measured.json) or "paper" (Table 3)
    delta_file: str = ""  # a JSON with `delta_measured` (e.g. a passive.json); "" = constants.DELTA_MEASURED_JSON
    reward_hei: str = "end"  # HEI of the reward: "end" of the policy step, "mean" or "rms" over it
    horizon_s: float = constants.EPISODE_HORIZON_S  # time limit (truncation)
    time_limit: bool = True  # False: never truncates (Brax's EpisodeWrapper owns the limit)
    substeps_per_step: int = constants.SUBSTEPS_PER_POLICY_STEP  # 2 kHz / 25 Hz
    period_min_s: float = constants.PERIOD_MIN_S  # reset: uniform gait period range
    period_max_s: float = constants.PERIOD_MAX_S
    normalized_actions: bool = False  # True: actions in [-1, 1], times pi/10
    scale_observations: bool = False  # True: obs / observation_scale (fixed, not running)
    oracle_lookahead_s: float = 0.04  # oracle_policy: human angle this far ahead (the ramp's lag)
    # True: info["hei_substeps"] (substeps_per_step, 11) holds the HEI of every
    # substep and info["grf_substeps"] (substeps_per_step, 2) each exo foot's
    # vertical ground force (right, left; N), for figures and oscillation measures
    # of forces that vary within a step (evaluation only).
    record_substep_hei: bool = False
    # True: info["physics_substeps"] holds the physics state after every substep,
    # info["substep_info"] the forces that acted in it (a PhysicsState and a
    # physics.SubstepInfo, leading axis substeps_per_step) and info["substep_torque_nm"]
    # (substeps_per_step, 4) the joint torques of the low-level law, for rendering and
    # the deployment checks (lehpa_mjx.sim2sim, the contract's law).
    record_substep_physics: bool = False
    # Domain randomisation (lehpa_mjx.sim.randomize): None = the nominal wearer, gait, exo,
    # ground and exact, instant sensors; a RandomizationConfig (or its dict) = a new draw
    # every episode, and speeds (not periods) drawn over the same range on each wearer's stride.
    randomization: Optional[randomize.RandomizationConfig] = None
    # The observation (constants.observation_layout): the 25 sensed signals of the last
    # `observation_history` policy steps, newest first, and with `observe_previous_action`
    # the last action. A policy can then see a latency (the delay between its action and
    # the signals' response) that one 25-D observation cannot show.
    observation_history: int = 1
    observe_previous_action: bool = False
    # The wearer: a subject folder or bundled name (lehpa_mjx.sim.subject), "" = subject01, the
    # bundled default. Its body and gait make the model; Delta "measured" is the subject's own.
    subject: str = ""
    # True: info["privileged_obs"] (privileged_observation_size,) holds what the policy cannot
    # sense, for an asymmetric critic (td3 feeds it to the critics only; the actor and
    # every export see `obs` alone): the 25 signals exact and undelayed, the wearer's
    # joint angles (against the exo's) and rates, and with randomisation the episode's
    # draw (randomize.privileged_features), all scaled to O(1).
    privileged_critic: bool = False

    def __post_init__(self):
        config_util.check_fields(self, _RULES)
        if self.scale_observations and (self.observation_history > 1 or self.observe_previous_action):
            raise ValueError(
                "EnvConfig.scale_observations scales the 25 signals only: use the "
                "normaliser (td3.normalize_observations) with an observation history "
                "or the previous action"
            )
        if isinstance(self.randomization, Mapping):
            object.__setattr__(self, "randomization", randomize.RandomizationConfig.from_dict(self.randomization))
        if not (self.randomization is None or isinstance(self.randomization, randomize.RandomizationConfig)):
            raise ValueError(
                f"EnvConfig.randomization must be None or a RandomizationConfig (or its dict), "
                f"got {self.randomization!r}"
            )
        if self.randomization is not None and self.randomization.max_latency_substeps > self.substeps_per_step:
            raise ValueError(
                f"EnvConfig.randomization: a latency of {self.randomization.max_latency_substeps} "
                f"substeps is longer than a policy step ({self.substeps_per_step} substeps)"
            )
        if self.period_min_s > self.period_max_s:
            raise ValueError(
                f"EnvConfig.period_min_s ({self.period_min_s}) must not exceed "
                f"EnvConfig.period_max_s ({self.period_max_s})"
            )
        if self.time_limit and self.horizon_steps < 1:
            raise ValueError(
                f"EnvConfig.horizon_s ({self.horizon_s}) is shorter than one policy step ({self.policy_dt_s} s)"
            )

    @property
    def policy_dt_s(self) -> float:
        return self.substeps_per_step * constants.PHYSICS_DT_S

    @property
    def observation_names(self) -> tuple:
        return constants.observation_layout(self.observation_history, self.observe_previous_action)[0]

    @property
    def speed_range_kmh(self) -> tuple:
        """Walking speeds of the period range on the default wearer's stride (slow, fast)."""
        return (constants.speed_kmh_from_period(self.period_max_s), constants.speed_kmh_from_period(self.period_min_s))

    @property
    def horizon_steps(self) -> int:
        """Policy steps in an episode that reaches the time limit (125 by default)."""
        return int(round(self.horizon_s / self.policy_dt_s))

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> "EnvConfig":
        return config_util.strict_from_dict(cls, values)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def recorded_env_dict(values: Mapping[str, Any]) -> dict:
    """The env section recorded with a policy (`EnvConfig.to_dict` in a manifest or a
    run's config.json), completed with what the code did when it was recorded: records
    from before `target_interpolation` existed held the target (and name their filter)."""
    values = dict(values)
    if values and "target_interpolation" not in values:
        values["target_interpolation"] = "hold"
    return values


def _choice(options):
    return lambda v: v in options


_finite_pos = lambda v: 0 < v < math.inf
_finite_nonneg = lambda v: 0 <= v < math.inf
_RULES = {  # field: (type, check, what a valid value is)
    "control": (str, _choice(CONTROL_MODES), f"one of {CONTROL_MODES}"),
    "pd_p_nm_per_rad": (float, _finite_nonneg, "a finite float >= 0"),
    "pd_d_nms_per_rad": (float, _finite_nonneg, "a finite float >= 0"),
    "torque_limit_nm": (float, _finite_pos, "a finite float > 0"),
    "target_interpolation": (str, _choice(TARGET_INTERPOLATIONS), f"one of {TARGET_INTERPOLATIONS}"),
    "filter_cutoff_hz": (float, _finite_nonneg, "a finite float >= 0 (0 = no filter)"),
    "delta": (str, _choice(DELTA_KINDS), f"one of {DELTA_KINDS}"),
    "delta_file": (str, lambda v: True, "a path string ('' = models/delta_measured.json)"),
    "reward_hei": (str, _choice(REWARD_HEI_MODES), f"one of {REWARD_HEI_MODES}"),
    "horizon_s": (float, _finite_pos, "a finite float > 0"),
    "time_limit": (bool, lambda v: True, "a bool"),
    "substeps_per_step": (int, lambda v: v >= 1, "an int >= 1"),
    "period_min_s": (float, _finite_pos, "a finite float > 0"),
    "period_max_s": (float, _finite_pos, "a finite float > 0"),
    "normalized_actions": (bool, lambda v: True, "a bool"),
    "scale_observations": (bool, lambda v: True, "a bool"),
    "oracle_lookahead_s": (float, _finite_nonneg, "a finite float >= 0"),
    "record_substep_hei": (bool, lambda v: True, "a bool"),
    "record_substep_physics": (bool, lambda v: True, "a bool"),
    "observation_history": (int, lambda v: v >= 1, "an int >= 1"),
    "observe_previous_action": (bool, lambda v: True, "a bool"),
    "privileged_critic": (bool, lambda v: True, "a bool"),
    "subject": (str, lambda v: True, "a subject folder or bundled name ('' = subject01)"),
}


# --- reward, Eq. (3)-(4) ----------------------------------------------------------
def load_delta(kind: str = "measured", path=None) -> np.ndarray:
    """Delta_ij (11,), constants.HEI_COMPONENTS order: "paper" (Table 3) or "measured"
    (`delta_measured` of models/delta_measured.json or of the JSON at `path`, 0.9 x the
    passive maximum of this model)."""
    if kind == "paper":
        return np.asarray(constants.PAPER_DELTA, np.float32)
    if kind != "measured":
        raise ValueError(f"delta={kind!r}; choose one of {DELTA_KINDS}")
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


def observation_scale(delta) -> np.ndarray:
    """Fixed scales of the 25 observations (`scale_observations`): obs / scale is O(1)."""
    exo = np.tile([ANGLE_SCALE_RAD, RATE_SCALE_RAD_PER_S], 7)
    return np.concatenate([exo, np.asarray(delta)]).astype(np.float32)


# --- state ---------------------------------------------------------------------------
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
        self.delta = load_delta(config.delta, config.delta_file or self.subject.delta_path)  # (11,)
        # Periods walk the default wearer's speeds on this model's stride.
        self.period_scale = float(self.model.wearer.stride_length_m / constants.DEFAULT_STRIDE_LENGTH_M)
        self.obs_scale = observation_scale(self.delta)  # (25,)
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
            obs, extra = self._observation(phys, hei), {}
        else:
            variation = randomize.nominal(self.model) if variation is None else variation
            sensor_rng = jax.random.PRNGKey(0) if sensor_rng is None else sensor_rng
            sensor_rng, k_noise = jax.random.split(sensor_rng)
            obs = self._sensed(self._true_observation(phys, hei), variation, variation.obs_offset, k_noise)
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
        """One policy step: 80 substeps of PD on the interpolated target (or zero torque)."""
        cfg = self.config
        ps = state.pipeline_state
        model = self.model_for(ps.variation)
        randomized = self.wearer_pool is not None
        action = jnp.asarray(action, jnp.float32)
        if cfg.normalized_actions:
            action = action * constants.ACTION_SCALE_RAD
        increment = jnp.clip(action, -constants.ACTION_SCALE_RAD, constants.ACTION_SCALE_RAD)
        target = ps.physics.exo_qpos[self.joint_dof] + increment  # (4,) rad
        ramp = cfg.target_interpolation == "ramp"
        start = ps.previous_target if ramp else target
        limit = jnp.asarray(self.torque_limit)
        n = cfg.substeps_per_step
        # The PD target of each substep, `action_latency_substeps` late (randomised only).
        latency = ps.variation.action_latency_substeps if randomized else 0
        previous_start = ps.target_before_previous if randomized and ramp else ps.previous_target
        applied = delayed_targets(previous_start, ps.previous_target, start, target, n, latency)  # (n, 4)
        # (cfg.randomization is set whenever randomized is true: __init__)
        record_obs = randomized and cfg.randomization.obs_latency_s[1] > 0  # type: ignore[union-attr]

        def substep(carry, applied_target):
            phys, filtered, max_torque, hei_sum, hei_sq_sum = carry
            before = phys
            if cfg.control == "passive":
                torque = jnp.zeros(self.action_size)
            else:
                filtered = filtered + self.filter_alpha * (applied_target - filtered)
                theta, theta_dot = phys.exo_qpos[self.joint_dof], phys.exo_qvel[self.joint_dof]
                torque = jnp.clip(
                    cfg.pd_p_nm_per_rad * (filtered - theta) - cfg.pd_d_nms_per_rad * theta_dot, -limit, limit
                )
            phys, info = model.substep(phys, torque)
            max_torque = jnp.maximum(max_torque, jnp.max(jnp.abs(torque)))
            hei_sum = hei_sum + info.hei if cfg.reward_hei == "mean" else hei_sum
            recorded = (
                (info.hei, model.foot_totals(info.contact_normal_n)) if cfg.record_substep_hei else None,
                (phys, info, torque) if cfg.record_substep_physics else None,
                self._true_observation(before, info.hei) if record_obs else None,
            )
            return (phys, filtered, max_torque, hei_sum, hei_sq_sum + info.hei**2), recorded

        n_hei = len(constants.HEI_COMPONENTS)
        carry0 = (ps.physics, ps.filtered_target, jnp.zeros(()), jnp.zeros(n_hei), jnp.zeros(n_hei))
        (phys, filtered, max_torque, hei_sum, hei_sq_sum), (substep_forces, phys_substeps, substep_obs) = jax.lax.scan(
            substep, carry0, applied
        )

        hei, gap = model.hei_and_back_gap(phys)
        extra = {}
        if randomized:
            true_obs = self._true_observation(phys, hei)
            if record_obs:  # the signals `obs_latency_substeps` ago: the start of substep n - k (0-based)
                signals = jnp.concatenate([substep_obs, true_obs[None]])  # (n + 1, 25)
                true_obs = signals[n - ps.variation.obs_latency_substeps]
            sensor_rng, k_drift, k_noise = jax.random.split(ps.sensor_rng, 3)
            v = ps.variation
            drift = v.obs_drift_std * math.sqrt(cfg.policy_dt_s) * jax.random.normal(k_drift, (randomize.N_OBS,))
            offset = jnp.clip(ps.sensor_offset + drift, -v.obs_offset_max, v.obs_offset_max)
            obs = self._sensed(true_obs, v, offset, k_noise)
            extra = dict(
                variation=v, sensor_offset=offset, sensor_rng=sensor_rng, target_before_previous=ps.previous_target
            )
        else:
            obs = self._observation(phys, hei)
        obs = self._stacked(obs, state.obs, increment)
        reward_hei = {
            "end": hei,
            "mean": hei_sum / cfg.substeps_per_step,
            "rms": jnp.sqrt(hei_sq_sum / cfg.substeps_per_step),
        }[cfg.reward_hei]
        finite = jnp.all(jnp.isfinite(obs)) & jnp.all(jnp.isfinite(reward_hei)) & jax_util.all_finite(phys)
        pitch = phys.exo_qpos[PITCH_INDEX]
        terminated = (
            (jnp.abs(pitch) > constants.MAX_ABS_EXO_PITCH_RAD)
            | (jnp.abs(gap) > constants.MAX_BACK_VERTICAL_GAP_M)
            | ~finite
        )
        steps = ps.step + 1
        truncated = (steps >= cfg.horizon_steps) & ~terminated if cfg.time_limit else jnp.zeros((), bool)
        r = jnp.where(finite, reward(reward_hei, self.delta), 0.0)
        obs = jnp.where(finite, obs, 0.0)
        f32 = lambda x: x.astype(jnp.float32)
        metrics = dict(self._state_metrics(model, phys, hei, gap))
        metrics = {k: jnp.where(finite, v, 0.0) for k, v in metrics.items()}
        metrics.update(termination=f32(terminated), nonfinite=f32(~finite), max_abs_torque_nm=f32(max_torque))
        info = dict(state.info)
        info["truncation"] = f32(truncated)
        # Mean over the 2 kHz substeps of HEI^2: the RMS of Eq. (6) without aliasing.
        info["hei_sq_mean"] = jnp.where(finite, hei_sq_sum / cfg.substeps_per_step, 0.0)
        if cfg.privileged_critic:
            privileged = self._privileged(model, phys, hei, extra.get("variation"), extra.get("sensor_offset"))
            info["privileged_obs"] = jnp.where(finite, privileged, 0.0)
        if cfg.record_substep_hei:
            info["hei_substeps"] = jnp.where(finite, substep_forces[0], 0.0)
            info["grf_substeps"] = jnp.where(finite, substep_forces[1], 0.0)
        if cfg.record_substep_physics:
            info["physics_substeps"], info["substep_info"], info["substep_torque_nm"] = phys_substeps
        return state.replace(
            pipeline_state=EnvPipelineState(
                physics=phys, previous_target=target, filtered_target=filtered, step=steps, **extra
            ),
            obs=obs,
            reward=f32(r),
            done=f32(terminated | truncated),
            metrics=metrics,
            info=info,
        )

    # --- pieces -----------------------------------------------------------------------
    def _true_observation(self, phys, hei):
        """The 25 signals as they are (SI units, unscaled)."""
        return jnp.concatenate([physics.exo_joint_state(phys), hei]).astype(jnp.float32)

    def _privileged(self, model, phys, hei, variation, sensor_offset):
        """info["privileged_obs"] (EnvConfig.privileged_critic): the 25 true signals (over
        observation_scale), the wearer's 7 joint angles less the exo's (over
        ANGLE_ERROR_SCALE_RAD) and the wearer's rates, then the draw's features."""
        signals = self._true_observation(phys, hei)  # (25,): 7 (angle, rate) pairs (JOINT_NAMES), HEI
        human_angles, human_rates, _ = model.human_joint_motion(phys.time_s, phys.period_s, phys.phase0)
        parts = [
            signals / self.obs_scale,
            (human_angles - signals[0 : 2 * gait.NUM_JOINTS : 2]) / ANGLE_ERROR_SCALE_RAD,
            human_rates / RATE_SCALE_RAD_PER_S,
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
        """The observation (EnvConfig.observation_names) from this step's 25 signals, the
        observation before it (its newest frames become this one's older ones) and the
        action (rad) applied in the step."""
        cfg = self.config
        parts = [signals]
        if cfg.observation_history > 1:
            parts.append(earlier_obs[: signals.shape[0] * (cfg.observation_history - 1)])
        if cfg.observe_previous_action:
            parts.append(increment)
        return jnp.concatenate(parts) if len(parts) > 1 else signals

    def _observation(self, phys, hei):
        return self._scaled(self._true_observation(phys, hei))

    def _scaled(self, obs):
        return obs / self.obs_scale if self.config.scale_observations else obs

    def _sensed(self, true_obs, variation, offset, rng):
        """What the sensors report (randomize's sensor model): offset plus white noise,
        the HEI's in part proportional to |F|; then the fixed scales if asked."""
        n_exo = randomize.N_OBS - len(constants.HEI_COMPONENTS)
        relative = jnp.concatenate([jnp.zeros(n_exo), variation.hei_noise_fraction * jnp.abs(true_obs[n_exo:])])
        std = variation.obs_noise_std + relative
        return self._scaled(true_obs + offset + std * jax.random.normal(rng, true_obs.shape))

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
