"""Benchmarks, with the device named; `--out experiments/results` records one (default runs/bench).

  physics   physics substeps/s of the coupled model (passive torques) at several env
            counts, and single-thread C MuJoCo on the same MJCF;
  compile   seconds to trace and to compile the training chunk and the sweep, cold;
  profile   time and kernels per substep of each stage of the substep (bench_profile);
  train     env steps/s and gradient updates/s of the jitted training iteration, and its
            weak scaling over `--devices` (bench_train).
Times exclude compilation: each measurement runs once to compile, then is timed over
`--repeats` calls (median), with block_until_ready. Options: docs/commands.md.
"""

import argparse
import datetime
import json
import pathlib
import os
import statistics
import sys
import time

from lehpa_mjx.infra import runtime

if __name__ == "__main__":  # before jax and mujoco load: their flags, GL backend and logging
    runtime.configure()

import jax
import jax.numpy as jnp
import mujoco

from lehpa_mjx.infra import cli, progress as progress_lib
from lehpa_mjx.sim import constants, exo_dynamics, physics


def device_description() -> str:
    from lehpa_mjx.export import cpu_name

    d = jax.devices()[0]
    return f"{d.platform}:{d.device_kind}" if d.platform == "gpu" else f"cpu: {cpu_name()}, {os.cpu_count()} cores"


def _median_time(fn, repeats: int, after_each=lambda: None) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - start)
        after_each()  # outside the timed region
    return statistics.median(times)


def bench_physics(
    env_counts=(1024, 4096, 16384, 65536), substeps: int = 400, repeats: int = 3, exo_dynamics_modes=("planar",)
) -> dict:
    results = []
    models = {
        mode: physics.CoupledModel(config=physics.PhysicsConfig(exo_dynamics=mode)) for mode in exo_dynamics_modes
    }
    runs = [(mode, n) for mode in exo_dynamics_modes for n in env_counts]
    with progress_lib.bar(len(runs) * repeats, "physics benchmark", "call") as bar:
        for mode, n in runs:
            model = models[mode]
            key = jax.random.key(n)
            phases = jax.random.uniform(key, (n,))
            periods = jnp.full((n,), 1.0)
            states = jax.jit(jax.vmap(model.reset))(phases, periods)
            run = progress_lib.compile_with_phase_line(
                jax.vmap(lambda s: physics.simulate(model, s, substeps)[0]),
                states,
                what=f"{substeps} substeps at {n} envs ({mode})",
            )
            jax.block_until_ready(run(states))  # a first call outside the timing
            seconds = _median_time(lambda: run(states), repeats, lambda: bar.update(1))
            results.append(
                {
                    "exo_dynamics": mode,
                    "num_envs": n,
                    "substeps": substeps,
                    "seconds": seconds,
                    "physics_steps_per_s": n * substeps / seconds,
                }
            )
            bar.write(f"  {mode:6s} {n:7d} envs: {n * substeps / seconds / 1e6:8.2f} M physics steps/s")
    return {
        "model": "coupled human + exo (penalty contact)",
        "results": results,
        "c_mujoco_single_thread": bench_c_mujoco(),
    }


def bench_compile(config_names=("cpu", "paper")) -> dict:
    """Seconds to trace and lower, then to XLA-compile, the training chunk and the evaluation
    sweep of each config, cold (the persistent compilation cache off for this process)."""
    from lehpa_mjx import env as env_lib, training
    from lehpa_mjx.eval import selection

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
        evaluation = selection.PaperEvaluation(env, config, name)
        lowered = evaluation.trace(programs.abstract_state).lowered
        row["sweep_on"] = "host" if evaluation.on_host else "device"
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


