"""The simulation core checked against physics: C MuJoCo, Newton's laws, the
contact law's bounds, batching, and passive walking (issue: coupled model)."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from lehpa_mjx.sim import constants, gait, passive, physics

jax.config.update("jax_debug_key_reuse", True)


@pytest.fixture(scope="module")
def model():
    return physics.CoupledModel()


@pytest.fixture(scope="module")
def rollout(model):
    """One passive rollout at 4.2 km/h from phase 0.3, every substep recorded."""
    state0 = model.reset(0.3, constants.period_from_speed_kmh(4.2))
    n = 600

    @jax.jit
    def run(s):
        def body(s, _):
            s1, info = model.substep(s, jnp.zeros(4))
            return s1, (s, info)

        return jax.lax.scan(body, s, None, length=n)

    final, (states, infos) = run(state0)
    return state0, jax.tree.map(np.asarray, states), jax.tree.map(np.asarray, infos)


def _human_qpos(model, root_pos, angles):
    return np.concatenate([np.asarray(root_pos) - model.mj_human.body_pos[1, [0, 2]], np.asarray(angles)])


def test_exo_dynamics_match_c_mujoco(model):
    """Same MJCF, same applied forces and motor torques: our step (the closed-form planar
    exo terms) vs mj_step."""
    m = model.mj_exo
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    d.qpos[:] = rng.uniform(-0.3, 0.3, m.nq)
    d.qvel[:] = rng.uniform(-1, 1, m.nv)
    n = 200
    qfrc = rng.normal(0, 20, (n, m.nv)).astype(np.float32)
    torque = rng.uniform(-100, 100, (n, m.nu)).astype(np.float32)

    @jax.jit
    def mjx_run(qpos, qvel):
        def body(c, inputs):
            f, tau = inputs
            kin = model.exo_kinematics(*c)
            return model.exo_integrate(kin, c[0], c[1], f + model.actuator_qfrc(tau))[:2], None

        return jax.lax.scan(body, (qpos, qvel), (qfrc, torque))[0]

    qpos, qvel = mjx_run(jnp.asarray(d.qpos, jnp.float32), jnp.asarray(d.qvel, jnp.float32))
    for k in range(n):
        d.qfrc_applied[:] = qfrc[k]
        d.ctrl[:] = torque[k]
        mujoco.mj_step(m, d)
    # float32 (MJX) against float64 (C) over 200 steps of 0.5 ms.
    np.testing.assert_allclose(np.asarray(qpos), d.qpos, atol=2e-5)
    np.testing.assert_allclose(np.asarray(qvel), d.qvel, atol=2e-3, rtol=1e-3)


def test_human_follows_the_reference_at_every_substep(model, rollout):
    """Human sites from our planar kinematics = C MuJoCo's on the human MJCF,
    with the joint angles of the reference at each substep's time."""
    _, states, _ = rollout
    mh = model.mj_human
    d = mujoco.MjData(mh)
    ids = [mujoco.mj_name2id(mh, mujoco.mjtObj.mjOBJ_SITE, f"human_{n}") for n in constants.HEI_SITES]
    for k in range(0, len(states.time_s), 50):
        ref, _, _ = gait.angles_rates_accels(model.gait, states.time_s[k], states.period_s[k], states.phase0[k])
        s = jax.tree.map(lambda x: x[k], states)
        np.testing.assert_allclose(np.asarray(model.human_angles(s)), np.asarray(ref), atol=1e-6)
        d.qpos[:] = _human_qpos(model, s.human_root_pos, ref)
        mujoco.mj_kinematics(mh, d)
        sites, _ = model.human.sites(jnp.asarray(s.human_root_pos), ref)
        np.testing.assert_allclose(np.asarray(sites), d.site_xpos[ids][:, [0, 2]], atol=2e-6)


def test_human_root_obeys_newtons_law(model, rollout):
    """m * (second difference of the human CoM, from C MuJoCo) / dt^2 = F_HEI + m g."""
    _, states, infos = rollout
    mh = model.mj_human
    d = mujoco.MjData(mh)
    com = []
    for k in range(len(states.time_s)):
        ref = np.asarray(
            gait.angles_rates_accels(model.gait, states.time_s[k], states.period_s[k], states.phase0[k])[0], np.float64
        )
        d.qpos[:] = _human_qpos(model, states.human_root_pos[k].astype(np.float64), ref)
        mujoco.mj_kinematics(mh, d)
        mujoco.mj_comPos(mh, d)
        com.append(d.subtree_com[1, [0, 2]].copy())
    com = np.array(com)
    dt = model.dt
    accel = (com[2:] - 2 * com[1:-1] + com[:-2]) / dt**2
    expected = infos.force_on_human_n[1:-1] / model.human.mass_kg + np.array([0.0, -constants.GRAVITY_M_PER_S2])
    # float32 positions (~1 m, eps 6e-8) over dt^2 = 2.5e-7 s^2: about 0.5 m/s^2 of noise
    # per sample; averaged over 10 samples, the law holds to well under that.
    err = accel - expected
    window = 10
    smooth = np.array([err[i : i + window].mean(axis=0) for i in range(0, len(err) - window, window)])
    assert np.abs(smooth).max() < 0.3, np.abs(smooth).max()
    assert np.abs(expected).max() > 3.0  # the check is not vacuous


