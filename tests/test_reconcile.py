"""The reconciliation fit's pieces against hand computation (the fit itself is checked
by its outcome: tests/test_validate.py holds the simulated GRF to subject01's)."""

import jax
import numpy as np
import pytest

from lehpa_mjx.sim import constants, physics, reconcile, subject as subject_lib


@pytest.fixture(scope="module")
def fit():
    walker = subject_lib.default()
    return reconcile.StrideFit(physics.CoupledModel(), walker.period_s, walker.raw_series(), walker.measured_forces())


def test_spectral_time_derivative(fit):
    w = 2 * np.pi * 3 / fit.period_s  # third harmonic, rad/s
    y = np.sin(2 * np.pi * 3 * fit.phase)
    with jax.enable_x64():  # the fit's own precision
        first, second = fit.time_derivative(y), fit.time_derivative(y, 2)
    np.testing.assert_allclose(first, w * np.cos(2 * np.pi * 3 * fit.phase), atol=1e-9)
    np.testing.assert_allclose(second, -(w**2) * y, atol=1e-7)


def test_root_trajectory_round_trip(fit):
    speed = 1.1
    root_x = speed * fit.period_s * fit.phase + 0.01 * np.sin(2 * np.pi * 2 * fit.phase)
    root_z = 0.9 + 0.02 * np.cos(2 * np.pi * fit.phase)
    v = np.concatenate([np.zeros(fit.n_correction), fit.pack_root(root_x, root_z, speed)])
    assert len(v) == fit.n_unknowns
    _, q, x, z, s = fit.unpack(v)
    np.testing.assert_allclose(q, fit.q_reference)
    np.testing.assert_allclose(x, root_x, atol=1e-12)
    np.testing.assert_allclose(z, root_z, atol=1e-12)
    assert s == speed


def test_ground_law_on_the_grid_by_hand(fit):
    """Points held 2 mm deep carry rows x 2e4 N/m x 2 mm each and no friction; points
    in the air carry nothing; points dragged through the floor slip at mu_k N."""
    n = fit.model.n_contact
    rows = fit.model.exo_design.contact_rows
    sites = np.zeros((reconcile.N_PHASES, n, 2))
    sites[:, : n // 2, 1] = -0.002  # right foot pressed in, left foot 5 cm up
    sites[:, n // 2 :, 1] = 0.05
    still = np.zeros(reconcile.N_PHASES)
    with jax.enable_x64():  # the fit's own precision
        normal, friction = (np.asarray(f) for f in fit.ground(sites, still, still, 0.0))
        dragged = [np.asarray(f) for f in fit.ground(sites, 0.5 * fit.period_s * fit.phase, still, 0.5)]  # moving on
    np.testing.assert_allclose(normal[:, : n // 2], rows * constants.GROUND_STIFFNESS_N_PER_M * 0.002, rtol=1e-9)
    assert np.all(normal[:, n // 2 :] == 0) and np.abs(friction).max() < 1e-9
    np.testing.assert_allclose(
        dragged[1][:, : n // 2], -constants.FRICTION_DYNAMIC * dragged[0][:, : n // 2], rtol=1e-9
    )


def test_the_fits_jacobian_is_exact_where_the_residuals_are_smooth():
    """The forward-mode Jacobian (the fit's exact one, where it once took finite steps)
    against central differences, on columns of a leg's correction, the root's height and the
    speed (the root's fore-aft path moves feet that slip at mu_k N: no derivative to see)."""
    walker = subject_lib.default()
    fit = reconcile.StrideFit(
        physics.CoupledModel(), walker.period_s, walker.raw_series(), walker.measured_forces(), n_phases=100
    )
    phase = fit.phase
    with jax.enable_x64():  # the lowest sole point 2 mm in the floor at every phase: the ground law loaded
        sites, _ = fit.kinematics(np.asarray(fit.q_reference), fit.lag)
    root_z = -np.asarray(sites)[..., 1].min(1) - 0.002
    root_x = 1.2 * fit.period_s * phase + 0.01 * np.sin(2 * np.pi * phase)
    v = np.concatenate([np.zeros(fit.n_correction), fit.pack_root(root_x, root_z, 1.2)])
    jacobian = fit.jacobian(v)
    assert jacobian.shape == (len(fit.residuals(v)), fit.n_unknowns)
    z_mean = fit.n_correction + 2 * reconcile.ROOT_HARMONICS  # the root height's mean, then its harmonics
    for column, step in ((0, 1e-6), (z_mean, 1e-6), (z_mean + 2, 1e-6), (fit.n_unknowns - 1, 1e-6)):
        e = np.zeros_like(v)
        e[column] = step
        numeric = (fit.residuals(v + e) - fit.residuals(v - e)) / (2 * step)
        assert np.abs(numeric).max() > 1.0  # the column moves the residuals
        np.testing.assert_allclose(jacobian[:, column], numeric, rtol=1e-4, atol=1e-5 * np.abs(numeric).max())