def bench_c_mujoco(seconds: float = 2.0) -> dict:
    """mj_step, one thread, on the committed MJCF (constraint solver off as in the
    default path); the HEI and the human's hybrid dynamics are ours, not MuJoCo's."""
    out = {}
    for name, path in (("scene", constants.SCENE_XML), ("exo", constants.EXO_XML)):
        m = mujoco.MjModel.from_xml_path(str(path))
        m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
        d = mujoco.MjData(m)
        steps, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds:
            mujoco.mj_resetData(m, d)  # 0.5 s of free fall, then start again
            for _ in range(1000):
                mujoco.mj_step(m, d)
            steps += 1000
            if d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number:  # would time a diverged state
                raise FloatingPointError(f"C MuJoCo diverged on {path.name} (bad qacc at t = {d.time:.3f} s)")
        out[name] = {"steps_per_s": steps / (time.perf_counter() - start), "nv": m.nv}
    print(
        f"  C MuJoCo mj_step, 1 thread: scene {out['scene']['steps_per_s'] / 1e3:.0f} k/s, "
        f"exo {out['exo']['steps_per_s'] / 1e3:.0f} k/s"
    )
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("what", choices=("physics", "train", "compile", "profile"))
    parser.add_argument(
        "--configs", nargs="+", help="compile: the configs (default cpu paper); train: the one config (default best)"
    )
    parser.add_argument("--envs", type=int, nargs="+")
    parser.add_argument("--substeps", type=int, help="physics, profile: substeps per timed call (default 400, 200)")
    parser.add_argument(
        "--devices", type=int, nargs="+", help="train: device counts (weak scaling; --envs are per device)"
    )
    parser.add_argument("--unrolls", type=int, nargs="*", default=[2, 4, 8], help="profile: scan unroll factors")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--subjects",
        type=int,
        nargs="+",
        help="train: subject slots of the pool, one run each (e.g. 0 8: none, and 8 of the bundled subjects cycled)",
    )
    parser.add_argument(
        "--exo-dynamics",
        nargs="+",
        choices=exo_dynamics.EXO_DYNAMICS,
        default=["planar"],
        help="physics, profile: the exo's rigid-body terms, each in turn (default planar)",
    )
    parser.add_argument(
        "--out",
        type=pathlib.Path,
        default=constants.RUNS_DIR / "bench",
        help="default runs/bench; experiments/results to record a result",
    )
    cli.add_verbose(parser)
    args = parser.parse_args(argv)
    print(f"device: {device_description()}")
    if args.what == "physics":
        data = bench_physics(
            tuple(args.envs or (1024, 4096, 16384, 65536)), args.substeps or 400, args.repeats, args.exo_dynamics
        )
    elif args.what == "compile":
        data = bench_compile(tuple(args.configs or ("cpu", "paper")))
    elif args.what == "profile":
        from lehpa_mjx import bench_profile

        if args.envs and len(args.envs) > 1:
            raise ValueError("profile: one --envs value")
        data = bench_profile.profile(
            (args.envs or [16384])[0],
            args.substeps or 200,
            args.repeats,
            unrolls=args.unrolls,
            exo_dynamics_modes=args.exo_dynamics,
        )
    else:
        from lehpa_mjx import bench_train

        if args.configs and len(args.configs) > 1:
            raise ValueError("train: one --configs value")
        data = bench_train.bench_train(
            config=args.configs[0] if args.configs else None,
            **({"env_counts": tuple(args.envs)} if args.envs else {}),
            **({"devices": tuple(args.devices)} if args.devices else {}),
            **({"subject_slots": tuple(args.subjects)} if args.subjects else {}),
        )
    data.update(
        device=device_description(),
        date=datetime.date.today().isoformat(),
        jax=jax.__version__,
        mujoco=mujoco.__version__,
    )
    args.out.mkdir(parents=True, exist_ok=True)
    kind = jax.devices()[0].device_kind.replace(" ", "_")
    scaling = "_scaling" if args.what == "train" and args.devices else ""
    scaling += "_subjects" if args.what == "train" and args.subjects else ""
    path = args.out / f"bench_{args.what}{scaling}_{kind}.json"
    path.write_text(json.dumps(data, indent=2))
    print(f"wrote {path}")


if __name__ == "__main__":
    sys.exit(cli.run(main))
