"""Physics fidelity (lehpa_mjx.validate) on short CPU runs: no chatter, no force
step at touchdown, dt convergence, the geometry, and the GRF against subject01."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lehpa_mjx.sim import fidelity
from lehpa_mjx.sim import constants, physics, subject as subject_lib, validation

jax.config.update("jax_debug_key_reuse", True)

CYCLES = 3  # the last is measured


@pytest.fixture(scope="module")
def model():
    return physics.CoupledModel()


@pytest.fixture(scope="module")
def natural(model):
    """Passive mode at subject01's stride period, every substep recorded."""
    period = subject_lib.default().period_s
    infos = validation.passive_substeps(model, [period], CYCLES)
    return period, jax.tree.map(lambda x: x[0], infos)


def test_measured_forces_by_hand():
    """The data's normalisation: the mean total vertical force over the stride is one
    body weight; its stance and double-support fractions are the gait events'."""
    data = subject_lib.default().measured_forces()
    assert data.vertical_bw.sum(1).mean() == pytest.approx(1.0, abs=1e-9)
    assert 650 < data.weight_n < 750  # subject01, about 73 kg
    grid = validation.on_grid(data)
    stance = validation.stance_mask(grid)
    assert stance[:, 0].mean() == pytest.approx(0.64, abs=0.01)
    assert (stance[:, 0] & stance[:, 1]).mean() == pytest.approx(0.27, abs=0.01)


def test_no_chatter_and_no_force_step_at_touchdown(model, natural):
    """Per substep: the feet's vertical force and every HEI component vary smoothly
    (the landed model alternated 0.39 <-> 1.48 BW from one substep to the next), and
    no substep adds more than a few per cent of body weight at touchdown (the landed
    damper law jumped 0.29-0.36 BW in one substep)."""
    period, info = natural
    signals = validation.substep_signals(model, jax.tree.map(lambda x: x[None], info), [period], CYCLES)[0]
    assert max(signals["oscillation_foot_bw"]) < validation.ALL_BOUNDS["oscillation_foot_bw"]
    assert max(signals["oscillation_hei"].values()) < validation.ALL_BOUNDS["oscillation_hei_n"]
    assert max(signals["alternation_foot_bw"]) < validation.BOUNDS["alternation_foot_bw"]
    assert max(signals["alternation_hei"].values()) < validation.BOUNDS["alternation_hei_n"]
    assert max(signals["touchdown_jump_bw"]) < 0.05
    # The measure sees a real period-2 oscillation.
    t = np.arange(2000)
    chatter = 0.5 + 0.2 * (-1.0) ** t
    assert validation.alternation(chatter[:, None])[0] == pytest.approx(0.4, rel=1e-6)
    assert validation.oscillation(chatter[:, None], model.dt)[0] == pytest.approx(0.2, rel=0.05)


def test_geometry_allows_double_support(model, natural):
    """In the data's double support the two exo feet's lowest sole points, simulated,
    stay within 1 cm of each other (landed model: 2.9-5.3 cm apart, with the wearer's
    pose)."""
    period, info = natural
    simulated = validation.simulated_sole_heights(model, info, period, CYCLES)
    check = fidelity.geometry_check(subject_lib.default(), simulated)
    assert check["simulated_max_gap_m"] < validation.ALL_BOUNDS["double_support_height_gap_m"]
    assert check["kinematic_max_gap_m"] < 0.02


def test_ground_reaction_force_against_subject01(model, natural):
    """Passive GRF at subject01's stride period against the measured GRF, every bound
    of the physics-fidelity issue (IK angles as measured gave vertical r 0.91, peaks
    +28 %, a 1.93 BW pair maximum, horizontal r 0.31 and peaks 4.8 x)."""
    period, info = natural
    sim = validation.simulated_forces(model, info, period, CYCLES)
    grf = validation.grf_comparison(sim, subject_lib.default().measured_forces())
    b = validation.ALL_BOUNDS
    for foot in grf["feet"].values():
        assert abs(foot["stance_fraction_sim"] - foot["stance_fraction_measured"]) <= b["stance_fraction_error"]
        assert foot["vertical_r"] >= b["vertical_r"]
        assert max(abs(e) for e in foot["peak_error"].values()) <= b["vertical_peak_error"]
        assert foot["horizontal_r"] >= b["horizontal_r"]
        assert max(abs(e) for e in foot["horizontal_peak_error"].values()) <= b["horizontal_peak_error"]
        # Peaks at about the measured phase.
        for p in ("first", "second"):
            shift = foot["peaks_sim"][p]["phase"] - foot["peaks_measured"][p]["phase"]
            assert abs((shift + 0.5) % 1.0 - 0.5) < 0.03  # phase is periodic
    assert abs(grf["double_support_sim"] - grf["double_support_measured"]) <= b["double_support_error"]
    assert abs(grf["pair_max_bw_sim"] - grf["pair_max_bw_measured"]) <= b["pair_max_error_bw"]


def test_halving_dt_changes_little(model):
    """2 kHz against 4 kHz at the fastest sweep speed (the worst): HEI RMS within 2 %,
    HEI maxima and the GRF peaks within 5 % (backward-Euler dampers, damper_theta = 1,
    moved the shank's axial F_t RMS by 2.1 % here)."""
    fine = physics.CoupledModel(config=physics.PhysicsConfig(dt_s=model.dt / 2))
    period = constants.period_from_speed_kmh(max(constants.EVAL_SPEEDS_KMH))
    rows = [
        validation.substep_signals(m, validation.passive_substeps(m, [period], 2), [period], 2)[0]
        for m in (model, fine)
    ]
    table = validation.dt_table(rows[:1], rows[1:])[0]
    assert max(abs(v) for v in table["hei_rms_change"].values()) < validation.BOUNDS["dt_rms_change"]
    assert max(abs(v) for v in table["hei_max_change"].values()) < validation.BOUNDS["dt_max_change"]
    assert max(abs(v) for v in table["grf_peak_change"]) < validation.BOUNDS["dt_grf_peak_change"]


def test_damper_theta_is_validated():
    with pytest.raises(ValueError, match="damper_theta"):
        physics.PhysicsConfig(damper_theta=0.4)


def test_time_is_counted_not_summed(model):
    """After 15 s of substeps the time is substep x dt exactly (a float32 sum of dt
    drifted 2.4 ms behind)."""
    state = model.reset(0.0, 1.2)
    late = state.replace(substep=jnp.asarray(29_999, jnp.int32))
    after, _ = jax.jit(model.substep)(late, jnp.zeros(4))
    assert int(after.substep) == 30_000
    assert float(after.time_s) == pytest.approx(15.0, abs=1e-6)


def test_knee_stop(model):
    """The exo knee stop pushes only past its angle, from zero force at contact."""
    qvel = jnp.zeros(model.mj_exo.nv)
    at = lambda knee: model.knee_stop_torque(jnp.zeros(model.mj_exo.nv).at[model.knee_dofs].set(knee), qvel)[0]
    np.testing.assert_allclose(np.asarray(at(constants.EXO_KNEE_STOP_RAD + 0.01)), 0.0)
    np.testing.assert_allclose(np.asarray(at(constants.EXO_KNEE_STOP_RAD)), 0.0, atol=1e-6)
    pushed = np.asarray(at(constants.EXO_KNEE_STOP_RAD - 0.02))
    np.testing.assert_allclose(pushed, constants.EXO_KNEE_STOP_STIFFNESS_NM_PER_RAD * 0.02, rtol=1e-3)
