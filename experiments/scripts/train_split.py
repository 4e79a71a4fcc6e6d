"""Where a training iteration's time goes on an accelerator: `bench train` of the paper
preset at 16 384 envs with K = 16 (the preset), 8 and 1 gradient updates per iteration,
one process, in turn; the slope over K is one update's time, the intercept the env step
(physics, the policy's action, the replay insert and the resets):

    python experiments/scripts/train_split.py OUT.json
"""

import json
import sys

from lehpa_mjx.infra import runtime

if __name__ == "__main__":  # before jax and mujoco load: their flags, GL backend and logging
    runtime.configure()

from lehpa_mjx.bench import timing, train as bench_train

ENVS = 16384


def main(out_path: str):
    rows = []
    for k in (16, 8, 1, 16):  # the preset again last: drift over the run
        result = bench_train.bench_train(
            env_counts=[ENVS], repeats=5, config="paper", config_overrides={"grad_updates_per_step": k}
        )
        rows.append({"grad_updates_per_step": k, **result["results"][0]})
    ms = {r["grad_updates_per_step"]: r["iteration_ms"] for r in rows}  # the last K = 16 kept
    update_ms = (ms[16] - ms[1]) / 15
    summary = {
        "device": timing.device_description(),
        "num_envs": ENVS,
        "rows": rows,
        "update_ms": update_ms,
        "env_step_ms": ms[1] - update_ms,
        "learner_share_at_16": 16 * update_ms / ms[16],
    }
    with open(out_path, "w") as f:
        json.dump(summary, f, indent=2)
    print(json.dumps({k: v for k, v in summary.items() if k != "rows"}, indent=2))


if __name__ == "__main__":
    main(sys.argv[1])
