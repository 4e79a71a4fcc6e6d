"""The training loop's chunk (training.make_programs, 1 seed) timed: env steps/s.

python experiments/scripts/loop_rate.py CONFIG
"""

import json
import statistics
import sys
import time

from lehpa_mjx.infra import runtime

if __name__ == "__main__":  # before jax and mujoco load: their flags, GL backend and logging
    runtime.configure()

import jax

from lehpa_mjx import env as env_lib
from lehpa_mjx import training

name = sys.argv[1]
_, config = training.load_config(name)
env = env_lib.ExoEnv(config.env)
programs = training.make_programs(env, config.td3, config.run)
state = programs.compile_init().result()
t0 = time.perf_counter()
chunk = programs.compile_chunk(config.run.chunk_iterations).compiled.result()
compile_s = time.perf_counter() - t0
times = []
for i in range(6):
    t = time.perf_counter()
    state, m = chunk(state)
    jax.block_until_ready(m)
    times.append(time.perf_counter() - t)
steps = config.run.chunk_iterations * config.td3.num_envs
print(
    json.dumps(
        {
            "config": name,
            "trace_and_compile_s": round(compile_s, 2),
            "chunk_s": [round(x, 3) for x in times],
            "env_steps_per_s_median_after_first_2": steps / statistics.median(times[2:]),
        }
    )
)
