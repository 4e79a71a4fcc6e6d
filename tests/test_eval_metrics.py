"""Evaluation metrics (paper Eq. (6)-(10)) and the report writer."""

import json
import math

import jax
import numpy as np
import pytest

from lehpa_mjx.sim import constants
from lehpa_mjx.eval import metrics, report

N_SPEEDS = len(constants.EVAL_SPEEDS_KMH)
N_HEI = len(constants.HEI_COMPONENTS)
# The paper's Table 4 rounds every entry to 0.01.
TABLE4_HALF_ULP = 0.005


def _paper_weighted():
    return {name: row[-1] for name, row in constants.PAPER_TABLE4.items()}


def _paper_per_speed():  # (n_speeds, 7)
    return np.array([constants.PAPER_TABLE4[n][:N_SPEEDS] for n in metrics.TABLE4_COMPONENTS]).T


# --- Eq. (6) -------------------------------------------------------------------


def test_rms_of_sine_over_whole_periods_is_amplitude_over_sqrt2():
    amplitude, periods, samples_per_period = 3.0, 5, 80
    t = np.arange(periods * samples_per_period) / samples_per_period  # [0, 5) periods
    force = amplitude * np.sin(2.0 * np.pi * t + 0.3)
    np.testing.assert_allclose(metrics.rms(force), amplitude / math.sqrt(2.0), rtol=1e-5)


def test_rms_of_constant_is_its_magnitude():
    np.testing.assert_allclose(metrics.rms(np.full(17, -4.5)), 4.5, rtol=1e-6)


def test_rms_hand_computed_four_samples_and_axis():
    force = np.array([1.0, -2.0, 3.0, -4.0])
    np.testing.assert_allclose(metrics.rms(force), math.sqrt((1 + 4 + 9 + 16) / 4), rtol=1e-6)
    # (n_speeds=2, n_samples=4, n_hei=1), time on axis -2
    stacked = np.stack([force, 2 * force])[:, :, None]
    out = metrics.rms(stacked, axis=-2)
    assert out.shape == (2, 1)
    np.testing.assert_allclose(out[:, 0], [math.sqrt(7.5), 2 * math.sqrt(7.5)], rtol=1e-6)


def test_metrics_chain_is_jittable():
    """Eq. (6)-(9) from force histories under one jit: (n_speeds, n_samples, n_hei) -> lambda*."""

    def chain(policy, passive):
        ratios = metrics.normalised_ratio(metrics.rms(policy, axis=1), metrics.rms(passive, axis=1))
        weighted = metrics.weighted_ratio(ratios, axis=0)  # (n_hei,)
        return metrics.global_ratio(dict(zip(constants.HEI_COMPONENTS, weighted)), legs="both")

    passive = np.random.default_rng(0).normal(size=(N_SPEEDS, 8, N_HEI)).astype(np.float32)
    lam_star = jax.jit(chain)(0.5 * passive, passive)
    assert isinstance(lam_star, jax.Array)
    np.testing.assert_allclose(lam_star, 0.5, rtol=1e-5)


# --- Eq. (7), (8) --------------------------------------------------------------


def test_normalised_ratio_hand_numbers():
    np.testing.assert_allclose(metrics.normalised_ratio([2.0, 3.0], [4.0, 2.0]), [0.5, 1.5])


def test_weighted_ratio_hand_numbers():
    # 0.15*1 + 0.25*2 + 0.3*3 + 0.2*4 + 0.1*5 = 2.85
    np.testing.assert_allclose(metrics.weighted_ratio([1.0, 2.0, 3.0, 4.0, 5.0]), 2.85, rtol=1e-6)
    per_component = np.array([[1.0] * 5, [1.0, 2.0, 3.0, 4.0, 5.0]])  # (n_hei=2, n_speeds)
    np.testing.assert_allclose(metrics.weighted_ratio(per_component), [1.0, 2.85], rtol=1e-6)
    np.testing.assert_allclose(metrics.weighted_ratio(per_component.T, axis=0), [1.0, 2.85], rtol=1e-6)
    np.testing.assert_allclose(metrics.weighted_ratio([2.0, 4.0], mu=(0.25, 0.75)), 3.5, rtol=1e-6)


def test_weighted_ratio_validates_mu():
    with pytest.raises(ValueError, match="sum to 1"):
        metrics.weighted_ratio([1.0, 1.0], mu=(0.5, 0.6))
    with pytest.raises(ValueError, match="speeds"):
        metrics.weighted_ratio([1.0, 1.0, 1.0], mu=(0.5, 0.5))


# --- Eq. (9), (10) against the paper's Table 4 ------------------------------------


