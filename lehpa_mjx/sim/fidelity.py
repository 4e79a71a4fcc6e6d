"""A subject's physics fidelity: its simulated passive walk against its own measured ground
forces, every measure from per-substep data (lehpa_mjx.sim.validation): passive mode at
the subject's stride period against its measured GRF, substep-to-substep oscillation and
1 kHz content of the foot forces and every HEI component at the five sweep speeds,
touchdown jumps, 2 kHz against 4 kHz, and the two feet's lowest sole points in the
subject's double support; which bounds (validation.BOUNDS) hold and, for each missed one,
why; validation.json and the figures (docs/fidelity.md). `run` takes the oscillation
measures under controllers (lehpa_mjx.eval.oscillation) as a function, where asked.
"""

import json
import pathlib
import time
from typing import Callable, Optional, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from matplotlib.figure import Figure

from lehpa_mjx.sim import constants, gait, model as model_lib, physics, subject as subject_lib
from lehpa_mjx.sim import validation as measures
from lehpa_mjx.sim.validation import ALL_BOUNDS, BOUNDS, GRF_BOUNDS, FootForces

AT_LEAST = {"vertical_r", "horizontal_r"}  # bounds from below; the rest from above


def sole_heights(walker: subject_lib.Subject, exo=model_lib.ExoDesign(), n_phase: int = measures.PHASE_GRID):
    """Lowest sole point of each exo foot relative to the hip, (n_phase, 2) m, with the
    subject's reference joint angles (exo = human pose) over one cycle, from C MuJoCo kinematics."""
    phase = np.arange(n_phase) / n_phase
    angles = np.asarray(gait.angles_at_phase(walker.reference_series(), jnp.asarray(phase, jnp.float32)), np.float64)
    m = model_lib.exo_spec(walker.wearer, exo).compile()
    d = mujoco.MjData(m)
    ids = [
        [
            mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, f"exo_contact_{side}_{k}")
            for k in range(exo.contact_points_per_foot)
        ]
        for side in constants.SIDES
    ]
    low = np.zeros((n_phase, 2))
    for i in range(n_phase):
        d.qpos[:] = 0.0
        d.qpos[2:] = angles[i]
        mujoco.mj_kinematics(m, d)
        low[i] = [d.site_xpos[foot][:, 2].min() for foot in ids]
    return phase, low


def geometry_check(walker: subject_lib.Subject, simulated=None) -> dict:
    """Gaps between the feet's lowest sole points in the subject's double support:
    kinematic (sole_heights) and, given `simulated` = simulated_sole_heights(...),
    simulated (the bound's measure)."""
    out = {"stature_m": walker.wearer.stature_m}
    measured = [("kinematic", sole_heights(walker))] + ([("simulated", simulated)] if simulated is not None else [])
    for name, (phase, low) in measured:
        ds = walker.double_support(phase)
        gap = low[:, 0] - low[:, 1]
        out[f"{name}_max_gap_m"] = float(np.abs(gap[ds]).max())
        out[f"{name}_rms_gap_m"] = float(np.sqrt(np.mean(gap[ds] ** 2)))
    return out


def check_bounds(report: dict) -> dict:
    """Each bound of ALL_BOUNDS against the report: {name: {"value", "limit", "holds",
    "supplementary" (not one of BOUNDS, every subject's)}}."""
    grf = report["grf"]
    feet = grf["feet"].values()
    substeps = report["substeps_2khz"]
    dt_rows = report["dt_halving"]
    values = {
        "oscillation_foot_bw": max(max(s["oscillation_foot_bw"]) for s in substeps),
        "oscillation_hei_n": max(max(s["oscillation_hei"].values()) for s in substeps),
        "alternation_foot_bw": max(max(s["alternation_foot_bw"]) for s in substeps),
        "alternation_hei_n": max(max(s["alternation_hei"].values()) for s in substeps),
        "dt_rms_change": max(abs(v) for r in dt_rows for v in r["hei_rms_change"].values()),
        "dt_max_change": max(abs(v) for r in dt_rows for v in r["hei_max_change"].values()),
        "dt_grf_peak_change": max(abs(v) for r in dt_rows for v in r["grf_peak_change"]),
        "double_support_height_gap_m": report["geometry"]["simulated_max_gap_m"],
        "vertical_r": min(f["vertical_r"] for f in feet),
        "vertical_peak_error": max(abs(v) for f in feet for v in f["peak_error"].values()),
        "pair_max_error_bw": abs(grf["pair_max_bw_sim"] - grf["pair_max_bw_measured"]),
        "stance_fraction_error": max(abs(f["stance_fraction_sim"] - f["stance_fraction_measured"]) for f in feet),
        "double_support_error": abs(grf["double_support_sim"] - grf["double_support_measured"]),
        "horizontal_r": min(f["horizontal_r"] for f in feet),
        "horizontal_peak_error": max(abs(v) for f in feet for v in f["horizontal_peak_error"].values()),
    }
    if "controlled" in report:  # the worst of the oracle and the policy
        rows = [r for name in ("oracle", "policy") for r in report["controlled"][name]["alternation"]]
        values["controlled_alternation_foot_bw"] = max(max(r["foot_bw"]) for r in rows)
        values["controlled_alternation_hei_n"] = max(max(r["hei"].values()) for r in rows)
    return {
        k: {
            "value": float(v),
            "limit": ALL_BOUNDS[k],
            "holds": bool(v >= ALL_BOUNDS[k] if k in AT_LEAST else v <= ALL_BOUNDS[k]),
            "supplementary": k not in BOUNDS,
        }
        for k, v in values.items()
    }


