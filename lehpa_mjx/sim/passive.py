"""Passive mode (all exo joints unpowered), the benchmark: does the pair walk?

`python -m lehpa_mjx.sim.passive --out DIR [--cycles 10] [--speeds 2.8 3.5 ...]`
simulates the five walking speeds as one vmapped batch from right heel strike
and writes, into DIR:
  passive.json  per speed: max and RMS of each of the 11 HEI components over the
                cycles after the first, early-termination flag, the largest
                stance-foot slide per step, and Delta = 0.9 x max over speeds
                (the paper's normalisation procedure applied to this model);
  delta_measured.json  that Delta alone, what the env reads as "measured" (a copy
                lives in models/; lehpa_mjx.sim.constants.DELTA_MEASURED_JSON);
  passive_forces.png  the 11 components over the last cycle, one line per speed.
"""

import argparse
import json
import pathlib
import sys
import time
from typing import Optional

from lehpa_mjx.infra import runtime

if __name__ == "__main__":  # before jax and mujoco load: their flags, GL backend and logging
    runtime.configure()

import jax
import jax.numpy as jnp
import numpy as np

from lehpa_mjx.infra import cli, progress as progress_lib
from lehpa_mjx.sim import constants, physics, subject as subject_lib

POINT_LOADED_N = 1.0  # a contact point is loaded above this
# A foot is in stance while it carries at least this fraction of the pair's weight.
STANCE_LOAD_FRACTION = 0.1
CHUNK_SUBSTEPS = 2000  # 1 s of simulation per call of the compiled rollout (the bar's grain)


def period_s(model: physics.CoupledModel, speed_kmh: float) -> float:
    """The gait period that walks the model's wearer at `speed_kmh` (stride / speed)."""
    return constants.period_from_speed_kmh(speed_kmh, model.wearer.stride_length_m)


