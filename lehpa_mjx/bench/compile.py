"""Seconds to trace and to compile the training chunk and the evaluation sweep of a config,
cold (`python -m lehpa_mjx.bench compile`)."""

import time

import jax

from lehpa_mjx import env as env_lib, training
from lehpa_mjx.training import evaluation as evaluation_lib


def bench_compile(config_names=("cpu", "paper")) -> dict:
    """Seconds to trace and lower, then to XLA-compile, the training chunk and the evaluation
    sweep of each config, cold (the persistent compilation cache off for this process)."""
    jax.config.update("jax_enable_compilation_cache", False)
    results = []
    for name in config_names:
        _, config = training.load_config(name)
        env = env_lib.ExoEnv(config.env)
        row: dict = {
            "config": name,
            "chunk_iterations": config.run.chunk_iterations,
            "eval_cycles": config.run.eval_cycles,
            "num_envs": config.td3.num_envs,
        }
        start = time.perf_counter()
        programs = training.make_programs(env, config.td3, config.run)
        lowered = programs.chunk.lower(programs.abstract_state, config.run.chunk_iterations)
        row["chunk_trace_s"] = time.perf_counter() - start
        start = time.perf_counter()
        lowered.compile()
        row["chunk_compile_s"] = time.perf_counter() - start
        start = time.perf_counter()
        sweeps = evaluation_lib.Sweeps(env, config)
        lowered = sweeps.trace(programs.abstract_state).lowered
        row["sweep_on"] = "host" if sweeps.on_host else "device"
        row["sweep_trace_s"] = time.perf_counter() - start
        start = time.perf_counter()
        lowered.compile()
        row["sweep_compile_s"] = time.perf_counter() - start
        results.append(row)
        print(
            f"  {name}: chunk {row['chunk_trace_s']:.1f} s trace + {row['chunk_compile_s']:.1f} s compile, "
            f"sweep {row['sweep_trace_s']:.1f} s + {row['sweep_compile_s']:.1f} s",
            flush=True,
        )
    return {"what": "cold compile of the training chunk and the evaluation sweep", "results": results}
