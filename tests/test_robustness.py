"""The robustness suite (lehpa_mjx.eval.robustness): its conditions move one factor each to
the ends of its range, random draws are reproducible, and the metrics are the paper's
(passive mode scores 1, a policy at 0.4 x the passive RMS scores 0.4, by hand).

The suite's rollout itself is the env's and the sweep's (tests/test_randomize.py,
tests/test_eval_*); running it here would cost a compile of minutes on 2 cores.
"""

import json

import jax
import numpy as np
import pytest

from lehpa_mjx.eval import robustness
from lehpa_mjx.sim import constants, randomize


@pytest.fixture(scope="module")
def suite():
    return robustness.build_suite(n_random=2, seed=7)


def _changed_fields(suite, c):
    """Variation fields of condition c (at the first speed) that differ from nominal's."""
    nominal = jax.tree.map(lambda x: np.asarray(x[0, 0]), suite.variations)
    this = jax.tree.map(lambda x: np.asarray(x[c, 0]), suite.variations)
    flat_n = jax.tree_util.tree_flatten_with_path(nominal)[0]
    flat_c = jax.tree.leaves(this)
    return {jax.tree_util.keystr(path) for (path, a), b in zip(flat_n, flat_c) if not np.array_equal(a, b)}


def test_each_named_condition_moves_its_own_factor(suite):
    names = suite.names
    assert names[0] == "nominal" and _changed_fields(suite, 0) == set()
    expected = {  # condition -> the Variation fields it changes (wearers: the pool index)
        "ground_friction_low": {".ground_friction_scale"},
        "strap_damping_high": {".strap_damping_scale"},
        "gait_harmonics_low": {".harmonic_scale"},
        "cuff_offset_high": {".cuff_offset_m"},
        "speed_change": {".pace.amplitude", ".pace.frequency_hz"},
        "action_latency_high": {".action_latency_substeps"},
        "stature_high": {".wearer_index"},
        "sensor_noise_high": {".obs_noise_std", ".hei_noise_fraction"},
    }
    for name, fields in expected.items():
        assert _changed_fields(suite, names.index(name)) == fields, name
    # Every randomised factor has a condition at each end (or at its far end, for those that start at 0).
    config_fields = {
        f
        for f in randomize.RandomizationConfig.__dataclass_fields__
        if f
        not in (
            "wearer_pool_size",
            "wearer_pool_seed",
            "subjects",  # the suite runs on one subject (robustness --subject), the conditions around it
            "speed_range_kmh",
            "drift_fraction_per_sqrt_s",
            "angle_offset_max_rad",
            "rate_offset_max_rad_per_s",
            "hei_offset_max_n",
            "rate_noise_rad_per_s",
            "hei_noise_n",
            "hei_noise_fraction",
        )
    }
    covered = {
        "stature_m": "stature_",
        "body_mass_kg": "mass_",
        "segment_scale": "legs_",
        "amplitude_scale": "gait_amplitude_",
        "harmonic_scale": "gait_harmonics_",
        "angle_offset_rad": "gait_offset_",
        "period_jitter": "pace_jitter",
        "speed_change": "speed_change",
        "strap_stiffness_scale": "strap_stiffness_",
        "strap_damping_scale": "strap_damping_",
        "cuff_offset_m": "cuff_offset_",
        "exo_mass_scale": "exo_mass_",
        "actuator_strength": "actuator_strength_",
        "joint_friction_nms_per_rad": "joint_friction_",
        "ground_friction_scale": "ground_friction_",
        "angle_noise_rad": "sensor_noise_",
        "obs_latency_s": "obs_latency_",
        "action_latency_s": "action_latency_",
    }
    assert config_fields == set(covered)
    for prefix in covered.values():
        assert any(n.startswith(prefix) for n in names), prefix
    stature = [
        suite.pool.wearers[int(suite.variations.wearer_index[names.index(n), 0])].stature_m
        for n in ("stature_low", "stature_high")
    ]
    assert stature == list(randomize.RandomizationConfig().stature_m)
    # Periods walk each condition's wearer at the five speeds.
    tall = names.index("stature_high")
    w = suite.pool.wearers[int(suite.variations.wearer_index[tall, 0])]
    np.testing.assert_allclose(suite.periods_s[tall], [3.6 * w.stride_length_m / v for v in constants.EVAL_SPEEDS_KMH])


def test_random_draws_are_reproducible_and_differ(suite):
    again = robustness.build_suite(n_random=2, seed=7, only=["nominal"])
    a = jax.tree.map(lambda x: np.asarray(x[-2:]), suite.variations)
    b = jax.tree.map(lambda x: np.asarray(x[-2:]), again.variations)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        if x.dtype != np.int32:  # wearer indices depend on the pool's order
            np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a.amplitude_scale[0], a.amplitude_scale[1])
    with pytest.raises(ValueError, match="unknown condition"):
        robustness.build_suite(n_random=0, only=["nominal", "moon_gravity"])


def test_metrics_by_hand(suite, tmp_path):
    n_c, n_s, n_hei = len(suite.names), len(constants.EVAL_SPEEDS_KMH), len(constants.HEI_COMPONENTS)
    passive = np.random.default_rng(0).uniform(5.0, 50.0, (n_c, n_s, n_hei))
    rms = np.stack([passive, 0.8 * passive, 0.4 * passive])  # passive, oracle, policy
    terminated = np.zeros((3, n_c, n_s), bool)
    terminated[2, 1, 3] = True  # the policy fell once, on condition 1
    summary = robustness.summarise(suite, {"rms": rms, "terminated": terminated})
    # Eq. (9): sum_i w_i sum_j k_ij lambda = lambda (the weights sum to 1) for a uniform ratio.
    weights = sum(
        w * sum(constants.REWARD_EXPONENT_WEIGHTS[j] for j in comps)
        for w, comps in zip(constants.REWARD_WEIGHTS, constants.REWARD_COMPONENTS)
    )
    assert weights == pytest.approx(1.0)
    for e in summary["conditions"]:
        assert e["policy"]["global_ratio"] == pytest.approx(0.4), e["name"]
        assert e["oracle"]["global_ratio"] == pytest.approx(0.8), e["name"]
        assert e["policy"]["max_weighted_ratio_table4"] == pytest.approx(0.4)
    assert summary["conditions"][1]["policy"]["terminated"] and not summary["goals"]["named_met"]
    assert summary["random"]["policy"]["median"] == pytest.approx(0.4) and summary["goals"]["random_met"]
    passive_only = robustness.summarise(suite, {"rms": np.stack([passive] * 3), "terminated": terminated * False})
    assert all(e["policy"]["global_ratio"] == pytest.approx(1.0) for e in passive_only["conditions"])
    robustness.write_table(tmp_path / "table.md", summary, "test")
    robustness.plot(tmp_path / "robustness.png", summary, "test")
    text = (tmp_path / "table.md").read_text()
    assert "| nominal | 0.40 |" in text and "not met" in text and (tmp_path / "robustness.png").stat().st_size > 10_000
    json.dumps(summary)  # JSON-ready
