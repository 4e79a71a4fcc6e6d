"""Throughput of the whole jitted TD3 training iteration on the E2EDRL env (`bench train`).

One iteration = one env step of every env (80 physics substeps each), the replay
insert, the resets of done envs and K gradient updates. Each env count compiles
and runs one chunk of `iterations` iterations (the warm-up), then times
`repeats` more chunks (median) with block_until_ready; compile is excluded.
The learner config is `training.load_config(config)`'s (default: best.json on a GPU,
cpu.json otherwise) with num_envs set, warmup_steps = 0 and `config_overrides` applied.

`subject_slots` (e.g. 0 8) measures the cost of a pool of real walkers: each value k is a
run of the config with `env.randomization.subjects` set to k slots (the bundled subjects,
cycled), 0 keeping the config's own (lehpa_mjx.sim.randomize's pool of bodies alone).
`devices` (e.g. 1 2 4 8) measures weak scaling: on d devices (td3.make_train over
td3.make_mesh(d), data_shards = d) every device keeps the work of one, so the env
count, the batch size and the buffer capacity are d times those of one device.
"""

import dataclasses
import statistics
import time
from typing import Mapping, Optional, Sequence

import jax

from lehpa_mjx import env as env_lib
from lehpa_mjx import td3
from lehpa_mjx.sim import physics, randomize, subject as subject_lib
from lehpa_mjx import training

DEFAULT_ENV_COUNTS = {"gpu": (1024, 4096, 16384), "cpu": (8, 32)}


def bench_train(
    env_counts: Optional[Sequence[int]] = None,
    iterations: int = 20,
    repeats: int = 3,
    config_overrides: Optional[Mapping] = None,
    config: Optional[str] = None,
    devices: Sequence[int] = (1,),
    subject_slots: Sequence[int] = (0,),
) -> dict:
    """env steps/s and gradient updates/s per device count and env count (per device);
    plain JSON-able data."""
    name, base = training.load_config(config or training.default_config_name())
    env_counts = tuple(env_counts or DEFAULT_ENV_COUNTS["gpu" if training.on_gpu() else "cpu"])
    learner_base = {**base.td3.to_dict(), "warmup_steps": 0, **(config_overrides or {})}
    results = []
    for slots in subject_slots:
        env = env_lib.ExoEnv(_with_subjects(base.env, int(slots)), physics.CoupledModel())
        for row in _bench_env(env, learner_base, env_counts, devices, iterations, repeats):
            results.append({**row, "subject_slots": int(slots)})
    return {
        "config": name,
        "device_kind": jax.devices()[0].device_kind,
        "backend": jax.default_backend(),
        "device_count": len(jax.devices()),
        # batch_size and buffer_capacity per device (the rows have the global batch);
        # data_shards is the row's device count.
        "td3": {k: v for k, v in learner_base.items() if k not in ("num_envs", "data_shards")},
        "substeps_per_step": base.env.substeps_per_step,
        "results": results,
    }


def _with_subjects(env_config: env_lib.EnvConfig, slots: int) -> env_lib.EnvConfig:
    """The env config with `slots` subject slots in its pool (0: as it is)."""
    if slots == 0:
        return env_config
    names = subject_lib.bundled_names()
    randomization = env_config.randomization or randomize.RandomizationConfig()
    subjects = tuple(names[k % len(names)] for k in range(slots))
    return dataclasses.replace(env_config, randomization=dataclasses.replace(randomization, subjects=subjects))


def _bench_env(env, learner_base, env_counts, devices, iterations: int, repeats: int) -> list:
    results = []
    for d, n_per_device in ((int(d), int(n)) for d in devices for n in env_counts):
        n = d * n_per_device
        cfg = td3.TD3Config.from_dict(
            {
                **learner_base,
                "num_envs": n,
                "batch_size": d * learner_base["batch_size"],
                "buffer_capacity": d * max(learner_base["buffer_capacity"], n_per_device),
                "data_shards": d,
            }
        )
        learner = td3.make_train(env, cfg, td3.make_mesh(d))
        start = time.perf_counter()
        ts = learner.init(jax.random.key(0))
        ts, metrics = learner.train_chunk(ts, iterations)
        jax.block_until_ready(metrics)
        compile_s = time.perf_counter() - start
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            ts, metrics = learner.train_chunk(ts, iterations)
            jax.block_until_ready((ts, metrics))
            times.append(time.perf_counter() - start)
        seconds = statistics.median(times)
        row = {
            "devices": d,
            "num_envs": n,
            "envs_per_device": n_per_device,
            "batch_size": cfg.batch_size,
            "iterations": iterations,
            "seconds": seconds,
            "iteration_ms": 1e3 * seconds / iterations,
            "env_steps_per_s": n * iterations / seconds,
            "physics_steps_per_s": n * iterations * env.config.substeps_per_step / seconds,
            "grad_updates_per_s": cfg.grad_updates_per_step * iterations / seconds,
            "first_chunk_s": compile_s,
        }
        results.append(row)
        print(
            f"  {d} device(s), {n:7d} envs: {row['env_steps_per_s']:10.0f} env steps/s, "
            f"{row['grad_updates_per_s']:8.1f} grad updates/s, {row['iteration_ms']:.1f} ms/iteration "
            f"(first chunk, with compile: {compile_s:.1f} s)",
            flush=True,
        )
        del ts, metrics
    return results
