"""The reconciliation fit's pieces against hand computation (the fit itself is checked
by its outcome: tests/test_validate.py holds the simulated GRF to subject01's)."""

import numpy as np
import pytest

from lehpa_mjx import validate
from lehpa_mjx.sim import constants, gait, physics, reconcile


@pytest.fixture(scope="module")
def fit():
    return reconcile.StrideFit(
        physics.CoupledModel(), validate.natural_period_s(), gait.load_reference_gait(corrected=False)
    )


def test_spectral_time_derivative(fit):
    w = 2 * np.pi * 3 / fit.period_s  # third harmonic, rad/s
    y = np.sin(2 * np.pi * 3 * fit.phase)
    np.testing.assert_allclose(fit.time_derivative(y), w * np.cos(2 * np.pi * 3 * fit.phase), atol=1e-9)
    np.testing.assert_allclose(fit.time_derivative(y, 2), -(w**2) * y, atol=1e-7)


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
    normal, friction = fit.ground(sites, still, still, 0.0)
    np.testing.assert_allclose(normal[:, : n // 2], rows * constants.GROUND_STIFFNESS_N_PER_M * 0.002, rtol=1e-9)
    assert np.all(normal[:, n // 2 :] == 0) and np.abs(friction).max() < 1e-9
    dragged = fit.ground(sites, 0.5 * fit.period_s * fit.phase, still, 0.5)  # the root moves on at 0.5 m/s
    np.testing.assert_allclose(
        dragged[1][:, : n // 2], -constants.FRICTION_DYNAMIC * dragged[0][:, : n // 2], rtol=1e-9
    )
