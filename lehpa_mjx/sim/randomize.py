"""Domain randomisation: a different wearer, gait, fit, exoskeleton, ground and sensor
set in every episode, drawn inside the one jitted, vmapped program (after MuJoCo
Playground's `randomize.py`: per-episode model fields are arrays with a leading
batch axis, never a recompile). The ranges: docs/modelling-choices.md.

`RandomizationConfig` holds every range. `WearerPool`: a wearer's body comes from the
MjSpec builder (host code), so a pool is built once (`draw`: stature, mass and leg
proportions from the config's ranges; `of`: given wearers) and its differing model
fields stacked; an episode draws an index. `Variation`: one episode's draw of everything
else, and `apply(model, pool, variation)` its CoupledModel (`CoupledModel.varied`).
Sensor model (env): obs = true signal (`obs_latency_substeps` late) + offset + white
noise (`obs_noise_std`; HEI also `hei_noise_fraction` |F|), the offset a clipped random
walk (`obs_drift_std` per sqrt(s)); the PD target is `action_latency_substeps` late.
"""

import dataclasses
import math
from typing import Any, Mapping, Optional, Sequence

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from lehpa_mjx.infra import config_util
from lehpa_mjx.sim import constants, gait, model as model_lib, physics, subject as subject_lib

# Cuffs whose position along their segment is randomised: HEI site indices (HEI_SITES).
CUFF_SITES = ("back", "thigh_r", "shank_r", "thigh_l", "shank_l")
CUFF_SITE_INDEX = np.array([constants.HEI_SITES.index(s) for s in CUFF_SITES])
N_PACE_TERMS = 2  # the slow speed change and the stride-to-stride jitter
N_STRAPS = 1 + len(constants.HEI_SITES)  # the back's torsion spring, then the 9 linear pairs
N_OBS = len(constants.OBSERVATION_NAMES)
N_EXO_JOINTS = 6


def _range(lo, hi):
    return (float(lo), float(hi))


