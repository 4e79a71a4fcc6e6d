"""The committed results still hold on this machine: the exported `best` policy (trained
on the GPU), evaluated here by `python -m lehpa_mjx.eval --policy experiments/results/best`,
gives the lambda* recorded for it (experiments/results/best/cpu_reeval). A change of the
physics or the environment moves this number: re-evaluate, or retrain, and record it again."""

import json

import numpy as np
import pytest

from lehpa_mjx import policy_numpy
from lehpa_mjx.sim import constants, physics
from lehpa_mjx.eval import __main__ as eval_cli
from lehpa_mjx.eval import protocol

BEST = constants.RESULTS_DIR / "best"
REEVALUATED = BEST / "cpu_reeval"
REPRODUCE_TOLERANCE = 0.01  # |lambda* here - lambda* recorded|, issue 6


def test_committed_best_policy_reproduces_its_recorded_lambda(tmp_path, monkeypatch):
    recorded = json.loads((REEVALUATED / "report.json").read_text())
    sweeps = []  # the eval command's SweepResult, for the physics check below
    run_sweep = protocol.run_sweep
    monkeypatch.setattr(protocol, "run_sweep", lambda *a, **k: sweeps.append(run_sweep(*a, **k)) or sweeps[-1])
    assert eval_cli.main(["--policy", str(BEST), "--out", str(tmp_path)]) == 0
    here = json.loads((tmp_path / "report.json").read_text())
    manifest = json.loads((BEST / policy_numpy.MANIFEST_NAME).read_text())
    assert here["policy"]["kind"] == "exported" and here["policy"]["sha256"] == manifest["sha256"]
    assert here["all_speeds_completed"]
    assert here["global_ratio"] == pytest.approx(recorded["global_ratio"], abs=REPRODUCE_TOLERANCE)
    assert here["global_ratio"] <= 0.45  # issue 6's goal
    # Newton over whole cycles: the per-substep vertical GRF of the two feet averages
    # to the pair's weight under every controller at every speed (its window is whole
    # cycles to within one 40 ms step).
    (result,) = sweeps
    weight_n = physics.CoupledModel().weight_n
    substeps = result.grf_n.shape[2] // result.measured.shape[1]
    for i in range(len(result.speeds_kmh)):
        window = np.repeat(result.measured[i], substeps)
        mean_total = result.grf_n[:, i][:, window].sum(-1).mean(-1)  # (controllers,)
        np.testing.assert_allclose(mean_total / weight_n, 1.0, atol=0.03)