def test_left_leg_mirror_map():
    assert metrics.LEFT_TO_RIGHT == {"F_nLT": "F_nRT", "F_tLT": "F_tRT", "F_nLS": "F_nRS", "F_tLS": "F_tRS"}
    assert metrics.TABLE4_COMPONENTS == tuple(constants.PAPER_TABLE4)


def test_paper_weighted_ratios_give_paper_global_ratio():
    lam_star = float(metrics.global_ratio(_paper_weighted()))  # 0.64925
    assert abs(lam_star - constants.PAPER_GLOBAL_RATIO) <= 0.005


def test_paper_per_speed_ratios_reproduce_weighted_column_within_rounding():
    """Eq. (8) on Table 4's per-speed entries vs its weighted-average column.

    Each per-speed entry is rounded to +-0.005, so its mu-weighted sum carries up
    to sum(mu) * 0.005 = 0.005 of error, and the listed average another 0.005.
    All rows lie within 0.005 of the listed average except T_pitch: 0.337 from
    the listed entries vs 0.33 listed (0.34 if re-rounded). It is still
    consistent with rounding (needs the unrounded entries low in their
    intervals), so the bound on every row is 0.005 + 0.005.
    """
    computed = np.asarray(metrics.weighted_ratio(_paper_per_speed(), axis=0))
    listed = np.array([constants.PAPER_TABLE4[n][-1] for n in metrics.TABLE4_COMPONENTS])
    diff = np.abs(computed - listed)
    assert np.all(diff <= 2 * TABLE4_HALF_ULP + 1e-6), dict(zip(metrics.TABLE4_COMPONENTS, computed))
    beyond_one_rounding = {n for n, d in zip(metrics.TABLE4_COMPONENTS, diff) if d > TABLE4_HALF_ULP + 1e-6}
    assert beyond_one_rounding == {"T_pitch"}
    # lambda* from the recomputed averages also rounds to the paper's 0.65 (0.6522).
    lam_star = float(metrics.global_ratio(dict(zip(metrics.TABLE4_COMPONENTS, computed))))
    assert abs(lam_star - constants.PAPER_GLOBAL_RATIO) <= 0.005


def test_global_ratio_weights_sum_to_one():
    ones = {n: 1.0 for n in constants.HEI_COMPONENTS}
    assert float(metrics.global_ratio(ones)) == pytest.approx(1.0, abs=1e-6)
    assert float(metrics.global_ratio(ones, legs="both")) == pytest.approx(1.0, abs=1e-6)


def test_global_ratio_requires_components():
    with pytest.raises(KeyError, match="F_nRS"):
        metrics.global_ratio({n: 1.0 for n in ("T_pitch", "F_S", "F_V", "F_nRT", "F_tRT", "F_tRS")})
    with pytest.raises(KeyError, match="F_nLT"):
        metrics.global_ratio(_paper_weighted(), legs="both")
    with pytest.raises(ValueError):
        metrics.global_ratio(_paper_weighted(), legs="left")


def test_both_legs_differs_from_right_when_left_leg_differs():
    lam = dict(_paper_weighted())
    lam.update({left: lam[right] for left, right in metrics.LEFT_TO_RIGHT.items()})
    right, both = float(metrics.global_ratio(lam)), float(metrics.global_ratio(lam, legs="both"))
    assert both == pytest.approx(right, abs=1e-6)  # symmetric legs: Eq. (10) exact
    lam["F_nLS"] += 0.4  # left shank normal force worse
    assert float(metrics.global_ratio(lam)) == pytest.approx(right, abs=1e-6)  # left ignored
    # lambda* grows by w_5 k_51 * 0.4 = 0.15 * 0.75 * 0.4
    assert float(metrics.global_ratio(lam, legs="both")) == pytest.approx(right + 0.045, abs=1e-5)


# --- summary -----------------------------------------------------------------------


def _rms_passive(seed=0):
    return np.random.default_rng(seed).uniform(1.0, 80.0, (N_SPEEDS, N_HEI))


def test_passive_against_itself_is_one_everywhere():
    passive = _rms_passive()
    summary = metrics.summarise(passive, passive.copy())
    for comp in summary["components"].values():
        np.testing.assert_allclose(comp["ratio"], 1.0, rtol=1e-6)
        assert comp["weighted_ratio"] == pytest.approx(1.0, abs=1e-6)
    assert summary["global_ratio"] == pytest.approx(1.0, abs=1e-6)
    assert summary["global_ratio_both_legs"] == pytest.approx(1.0, abs=1e-6)
    assert summary["all_speeds_completed"] is True