@dataclasses.dataclass(frozen=True)
class RandomizationConfig:
    """Ranges of the per-episode draw (uniform unless said). A range (lo, hi) with lo = hi
    (or a bound of 0) switches that factor off. Defaults: issue 15's ranges."""

    # Wearer, drawn into the pool: GB 10000-1988 P5 woman to P95 man (about 1.48-1.78 m,
    # 41-75 kg) and beyond, to 1.90 m / 95 kg; mass drawn independently of stature.
    stature_m: tuple = (1.48, 1.90)
    body_mass_kg: tuple = (41.0, 95.0)
    segment_scale: tuple = (0.95, 1.05)  # thigh and shank length, each, relative to stature
    wearer_pool_size: int = 64  # bodies built on the host (about 50 ms each)
    wearer_pool_seed: int = 0
    # Real walkers (lehpa_mjx.sim.subject names or folders): the pool's bodies and gaits come
    # from them, each subject's own body first, then bodies drawn from the ranges above that
    # walk a subject's gait (round robin; leg scales relative to the subject's, its feet and
    # stride as fractions of stature). Empty: the default wearer's gait (subject01) for all.
    subjects: tuple = ()
    # Gait: the wearer's joint angles are the reference series, changed per episode.
    amplitude_scale: tuple = (0.8, 1.2)  # per joint, every harmonic
    harmonic_scale: tuple = (0.9, 1.1)  # per joint and harmonic, on top
    angle_offset_rad: float = math.radians(3.0)  # per joint mean offset, +-
    period_jitter: float = 0.03  # pace jitter amplitude (fraction), over 2-3 strides
    speed_change: float = 0.3  # slow pace change amplitude (fraction), at 0.05-0.2 Hz ...
    speed_range_kmh: tuple = (2.5, 6.0)  # ... kept inside this range of walking speed
    # Interfaces: each strap's stiffness and damping, each cuff's position along its segment.
    strap_stiffness_scale: tuple = (0.7, 1.3)
    strap_damping_scale: tuple = (0.7, 1.3)
    cuff_offset_m: float = 0.02
    # Exoskeleton.
    exo_mass_scale: tuple = (0.8, 1.2)  # each body, mass and inertia
    actuator_strength: tuple = (0.8, 1.2)  # applied / commanded torque, each motor
    joint_friction_nms_per_rad: tuple = (0.0, 0.5)  # viscous, each of the 6 joints
    # Ground: static and kinetic friction coefficients together.
    ground_friction_scale: tuple = (0.6, 1.4)
    # Sensors: white noise std drawn per episode in [0, max]; offsets drawn in [-max, max].
    angle_noise_rad: float = 0.01
    rate_noise_rad_per_s: float = 0.1
    hei_noise_n: float = 2.0  # forces, N (the back torque: this x 0.1 m, N m)
    hei_noise_fraction: float = 0.05  # of |F|
    angle_offset_max_rad: float = 0.01
    rate_offset_max_rad_per_s: float = 0.05
    hei_offset_max_n: float = 2.0
    drift_fraction_per_sqrt_s: float = 0.2  # random-walk std of the offset, of its max, per sqrt(s)
    # Timing: whole substeps (0.5 ms), drawn uniformly.
    obs_latency_s: tuple = (0.0, 0.02)
    action_latency_s: tuple = (0.0, 0.02)

    def __post_init__(self):
        for name in _RANGE_LIMITS:  # (low, high) pairs of numbers, lists accepted (JSON)
            value = getattr(self, name)
            if not (
                isinstance(value, (list, tuple))
                and len(value) == 2
                and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in value)
            ):
                raise ValueError(f"RandomizationConfig.{name} must be a (low, high) pair of numbers, got {value!r}")
            object.__setattr__(self, name, (float(value[0]), float(value[1])))
        if isinstance(self.subjects, list):
            object.__setattr__(self, "subjects", tuple(self.subjects))
        if not (isinstance(self.subjects, tuple) and all(isinstance(x, str) and x for x in self.subjects)):
            raise ValueError(
                f"RandomizationConfig.subjects must be a list of subject names or folders, got {self.subjects!r}"
            )
        config_util.check_fields(self, _RULES)
        if self.subjects and self.wearer_pool_size < len(self.subjects):
            raise ValueError(
                f"RandomizationConfig.wearer_pool_size ({self.wearer_pool_size}) must hold every one of the "
                f"{len(self.subjects)} subjects"
            )
        if self.wearer_pool_size < 1:
            raise ValueError(f"RandomizationConfig.wearer_pool_size ({self.wearer_pool_size}) must be >= 1")
        for name, value in ((f, getattr(self, f)) for f in _RANGE_LIMITS):
            lo, hi = _RANGE_LIMITS[name]
            if not lo <= value[0] <= value[1] <= hi:
                raise ValueError(f"RandomizationConfig.{name}={value}: need {lo} <= low <= high <= {hi}")
        if self.period_jitter + self.speed_change >= 1.0:
            raise ValueError("RandomizationConfig.period_jitter + speed_change must be < 1 (the pace never stops)")

    @property
    def max_latency_substeps(self) -> int:
        return max(substeps_of(self.obs_latency_s[1]), substeps_of(self.action_latency_s[1]))

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> "RandomizationConfig":
        return config_util.strict_from_dict(cls, values)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def substeps_of(seconds: float) -> int:
    return int(round(seconds / constants.PHYSICS_DT_S))