def passive_rollout(
    model: physics.CoupledModel, speeds_kmh, n_substeps: int, record_every: int = 1, progress: bool = False
):
    """Passive rollouts from phase 0 at each speed, batched; infos every `record_every`
    substeps (host arrays, leading axes speed, sample). `progress`: a bar on stderr."""
    periods = jnp.asarray([period_s(model, v) for v in speeds_kmh], jnp.float32)
    states = jax.vmap(model.reset)(jnp.zeros_like(periods), periods)

    def sample(state, _):
        state, _, infos = physics.simulate(model, state, record_every)
        return state, jax.tree.map(lambda x: x[-1], infos)

    per_call = max(CHUNK_SUBSTEPS // record_every, 1)  # samples per call of the compiled chunk
    advance = jax.vmap(lambda s: jax.lax.scan(sample, s, None, length=per_call))
    return progress_lib.run_chunked(
        advance,
        states,
        n_substeps // record_every,
        per_call,
        what=f"passive mode ({len(speeds_kmh)} speeds)",
        unit="sample",
        label="passive",
        axis=1,
        enabled=progress,
    )


def termination_flags(infos, exo_pitch):
    """Early-termination conditions (docs/design.md) at each recorded sample: (n_envs, T) bool."""
    return (np.abs(exo_pitch) > constants.MAX_ABS_EXO_PITCH_RAD) | (
        np.abs(infos.back_vertical_gap_m) > constants.MAX_BACK_VERTICAL_GAP_M
    )


def stance_slides_m(contact_x, contact_normal, points_per_foot: int, stance_load_n: float):
    """Slide of each stance of each foot, (list per foot) m.

    A foot is in stance while it carries at least `stance_load_n`; its slide is
    the largest distance that any of its loaded points gets, during the stance,
    from where that point was first loaded (the points of a rolling foot stay
    put; those of a sliding one move).
    contact_x, contact_normal: (T, n_contact) for one environment.
    """
    loaded = contact_normal > POINT_LOADED_N
    slides = []
    for foot in range(contact_x.shape[1] // points_per_foot):
        cols = slice(foot * points_per_foot, (foot + 1) * points_per_foot)
        in_stance = contact_normal[:, cols].sum(axis=1) >= stance_load_n
        edges = np.flatnonzero(np.diff(in_stance.astype(int)))
        bounds = np.concatenate([[0], edges + 1, [len(in_stance)]])
        per_stance = []
        for a, b in zip(bounds[:-1], bounds[1:]):
            if not in_stance[a]:
                continue
            x, on = contact_x[a:b, cols], loaded[a:b, cols]
            first = np.argmax(on, axis=0)  # first loaded sample of each point
            moved = np.where(on, np.abs(x - x[first, np.arange(x.shape[1])]), 0.0)
            per_stance.append(float(moved.max()))
        slides.append(per_stance)
    return slides


def summarise(model, speeds_kmh, infos, exo_pitch, samples_per_cycle, cycles):
    """Per-speed max/RMS over the cycles after the first, termination, slides."""
    terminated = termination_flags(infos, exo_pitch)
    points_per_foot = model.n_contact // 2
    out = {
        "speeds_kmh": list(speeds_kmh),
        "cycles": cycles,
        "components": list(constants.HEI_COMPONENTS),
        "per_speed": [],
    }
    for i, v in enumerate(speeds_kmh):
        n = samples_per_cycle[i]
        measured = infos.hei[i, n : n * cycles]
        slides = stance_slides_m(
            infos.contact_x[i, : n * cycles],
            infos.contact_normal_n[i, : n * cycles],
            points_per_foot,
            STANCE_LOAD_FRACTION * model.weight_n,
        )
        # The first stance of each foot starts from the reset; skip it.
        steady = [s for foot in slides for s in foot[1:]]
        out["per_speed"].append(
            {
                "speed_kmh": v,
                "period_s": period_s(model, v),
                "terminated": bool(terminated[i, : n * cycles].any()),
                "max": dict(zip(constants.HEI_COMPONENTS, np.abs(measured).max(axis=0).tolist())),
                "rms": dict(zip(constants.HEI_COMPONENTS, np.sqrt(np.mean(measured**2, axis=0)).tolist())),
                "max_abs_exo_pitch_rad": float(np.abs(exo_pitch[i, : n * cycles]).max()),
                "max_abs_back_vertical_gap_m": float(np.abs(infos.back_vertical_gap_m[i, : n * cycles]).max()),
                "max_stance_slide_m": float(max(steady)) if steady else float("nan"),
                "stances_counted": len(steady),
            }
        )
    overall_max = {c: max(s["max"][c] for s in out["per_speed"]) for c in constants.HEI_COMPONENTS}
    out["delta_measured"] = {
        c: constants.DELTA_FRACTION_OF_PASSIVE_MAX * overall_max[c] for c in constants.HEI_COMPONENTS
    }
    out["delta_paper"] = dict(zip(constants.HEI_COMPONENTS, constants.PAPER_DELTA))
    return out


def plot_last_cycle(path, speeds_kmh, infos, samples_per_cycle, cycles):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 4, figsize=(16, 10))
    for k, name in enumerate(constants.HEI_COMPONENTS):
        ax = axes.flat[k]
        for i, v in enumerate(speeds_kmh):
            n = samples_per_cycle[i]
            y = infos.hei[i, n * (cycles - 1) : n * cycles, k]
            ax.plot(np.linspace(0, 100, len(y), endpoint=False), y, label=f"{v} km/h")
        ax.set_title(f"{name} [{constants.HEI_UNITS[k]}]")
        ax.set_xlabel("% gait cycle (0 = right heel strike)")
        ax.grid(alpha=0.3)
    axes.flat[-1].axis("off")
    axes.flat[0].legend(fontsize=8)
    fig.suptitle("Passive mode: HEI forces on the exoskeleton over the last gait cycle")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(
    out_dir,
    speeds_kmh=constants.EVAL_SPEEDS_KMH,
    cycles: int = 10,
    record_every: int = 1,
    model: Optional[physics.CoupledModel] = None,
    progress: bool = False,
    figure: bool = True,
):
    model = model or physics.CoupledModel()
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    longest = max(period_s(model, v) for v in speeds_kmh)
    n_substeps = int(np.ceil(cycles * longest / model.dt / record_every)) * record_every
    start = time.time()
    final, infos = passive_rollout(model, speeds_kmh, n_substeps, record_every, progress=progress)
    elapsed = time.time() - start
    samples_per_cycle = [int(round(period_s(model, v) / model.dt / record_every)) for v in speeds_kmh]
    summary = summarise(model, speeds_kmh, infos, infos.exo_pitch_rad, samples_per_cycle, cycles)
    summary["wall_clock_s"] = elapsed
    summary["device"] = jax.devices()[0].device_kind
    (out_dir / "passive.json").write_text(json.dumps(summary, indent=2))
    delta = {
        "delta_measured": summary["delta_measured"],
        "source": "python -m lehpa_mjx.sim.passive: 0.9 x the passive maximum over the sweep's speeds",
    }
    (out_dir / constants.DELTA_MEASURED_JSON.name).write_text(json.dumps(delta, indent=2) + "\n")
    if figure:
        plot_last_cycle(out_dir / "passive_forces.png", speeds_kmh, infos, samples_per_cycle, cycles)
    return summary


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=pathlib.Path, required=True)
    parser.add_argument("--cycles", type=int, default=10)
    parser.add_argument("--speeds", type=float, nargs="+", default=list(constants.EVAL_SPEEDS_KMH))
    parser.add_argument("--subject", default="", help="a subject folder or bundled name (default subject01)")
    cli.add_verbose(parser)
    args = parser.parse_args(argv)
    walker = subject_lib.load(args.subject)
    summary = run(args.out, args.speeds, args.cycles, model=subject_lib.coupled_model(walker), progress=True)
    print(f"{'speed':>6} {'term':>5} {'slide_cm':>8} " + " ".join(f"{c:>8}" for c in constants.HEI_COMPONENTS))
    for s in summary["per_speed"]:
        print(
            f"{s['speed_kmh']:6.1f} {str(s['terminated']):>5} {100 * s['max_stance_slide_m']:8.2f} "
            + " ".join(f"{s['max'][c]:8.1f}" for c in constants.HEI_COMPONENTS)
        )
    print("delta (0.9 x max): " + " ".join(f"{c}={v:.1f}" for c, v in summary["delta_measured"].items()))
    print(
        f"wrote {args.out}/passive.json, {constants.DELTA_MEASURED_JSON.name} and passive_forces.png "
        f"({summary['wall_clock_s']:.1f} s)"
    )


if __name__ == "__main__":
    sys.exit(cli.run(main))
