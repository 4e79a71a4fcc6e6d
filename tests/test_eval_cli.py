"""The evaluation command end to end on the CPU (short: 2 cycles, all five speeds)."""

import json

import numpy as np
import pytest

from lehpa_mjx.infra import cli
from lehpa_mjx.sim import constants
from lehpa_mjx.eval import __main__ as eval_cli
from lehpa_mjx.eval import protocol
import test_eval_metrics  # tests/ is on sys.path (rootdir conftest)


@pytest.fixture(scope="module")
def oracle_report(tmp_path_factory):
    out = tmp_path_factory.mktemp("eval_oracle")
    assert eval_cli.main(["--policy", "oracle", "--cycles", "2", "--out", str(out)]) == 0
    return out, json.loads((out / "report.json").read_text())


def test_report_has_every_key_and_figure(oracle_report):
    out, report = oracle_report
    for key in (*test_eval_metrics.REPORT_KEYS, "oracle_global_ratio"):  # summarise's, and the CLI's
        assert key in report
    assert report["speeds_kmh"] == list(constants.EVAL_SPEEDS_KMH)
    for name in constants.HEI_COMPONENTS:
        c = report["components"][name]
        for key in ("rms_policy", "rms_passive", "ratio"):
            assert len(c[key]) == len(constants.EVAL_SPEEDS_KMH)
        assert np.isfinite(c["weighted_ratio"])
        assert all(r > 0 for r in c["rms_passive"])
    for png in (
        "rms_back.png",
        "rms_right_thigh.png",
        "rms_right_shank.png",
        "ratios.png",
        "hei_over_cycle.png",
        "joint_angles_over_cycle.png",
    ):
        assert (out / png).stat().st_size > 10_000
    assert "0.65" in (out / "table.md").read_text()
    # The oracle tracks the wearer: it must beat passive mode overall.
    assert report["global_ratio"] < 1.0
    assert report["global_ratio"] == pytest.approx(report["oracle_global_ratio"])


def test_training_baseline_is_the_sweep_passive_and_oracle(oracle_report):
    """The lean passive/oracle program of evaluations during training (one scan, no
    per-substep records) gives the eval command's RMS and terminations (to float32's
    rounding over 10 000 substeps fused otherwise: up to 1.2e-4 relative seen, in F_tRS)."""
    import jax

    _, report = oracle_report
    baseline = jax.device_get(jax.jit(protocol.make_baseline_sweep(cycles=2))())
    for i, name in enumerate(constants.HEI_COMPONENTS):
        c = report["components"][name]
        np.testing.assert_allclose(baseline.passive_rms[:, i], c["rms_passive"], rtol=5e-4, err_msg=name)
        np.testing.assert_allclose(baseline.oracle_rms[:, i], c["rms_policy"], rtol=5e-4, err_msg=name)
    assert baseline.oracle_terminated.tolist() == report["terminated"]
    # One speed alone, as evaluations on the host run it (the fastest: its window ends first).
    speed, inputs = protocol.make_baseline_speed(cycles=2)
    fastest = len(inputs.period_s) - 1
    alone = jax.device_get(jax.jit(speed)(*(x[fastest] for x in inputs)))
    for got, want in zip(alone, baseline):
        np.testing.assert_allclose(got, want[fastest], rtol=5e-4)


def test_passive_against_itself_is_one(tmp_path):
    # --cycles 2 as the oracle's run: the same sweep program (compilation cache)
    assert eval_cli.main(["--policy", "passive", "--cycles", "2", "--out", str(tmp_path)]) == 0
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["global_ratio"] == pytest.approx(1.0, abs=1e-6)
    for name in constants.HEI_COMPONENTS:
        np.testing.assert_allclose(report["components"][name]["ratio"], 1.0, atol=1e-6)
    assert not any(report["terminated"])


def test_missing_policy_is_a_clear_error(tmp_path, capsys):
    assert cli.run(eval_cli.main, ["--policy", str(tmp_path / "nope"), "--out", str(tmp_path)]) == 2
    assert "no such file or directory" in capsys.readouterr().err


def test_window_is_whole_cycles():
    # 5 cycles of 1.392 s are 174 policy steps of 40 ms (6.96 s / 0.04 s = 174);
    # at 2.8 km/h the default wearer's stride (1.288 m) takes 1.656 s, 207 steps.
    assert protocol.steps_for(1.392, 5, constants.POLICY_DT_S) == 174
    period = constants.period_from_speed_kmh(2.8)
    assert period == pytest.approx(3.6 * constants.DEFAULT_STRIDE_LENGTH_M / 2.8)
    assert protocol.steps_for(period, 5, constants.POLICY_DT_S) == round(5 * period / 0.04)
