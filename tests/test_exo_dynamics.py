"""The exo's closed-form rigid-body terms (lehpa_mjx.sim.exo_dynamics) against MJX's
general tree code, and the tree Cholesky against a float64 solve."""

import copy

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lehpa_mjx.sim import exo_dynamics, physics

jax.config.update("jax_debug_key_reuse", True)


@pytest.fixture(scope="module")
def model():
    return physics.CoupledModel()


def test_planar_exo_terms_equal_mjx_field_by_field(model):
    """exo_dynamics.PlanarExo against MJX's general tree code on the same model, at random
    configurations and rates, nominal and with the fields randomisation varies (masses,
    inertias, segment lengths, sites) changed: points, Jacobians, M, bias, frames."""
    rng = np.random.default_rng(1)
    n = 8
    qpos = jnp.asarray(rng.uniform(-0.6, 0.6, (n, 9)), jnp.float32)
    qvel = jnp.asarray(rng.uniform(-4, 4, (n, 9)), jnp.float32)
    m0 = model.mjx_exo
    scale = lambda shape: jnp.asarray(rng.uniform(0.7, 1.3, shape), jnp.float32)
    varied = m0.replace(
        body_mass=m0.body_mass * scale(m0.body_mass.shape),
        body_inertia=m0.body_inertia * scale(m0.body_inertia.shape),
        body_pos=m0.body_pos * scale(m0.body_pos.shape),
        body_ipos=m0.body_ipos * scale(m0.body_ipos.shape),
        site_pos=m0.site_pos + jnp.asarray(rng.uniform(-0.02, 0.02, m0.site_pos.shape), jnp.float32),
    )

    @jax.jit
    def both(m, q, v):
        planar = jax.vmap(lambda q, v: model.planar_exo(m, q, v))(q, v)
        general = jax.vmap(
            lambda q, v: exo_dynamics.mjx_kinematics(
                m, model.mjx_data0, model.point_site_ids, model.point_dof_mask, q, v
            )
        )(q, v)
        return planar, general

    for m in (m0, varied):
        planar, general = both(m, qpos, qvel)
        for name, ours, theirs in zip(exo_dynamics.ExoKinematics._fields, planar, general):
            theirs = np.asarray(theirs)
            # float32 sums of terms up to |bias| ~ 500 N, |M| ~ 50 kg
            np.testing.assert_allclose(ours, theirs, atol=2e-6 * max(1.0, np.abs(theirs).max()), err_msg=name)
    assert np.abs(np.asarray(planar.bias)).max() > 100  # gravity and rates present: not vacuous


def test_planar_exo_refuses_a_non_planar_model(model):
    m = copy.copy(model.mj_exo)
    m.body_quat[3] = [np.cos(0.1), np.sin(0.1), 0, 0]  # the right shank turned about x
    with pytest.raises(ValueError, match="not a planar chain.*body_quat"):
        exo_dynamics.PlanarExo(m, model.point_site_ids)


def test_tree_cholesky_solves_like_float64(model):
    """SPD matrices as the implicit step builds them (M plus the dampers' J' C J, up to
    1e5 N s/m, at random configurations): the tree Cholesky's x against numpy's float64
    solve, and the residual A x - b."""
    solve = exo_dynamics.TreeCholesky(model.mj_exo.dof_parentid)
    rng = np.random.default_rng(2)
    n = 16
    qpos = jnp.asarray(rng.uniform(-0.6, 0.6, (n, 9)), jnp.float32)
    kin = jax.vmap(lambda q: model.exo_kinematics(q, jnp.zeros(9)))(qpos)
    damping = jnp.asarray(10 ** rng.uniform(1, 5, (n, kin.points.shape[1], 2)), jnp.float32)
    a = kin.mass_matrix + 0.5 * model.dt * jnp.einsum("npvk,npk,npwk->nvw", kin.point_jac, damping, kin.point_jac)
    b = jnp.asarray(rng.normal(0, 100, (n, 9)), jnp.float32)
    x = np.asarray(jax.jit(jax.vmap(solve))(a, b))
    a64, b64 = np.asarray(a, np.float64), np.asarray(b, np.float64)
    expected = np.linalg.solve(a64, b64[..., None])[..., 0]
    # float32 back-substitution: relative to the solution's size and A's conditioning
    np.testing.assert_allclose(x, expected, atol=1e-4 * np.abs(expected).max())
    residual = np.einsum("nvw,nw->nv", a64, x) - b64
    assert np.abs(residual).max() < 1e-3 * np.abs(b64).max()
    # the pattern the solver relies on (its zeros are skipped): the legs' dofs never meet
    legs = np.ix_([3, 4, 5], [6, 7, 8])
    assert not np.asarray(a)[0][legs].any()