# Bounds of each range field: what the models can take.
_RANGE_LIMITS = {
    "stature_m": (1.2, 2.2),
    "body_mass_kg": (30.0, 150.0),
    "segment_scale": (0.8, 1.2),
    "amplitude_scale": (0.0, 2.0),
    "harmonic_scale": (0.0, 2.0),
    "speed_range_kmh": (0.5, 12.0),
    "strap_stiffness_scale": (0.1, 10.0),
    "strap_damping_scale": (0.1, 10.0),
    "exo_mass_scale": (0.1, 10.0),
    "actuator_strength": (0.0, 10.0),
    "joint_friction_nms_per_rad": (0.0, 100.0),
    "ground_friction_scale": (0.1, 3.0),
    "obs_latency_s": (0.0, 0.04),
    "action_latency_s": (0.0, 0.04),
}
_nonneg = lambda v: 0 <= v < math.inf
_RULES = {  # the scalar fields' (check, meaning); their types are the fields' own, the ranges' checked above
    "wearer_pool_size": (lambda v: v >= 1, "an int >= 1"),
    "wearer_pool_seed": (lambda v: True, "an int"),
    "angle_offset_rad": (lambda v: 0 <= v <= 0.2, "a float in [0, 0.2] rad"),
    "period_jitter": (lambda v: 0 <= v < 0.5, "a float in [0, 0.5)"),
    "speed_change": (lambda v: 0 <= v < 0.9, "a float in [0, 0.9)"),
    "cuff_offset_m": (lambda v: 0 <= v <= 0.05, "a float in [0, 0.05] m"),
    **{
        name: (_nonneg, "a finite float >= 0")
        for name in (
            "angle_noise_rad",
            "rate_noise_rad_per_s",
            "hei_noise_n",
            "hei_noise_fraction",
            "angle_offset_max_rad",
            "rate_offset_max_rad_per_s",
            "hei_offset_max_n",
            "drift_fraction_per_sqrt_s",
        )
    },
}
BACK_TORQUE_ARM_M = 0.1  # the back torque sensor's noise and offset: the force figures x this


@flax.struct.dataclass
class Variation:
    """One episode's draw (add a leading axis to batch). `nominal` is the identity."""

    wearer_index: jax.Array  # () int32, into the WearerPool
    amplitude_scale: jax.Array  # (7,) gait.JOINT_NAMES
    harmonic_scale: jax.Array  # (H, 7)
    angle_offset_rad: jax.Array  # (7,)
    pace: gait.PhaseModulation  # (N_PACE_TERMS,) each
    strap_stiffness_scale: jax.Array  # (10,) back torsion, then constants.HEI_SITES
    strap_damping_scale: jax.Array  # (10,)
    cuff_offset_m: jax.Array  # (5,) CUFF_SITES, along the segment's axis (+ towards the proximal joint)
    exo_mass_scale: jax.Array  # (n_exo_bodies,) exo bodies 1.. (trunk, thigh_r, ...)
    actuator_strength: jax.Array  # (4,) ACTION_JOINTS
    joint_friction_nms_per_rad: jax.Array  # (6,) the exo's hip, knee, ankle joints (r, l)
    ground_friction_scale: jax.Array  # ()
    obs_noise_std: jax.Array  # (25,) white noise, observation units
    hei_noise_fraction: jax.Array  # () of |F|, on the 11 HEI signals
    obs_offset: jax.Array  # (25,) the sensor offsets at reset
    obs_drift_std: jax.Array  # (25,) random-walk std per sqrt(s)
    obs_offset_max: jax.Array  # (25,) bound of the drifting offset
    obs_latency_substeps: jax.Array  # () int32
    action_latency_substeps: jax.Array  # () int32


