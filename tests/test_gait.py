"""Reference gait: fit quality, smoothness, analytic derivatives, sign conventions, jit/vmap."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lehpa_mjx.sim import constants
from lehpa_mjx.sim import gait

J = gait.JOINT_NAMES.index
FIT_TOL_DEG = 0.3  # per-joint RMS of series minus (gap-corrected) data at DEFAULT_HARMONICS
RAW_FIT_TOL_DEG = 1.0  # against the stride before its end gap (<= 3 deg) was removed


@pytest.fixture(scope="module")
def stride():
    return gait.stride_data()


@pytest.fixture(scope="module")
def series(stride):
    return gait.fit_series(stride.phase, stride.angles_rad, gait.DEFAULT_HARMONICS)


@pytest.fixture(scope="module")
def rates_fn():
    return jax.jit(gait.angles_rates_accels)


@pytest.fixture(scope="module")
def angles_fn():
    return jax.jit(gait.angles_at_phase)


def test_series_is_float32_with_static_harmonics(series):
    assert series.mean.shape == (7,) and series.cos.shape == series.sin.shape == (gait.DEFAULT_HARMONICS, 7)
    assert all(x.dtype == jnp.float32 for x in (series.mean, series.cos, series.sin))
    loaded = gait.load_reference_gait(5)
    assert loaded.n_harmonics == 5


def test_stride_found_from_right_grf(stride):
    t0, t1 = stride.heel_strike_s
    assert t0 == pytest.approx(0.618, abs=2e-3)
    assert t1 == pytest.approx(1.852, abs=2e-3)
    ev = stride.events
    assert 0.0 < ev["left_toe_off"] < ev["left_heel_strike"] < ev["right_toe_off"] < 1.0
    assert 0.58 < ev["right_toe_off"] < 0.68  # stance about 60-62 % of the cycle


def test_fit_error_per_joint_under_tolerance(series, stride):
    rms_deg = np.rad2deg(gait.fit_rms_error_rad(series, stride))
    assert np.all(rms_deg < FIT_TOL_DEG), dict(zip(gait.JOINT_NAMES, rms_deg.round(3)))
    raw_deg = np.rad2deg(gait.fit_rms_error_rad(series, stride, raw=True))
    assert np.all(raw_deg < RAW_FIT_TOL_DEG), dict(zip(gait.JOINT_NAMES, raw_deg.round(3)))
    # The tolerance discriminates: too few harmonics miss it.
    coarse = gait.fit_series(stride.phase, stride.angles_rad, 3)
    assert np.rad2deg(gait.fit_rms_error_rad(coarse, stride)).max() > FIT_TOL_DEG


def test_gap_removal_keeps_stride_mean_and_levels_trunk(series, stride):
    np.testing.assert_allclose(stride.angles_rad.mean(0), stride.raw_angles_rad.mean(0), atol=1e-12)
    assert abs(float(series.mean[J("trunk_pitch")])) < 1e-6
    assert np.rad2deg(np.abs(stride.end_gap_rad)).max() > 1.0  # the data really did not close

    def kink_deg(angles):  # |d_k - (d_{k-1} + d_{k+1}) / 2| of the first differences d, (N, 7)
        d = np.diff(angles, axis=0, append=angles[:1])  # cyclic: the last one crosses the seam
        return np.rad2deg(np.abs(d - (np.roll(d, 1, axis=0) + np.roll(d, -1, axis=0)) / 2))

    seam, interior = -1, slice(1, -2)
    raw, fixed = kink_deg(stride.raw_angles_rad), kink_deg(stride.angles_rad)
    # The raw stride jumps at the seam (left ankle: 2.9 deg against <= 0.2 deg inside);
    # the corrected one is about as smooth there as inside (the right knee's kink,
    # 0.36 deg against 0.31 inside, is heel strike itself, not a gap).
    assert np.any(raw[seam] > 5 * raw[interior].max(0))
    assert np.all(fixed[seam] <= 1.5 * fixed[interior].max(0))


def test_conventions_against_opensim_columns(stride):
    names, ik = gait.read_mot(constants.GAIT_DIR / gait.IK_FILE)
    col = {n: ik[:, names.index(n)] for n in names}
    t0, t1 = stride.heel_strike_s
    times = t0 + (t1 - t0) * stride.phase
    os_deg = {n: np.interp(times, col["time"], v) for n, v in col.items()}
    tilt_mean = os_deg["pelvis_tilt"].mean()
    expect_deg = {
        "trunk_pitch": -(os_deg["pelvis_tilt"] - tilt_mean),
        "hip_r": os_deg["hip_flexion_r"] + tilt_mean,
        "knee_r": -os_deg["knee_angle_r"],
        "ankle_r": os_deg["ankle_angle_r"],
        "hip_l": os_deg["hip_flexion_l"] + tilt_mean,
        "knee_l": -os_deg["knee_angle_l"],
        "ankle_l": os_deg["ankle_angle_l"],
    }
    got_deg = np.rad2deg(stride.raw_angles_rad)
    for name, expect in expect_deg.items():  # linear vs cubic interpolation of 60 Hz data
        np.testing.assert_allclose(got_deg[:, J(name)], expect, atol=0.3, err_msg=name)
    # Thigh world angle (trunk_pitch - hip) is -(pelvis_tilt + hip_flexion), whatever the offset.
    thigh = got_deg[:, J("trunk_pitch")] - got_deg[:, J("hip_r")]
    np.testing.assert_allclose(thigh, -(os_deg["pelvis_tilt"] + os_deg["hip_flexion_r"]), atol=0.3)


def test_periodic_c2(series, rates_fn):
    at = [rates_fn(series, 0.0, 1.0, p) for p in (0.0, 1.0, -1.0, 3.0)]
    for other in at[1:]:
        for a, b in zip(at[0], other):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
    # Across the seam: values and both derivatives continuous from either side.
    delta = 1e-3  # cycles
    before = rates_fn(series, 0.0, 1.0, -delta)
    after = rates_fn(series, 0.0, 1.0, delta)
    grid = jnp.linspace(0.0, 1.0, 400, endpoint=False)
    _, qd, qdd = jax.vmap(lambda p: rates_fn(series, 0.0, 1.0, p))(grid)
    bound_q = 2 * delta * np.abs(qd).max(0) * 1.1
    bound_qd = 2 * delta * np.abs(qdd).max(0) * 1.1
    assert np.all(np.abs(before[0] - after[0]) <= bound_q + 1e-6)
    assert np.all(np.abs(before[1] - after[1]) <= bound_qd + 1e-5)
    third = np.abs(np.diff(np.asarray(qdd), axis=0)).max(0) / (1.0 / 400)  # ~max |q'''|
    assert np.all(np.abs(before[2] - after[2]) <= 2 * delta * third * 1.5 + 1e-3)


def test_analytic_derivatives_match_finite_differences(series, rates_fn, angles_fn):
    rng = np.random.default_rng(0)
    phase = jnp.asarray(rng.uniform(-1.0, 2.0, 64), jnp.float32)
    _, f1, f2 = jax.vmap(lambda p: rates_fn(series, 0.0, 1.0, p))(phase)  # per cycle, per cycle^2
    # Central differences of angles_at_phase in float32. h = 1e-3 cycles for f':
    # truncation + rounding about 1e-3 rad/cycle (max |f'| about 10); h = 3e-3 for
    # f'': about 0.12 rad/cycle^2 (max |f''| about 180). Tolerances 5x that.
    h1, h2 = 1e-3, 3e-3
    fd1 = (angles_fn(series, phase + h1) - angles_fn(series, phase - h1)) / (2 * h1)
    fd2 = (angles_fn(series, phase + h2) - 2 * angles_fn(series, phase) + angles_fn(series, phase - h2)) / h2**2
    np.testing.assert_allclose(f1, fd1, atol=5e-3)
    np.testing.assert_allclose(f2, fd2, atol=0.6)


@pytest.mark.parametrize("period_s", [constants.PERIOD_MIN_S, constants.PERIOD_MAX_S])
def test_time_scaling_matches_finite_differences_in_time(series, rates_fn, period_s):
    rng = np.random.default_rng(1)
    time_s = jnp.asarray(rng.uniform(0.0, 1.5, 32), jnp.float32)
    phase0 = 0.37
    batched = jax.vmap(rates_fn, in_axes=(None, 0, None, None))
    q, qd, qdd = batched(series, time_s, period_s, phase0)
    # Same step in phase as above, so the same error per cycle, divided by T (T^2).
    dt1, dt2 = 1e-3 * period_s, 3e-3 * period_s
    fd1 = (batched(series, time_s + dt1, period_s, phase0)[0] - batched(series, time_s - dt1, period_s, phase0)[0]) / (
        2 * dt1
    )
    fd2 = (
        batched(series, time_s + dt2, period_s, phase0)[0] - 2 * q + batched(series, time_s - dt2, period_s, phase0)[0]
    ) / dt2**2
    np.testing.assert_allclose(qd, fd1, atol=5e-3 / period_s)
    np.testing.assert_allclose(qdd, fd2, atol=0.6 / period_s**2)
    # And exactly the per-cycle derivatives scaled by 1/T, 1/T^2.
    phase = phase0 + time_s / period_s
    _, f1, f2 = jax.vmap(lambda p: rates_fn(series, 0.0, 1.0, p))(phase)
    np.testing.assert_allclose(qd * period_s, f1, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(qdd * period_s**2, f2, rtol=1e-4, atol=1e-2)


def test_sign_checks(series, angles_fn):
    deg0 = np.rad2deg(np.asarray(angles_fn(series, 0.0)))
    assert deg0[J("hip_r")] > 10.0  # right heel strike: hip flexed ...
    assert deg0[J("knee_r")] < 15.0  # ... knee nearly straight
    assert deg0[J("hip_l")] < -10.0  # left leg trailing, hip extended
    grid = np.linspace(0.0, 1.0, 1000, endpoint=False)
    deg = np.rad2deg(np.asarray(angles_fn(series, jnp.asarray(grid, jnp.float32))))
    knee_r = deg[:, J("knee_r")]
    assert 50.0 < knee_r.max() < 75.0
    assert 0.60 < grid[knee_r.argmax()] < 0.85  # swing-phase peak
    ankle_r = deg[:, J("ankle_r")]
    assert 0.55 < grid[ankle_r.argmin()] < 0.75  # plantarflexion peak around toe-off


def test_left_half_cycle_out_of_phase(series, stride, angles_fn):
    n = 400
    grid = jnp.arange(n) / n
    q = np.asarray(angles_fn(series, grid))
    for joint in ("hip", "knee", "ankle"):
        right, left = q[:, J(joint + "_r")], q[:, J(joint + "_l")]
        right, left = right - right.mean(), left - left.mean()
        corr = [np.dot(np.roll(right, lag), left) for lag in range(n)]  # left(p) ~ right(p - lag)
        lag = np.argmax(corr) / n
        assert 0.45 < lag < 0.55, (joint, lag)
        # The premise of td3.mirror_actor (one control law for both legs): half a cycle
        # apart the legs differ by 2.7-4.2 deg RMS (of 22-69 deg ranges), offsets included.
        mirrored = np.roll(q[:, J(joint + "_l")], -n // 2)  # left(p + 0.5)
        assert np.degrees(np.sqrt(np.mean((q[:, J(joint + "_r")] - mirrored) ** 2))) < 5.0, joint
    assert 0.45 < stride.events["left_heel_strike"] < 0.55


def test_jit_vmap_equals_unbatched(series, rates_fn):
    rng = np.random.default_rng(2)
    time_s = jnp.asarray(rng.uniform(0.0, constants.EPISODE_HORIZON_S, 16), jnp.float32)
    period_s = jnp.asarray(rng.uniform(constants.PERIOD_MIN_S, constants.PERIOD_MAX_S, 16), jnp.float32)
    phase0 = jnp.asarray(rng.uniform(0.0, 1.0, 16), jnp.float32)
    over_time = jax.jit(jax.vmap(gait.angles_rates_accels, in_axes=(None, 0, None, None)))
    over_all = jax.jit(jax.vmap(gait.angles_rates_accels, in_axes=(None, 0, 0, 0)))
    batched_t = over_time(series, time_s, period_s[0], phase0[0])
    batched = over_all(series, time_s, period_s, phase0)
    for i in range(4):
        single_t = gait.angles_rates_accels(series, time_s[i], period_s[0], phase0[0])
        single = gait.angles_rates_accels(series, time_s[i], period_s[i], phase0[i])
        for b, s in zip(batched_t, single_t):
            assert b[i].shape == (7,)
            np.testing.assert_allclose(b[i], s, rtol=1e-5, atol=1e-5)
        for b, s in zip(batched, single):
            np.testing.assert_allclose(b[i], s, rtol=1e-5, atol=1e-5)
    # angles_at_phase broadcasts over any leading shape like vmap does.
    phases = phase0.reshape(4, 4)
    np.testing.assert_allclose(
        gait.angles_at_phase(series, phases),
        jax.vmap(jax.vmap(gait.angles_at_phase, (None, 0)), (None, 0))(series, phases),
        rtol=1e-6,
        atol=1e-6,
    )


def test_read_mot_rejects_missing_endheader(tmp_path):
    path = tmp_path / "bad.mot"
    path.write_text("version=1\ntime\ta\n0\t1\n")
    with pytest.raises(ValueError, match="endheader"):
        gait.read_mot(path)


def test_reference_is_the_data_plus_a_small_committed_correction():
    """load_reference_gait is the IK series plus the reconciled correction of the leg
    angles (models/gait, lehpa_mjx.sim.reconcile): the trunk untouched, each leg angle
    moved by at most a few degrees; add_correction adds by hand-checkable terms and
    refuses a malformed correction by name."""
    raw = gait.load_reference_gait(corrected=False)
    phase = jnp.arange(400) / 400
    moved = np.rad2deg(
        np.asarray(gait.angles_at_phase(gait.load_reference_gait(), phase) - gait.angles_at_phase(raw, phase))
    )
    assert np.abs(moved[:, J("trunk_pitch")]).max() == 0.0
    rms = np.sqrt(np.mean(moved[:, 1:] ** 2, 0))
    assert 0.5 < rms.max() and np.all(rms < 4.0), rms.round(2)
    assert np.abs(moved[:, 1:]).max() < 10.0
    by_hand = {"joints": ["hip_r", "knee_l"], "mean_rad": [0.1, 0.0], "cos_rad": [[0.0, 0.2]], "sin_rad": [[0.0, 0.0]]}
    added = gait.add_correction(raw, by_hand)
    delta = np.asarray(
        gait.angles_at_phase(added, jnp.array([0.0, 0.25])) - gait.angles_at_phase(raw, jnp.array([0.0, 0.25]))
    )
    np.testing.assert_allclose(delta[:, J("hip_r")], [0.1, 0.1], atol=1e-6)
    np.testing.assert_allclose(delta[:, J("knee_l")], [0.2, 0.0], atol=1e-6)
    assert np.abs(np.delete(delta, [J("hip_r"), J("knee_l")], axis=1)).max() < 1e-6
    with pytest.raises(ValueError, match="reconcile"):
        gait.add_correction(raw, {"joints": ["elbow"], "mean_rad": [0.0]})
