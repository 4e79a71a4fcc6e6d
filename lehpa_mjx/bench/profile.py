"""Where a physics substep's time goes (`python -m lehpa_mjx.bench profile`).

Each of `STAGES` runs alone in a lax.scan of `substeps` iterations, vmapped over
`num_envs`, its output fed back into its input through a term too small to change
anything (EPS x a sum of what it computed), so that XLA can neither drop the stage nor
hoist it out of the loop: the human (reference gait, a jvp of its planar kinematics),
the exo's kinematics (`CoupledModel.exo_kinematics`), the interaction (HEI, ground, knee
stops, generalized damping; kinematics held fixed), the implicit step (M and the bias
held fixed), and the whole substep, also with its scan unrolled (`unrolls`). Per
program: the time per substep of the batch, its share of the substep's, and the
kernels of one substep (the loop body's fusions, custom calls and unfused ops in the
optimized HLO).
"""

import functools
import re
import time
from typing import Callable, Sequence

import jax
import jax.numpy as jnp

from lehpa_mjx.bench import timing
from lehpa_mjx.sim import constants, physics

EPS = 1e-20  # the feedback's weight: far below float32's resolution of any state
STAGES = ("human", "exo_kinematics", "interaction", "integrate", "substep")
# HLO operations that launch no kernel of their own.
_FREE_OPS = frozenset(
    "parameter constant get-tuple-element tuple bitcast while conditional call opt-barrier after-all".split()
)


def loop_body_kernels(hlo_text: str) -> dict:
    """Operations of the largest while-loop body of an optimized HLO module, by kind:
    {"fusion": n, "custom-call": n, "other": n, "total": n}. Fused computations are not
    entered (a fusion is one kernel); a nested loop's body counts once."""
    computations: dict[str, list[str]] = {}
    name = None
    for line in hlo_text.splitlines():
        if line and not line[0].isspace() and line.rstrip().endswith("{"):
            name = line.split("(")[0].replace("ENTRY", "").strip().lstrip("%").strip()
            computations[name] = []
        elif line.strip() == "}":
            name = None
        elif name is not None and "=" in line:
            computations[name].append(line)
    bodies = {m for lines in computations.values() for line in lines for m in re.findall(r"body=%?([\w.\-]+)", line)}
    if not bodies:
        raise ValueError("no while loop in the HLO module")
    body = max(bodies, key=lambda b: len(computations.get(b, [])))
    counts = {"fusion": 0, "custom-call": 0, "other": 0}
    for line in computations[body]:
        rhs = line.split("=", 1)[1]
        match = re.search(r"(?<=\s)([a-z][a-z0-9\-]*)\(", rhs)
        op = match.group(1) if match else ""
        if op in _FREE_OPS or not op:
            continue
        counts[op if op in counts else "other"] += 1
    counts["total"] = sum(counts.values())
    return counts


def _stage_programs(model: physics.CoupledModel, state0: physics.PhysicsState, substeps: int, unrolls: Sequence[int]):
    """{name: () -> (the stage's vmapped scan, its batched arguments)}; the kinematics and
    forces that some stages hold fixed are computed only where one of them is built."""
    nv = model.mj_exo.nv

    def scanned(body, unroll=1):
        return lambda carry: jax.lax.scan(lambda c, _: (body(c), None), carry, None, length=substeps, unroll=unroll)[0]

    def human(s):
        def body(t):
            q, qd, qdd = model.human_joint_motion(t, s.period_s, s.phase0)
            (sites, pitch), (vel, rate) = jax.jvp(model.human.sites, (s.human_root_pos, q), (s.human_root_vel, qd))
            return t + model.dt + EPS * (sites.sum() + vel.sum() + pitch + rate + qdd.sum())

        return scanned(body)(s.time_s)

    def exo_kinematics(s):
        def body(c):
            total = sum(x.sum() for x in model.exo_kinematics(*c))
            return c[0] + EPS * total, c[1] + EPS * total

        return scanned(body)((s.exo_qpos, s.exo_qvel))

    def interaction(s, kin):
        def body(c):
            it = model.interaction(c, kin)
            total = it.qfrc.sum() + it.damping.sum() + it.point_force.sum() + it.anchor_x.sum()
            return c.replace(exo_qvel=c.exo_qvel + EPS * total, time_s=c.time_s + model.dt)

        return scanned(body)(s)

    def integrate(s, kin, it):
        def body(c):
            damping = it.damping + EPS * c[1].sum() * jnp.eye(nv)
            return model.exo_integrate(kin, c[0], c[1], it.qfrc, damping)[:2]

        return scanned(body)((s.exo_qpos, s.exo_qvel))

    def substep(unroll):
        torque = jnp.zeros(len(constants.ACTION_JOINTS))
        return lambda s: scanned(lambda c: model.substep(c, torque)[0], unroll)(s)

    @functools.cache
    def held_fixed():  # the kinematics and forces at the start, for the stages that hold them
        kin = jax.jit(jax.vmap(model.exo_kinematics))(state0.exo_qpos, state0.exo_qvel)
        return kin, jax.jit(jax.vmap(model.interaction))(state0, kin)

    # {name: () -> (batched fn, its arguments)}, built only where the stage is run
    programs: dict[str, Callable[[], tuple[Callable, tuple]]] = {
        "human": lambda: (jax.vmap(human), (state0,)),
        "exo_kinematics": lambda: (jax.vmap(exo_kinematics), (state0,)),
        "interaction": lambda: (jax.vmap(interaction), (state0, held_fixed()[0])),
        "integrate": lambda: (jax.vmap(integrate), (state0, *held_fixed())),
        "substep": lambda: (jax.vmap(substep(1)), (state0,)),
    }

    def unrolled(k: int) -> tuple[Callable, tuple]:
        return jax.vmap(substep(k)), (state0,)

    for k in unrolls:
        programs[f"substep_unroll{k}"] = functools.partial(unrolled, k)
    return programs


