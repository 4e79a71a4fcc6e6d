"""Domain randomisation (lehpa_mjx.sim.randomize): every draw inside its range, a batch of
pooled wearers equal to each wearer's own model, the gait's varying pace against its
derivatives, and the sensor model and latencies doing what they say.

Few compiles: one vmapped draw, one physics rollout of the pool and one per direct
model, one env step (8 substeps) shared by every sensor check.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lehpa_mjx import env as env_lib
from lehpa_mjx.sim import constants, gait, model as model_lib, physics, randomize

POOL_WEARERS = (model_lib.Wearer(), model_lib.Wearer(1.50, 45.0, 0.96, 1.04), model_lib.Wearer(1.88, 92.0, 1.03, 0.97))
SUBSTEPS = 8  # a short policy step for the env checks
CONFIG = randomize.RandomizationConfig(wearer_pool_size=3, obs_latency_s=(0.0, 0.004), action_latency_s=(0.0, 0.004))


pytestmark = pytest.mark.usefixtures("key_reuse_checks")  # tests/conftest.py


@pytest.fixture(scope="module")
def pool():
    return randomize.WearerPool(POOL_WEARERS)


@pytest.fixture(scope="module")
def model(pool):
    return pool.nominal_model


# --- config ------------------------------------------------------------------------
def test_config_checks_ranges_and_keys():
    assert randomize.RandomizationConfig.from_dict({"stature_m": [1.5, 1.8]}).stature_m == (1.5, 1.8)
    with pytest.raises(ValueError, match="stature_m"):
        randomize.RandomizationConfig(stature_m=(1.8, 1.5))
    with pytest.raises(ValueError, match="ground_friction_scale"):
        randomize.RandomizationConfig(ground_friction_scale=(0.6,))
    with pytest.raises(ValueError, match="unknown RandomizationConfig key"):
        randomize.RandomizationConfig.from_dict({"statue_m": [1.5, 1.8]})
    with pytest.raises(ValueError, match="latency"):  # longer than a policy step of 8 substeps
        env_lib.EnvConfig(substeps_per_step=SUBSTEPS, randomization=randomize.RandomizationConfig())
    from_json = env_lib.EnvConfig.from_dict({"randomization": {"wearer_pool_size": 5}})
    assert from_json.randomization.wearer_pool_size == 5
    assert env_lib.EnvConfig.from_dict(from_json.to_dict()) == from_json


# --- draws ---------------------------------------------------------------------------
def test_every_draw_lies_in_its_range(model, pool):
    n = 512
    keys = jax.random.split(jax.random.PRNGKey(3), n)
    speeds = jnp.linspace(2.8, 5.6, n)
    v, period = jax.jit(jax.vmap(lambda k, s: randomize.sample(CONFIG, k, model, pool, s)))(keys, speeds)
    v, period = jax.tree.map(np.asarray, (v, period))
    c = CONFIG

    def within(x, lo, hi, spread=True):
        assert x.min() >= lo - 1e-6 and x.max() <= hi + 1e-6, (x.min(), x.max(), lo, hi)
        if spread:  # a draw, not a constant: it covers most of the range
            assert x.max() - x.min() > 0.8 * (hi - lo), (x.min(), x.max(), lo, hi)

    within(v.amplitude_scale, *c.amplitude_scale)
    within(v.harmonic_scale, *c.harmonic_scale)
    within(v.angle_offset_rad, -c.angle_offset_rad, c.angle_offset_rad)
    within(v.strap_stiffness_scale, *c.strap_stiffness_scale)
    within(v.strap_damping_scale, *c.strap_damping_scale)
    within(v.cuff_offset_m, -c.cuff_offset_m, c.cuff_offset_m)
    within(v.exo_mass_scale, *c.exo_mass_scale)
    within(v.actuator_strength, *c.actuator_strength)
    within(v.joint_friction_nms_per_rad, *c.joint_friction_nms_per_rad)
    within(v.ground_friction_scale, *c.ground_friction_scale)
    noise_max = np.asarray(randomize.noise_maxima(c))
    within(v.obs_noise_std / noise_max, 0.0, 1.0)
    within(v.hei_noise_fraction, 0.0, c.hei_noise_fraction)
    within(v.obs_offset / v.obs_offset_max, -1.0, 1.0)
    within(v.obs_latency_substeps, 0, 8)
    within(v.action_latency_substeps, 0, 8)
    assert set(np.unique(v.wearer_index)) == {0, 1, 2}
    # The period walks the drawn wearer's stride at the drawn speed; the pace's slow change
    # stays inside the speed range, its jitter inside its bound.
    np.testing.assert_allclose(period, 3.6 * pool.stride_length_m[v.wearer_index] / np.asarray(speeds), rtol=1e-5)
    slow, jitter = v.pace.amplitude[:, 0], v.pace.amplitude[:, 1]
    within(jitter, 0.0, c.period_jitter)
    within(slow, 0.0, c.speed_change, spread=False)
    fastest, slowest = np.asarray(speeds) * (1 + slow), np.asarray(speeds) * (1 - slow)
    assert fastest.max() <= c.speed_range_kmh[1] + 1e-4 and slowest.min() >= c.speed_range_kmh[0] - 1e-4
    within(v.pace.frequency_hz[:, 0], 0.05, 0.2)
    within(v.pace.frequency_hz[:, 1] * period, 0.35, 0.5)


def test_pooled_wearers_lie_in_their_ranges():
    config = randomize.RandomizationConfig(wearer_pool_size=40)
    wearers = randomize.WearerPool.draw(config).wearers
    assert wearers[0] == model_lib.Wearer()  # the nominal body is always in the pool
    stature = np.array([w.stature_m for w in wearers[1:]])
    mass = np.array([w.body_mass_kg for w in wearers[1:]])
    scales = np.array([(w.thigh_scale, w.shank_scale) for w in wearers[1:]])
    assert config.stature_m[0] <= stature.min() and stature.max() <= config.stature_m[1]
    assert config.body_mass_kg[0] <= mass.min() and mass.max() <= config.body_mass_kg[1]
    assert config.segment_scale[0] <= scales.min() and scales.max() <= config.segment_scale[1]
    assert stature.std() > 0.05 and mass.std() > 5.0


def test_apply_scales_the_fields_it_names(model, pool):
    """Each drawn factor lands on the model field it names, by hand."""
    base = randomize.nominal(model)
    v = base.replace(
        strap_stiffness_scale=jnp.linspace(0.7, 1.3, randomize.N_STRAPS),
        strap_damping_scale=jnp.full(randomize.N_STRAPS, 1.2),
        ground_friction_scale=jnp.float32(0.6),
        actuator_strength=jnp.array([0.8, 0.9, 1.1, 1.2]),
        exo_mass_scale=jnp.full(7, 1.1),
        joint_friction_nms_per_rad=jnp.full(6, 0.3),
        cuff_offset_m=jnp.full(5, 0.02),
        amplitude_scale=jnp.full(7, 1.2),
        angle_offset_rad=jnp.full(7, 0.05),
    )
    m = randomize.apply(model, pool, v)
    k = np.linspace(0.7, 1.3, randomize.N_STRAPS)
    np.testing.assert_allclose(m.hei_stiffness, model.hei_stiffness * k[1:], rtol=1e-6)
    np.testing.assert_allclose(m.back_torsion_stiffness, constants.BACK_TORSION_STIFFNESS_NM_PER_RAD * 0.7, rtol=1e-6)
    np.testing.assert_allclose(m.hei_damping, model.hei_damping * 1.2, rtol=1e-6)
    np.testing.assert_allclose(m.friction_static, constants.FRICTION_STATIC * 0.6, rtol=1e-6)
    np.testing.assert_allclose(
        m.actuator_qfrc(jnp.full(4, 10.0))[model.actuator_dof], [8.0, 9.0, 11.0, 12.0], rtol=1e-6
    )
    np.testing.assert_allclose(m.mjx_exo.body_mass[1:], model.mjx_exo.body_mass[1:] * 1.1, rtol=1e-6)
    np.testing.assert_allclose(m.joint_damping_extra, [0, 0, 0] + [0.3] * 6, rtol=1e-6)
    cuffs = model.hei_site_ids[randomize.CUFF_SITE_INDEX]
    np.testing.assert_allclose(m.mjx_exo.site_pos[cuffs, 2] - model.mjx_exo.site_pos[cuffs, 2], 0.02, atol=1e-7)
    np.testing.assert_allclose(
        m.human.site_pos[randomize.CUFF_SITE_INDEX, 1] - model.human.site_pos[randomize.CUFF_SITE_INDEX, 1],
        0.02,
        atol=1e-7,
    )
    np.testing.assert_allclose(m.gait.cos, model.gait.cos * 1.2, rtol=1e-6)
    np.testing.assert_allclose(m.gait.mean, model.gait.mean + 0.05, rtol=1e-6)
    with pytest.raises(ValueError, match="not per-episode fields"):
        model.varied(dt=0.001)


def test_a_batch_of_wearers_equals_each_wearer_alone(model, pool):
    """The pooled, vmapped wearers reproduce each wearer's own CoupledModel (passive, 60 substeps)."""
    n_substeps, phase0, period = 60, 0.3, 1.1

    def run(m):
        return physics.simulate(m, m.reset(phase0, period), n_substeps)

    def pooled(index):
        return run(randomize.apply(model, pool, randomize.nominal(model).replace(wearer_index=index)))

    batch = jax.jit(jax.vmap(pooled))(jnp.arange(len(POOL_WEARERS)))
    for k in (0, 2):  # the nominal body (the static model) and the tall, heavy one (its own model)
        alone = jax.jit(lambda: run(physics.CoupledModel(POOL_WEARERS[k]) if k else model))()
        for got, want in (
            (batch[0].exo_qpos[k], alone[0].exo_qpos),
            (batch[0].human_root_pos[k], alone[0].human_root_pos),
            (batch[2].hei[k], alone[2].hei),
            (batch[2].contact_normal_n[k], alone[2].contact_normal_n),
        ):
            # float32 programs of different shapes: the stiff contact amplifies rounding to ~1e-3 N
            np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=2e-3, atol=1e-2)
    # The bodies differ, far beyond that: the tall, heavy wearer's HEI is not the small one's.
    assert np.abs(np.asarray(batch[2].hei[1] - batch[2].hei[2])).max() > 1.0


