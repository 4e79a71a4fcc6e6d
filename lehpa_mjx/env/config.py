"""`EnvConfig`: every choice of the control problem, defaults in code, validated on
construction (each field's type its annotation's, lehpa_mjx.infra.config_util); and the
env section of a recorded policy completed with what the code did when it was recorded."""

import dataclasses
import math
from typing import Any, Mapping, Optional

from lehpa_mjx.infra import config_util
from lehpa_mjx.sim import constants, randomize

CONTROL_MODES = ("pd", "passive")
DELTA_KINDS = ("measured", "paper")
TARGET_INTERPOLATIONS = ("ramp", "hold")
REWARD_HEI_MODES = ("end", "mean", "rms")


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
_RULES = {  # field: (check, what a valid value is); the types are the fields' own
    "control": (_choice(CONTROL_MODES), f"one of {CONTROL_MODES}"),
    "pd_p_nm_per_rad": (_finite_nonneg, "a finite float >= 0"),
    "pd_d_nms_per_rad": (_finite_nonneg, "a finite float >= 0"),
    "torque_limit_nm": (_finite_pos, "a finite float > 0"),
    "target_interpolation": (_choice(TARGET_INTERPOLATIONS), f"one of {TARGET_INTERPOLATIONS}"),
    "filter_cutoff_hz": (_finite_nonneg, "a finite float >= 0 (0 = no filter)"),
    "delta": (_choice(DELTA_KINDS), f"one of {DELTA_KINDS}"),
    "delta_file": (lambda v: True, "a path string ('' = models/delta_measured.json)"),
    "reward_hei": (_choice(REWARD_HEI_MODES), f"one of {REWARD_HEI_MODES}"),
    "horizon_s": (_finite_pos, "a finite float > 0"),
    "substeps_per_step": (lambda v: v >= 1, "an int >= 1"),
    "period_min_s": (_finite_pos, "a finite float > 0"),
    "period_max_s": (_finite_pos, "a finite float > 0"),
    "oracle_lookahead_s": (_finite_nonneg, "a finite float >= 0"),
    "observation_history": (lambda v: v >= 1, "an int >= 1"),
    "subject": (lambda v: True, "a subject folder or bundled name ('' = subject01)"),
}