def test_summary_reproduces_paper_from_table4_ratios():
    passive = _rms_passive(1)
    ratios = np.ones((N_SPEEDS, N_HEI))
    ratios[:, : len(metrics.TABLE4_COMPONENTS)] = _paper_per_speed()
    summary = metrics.summarise(passive * ratios, passive)
    for k, name in enumerate(metrics.TABLE4_COMPONENTS):
        np.testing.assert_allclose(
            summary["components"][name]["ratio"], constants.PAPER_TABLE4[name][:N_SPEEDS], rtol=1e-5
        )
    assert abs(summary["global_ratio"] - constants.PAPER_GLOBAL_RATIO) <= 0.005
    assert summary["global_ratio_both_legs"] != pytest.approx(summary["global_ratio"], abs=1e-3)


def test_summary_validates_shapes():
    with pytest.raises(ValueError, match="shape"):
        metrics.summarise(np.ones((N_SPEEDS, 7)), np.ones((N_SPEEDS, 7)))
    with pytest.raises(ValueError, match="terminated"):
        metrics.summarise(np.ones((N_SPEEDS, N_HEI)), np.ones((N_SPEEDS, N_HEI)), terminated=[False])


# --- report -------------------------------------------------------------------------

REPORT_KEYS = (
    "global_ratio",
    "global_ratio_both_legs",
    "speeds_kmh",
    "terminated",
    "policy",
    "config",
    "components",
    "all_speeds_completed",
)
COMPONENT_KEYS = ("rms_policy", "rms_passive", "ratio", "weighted_ratio")
FIGURES = ("rms_back.png", "rms_right_thigh.png", "rms_right_shank.png", "ratios.png")
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _assert_png(path):
    data = path.read_bytes()
    assert len(data) > 1000 and data.startswith(PNG_SIGNATURE), path


def test_report_files(tmp_path):
    passive = _rms_passive(2)
    ratios = np.ones((N_SPEEDS, N_HEI))
    ratios[:, : len(metrics.TABLE4_COMPONENTS)] = _paper_per_speed()
    terminated = [False, False, False, True, False]
    summary = metrics.summarise(
        passive * ratios,
        passive,
        terminated=terminated,
        policy={"name": "test", "checkpoint": "none"},
        config={"cycles": 5},
    )
    paths = report.write_report(tmp_path, summary)

    data = json.loads((tmp_path / "report.json").read_text())
    for key in REPORT_KEYS:
        assert key in data, key
    assert data["speeds_kmh"] == list(constants.EVAL_SPEEDS_KMH)
    assert data["terminated"] == terminated
    assert data["all_speeds_completed"] is False
    assert data["terminated_speeds_kmh"] == [4.9]
    assert set(data["components"]) == set(constants.HEI_COMPONENTS)
    for comp in data["components"].values():
        for key in COMPONENT_KEYS:
            assert key in comp, key
        assert len(comp["rms_policy"]) == len(comp["rms_passive"]) == len(comp["ratio"]) == N_SPEEDS

    table = (tmp_path / "table.md").read_text()
    for name, row in constants.PAPER_TABLE4.items():
        assert name in table
        for value in row:
            assert f"({value:.2f})" in table, (name, value)
    assert f"{constants.PAPER_GLOBAL_RATIO:.2f}" in table
    assert f"{summary['global_ratio']:.3f}" in table
    assert f"{summary['global_ratio_both_legs']:.3f}" in table
    assert "F_nLS" in table and "INCOMPLETE" in table and report.TERMINATED_MARK in table

    for name in FIGURES:
        assert paths[name] == tmp_path / name
        _assert_png(tmp_path / name)


def test_completed_run_table_has_no_failure_mark(tmp_path):
    passive = _rms_passive(3)
    table = report.format_table(metrics.summarise(0.5 * passive, passive))
    assert "INCOMPLETE" not in table and report.TERMINATED_MARK not in table


def test_cycle_plots(tmp_path):
    phase = np.linspace(0.0, 1.0, 50, endpoint=False)
    forces = {
        c: a * np.sin(2 * np.pi * phase)[:, None] * np.ones(N_HEI)
        for c, a in (("passive", 50.0), ("oracle", 5.0), ("policy", 20.0))
    }
    _assert_png(report.plot_hei_over_cycle(tmp_path / "hei.png", phase, forces))
    angles = 0.5 * np.sin(2 * np.pi * phase)[:, None] * np.ones(4)
    _assert_png(
        report.plot_joint_angles_over_cycle(
            tmp_path / "angles.png", phase, angles * 1.1, angles, constants.ACTION_JOINTS
        )
    )