def profile(
    num_envs: int = 16384,
    substeps: int = 200,
    repeats: int = 3,
    stages: Sequence[str] = STAGES,
    unrolls: Sequence[int] = (2, 4, 8),
    exo_dynamics_modes: Sequence[str] = ("planar",),
) -> dict:
    """Time per substep and kernels per substep of each stage (module docstring), for each
    way of computing the exo's rigid-body terms in turn; plain JSON-able data."""
    unknown = set(stages) - set(STAGES)
    if unknown:
        raise ValueError(f"unknown stage(s) {sorted(unknown)}; choose from {STAGES}")
    rows = []
    for mode in exo_dynamics_modes:
        rows += _profile_one(mode, num_envs, substeps, repeats, stages, unrolls)
    return {
        "what": "time and kernels per physics substep, by stage (lehpa_mjx.bench.profile)",
        "num_envs": num_envs,
        "substeps": substeps,
        "results": rows,
    }


def _profile_one(mode: str, num_envs: int, substeps: int, repeats: int, stages, unrolls) -> list[dict]:
    """`profile`'s rows for one PhysicsConfig.exo_dynamics."""
    model = physics.CoupledModel(config=physics.PhysicsConfig(exo_dynamics=mode))
    phases = jax.random.uniform(jax.random.key(0), (num_envs,))
    state0 = jax.jit(jax.vmap(model.reset))(phases, jnp.full((num_envs,), 1.0))
    programs = _stage_programs(model, state0, substeps, unrolls)
    rows = []
    print(f"exo_dynamics={mode}")
    for name, build in programs.items():
        if name not in stages and not name.startswith("substep_unroll"):
            continue
        fn, args = build()
        start = time.perf_counter()
        compiled = jax.jit(fn).lower(*args).compile()
        compile_s = time.perf_counter() - start
        unroll = int(name.removeprefix("substep_unroll")) if name.startswith("substep_unroll") else 1
        kernels = {k: v / unroll for k, v in loop_body_kernels(compiled.as_text() or "").items()}
        jax.block_until_ready(compiled(*args))  # a first call outside the timing
        us = timing.median_time(lambda: compiled(*args), repeats) / substeps * 1e6
        rows.append(
            {
                "exo_dynamics": mode,
                "program": name,
                "us_per_substep": us,
                "kernels_per_substep": kernels,
                "compile_s": compile_s,
            }
        )
        print(f"  {name:18s} {us:9.1f} us/substep  {kernels['total']:6.1f} kernels  (compile {compile_s:.1f} s)")
    whole = next((r["us_per_substep"] for r in rows if r["program"] == "substep"), None)
    for r in rows:
        r["share_of_substep"] = r["us_per_substep"] / whole if whole else None
        r["physics_steps_per_s"] = num_envs / r["us_per_substep"] * 1e6 if r["program"].startswith("substep") else None
    return rows