def test_a_varying_pace_is_the_derivative_of_its_phase(model):
    """phase' and phase'' of `modulated_phase` against finite differences, and the joint
    rates against differences of the angles; zero amplitudes give the steady pace."""
    mod = gait.PhaseModulation(
        amplitude=jnp.array([0.25, 0.03]), frequency_hz=jnp.array([0.15, 0.4]), phase_rad=jnp.array([0.4, 2.0])
    )
    t = jnp.linspace(0.1, 4.9, 9)
    h = 1e-3
    phase = jax.vmap(lambda s: gait.modulated_phase(s, 1.1, 0.2, mod))
    p, rate, accel = phase(t)
    np.testing.assert_allclose((phase(t + h)[0] - phase(t - h)[0]) / (2 * h), rate, rtol=2e-3)
    np.testing.assert_allclose((phase(t + h)[1] - phase(t - h)[1]) / (2 * h), accel, rtol=2e-2, atol=2e-3)
    assert float(gait.modulated_phase(0.0, 1.1, 0.2, mod)[0]) == pytest.approx(0.2, abs=1e-7)
    q = jax.vmap(lambda s: gait.modulated_angles_rates_accels(model.gait, s, 1.1, 0.2, mod))
    np.testing.assert_allclose((q(t + h)[0] - q(t - h)[0]) / (2 * h), q(t)[1], rtol=2e-2, atol=2e-2)
    steady = gait.PhaseModulation(jnp.zeros(2), jnp.ones(2), jnp.zeros(2))
    for a, b in zip(
        jax.vmap(lambda s: gait.modulated_angles_rates_accels(model.gait, s, 1.1, 0.2, steady))(t),
        jax.vmap(lambda s: gait.angles_rates_accels(model.gait, s, 1.1, 0.2))(t),
    ):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


