"""Physics substeps/s of the coupled model (passive torques) at several env counts, and
single-thread C MuJoCo on the same MJCF (`python -m lehpa_mjx.bench physics`)."""

import time

import jax
import jax.numpy as jnp
import mujoco

from lehpa_mjx.bench import timing
from lehpa_mjx.infra import progress as progress_lib
from lehpa_mjx.sim import constants, physics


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
            seconds = timing.median_time(lambda: run(states), repeats, lambda: bar.update(1))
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