def test_hei_zero_deflection_gives_zero_force(model):
    state = model.reset(0.1, 1.0)
    hei = np.asarray(model.hei_components(state))
    np.testing.assert_allclose(hei, 0.0, atol=1e-3)
    # The forces at the start of the substep (those reported also hold the implicit
    # dampers' share of the step's velocity change). Foot springs are 5e5 N/m:
    # float32 round-off of ~1 m positions is ~0.05 N.
    it = model.interaction(state, model.exo_kinematics(state.exo_qpos, state.exo_qvel))
    np.testing.assert_allclose(np.asarray(it.point_force[5 : model.n_hei]), 0.0, atol=0.1)


def test_hei_normal_tangential_decomposition_by_hand(model):
    """Rotate the exo right thigh by a known angle; compute F_n, F_t by hand."""
    state = model.reset(0.0, 1e6)  # a near-frozen gait: every rate ~ 0
    state = state.replace(exo_qvel=jnp.zeros(9), human_root_vel=jnp.zeros(2))
    dtheta = 0.1
    hip_r = 3
    rotated = state.replace(exo_qpos=state.exo_qpos.at[hip_r].add(dtheta))
    hei = np.asarray(model.hei_components(rotated))
    q = np.asarray(state.exo_qpos)
    thigh_world = q[2] - (q[hip_r] + dtheta)  # y-rotation of the thigh (hip axis is -y)
    # Cuff at distance L below the hip, on the thigh's long axis.
    cuff_l = -model.mj_exo.site_pos[model.hei_site_ids[1], 2]
    down = lambda a: np.array([-np.sin(a), -np.cos(a)])  # world (x, z) of the thigh's -z axis
    deflection = cuff_l * (down(thigh_world) - down(q[2] - q[hip_r]))
    force = -constants.THIGH_STIFFNESS_N_PER_M * deflection
    x_axis = np.array([np.cos(thigh_world), -np.sin(thigh_world)])
    z_axis = np.array([np.sin(thigh_world), np.cos(thigh_world)])
    f_n, f_t = force @ x_axis, force @ z_axis
    assert abs(f_n) > 10  # a real force
    np.testing.assert_allclose(hei[3:5], [f_n, f_t], rtol=2e-3, atol=0.05)
    # Nothing else moved: the other interfaces stay (almost) unloaded.
    np.testing.assert_allclose(hei[[0, 1, 2, 7, 8, 9, 10]], 0.0, atol=0.05)


def test_hei_equal_and_opposite_system_momentum(model, rollout):
    """Newton's third law: the pair's total momentum changes only by gravity and
    the ground, whatever the HEI forces are (they cancel between the two bodies)."""
    _, states, infos = rollout
    me, mh = model.mj_exo, model.mj_human
    de, dh = mujoco.MjData(me), mujoco.MjData(mh)
    m_exo, m_hum = float(me.body_subtreemass[1]), float(mh.body_subtreemass[1])
    com = []
    for k in range(len(states.time_s)):
        de.qpos[:] = states.exo_qpos[k]
        mujoco.mj_kinematics(me, de)
        mujoco.mj_comPos(me, de)
        ref = np.asarray(
            gait.angles_rates_accels(model.gait, states.time_s[k], states.period_s[k], states.phase0[k])[0], np.float64
        )
        dh.qpos[:] = _human_qpos(model, states.human_root_pos[k].astype(np.float64), ref)
        mujoco.mj_kinematics(mh, dh)
        mujoco.mj_comPos(mh, dh)
        com.append((m_exo * de.subtree_com[1, [0, 2]] + m_hum * dh.subtree_com[1, [0, 2]]) / (m_exo + m_hum))
    com = np.array(com)
    accel = (com[2:] - 2 * com[1:-1] + com[:-2]) / model.dt**2
    ground = np.stack([infos.contact_friction_n.sum(1), infos.contact_normal_n.sum(1)], -1)[1:-1]
    expected = ground / (m_exo + m_hum) + np.array([0.0, -constants.GRAVITY_M_PER_S2])
    err = accel - expected
    window = 10
    smooth = np.array([err[i : i + window].mean(axis=0) for i in range(0, len(err) - window, window)])
    assert np.abs(smooth).max() < 0.3, np.abs(smooth).max()
    # The HEI forces are large compared with that tolerance.
    assert np.abs(infos.force_on_human_n).max() > 100