class WearerPool:
    """Wearers built on the host, their differing model fields stacked (leading axis:
    wearer). `take(i)` gives one wearer's fields (traced index fine)."""

    def __init__(
        self,
        wearers: Sequence[model_lib.Wearer],
        exo: model_lib.ExoDesign = model_lib.ExoDesign(),
        config: physics.PhysicsConfig = physics.PhysicsConfig(),
        gaits: Optional[Sequence[gait.GaitSeries]] = None,
        subject_names: Optional[Sequence[str]] = None,
    ):
        """`gaits`: each wearer's reference gait (default: the model's, subject01's, for all);
        `subject_names`: whose body or gait each wearer is (for reports)."""
        if not wearers:
            raise ValueError("WearerPool needs at least one wearer")
        self.wearers = tuple(wearers)
        if gaits is not None and len(gaits) != len(self.wearers):
            raise ValueError(f"WearerPool: {len(gaits)} gaits for {len(self.wearers)} wearers")
        self.subject_names = tuple(subject_names) if subject_names else None
        models = [physics.CoupledModel(w, exo, config) for w in self.wearers]
        # The gaits, stacked (None: every wearer walks the model's own).
        self._gait = None if gaits is None else jax.tree.map(lambda *x: jnp.stack(x), *gaits)
        first = models[0]
        self.nominal_model = first
        # mjx.Model leaves: stacked where any wearer differs, else shared (Playground's in_axes).
        leaves, self._treedef = jax.tree.flatten(first.mjx_exo)
        per_model = [jax.tree.leaves(m.mjx_exo) for m in models]
        self._stacked = {}
        for i, leaf in enumerate(leaves):
            values = [np.asarray(p[i]) for p in per_model]
            if any(v.shape != values[0].shape or not np.array_equal(v, values[0]) for v in values[1:]):
                self._stacked[i] = jnp.asarray(np.stack(values))
        self._leaves = leaves
        human_fields = ("body_pos", "body_ipos", "body_mass", "site_pos")
        self._human = {
            f: jnp.asarray(np.stack([getattr(m.human, f) for m in models]), jnp.float32) for f in human_fields
        }
        self._human_mass = jnp.asarray([m.human.mass_kg for m in models], jnp.float32)
        self._root_offset = jnp.stack([m.root_offset for m in models])
        self.stride_length_m = np.array([w.stride_length_m for w in self.wearers], np.float32)
        self.weight_n = np.array([m.weight_n for m in models], np.float32)
        # (n, 4) stature m, mass kg, thigh and shank scales: the privileged features' body.
        self.body = np.array(
            [(w.stature_m, w.body_mass_kg, w.thigh_scale, w.shank_scale) for w in self.wearers], np.float32
        )

    def __len__(self) -> int:
        return len(self.wearers)

    @classmethod
    def draw(
        cls,
        config: RandomizationConfig,
        exo: model_lib.ExoDesign = model_lib.ExoDesign(),
        physics_config: physics.PhysicsConfig = physics.PhysicsConfig(),
    ) -> "WearerPool":
        """`config.wearer_pool_size` wearers from the config's ranges (its own seed); the
        first is the default wearer, so that the nominal body is always in the pool. With
        `config.subjects`, from them (RandomizationConfig.subjects)."""
        if config.subjects:
            return cls._of_subjects(config, exo, physics_config)
        rng = np.random.default_rng(config.wearer_pool_seed)
        n = config.wearer_pool_size - 1
        u = lambda r: rng.uniform(r[0], r[1], n)
        stature, mass = u(config.stature_m), u(config.body_mass_kg)
        thigh, shank = u(config.segment_scale), u(config.segment_scale)
        wearers = [model_lib.Wearer()] + [
            model_lib.Wearer(float(s), float(m), float(t), float(k)) for s, m, t, k in zip(stature, mass, thigh, shank)
        ]
        return cls(wearers, exo, physics_config)

    @classmethod
    def _of_subjects(cls, config: RandomizationConfig, exo, physics_config) -> "WearerPool":
        walkers = [subject_lib.load(spec) for spec in config.subjects]
        rng = np.random.default_rng(config.wearer_pool_seed)
        wearers, gaits, names = [], [], []
        for k in range(config.wearer_pool_size):
            walker = walkers[k % len(walkers)]
            wearer = walker.wearer
            if k >= len(walkers):  # a drawn body walking this subject's gait
                leg = lambda scale: float(np.clip(scale * rng.uniform(*config.segment_scale), 0.8, 1.2))
                wearer = dataclasses.replace(
                    wearer,
                    stature_m=float(rng.uniform(*config.stature_m)),
                    body_mass_kg=float(rng.uniform(*config.body_mass_kg)),
                    thigh_scale=leg(wearer.thigh_scale),
                    shank_scale=leg(wearer.shank_scale),
                )
            wearers.append(wearer)
            gaits.append(walker.reference_series(physics_config.gait_harmonics))
            names.append(walker.name)
        return cls(wearers, exo, physics_config, gaits, names)

    def take(self, index):
        """(mjx_exo, human kinematics arrays dict, root_offset, gait series or None) of
        wearer `index`."""
        leaves = [self._stacked[i][index] if i in self._stacked else leaf for i, leaf in enumerate(self._leaves)]
        mjx_exo = jax.tree.unflatten(self._treedef, leaves)
        human = {f: v[index] for f, v in self._human.items()}
        human["mass_kg"] = self._human_mass[index]
        series = None if self._gait is None else jax.tree.map(lambda x: x[index], self._gait)
        return mjx_exo, human, self._root_offset[index], series