# --- latency and sensors ---------------------------------------------------------------
@pytest.mark.parametrize("interpolation", ["ramp", "hold"])
def test_an_action_latency_of_k_substeps_shifts_the_applied_target_by_k(interpolation):
    n = 8
    targets = jax.random.normal(jax.random.PRNGKey(0), (4, 4))  # T0..T3

    def applied(m, k):  # step m's targets: ramp T_{m-1} -> T_m, or T_m held
        if interpolation == "ramp":
            return env_lib.delayed_targets(targets[m - 2], targets[m - 1], targets[m - 1], targets[m], n, k)
        return env_lib.delayed_targets(targets[m - 1], targets[m - 1], targets[m], targets[m], n, k)

    on_time = jnp.concatenate([applied(2, 0), applied(3, 0)])  # steps 2 and 3, substeps 1..2n
    for k in range(n + 1):
        np.testing.assert_allclose(applied(3, k), on_time[n - k : 2 * n - k], rtol=1e-6, atol=1e-6)


@pytest.fixture(scope="module")
def sensor_env(model, pool):
    cfg = env_lib.EnvConfig(
        substeps_per_step=SUBSTEPS,
        randomization=CONFIG,
        record_substep_physics=True,
        time_limit=False,
        privileged_critic=True,
    )
    env = env_lib.ExoEnv(cfg, model, pool)
    return env, jax.jit(env.reset_to), jax.jit(env.step)