def miss_reasons(bounds: dict, walker: subject_lib.Subject) -> dict:
    """For each missed bound, a sentence on why (what the subject's data and fits show)."""
    reasons = {}
    stride = walker.stride
    seam_deg = float(np.rad2deg(np.abs(stride.end_gap_rad)).max())
    fit = (walker.record or {}).get("reconciliation", {})
    for name, b in bounds.items():
        if b["holds"]:
            continue
        value, limit = b["value"], b["limit"]
        if name in GRF_BOUNDS:
            why = (
                f"{value:.3f} against {limit}: the reconciliation could not make this model carry the measured "
                "force there"
            )
            if fit:
                kept, excess = fit.get("kept_iteration"), fit.get("bound_excess")
                why += f" (its kept iteration {kept} missed the GRF bounds by {excess})"
            if stride.kind == "assembled" and seam_deg > 5.0:
                why += (
                    f"; the overground trial is not periodic (its angles at the same phase a period apart differ "
                    f"by up to {seam_deg:.1f} deg), so its one assembled stride is not a steady gait"
                )
        elif name.startswith("dt_"):
            why = f"halving the step changes it by {value:.3f} (bound {limit}): not converged at 2 kHz at these loads"
        elif name == "double_support_height_gap_m":
            why = (
                f"the feet's lowest points differ by {100 * value:.2f} cm in the subject's double support: the "
                "calibrated leg and sole (calibration.json) cannot put both feet on the floor there"
            )
        else:
            why = f"{value:.4f} against {limit}: substep-to-substep content at this subject's loads"
        reasons[name] = why
    return reasons