def nominal(model: physics.CoupledModel) -> Variation:
    """The identity draw: `apply` gives the nominal model's numbers (wearer 0 of the pool)."""
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    zeros = lambda *shape: jnp.zeros(shape, jnp.float32)
    ones = lambda *shape: jnp.ones(shape, jnp.float32)
    n_bodies = model.mj_exo.nbody - 1
    return Variation(
        wearer_index=jnp.zeros((), jnp.int32),
        amplitude_scale=ones(gait.NUM_JOINTS),
        harmonic_scale=ones(model.gait.n_harmonics, gait.NUM_JOINTS),
        angle_offset_rad=zeros(gait.NUM_JOINTS),
        pace=gait.PhaseModulation(zeros(N_PACE_TERMS), ones(N_PACE_TERMS), zeros(N_PACE_TERMS)),
        strap_stiffness_scale=ones(N_STRAPS),
        strap_damping_scale=ones(N_STRAPS),
        cuff_offset_m=zeros(len(CUFF_SITES)),
        exo_mass_scale=ones(n_bodies),
        actuator_strength=ones(len(constants.ACTION_JOINTS)),
        joint_friction_nms_per_rad=zeros(N_EXO_JOINTS),
        ground_friction_scale=f32(1.0),
        obs_noise_std=zeros(N_OBS),
        hei_noise_fraction=f32(0.0),
        obs_offset=zeros(N_OBS),
        obs_drift_std=zeros(N_OBS),
        obs_offset_max=zeros(N_OBS),
        obs_latency_substeps=jnp.zeros((), jnp.int32),
        action_latency_substeps=jnp.zeros((), jnp.int32),
    )


def per_signal(angle, rate, hei_n):
    """(25,) in observation order: 7 (angle, rate) pairs, then the back torque and 10 forces."""
    exo = np.tile([angle, rate], 7)
    hei = np.full(len(constants.HEI_COMPONENTS), hei_n)
    hei[0] = hei_n * BACK_TORQUE_ARM_M
    return jnp.asarray(np.concatenate([exo, hei]), jnp.float32)


def noise_maxima(config: RandomizationConfig):
    """(25,) the largest white-noise std of each observed signal (observation order)."""
    return per_signal(config.angle_noise_rad, config.rate_noise_rad_per_s, config.hei_noise_n)


def speed_change_room(speed_kmh, speed_range_kmh):
    """The largest slow-pace amplitude (fraction) that keeps `speed_kmh` x (1 +- a) inside
    `speed_range_kmh` (numpy or jnp)."""
    v_lo, v_hi = speed_range_kmh
    return jnp.clip(jnp.minimum(v_hi / speed_kmh - 1.0, 1.0 - v_lo / speed_kmh), 0.0, None)


