"""Issue 11 diagnostic (2026-12-22): the oracle's HEI 20 ms residual against the policy
rate. The design's PD law (P = 400 N m/rad, D = 2 N m s/rad, 100 N m), the ramped target and
the oracle (the wearer's true angle `lookahead` ahead) are unchanged; only the substeps per
policy step change (80: the design's 25 Hz). Two measured cycles per speed, as
`python -m lehpa_mjx.validate --policy`.

    python experiments/scripts/policy_rate.py 80:0.045 40:0.025 > rate.jsonl
    (SPEEDS="2.8 3.5 4.2 4.9 5.6" by default)
"""

import json
import os
import sys
import time

from lehpa_mjx.infra import runtime

if __name__ == "__main__":  # before jax and mujoco load: their flags, GL backend and logging
    runtime.configure()

import numpy as np

from lehpa_mjx import env as env_lib
from lehpa_mjx.eval import protocol
from lehpa_mjx.sim import constants, physics, validation

speeds = tuple(float(s) for s in os.environ.get("SPEEDS", "2.8 3.5 4.2 4.9 5.6").split())
for substeps, lookahead in [(int(a), float(b)) for a, b in (arg.split(":") for arg in sys.argv[1:])]:
    start = time.time()
    config = env_lib.EnvConfig(substeps_per_step=substeps, oracle_lookahead_s=lookahead)
    model = physics.CoupledModel()
    result = protocol.run_sweep(None, config, speeds, 2, model=model)
    per_step = result.hei.shape[2] // result.measured.shape[1]
    oracle = result.controllers.index("oracle")
    row = {"substeps_per_step": substeps, "policy_hz": 1.0 / (substeps * model.dt), "lookahead_s": lookahead}
    for i, speed in enumerate(speeds):
        hei = result.hei[oracle, i][np.repeat(result.measured[i], per_step)]  # (substeps, 11)
        residual = validation.oscillation(hei, model.dt)
        row[f"{speed:g} km/h"] = {
            "largest_residual_n": float(residual.max()),
            "component": constants.HEI_COMPONENTS[int(residual.argmax())],
            "mean_hei_rms_n": float(np.sqrt(np.mean(hei**2, 0)).mean()),
        }
    row["wall_clock_s"] = time.time() - start
    print(json.dumps(row), flush=True)