def _rollout(sensor_env, variation, n_steps=12):
    env, reset, step = sensor_env
    # The draw's own dtypes (a weak-typed leaf would be a new signature: a recompile).
    variation = jax.tree.map(lambda x, like: jnp.asarray(x, like.dtype), variation, randomize.nominal(env.model))
    s = reset(0.2, 1.1, variation, jax.random.PRNGKey(5))
    out = [s]
    for _ in range(n_steps):
        s = step(s, jnp.array([0.02, -0.01, 0.03, 0.0]))
        out.append(s)
    return out


def test_an_observation_latency_of_k_substeps_reports_the_signals_k_substeps_old(model, sensor_env):
    k = 3
    late = randomize.nominal(model).replace(obs_latency_substeps=jnp.int32(k))
    states = _rollout(sensor_env, late, n_steps=2)
    s = states[-1]
    before = jax.tree.map(lambda x: x[SUBSTEPS - k - 1], s.info["physics_substeps"])  # after substep n - k
    expected = np.concatenate([physics.exo_joint_state(before), s.info["substep_info"].hei[SUBSTEPS - k]])
    np.testing.assert_allclose(s.obs, expected, rtol=1e-6, atol=1e-6)
    on_time = _rollout(sensor_env, randomize.nominal(model), n_steps=2)[-1]
    end = s.pipeline_state.physics  # the same motion: latency changes what is seen, not what happens
    np.testing.assert_allclose(on_time.pipeline_state.physics.exo_qpos, end.exo_qpos, rtol=1e-6)
    hei, _ = model.hei_and_back_gap(end)
    np.testing.assert_allclose(on_time.obs, np.concatenate([physics.exo_joint_state(end), hei]), rtol=1e-4, atol=1e-3)
    assert np.abs(np.asarray(s.obs) - np.asarray(on_time.obs)).max() > 1e-3