def sample(
    config: RandomizationConfig,
    rng: jax.Array,
    model: physics.CoupledModel,
    pool: WearerPool,
    speed_kmh,
    wearer_index=None,
) -> tuple[Variation, jax.Array]:
    """One episode's draw and its mean gait period (jittable; vmap over `rng` and
    `speed_kmh` to batch): the period walks the drawn wearer's stride at `speed_kmh`.
    `wearer_index`: this wearer of the pool instead of a drawn one (the rest unchanged)."""
    keys = iter(jax.random.split(rng, 24))
    u = lambda shape, r: jax.random.uniform(next(keys), shape, minval=r[0], maxval=r[1])
    sym = lambda shape, bound: jax.random.uniform(next(keys), shape, minval=-bound, maxval=bound)
    wearer = jax.random.randint(next(keys), (), 0, len(pool))
    wearer = wearer if wearer_index is None else jnp.asarray(wearer_index, jnp.int32)
    n_h = model.gait.n_harmonics
    period_s = constants.period_from_speed_kmh(speed_kmh, jnp.asarray(pool.stride_length_m)[wearer])
    # Pace: a slow speed change inside the config's speed range, and a faster jitter.
    slow = jnp.minimum(u((), (0.0, config.speed_change)), speed_change_room(speed_kmh, config.speed_range_kmh))
    jitter = u((), (0.0, config.period_jitter))
    pace = gait.PhaseModulation(
        amplitude=jnp.stack([slow, jitter]),
        frequency_hz=jnp.stack([u((), (0.05, 0.2)), u((), (0.35, 0.5)) / period_s]),
        phase_rad=u((N_PACE_TERMS,), (0.0, 2.0 * math.pi)),
    )
    noise_max = noise_maxima(config)
    offset_max = per_signal(config.angle_offset_max_rad, config.rate_offset_max_rad_per_s, config.hei_offset_max_n)
    latency = lambda r: jax.random.randint(next(keys), (), substeps_of(r[0]), substeps_of(r[1]) + 1)
    variation = Variation(
        wearer_index=wearer.astype(jnp.int32),
        amplitude_scale=u((gait.NUM_JOINTS,), config.amplitude_scale),
        harmonic_scale=u((n_h, gait.NUM_JOINTS), config.harmonic_scale),
        angle_offset_rad=sym((gait.NUM_JOINTS,), config.angle_offset_rad),
        pace=pace,
        strap_stiffness_scale=u((N_STRAPS,), config.strap_stiffness_scale),
        strap_damping_scale=u((N_STRAPS,), config.strap_damping_scale),
        cuff_offset_m=sym((len(CUFF_SITES),), config.cuff_offset_m),
        exo_mass_scale=u((model.mj_exo.nbody - 1,), config.exo_mass_scale),
        actuator_strength=u((len(constants.ACTION_JOINTS),), config.actuator_strength),
        joint_friction_nms_per_rad=u((N_EXO_JOINTS,), config.joint_friction_nms_per_rad),
        ground_friction_scale=u((), config.ground_friction_scale),
        obs_noise_std=noise_max * jax.random.uniform(next(keys), ()),  # one noise level per episode
        hei_noise_fraction=u((), (0.0, config.hei_noise_fraction)),
        obs_offset=offset_max * jax.random.uniform(next(keys), (N_OBS,), minval=-1.0, maxval=1.0),
        obs_drift_std=offset_max * config.drift_fraction_per_sqrt_s,
        obs_offset_max=offset_max,
        obs_latency_substeps=latency(config.obs_latency_s),
        action_latency_substeps=latency(config.action_latency_s),
    )
    return variation, period_s


# Fixed scales of the privileged features (`privileged_features`): a factor's typical
# deviation from nominal, the half-width of its default range (issue 15's), so that each
# feature is O(1) there whatever a config's own ranges.
_BODY_NOMINAL = np.array([constants.DEFAULT_STATURE_M, constants.DEFAULT_BODY_MASS_KG, 1.0, 1.0], np.float32)
_BODY_SCALE = np.array([0.2, 25.0, 0.05, 0.05], np.float32)  # stature m, mass kg, thigh, shank
_DEFAULT_RANGES = RandomizationConfig()


def _half_width(r) -> float:
    return (r[1] - r[0]) / 2.0