def test_ground_never_pulls_and_friction_within_cone(model, rollout):
    _, _, infos = rollout
    assert (infos.contact_normal_n >= 0).all()
    # The law caps friction at mu_s N; the forces that acted also hold the implicit
    # damper's share of the step's velocity change, which at the stick-slip edge may
    # exceed the cap by a few per cent (measured: 1.7 % once in a 4-cycle walk), and
    # by a fraction of a newton on a point that has just touched (0.70 N on a 0.50 N
    # load, 1.5 ms after this rollout's reset).
    cone = constants.FRICTION_STATIC * infos.contact_normal_n
    assert (np.abs(infos.contact_friction_n) <= 1.03 * cone + 0.25).all()
    assert infos.contact_normal_n.max() > 50  # the feet are loaded
    # Random states of the law itself: points above, in and moving out of the floor.
    rng = np.random.default_rng(1)
    pos = jnp.asarray(rng.uniform([-1, -0.02], [1, 0.01], (2000, 2)), jnp.float32)
    vel = jnp.asarray(rng.uniform(-2, 2, (2000, 2)), jnp.float32)
    anchor = pos[:, 0] + jnp.asarray(rng.uniform(-0.02, 0.02, 2000), jnp.float32)
    ground = model.ground_forces(pos, vel, anchor)
    normal, friction = np.asarray(ground.normal), np.asarray(ground.friction)
    assert (normal >= 0).all()
    assert (normal[np.asarray(pos[:, 1]) > 0] == 0).all()
    assert (np.abs(friction) <= constants.FRICTION_STATIC * normal + 1e-4).all()
    slipping = np.abs(friction) > 0
    assert slipping.any()


# test_randomize's batch of wearers against each wearer alone covers vmapped == single runs
# in the default run; this one adds other phases and periods (`make test-all`).
@pytest.mark.slow
def test_batch_equals_single_runs(model):
    phases = jnp.array([0.0, 0.37, 0.81])
    periods = jnp.array([0.7, 1.0, 1.39])
    states = jax.vmap(model.reset)(phases, periods)
    run = jax.jit(lambda s: physics.simulate(model, s, 100)[0])
    batched = jax.jit(jax.vmap(lambda s: physics.simulate(model, s, 100)[0]))(states)
    for i in range(3):
        single = run(jax.tree.map(lambda x: x[i], states))
        one = jax.tree.map(lambda x: x[i], batched)
        # XLA reassociates float32 sums differently in batched kernels; the stiff
        # foot springs amplify that round-off in the velocities over 100 steps.
        for name in ("exo_qpos", "human_root_pos", "friction_anchor_x", "time_s"):
            np.testing.assert_allclose(
                np.asarray(getattr(single, name)), np.asarray(getattr(one, name)), rtol=1e-5, atol=1e-5, err_msg=name
            )
        for name in ("exo_qvel", "human_root_vel"):
            np.testing.assert_allclose(
                np.asarray(getattr(single, name)), np.asarray(getattr(one, name)), rtol=1e-3, atol=1e-3, err_msg=name
            )


def test_no_nan_with_random_torques(model):
    """2 s with random torques within the actuator limits, piecewise constant over 40 ms."""
    key = jax.random.key(0)
    limits = jnp.asarray(model.actuator_limit)

    def torque_fn(s, carry):
        step = jnp.floor(s.time_s / constants.POLICY_DT_S).astype(jnp.int32)
        return jax.random.uniform(jax.random.fold_in(key, step), (4,), minval=-1, maxval=1) * limits, carry

    final, _, infos = jax.jit(lambda s: physics.simulate(model, s, 4000, torque_fn))(model.reset(0.5, 1.1))
    for leaf in jax.tree.leaves(final) + [infos.hei]:
        assert np.isfinite(np.asarray(leaf)).all()


def test_passive_mode_walks(model):
    """A short CPU version of `python -m lehpa_mjx.sim.passive`: 3 cycles at the slowest
    and the fastest speed, no early termination, the stance foot holds."""
    speeds = (2.8, 5.6)
    cycles = 3
    record_every = 4
    n = int(np.ceil(cycles * constants.PERIOD_MAX_S / model.dt / record_every)) * record_every
    _, infos = passive.passive_rollout(model, speeds, n, record_every)
    per_cycle = [int(round(constants.period_from_speed_kmh(v) / model.dt / record_every)) for v in speeds]
    summary = passive.summarise(model, speeds, infos, infos.exo_pitch_rad, per_cycle, cycles)
    for s in summary["per_speed"]:
        assert not s["terminated"], s
        assert s["stances_counted"] >= 2
        # The full 10-cycle run: 1.1-1.2 mm (experiments/results/passive/passive.json); the
        # flat sole before the calibrated one slid 1.0-1.5 cm.
        assert s["max_stance_slide_m"] < 0.005, s
        assert 0.5 < s["max"]["F_S"] < 1000
    # The pair walked forward by about a stride per cycle.
    assert np.all(infos.contact_x[:, -1].mean(-1) > 1.5)