def test_sensor_noise_offsets_and_drift_do_what_they_say(model, sensor_env):
    base = randomize.nominal(model)
    exact = np.stack([s.obs for s in _rollout(sensor_env, base)[1:]])
    std = jnp.asarray(randomize.per_signal(0.01, 0.1, 2.0))
    noisy = np.stack([s.obs for s in _rollout(sensor_env, base.replace(obs_noise_std=std))[1:]])
    error = (noisy - exact) / np.asarray(std)  # 12 steps x 25 signals of unit noise
    assert abs(error.mean()) < 0.2 and 0.85 < error.std() < 1.15
    relative = np.stack([s.obs for s in _rollout(sensor_env, base.replace(hei_noise_fraction=jnp.float32(0.05)))[1:]])
    hei = slice(14, None)
    share = (relative[:, hei] - exact[:, hei]) / np.abs(exact[:, hei])
    assert 0.04 < share.std() < 0.06 and np.all(relative[:, :14] == exact[:, :14])
    offset = jnp.linspace(-1.0, 1.0, randomize.N_OBS)
    shifted = np.stack(
        [
            s.obs
            for s in _rollout(
                sensor_env, base.replace(obs_offset=offset, obs_offset_max=jnp.full(randomize.N_OBS, 2.0))
            )[1:]
        ]
    )
    np.testing.assert_allclose(shifted - exact, np.broadcast_to(offset, exact.shape), atol=1e-4)
    bound = jnp.full(randomize.N_OBS, 0.5)
    drifting = [
        s
        for s in _rollout(sensor_env, base.replace(obs_offset_max=bound, obs_drift_std=jnp.full(randomize.N_OBS, 2.0)))[
            1:
        ]
    ]
    offsets = np.stack([s.pipeline_state.sensor_offset for s in drifting])
    np.testing.assert_allclose(np.stack([s.obs for s in drifting]) - exact, offsets, atol=1e-4)
    assert np.abs(offsets).max() <= 0.5 and np.abs(np.diff(offsets, axis=0)).max() > 0.05


def test_the_critics_privileged_inputs_are_the_exact_on_time_signals_and_the_draw(model, sensor_env):
    env = sensor_env[0]
    std = jnp.asarray(randomize.per_signal(0.01, 0.1, 2.0))
    hidden = randomize.nominal(model).replace(obs_latency_substeps=jnp.int32(3), obs_noise_std=std, wearer_index=2)
    s = _rollout(sensor_env, hidden, n_steps=2)[-1]
    privileged = np.asarray(s.info["privileged_obs"])
    assert privileged.shape == (env.privileged_observation_size,)
    phys = s.pipeline_state.physics
    varied = env.model_for(s.pipeline_state.variation)
    hei, _ = varied.hei_and_back_gap(phys)
    exact = np.concatenate([physics.exo_joint_state(phys), hei])
    np.testing.assert_allclose(privileged[:25] * env.obs_scale, exact, rtol=1e-4, atol=1e-3)
    assert np.abs(np.asarray(s.obs) - exact).max() > 1e-3  # the actor's view: late and noisy
    error = (varied.human_angles(phys) - np.asarray(phys.exo_qpos)[2:]) / env_lib.ANGLE_ERROR_SCALE_RAD
    np.testing.assert_allclose(privileged[25:32], error, rtol=1e-5, atol=1e-5)
    features = privileged[25 + 2 * gait.NUM_JOINTS :]
    stature, mass = POOL_WEARERS[2].stature_m, POOL_WEARERS[2].body_mass_kg
    np.testing.assert_allclose(features[:2], [(stature - 1.678) / 0.2, (mass - 59.0) / 25.0], rtol=1e-5)
    np.testing.assert_allclose(features[-2:], [3 / 8, 0.0])  # latencies over CONFIG's 8-substep maxima
    noise = features[-(2 + 25 + 1 + 25) : -(2 + 25 + 1)]  # obs_noise_std over its maxima
    np.testing.assert_allclose(noise, 1.0, rtol=1e-6)