def privileged_features(config: RandomizationConfig, pool: WearerPool, variation: Variation, sensor_offset):
    """What an episode's draw hides from the policy, as a flat O(1) vector for an
    asymmetric critic (env.EnvConfig.privileged_critic): the wearer's body (stature,
    mass, thigh and shank scales), gait amplitudes and offsets, straps, cuffs, exo masses,
    motors, joint and ground friction, the sensors' noise and current offsets, and both
    latencies, each as its deviation from nominal over a fixed scale. Sensor figures and
    latencies are relative to the config's maxima (0 where a maximum is 0)."""
    v = variation
    body = jnp.asarray(pool.body)[v.wearer_index]
    d = _DEFAULT_RANGES
    relative = lambda x, bound: jnp.where(bound > 0, x / jnp.where(bound > 0, bound, 1.0), 0.0)
    latency = lambda k, r: relative(jnp.asarray(k, jnp.float32), jnp.float32(substeps_of(r[1])))
    parts = [
        (body - _BODY_NOMINAL) / _BODY_SCALE,  # (4,)
        (v.amplitude_scale - 1.0) / _half_width(d.amplitude_scale),  # (7,)
        v.angle_offset_rad / d.angle_offset_rad,  # (7,)
        (v.strap_stiffness_scale - 1.0) / _half_width(d.strap_stiffness_scale),  # (10,)
        (v.strap_damping_scale - 1.0) / _half_width(d.strap_damping_scale),  # (10,)
        v.cuff_offset_m / d.cuff_offset_m,  # (5,)
        (v.exo_mass_scale - 1.0) / _half_width(d.exo_mass_scale),  # (n_exo_bodies,)
        (v.actuator_strength - 1.0) / _half_width(d.actuator_strength),  # (4,)
        v.joint_friction_nms_per_rad / d.joint_friction_nms_per_rad[1],  # (6,)
        ((v.ground_friction_scale - 1.0) / _half_width(d.ground_friction_scale))[None],
        relative(v.obs_noise_std, noise_maxima(config)),  # (25,)
        relative(v.hei_noise_fraction, jnp.float32(config.hei_noise_fraction))[None],
        relative(sensor_offset, v.obs_offset_max),  # (25,) within the draw's drift bound
        jnp.stack(
            [
                latency(v.obs_latency_substeps, config.obs_latency_s),
                latency(v.action_latency_substeps, config.action_latency_s),
            ]
        ),
    ]
    return jnp.concatenate([jnp.ravel(x) for x in parts]).astype(jnp.float32)


def apply(model: physics.CoupledModel, pool: WearerPool, variation: Variation) -> physics.CoupledModel:
    """The CoupledModel of one episode's draw (unbatched; vmap the caller over episodes)."""
    v = variation
    mjx_exo, human_arrays, root_offset, pool_gait = pool.take(v.wearer_index)
    # Cuffs move along their segment's axis, on both sides of the strap (no preload).
    exo_sites = jnp.asarray(model.hei_site_ids[CUFF_SITE_INDEX])
    site_pos = mjx_exo.site_pos.at[exo_sites, 2].add(v.cuff_offset_m)
    human_site_pos = human_arrays["site_pos"].at[CUFF_SITE_INDEX, 1].add(v.cuff_offset_m)
    mass_scale = jnp.concatenate([jnp.ones(1), v.exo_mass_scale])
    mjx_exo = mjx_exo.replace(
        site_pos=site_pos,
        body_mass=mjx_exo.body_mass * mass_scale,
        body_inertia=mjx_exo.body_inertia * mass_scale[:, None],
    )
    human = _human_kinematics(model.human, {**human_arrays, "site_pos": human_site_pos})
    series = model.gait if pool_gait is None else pool_gait
    shape = v.amplitude_scale[None] * v.harmonic_scale  # (H, 7)
    series = gait.GaitSeries(mean=series.mean + v.angle_offset_rad, cos=series.cos * shape, sin=series.sin * shape)
    joint_damping = jnp.zeros(model.mj_exo.nv).at[3:].set(v.joint_friction_nms_per_rad)
    return model.varied(
        mjx_exo=mjx_exo,
        human=human,
        root_offset=root_offset,
        gait=series,
        phase_modulation=v.pace,
        back_torsion_stiffness=model.back_torsion_stiffness * v.strap_stiffness_scale[0],
        back_torsion_damping=model.back_torsion_damping * v.strap_damping_scale[0],
        hei_stiffness=model.hei_stiffness * v.strap_stiffness_scale[1:],
        hei_damping=model.hei_damping * v.strap_damping_scale[1:],
        friction_static=model.friction_static * v.ground_friction_scale,
        friction_dynamic=model.friction_dynamic * v.ground_friction_scale,
        actuator_strength=v.actuator_strength,
        joint_damping_extra=joint_damping,
    )


def _human_kinematics(template: physics.HumanKinematics, arrays: dict) -> physics.HumanKinematics:
    """A copy of `template` (its tree structure and hinge tables) with one wearer's arrays."""
    out = object.__new__(physics.HumanKinematics)
    out.__dict__.update(template.__dict__)
    out.__dict__.update(arrays)
    return out
