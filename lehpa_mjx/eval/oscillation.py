"""The fidelity measures of substep-to-substep content (lehpa_mjx.sim.validation) under
controllers: the eval sweep (lehpa_mjx.eval.protocol) of the oracle and an exported policy,
passive mode from the same starts, per substep (`python -m lehpa_mjx.validate --policy`)."""

import dataclasses

import numpy as np

from lehpa_mjx import env as env_lib
from lehpa_mjx.eval import policies, protocol
from lehpa_mjx.sim import constants, subject as subject_lib
from lehpa_mjx.sim import validation as measures


def controlled_oscillation(
    policy_spec: str,
    walker: subject_lib.Subject,
    subject_spec: str = "",
    cycles: int = 2,
    speeds_kmh=constants.EVAL_SPEEDS_KMH,
) -> dict:
    """The oscillation measures under the oracle and an exported policy (and passive mode,
    from the same starts) on `walker`, per substep over the eval sweep's window:
    {controller: {"oscillation": [per speed {"foot_bw", "hei"} (20 ms residual)],
    "alternation": [per speed {"foot_bw", "hei"} (1 kHz content)], "terminated"}}."""
    policy_fn, identity, env_dict = policies.load_policy(policy_spec)
    model = subject_lib.coupled_model(walker)
    env_config = dataclasses.replace(env_lib.EnvConfig.from_dict(env_dict), subject=subject_spec)
    result = protocol.run_sweep(policy_fn, env_config, tuple(speeds_kmh), cycles, model=model)
    substeps = result.hei.shape[2] // result.measured.shape[1]
    out = {"policy": identity, "speeds_kmh": list(speeds_kmh)}
    for k, name in enumerate(result.controllers):
        rows: dict = {"oscillation": [], "alternation": []}
        for i in range(len(speeds_kmh)):
            window = np.repeat(result.measured[i], substeps)
            foot, hei = result.grf_n[k, i][window] / model.weight_n, result.hei[k, i][window]
            for kind, measure in (
                ("oscillation", lambda x: measures.oscillation(x, model.dt)),
                ("alternation", measures.alternation),
            ):
                rows[kind].append(
                    {
                        "foot_bw": measure(foot).tolist(),
                        "hei": dict(zip(constants.HEI_COMPONENTS, measure(hei).tolist())),
                    }
                )
        out[name] = {**rows, "terminated": result.terminated[k].tolist()}
    return out