# --- figures ------------------------------------------------------------------------
def _over_cycle(fig, ax, ylabel, path):
    """Label a gait-cycle axis, add grid and legend, save the figure."""
    ax.set_xlabel("% gait cycle (0 = right heel strike)")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def plot_grf(path, sim: FootForces, data: FootForces, name: str):
    fig = Figure(figsize=(11, 7.5))
    axes = fig.subplots(2, 1, sharex=True)
    for k, (foot, color) in enumerate((("right", "tab:green"), ("left", "tab:red"))):
        axes[0].plot(
            100 * sim.phase, sim.vertical_bw[:, k], color=color, lw=1.2, label=f"{foot}, simulated (every substep)"
        )
        axes[0].plot(
            100 * data.phase, data.vertical_bw[:, k], color=color, ls="--", lw=1.5, label=f"{foot}, {name} measured"
        )
        axes[1].plot(100 * sim.phase, sim.horizontal_bw[:, k], color=color, lw=1.2)
        axes[1].plot(100 * data.phase, data.horizontal_bw[:, k], color=color, ls="--", lw=1.5)
    axes[0].set_ylabel("vertical GRF [body weights]")
    axes[1].set_ylabel("horizontal GRF [body weights]\n(+ propulsive)")
    axes[1].set_xlabel("% gait cycle (0 = right heel strike)")
    axes[0].legend(fontsize=8, ncol=2)
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.suptitle(
        f"Passive mode at {name}'s stride period: exo-foot GRF (simulated, over the pair's weight) "
        f"against {name}'s (over its weight)",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def plot_com_accel(path, sim: FootForces, data: FootForces, name: str):
    fig = Figure(figsize=(10, 4))
    ax = fig.subplots()
    ax.plot(100 * sim.phase, sim.com_accel_z, lw=1.2, label="simulated human (HEI force / mass - g)")
    ax.plot(100 * data.phase, data.com_accel_z, ls="--", lw=1.5, label=f"{name} (measured GRF / mass - g)")
    _over_cycle(fig, ax, "CoM vertical acceleration [m/s^2]", path)


def plot_substeps(path, model, info, period_s: float, cycles: int, threshold_n: float):
    """One right touchdown, every substep: both feet's vertical force and the shank HEI."""
    vertical = measures.per_foot_bw(model, info.contact_normal_n)[:, 0]
    start = int(round((cycles - 1) * period_s / model.dt))
    stance = vertical[start:] * model.weight_n > threshold_n
    rise = start + int(np.flatnonzero(stance[1:] & ~stance[:-1])[0]) + 1
    window = slice(rise - int(0.03 / model.dt), rise + int(0.15 / model.dt))
    t_ms = (np.arange(window.start, window.stop) - rise) * model.dt * 1e3
    fig = Figure(figsize=(10, 6))
    axes = fig.subplots(2, 1, sharex=True)
    axes[0].plot(t_ms, vertical[window], ".-", ms=2, lw=0.6)
    axes[0].set_ylabel("right foot vertical GRF [BW]")
    for name in ("F_nRS", "F_tRS"):
        axes[1].plot(t_ms, info.hei[window, constants.HEI_COMPONENTS.index(name)], ".-", ms=2, lw=0.6, label=name)
    axes[1].set_ylabel("right shank HEI [N]")
    axes[1].set_xlabel(f"time from right touchdown [ms] (one dot per {model.dt * 1e3:g} ms substep)")
    axes[1].legend(fontsize=8)
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def plot_geometry(path, simulated, walker: subject_lib.Subject):
    phase, low = sole_heights(walker)
    sim_phase, sim_low = simulated
    ds = walker.double_support(phase)
    fig = Figure(figsize=(10, 4))
    ax = fig.subplots()
    for k, (side, color) in enumerate((("right", "tab:green"), ("left", "tab:red"))):
        ax.plot(100 * sim_phase, 100 * sim_low[:, k], color=color, label=f"{side} foot, simulated (world z)")
        ax.plot(
            100 * phase,
            100 * (low[:, k] - low.min()),
            color=color,
            ls="--",
            label=f"{side} foot, wearer's pose (relative to the hip, shifted)",
        )
    ax.fill_between(
        100 * phase,
        100 * min(sim_low.min(), 0.0),
        100 * (low.max() - low.min()),
        where=ds,
        color="0.9",
        label=f"{walker.name}'s double support",
    )
    _over_cycle(fig, ax, "lowest sole point [cm]", path)


# --- the whole validation -----------------------------------------------------------
def run(
    out_dir,
    walker: subject_lib.Subject,
    cycles: int = 4,
    speeds_kmh=constants.EVAL_SPEEDS_KMH,
    controlled: Optional[Callable[[Sequence[float]], dict]] = None,
) -> dict:
    """The validation of `walker` into out_dir; `controlled(speeds_kmh)`: the oscillation
    measures under controllers (lehpa_mjx.eval.oscillation), reported as "controlled"."""
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    start = time.time()
    wearer = walker.wearer
    model = subject_lib.coupled_model(walker)
    fine = subject_lib.coupled_model(walker, config=physics.PhysicsConfig(dt_s=model.dt / 2))
    natural = walker.period_s
    periods = [natural] + [constants.period_from_speed_kmh(v, wearer.stride_length_m) for v in speeds_kmh]
    infos = measures.passive_substeps(model, periods, cycles)
    infos_fine = measures.passive_substeps(fine, periods[1:], cycles)
    data = walker.measured_forces()
    natural_info = jax.tree.map(lambda x: x[0], infos)
    sim = measures.simulated_forces(model, natural_info, natural, cycles, walker.threshold_n)
    substeps = measures.substep_signals(model, jax.tree.map(lambda x: x[1:], infos), periods[1:], cycles)
    soles = measures.simulated_sole_heights(model, natural_info, natural, cycles)
    cycle_starts = range(1, cycles) if cycles >= 3 else range(cycles)  # after the first cycle where there are two
    contact_x = natural_info.contact_x[:, 0][[int(round(k * natural / model.dt)) for k in cycle_starts]]
    report = {
        "subject": walker.identity(),
        "natural_period_s": natural,
        "natural_speed_kmh": constants.speed_kmh_from_period(natural, wearer.stride_length_m),
        "stride_length_m": wearer.stride_length_m,
        "simulated_stride_m": float(np.mean(np.diff(contact_x))),
        "cycles": cycles,
        "grf": measures.grf_comparison(sim, data),
        "substeps_natural": measures.substep_signals(model, jax.tree.map(lambda x: x[:1], infos), [natural], cycles)[0],
        "substeps_2khz": substeps,
        "dt_halving": measures.dt_table(substeps, measures.substep_signals(fine, infos_fine, periods[1:], cycles)),
        "geometry": geometry_check(walker, soles),
    }
    if controlled is not None:
        report["controlled"] = controlled(speeds_kmh)
    report["bounds"] = check_bounds(report)
    report["missed"] = miss_reasons(report["bounds"], walker)
    report["all_hold"] = all(b["holds"] for b in report["bounds"].values() if not b["supplementary"])
    report["supplementary_hold"] = all(b["holds"] for b in report["bounds"].values() if b["supplementary"])
    report["wall_clock_s"] = time.time() - start
    report["device"] = jax.devices()[0].device_kind
    (out_dir / "validation.json").write_text(json.dumps(report, indent=2))
    plot_grf(out_dir / "grf.png", sim, data, walker.name)
    plot_com_accel(out_dir / "com_acceleration.png", sim, data, walker.name)
    plot_substeps(out_dir / "substeps.png", model, natural_info, natural, cycles, walker.threshold_n)
    plot_geometry(out_dir / "geometry.png", soles, walker)
    return report


def print_bounds(report: dict) -> None:
    print(f"subject {report['subject']['name']}")
    for name, b in report["bounds"].items():
        extra = " (supplementary)" if b.get("supplementary") else ""
        print(f"{name:30s} {b['value']:9.4f}  limit {b['limit']:6.3f}  {'ok' if b['holds'] else 'MISSED'}{extra}")
    for name, why in report["missed"].items():
        print(f"  {name}: {why}")
