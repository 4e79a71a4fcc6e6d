"""Physics fidelity of the simulated walk, from per-substep data (never decimated).

`python -m lehpa_mjx.validate --out DIR [--cycles 4] [--policy DIR]` writes
DIR/validation.json and figures: passive mode's ground reaction force (GRF) of each exo
foot against subject01's measured GRF at subject01's period (`grf.png`), the human
centre of mass's vertical acceleration against the subject's (`com_acceleration.png`),
the substep-to-substep oscillation (RMS about a 20 ms moving mean) of each foot's force
and every HEI component and the largest jump after touchdown (`substeps.png`), a
dt-halving table (2 against 4 kHz) at the five sweep speeds, and the two feet's lowest
sole points in the data's double support (`geometry.png`). With `--policy` (an
exported policy), the oscillation measures also under the oracle and that policy.
Every bound is in `BOUNDS`, and `validation.json` says which hold; the figures and what
they mean: docs/fidelity.md.
"""

import argparse
import dataclasses
import json
import pathlib
import sys
import time
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from matplotlib.figure import Figure

from lehpa_mjx import cli, env as env_lib, policy_numpy
from lehpa_mjx.sim import constants, gait, model as model_lib, physics

# Bounds of the physics-fidelity issue (quantity -> limit), judged in `check_bounds`.
BOUNDS = {
    "oscillation_foot_bw": 0.03,  # max over feet and speeds, residual about a 20 ms mean
    "oscillation_hei_n": 2.0,  # max over the 11 components and speeds (N, N m)
    "alternation_foot_bw": 0.003,  # substep-to-substep content (`alternation`), not in the issue
    "alternation_hei_n": 0.2,
    "dt_rms_change": 0.02,  # |RMS(4 kHz) / RMS(2 kHz) - 1|, every component and speed
    "dt_max_change": 0.05,
    "dt_grf_peak_change": 0.05,
    "double_support_height_gap_m": 0.01,  # lowest sole points of the two feet
    "vertical_r": 0.95,  # each foot
    "vertical_peak_error": 0.15,  # first and second peak, relative
    "pair_max_bw": 1.4,
    "stance_fraction_error": 0.03,  # absolute, against the measured stance fraction
    "double_support_fraction": 0.20,  # at least
    "horizontal_r": 0.8,
    "horizontal_peak_error": 0.30,
    # under a controller (`--policy`: oracle and the policy, the eval sweep's window)
    "controlled_oscillation_foot_bw": 0.03,
    "controlled_oscillation_hei_n": 2.0,
}
SMOOTHING_WINDOW_S = 0.02  # moving mean for the oscillation residual
TOUCHDOWN_WINDOW_S = 0.03  # after each touchdown, for the largest single-substep jump
STANCE_THRESHOLD_N = gait.CONTACT_THRESHOLD_N  # foot loaded, as in the data's events
PHASE_GRID = 200  # samples per cycle of the resampled curves


@dataclasses.dataclass(frozen=True)
class FootForces:
    """One gait cycle from right heel strike, (n_samples, 2 feet: right, left), body weights."""

    phase: np.ndarray  # (n,) in [0, 1)
    vertical_bw: np.ndarray  # (n, 2)
    horizontal_bw: np.ndarray  # (n, 2), + forward (propulsive)
    com_accel_z: np.ndarray  # (n,) m/s^2, vertical acceleration of the human (subject) centre of mass
    weight_n: float  # the body weight of the normalisation


def measured_forces() -> FootForces:
    """Subject01's GRF over its first right stride (gait.stride_data), normalised by
    its body weight (the mean total vertical force over the stride)."""
    names, table = gait.read_mot(constants.GAIT_DIR / gait.GRF_FILE)
    column = lambda name: table[:, names.index(name)]
    t = column("time")
    t0, t1 = gait.stride_data().heel_strike_s
    inside = (t >= t0) & (t < t1)
    vertical = np.stack([column(gait.RIGHT_VERTICAL_GRF), column(gait.LEFT_VERTICAL_GRF)], 1)[inside]
    horizontal = np.stack([column("ground_force_vx"), column("1_ground_force_vx")], 1)[inside]
    weight = vertical.sum(1).mean()
    accel = (vertical.sum(1) / weight - 1.0) * constants.GRAVITY_M_PER_S2
    return FootForces((t[inside] - t0) / (t1 - t0), vertical / weight, horizontal / weight, accel, weight)


def natural_period_s() -> float:
    t0, t1 = gait.stride_data().heel_strike_s
    return t1 - t0


def passive_substeps(model: physics.CoupledModel, periods_s, cycles: int):
    """Passive rollouts from right heel strike, every substep recorded: SubstepInfo
    with leading axes (speed, substep), host arrays."""
    periods = jnp.asarray(periods_s, jnp.float32)
    n = int(np.ceil(cycles * max(periods_s) / model.dt))
    states = jax.vmap(model.reset)(jnp.zeros_like(periods), periods)
    run = jax.jit(jax.vmap(lambda s: physics.simulate(model, s, n)[2]))
    return jax.tree.map(np.asarray, run(states))


def last_cycle(x, period_s: float, dt: float, cycles: int):
    """The last whole cycle of a per-substep signal (substep axis first)."""
    per = int(round(period_s / dt))
    stop = int(round(cycles * period_s / dt))
    return x[stop - per : stop]


def per_foot_bw(model: physics.CoupledModel, point_forces):
    """Each foot's total of a per-contact-point force, over the pair's weight: (..., 2)."""
    return model.foot_totals(np.asarray(point_forces)) / model.weight_n


def simulated_forces(model: physics.CoupledModel, info, period_s: float, cycles: int) -> FootForces:
    """The pair's GRF per foot over its last cycle, over the pair's weight, from one
    environment's per-substep info."""
    cut = lambda x: last_cycle(x, period_s, model.dt, cycles)
    vertical = per_foot_bw(model, cut(info.contact_normal_n))
    horizontal = per_foot_bw(model, cut(info.contact_friction_n))
    accel = cut(info.force_on_human_n)[:, 1] / model.human.mass_kg - constants.GRAVITY_M_PER_S2
    return FootForces(np.arange(len(vertical)) / len(vertical), vertical, horizontal, accel, model.weight_n)


def on_grid(forces: FootForces, n: int = PHASE_GRID) -> FootForces:
    """Resampled on n phases k / n (linear, periodic)."""
    grid = np.arange(n) / n
    interp = lambda y: np.interp(grid, forces.phase, y, period=1.0)
    along = lambda a: np.stack([interp(a[:, k]) for k in range(a.shape[1])], 1)
    return FootForces(
        grid, along(forces.vertical_bw), along(forces.horizontal_bw), interp(forces.com_accel_z), forces.weight_n
    )


def stance_mask(vertical_bw, weight_n: float):
    return vertical_bw * weight_n > STANCE_THRESHOLD_N


def vertical_peaks(vertical_bw, stance) -> dict:
    """First and second peak of one foot's vertical force (largest in the first and the
    second half of its stance) and their phases, the stance starting at the rise."""
    n = len(vertical_bw)
    start = int(np.flatnonzero(stance & ~np.roll(stance, 1))[0])  # touchdown
    order = (start + np.arange(n)) % n
    inside = order[stance[order]]
    contiguous = inside[: np.argmax(~stance[order]) or len(inside)]
    half = len(contiguous) // 2
    out = {}
    for name, part in (("first", contiguous[:half]), ("second", contiguous[half:])):
        k = part[np.argmax(vertical_bw[part])]
        out[name] = {"bw": float(vertical_bw[k]), "phase": float(k / n)}
    return out


def _corr(a, b):
    return float(np.corrcoef(a, b)[0, 1])


def grf_comparison(sim: FootForces, data: FootForces) -> dict:
    """The measures of the issue, simulation against measurement, per foot."""
    sim, data = on_grid(sim), on_grid(data)
    out: dict[str, Any] = {"feet": {}}
    stance_s, stance_d = stance_mask(sim.vertical_bw, sim.weight_n), stance_mask(data.vertical_bw, data.weight_n)
    for k, foot in enumerate(("right", "left")):
        peaks_s = vertical_peaks(sim.vertical_bw[:, k], stance_s[:, k])
        peaks_d = vertical_peaks(data.vertical_bw[:, k], stance_d[:, k])
        h_s, h_d = sim.horizontal_bw[:, k], data.horizontal_bw[:, k]
        out["feet"][foot] = {
            "vertical_r": _corr(sim.vertical_bw[:, k], data.vertical_bw[:, k]),
            "peaks_sim": peaks_s,
            "peaks_measured": peaks_d,
            "peak_error": {p: peaks_s[p]["bw"] / peaks_d[p]["bw"] - 1 for p in ("first", "second")},
            "stance_fraction_sim": float(stance_s[:, k].mean()),
            "stance_fraction_measured": float(stance_d[:, k].mean()),
            "horizontal_r": _corr(h_s, h_d),
            "horizontal_peaks_sim": {"braking": float(h_s.min()), "propulsive": float(h_s.max())},
            "horizontal_peaks_measured": {"braking": float(h_d.min()), "propulsive": float(h_d.max())},
            "horizontal_peak_error": {
                "braking": float(h_s.min() / h_d.min() - 1),
                "propulsive": float(h_s.max() / h_d.max() - 1),
            },
        }
    out["pair_max_bw_sim"] = float(sim.vertical_bw.sum(1).max())
    out["pair_max_bw_measured"] = float(data.vertical_bw.sum(1).max())
    out["double_support_sim"] = float((stance_s[:, 0] & stance_s[:, 1]).mean())
    out["double_support_measured"] = float((stance_d[:, 0] & stance_d[:, 1]).mean())
    out["com_accel_r"] = _corr(sim.com_accel_z, data.com_accel_z)
    out["com_accel_range_sim"] = [float(sim.com_accel_z.min()), float(sim.com_accel_z.max())]
    out["com_accel_range_measured"] = [float(data.com_accel_z.min()), float(data.com_accel_z.max())]
    return out


def oscillation(x, dt: float):
    """RMS of x (substeps, ...) about its moving mean over SMOOTHING_WINDOW_S, per column."""
    w = max(int(round(SMOOTHING_WINDOW_S / dt)), 1)
    kernel = np.ones(w) / w
    flat = x.reshape(len(x), -1)
    mean = np.stack([np.convolve(flat[:, k], kernel, mode="same") for k in range(flat.shape[1])], 1)
    residual = (flat - mean)[w:-w]  # the ends see a partial window
    return np.sqrt(np.mean(residual**2, axis=0)).reshape(x.shape[1:])


def alternation(x):
    """RMS of x_k - (x_(k-1) + x_(k+1)) / 2 per column: a substep-to-substep (1 kHz at
    2 kHz) oscillation of amplitude A gives 2 A; a smooth signal, dt^2 |x''| / 2."""
    flat = x.reshape(len(x), -1)
    return np.sqrt(np.mean((flat[1:-1] - 0.5 * (flat[:-2] + flat[2:])) ** 2, axis=0)).reshape(x.shape[1:])


def touchdown_jumps(vertical_bw, weight_n: float, dt: float):
    """Largest single-substep change of each foot's vertical force in the
    TOUCHDOWN_WINDOW_S after each touchdown (BW), (2,)."""
    window = int(round(TOUCHDOWN_WINDOW_S / dt))
    stance = stance_mask(vertical_bw, weight_n)
    jumps = []
    for k in range(vertical_bw.shape[1]):
        rises = np.flatnonzero(stance[1:, k] & ~stance[:-1, k]) + 1
        steps = [np.abs(np.diff(vertical_bw[max(r - 2, 0) : r + window, k])).max() for r in rises]
        jumps.append(max(steps) if steps else float("nan"))
    return np.asarray(jumps)


def substep_signals(model, infos, periods_s, cycles: int) -> list[dict]:
    """Oscillation and touchdown measures at every speed of a batched per-substep run."""
    out = []
    for i, period in enumerate(periods_s):
        info = jax.tree.map(lambda x: x[i], infos)
        cut = lambda x: last_cycle(x, period, model.dt, cycles)
        run_vertical = per_foot_bw(model, info.contact_normal_n)
        vertical = cut(run_vertical)
        hei = cut(info.hei)
        out.append(
            {
                "period_s": float(period),
                "speed_kmh": float(constants.speed_kmh_from_period(period, model.wearer.stride_length_m)),
                "oscillation_foot_bw": oscillation(vertical, model.dt).tolist(),
                "oscillation_hei": dict(zip(constants.HEI_COMPONENTS, oscillation(hei, model.dt).tolist())),
                "alternation_foot_bw": alternation(vertical).tolist(),
                "alternation_hei": dict(zip(constants.HEI_COMPONENTS, alternation(hei).tolist())),
                # touchdowns after the first cycle (the first one starts from the reset)
                "touchdown_jump_bw": touchdown_jumps(
                    run_vertical[int(round(period / model.dt)) :], model.weight_n, model.dt
                ).tolist(),
                "hei_rms": dict(zip(constants.HEI_COMPONENTS, np.sqrt(np.mean(hei**2, 0)).tolist())),
                "hei_max": dict(zip(constants.HEI_COMPONENTS, np.abs(hei).max(0).tolist())),
                "grf_peak_bw": vertical.max(0).tolist(),
            }
        )
    return out


def controlled_oscillation(
    policy_spec: str, cycles: int = 2, speeds_kmh=constants.EVAL_SPEEDS_KMH, wearer=model_lib.Wearer()
) -> dict:
    """The oscillation measures under the oracle and an exported policy (and passive
    mode, from the same starts), per substep over the eval sweep's measurement window:
    {controller: {"oscillation": [per speed {"foot_bw": (2,), "hei": {component: N}}],
    "terminated": [per speed]}}."""
    from lehpa_mjx.eval import __main__ as eval_cli, protocol

    policy_fn, identity, env_dict = eval_cli.load_policy(policy_spec)
    model = physics.CoupledModel(wearer)
    result = protocol.run_sweep(
        policy_fn, env_lib.EnvConfig.from_dict(env_dict), tuple(speeds_kmh), cycles, model=model
    )
    substeps = result.hei.shape[2] // result.measured.shape[1]
    out = {"policy": identity, "speeds_kmh": list(speeds_kmh)}
    for k, name in enumerate(result.controllers):
        rows = []
        for i in range(len(speeds_kmh)):
            window = np.repeat(result.measured[i], substeps)
            rows.append(
                {
                    "foot_bw": oscillation(result.grf_n[k, i][window] / model.weight_n, model.dt).tolist(),
                    "hei": dict(
                        zip(constants.HEI_COMPONENTS, oscillation(result.hei[k, i][window], model.dt).tolist())
                    ),
                }
            )
        out[name] = {"oscillation": rows, "terminated": result.terminated[k].tolist()}
    return out


def dt_table(coarse: list, fine: list) -> list:
    """Relative change, fine (dt / 2) against coarse, of each speed's HEI RMS, HEI max
    and GRF peaks; and the oscillation measure at both steps (a numerical artefact
    would change with dt, a fast physical signal does not)."""
    rows = []
    for c, f in zip(coarse, fine):
        rel = lambda a, b: {k: b[k] / a[k] - 1 for k in a}
        rows.append(
            {
                "speed_kmh": c["speed_kmh"],
                "hei_rms_change": rel(c["hei_rms"], f["hei_rms"]),
                "hei_max_change": rel(c["hei_max"], f["hei_max"]),
                "grf_peak_change": [fp / cp - 1 for cp, fp in zip(c["grf_peak_bw"], f["grf_peak_bw"])],
                "oscillation_hei_max": [max(c["oscillation_hei"].values()), max(f["oscillation_hei"].values())],
                "oscillation_foot_bw_max": [max(c["oscillation_foot_bw"]), max(f["oscillation_foot_bw"])],
            }
        )
    return rows


def sole_heights(wearer=model_lib.Wearer(), exo=model_lib.ExoDesign(), n_phase: int = PHASE_GRID):
    """Lowest sole point of each exo foot relative to the hip, (n_phase, 2) m, with the
    reference joint angles (exo = human pose) over one cycle, from C MuJoCo kinematics."""
    series = gait.load_reference_gait()
    phase = np.arange(n_phase) / n_phase
    angles = np.asarray(gait.angles_at_phase(series, jnp.asarray(phase, jnp.float32)), np.float64)
    m = model_lib.exo_spec(wearer, exo).compile()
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


def data_double_support(phase):
    """Mask of the data's double support (both vertical GRF above the threshold)."""
    ev = gait.stride_data().events
    right = phase < ev["right_toe_off"]
    left = (phase < ev["left_toe_off"]) | (phase >= ev["left_heel_strike"])
    return right & left


def simulated_sole_heights(model: physics.CoupledModel, info, period_s: float, cycles: int, n_phase: int = PHASE_GRID):
    """Lowest contact point of each exo foot over the last simulated cycle, world z
    (n_phase, 2) m, on the phase grid, from one environment's per-substep info."""
    z = last_cycle(np.asarray(info.contact_z), period_s, model.dt, cycles)
    per_foot = model.n_contact // 2
    lowest = np.stack([z[:, :per_foot].min(1), z[:, per_foot:].min(1)], 1)
    k = (np.arange(n_phase) * len(lowest)) // n_phase
    return np.arange(n_phase) / n_phase, lowest[k]


def geometry_check(wearer=model_lib.Wearer(), simulated=None) -> dict:
    """Gaps between the feet's lowest sole points in the data's double support:
    kinematic (sole_heights) and, given `simulated` = simulated_sole_heights(...),
    simulated (the bound's measure)."""
    out = {"stature_m": wearer.stature_m}
    measures = [("kinematic", sole_heights(wearer))] + ([("simulated", simulated)] if simulated is not None else [])
    for name, (phase, low) in measures:
        ds = data_double_support(phase)
        gap = low[:, 0] - low[:, 1]
        out[f"{name}_max_gap_m"] = float(np.abs(gap[ds]).max())
        out[f"{name}_rms_gap_m"] = float(np.sqrt(np.mean(gap[ds] ** 2)))
    return out


def check_bounds(report: dict) -> dict:
    """Each bound of BOUNDS against the report: {name: {"value", "limit", "holds"}}."""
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
        "pair_max_bw": grf["pair_max_bw_sim"],
        "stance_fraction_error": max(abs(f["stance_fraction_sim"] - f["stance_fraction_measured"]) for f in feet),
        "double_support_fraction": grf["double_support_sim"],
        "horizontal_r": min(f["horizontal_r"] for f in feet),
        "horizontal_peak_error": max(abs(v) for f in feet for v in f["horizontal_peak_error"].values()),
    }
    if "controlled" in report:  # the worst of the oracle and the policy
        rows = [r for name in ("oracle", "policy") for r in report["controlled"][name]["oscillation"]]
        values["controlled_oscillation_foot_bw"] = max(max(r["foot_bw"]) for r in rows)
        values["controlled_oscillation_hei_n"] = max(max(r["hei"].values()) for r in rows)
    at_least = {"vertical_r", "double_support_fraction", "horizontal_r"}
    return {
        k: {"value": float(v), "limit": BOUNDS[k], "holds": bool(v >= BOUNDS[k] if k in at_least else v <= BOUNDS[k])}
        for k, v in values.items()
    }


# --- figures ------------------------------------------------------------------------
def _over_cycle(fig, ax, ylabel, path):
    """Label a gait-cycle axis, add grid and legend, save the figure."""
    ax.set_xlabel("% gait cycle (0 = right heel strike)")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def plot_grf(path, sim: FootForces, data: FootForces):
    fig = Figure(figsize=(11, 7.5))
    axes = fig.subplots(2, 1, sharex=True)
    for k, (foot, color) in enumerate((("right", "tab:green"), ("left", "tab:red"))):
        axes[0].plot(
            100 * sim.phase, sim.vertical_bw[:, k], color=color, lw=1.2, label=f"{foot}, simulated (every substep)"
        )
        axes[0].plot(
            100 * data.phase, data.vertical_bw[:, k], color=color, ls="--", lw=1.5, label=f"{foot}, subject01 measured"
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
        "Passive mode at subject01's stride period: exo-foot GRF (simulated, over the pair's weight) "
        "against subject01's (over its weight)",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def plot_com_accel(path, sim: FootForces, data: FootForces):
    fig = Figure(figsize=(10, 4))
    ax = fig.subplots()
    ax.plot(100 * sim.phase, sim.com_accel_z, lw=1.2, label="simulated human (HEI force / mass - g)")
    ax.plot(100 * data.phase, data.com_accel_z, ls="--", lw=1.5, label="subject01 (measured GRF / mass - g)")
    _over_cycle(fig, ax, "CoM vertical acceleration [m/s^2]", path)


def plot_substeps(path, model, info, period_s: float, cycles: int):
    """One right touchdown, every substep: both feet's vertical force and the shank HEI."""
    vertical = per_foot_bw(model, info.contact_normal_n)[:, 0]
    start = int(round((cycles - 1) * period_s / model.dt))
    stance = vertical[start:] * model.weight_n > STANCE_THRESHOLD_N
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


def plot_geometry(path, simulated, wearer=model_lib.Wearer()):
    phase, low = sole_heights(wearer)
    sim_phase, sim_low = simulated
    ds = data_double_support(phase)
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
        label="data's double support",
    )
    _over_cycle(fig, ax, "lowest sole point [cm]", path)


# --- the whole validation -----------------------------------------------------------
def run(
    out_dir, cycles: int = 4, speeds_kmh=constants.EVAL_SPEEDS_KMH, wearer=model_lib.Wearer(), policy_spec: str = ""
) -> dict:
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    start = time.time()
    model = physics.CoupledModel(wearer)
    fine = physics.CoupledModel(wearer, config=physics.PhysicsConfig(dt_s=model.dt / 2))
    natural = natural_period_s()
    periods = [natural] + [constants.period_from_speed_kmh(v, wearer.stride_length_m) for v in speeds_kmh]
    infos = passive_substeps(model, periods, cycles)
    infos_fine = passive_substeps(fine, periods[1:], cycles)
    data = measured_forces()
    natural_info = jax.tree.map(lambda x: x[0], infos)
    sim = simulated_forces(model, natural_info, natural, cycles)
    substeps = substep_signals(model, jax.tree.map(lambda x: x[1:], infos), periods[1:], cycles)
    soles = simulated_sole_heights(model, natural_info, natural, cycles)
    report = {
        "natural_period_s": natural,
        "natural_speed_kmh": constants.speed_kmh_from_period(natural, wearer.stride_length_m),
        "stride_length_m": wearer.stride_length_m,
        "simulated_stride_m": float(
            np.mean(
                np.diff(natural_info.contact_x[:, 0][[int(round(k * natural / model.dt)) for k in range(1, cycles)]])
            )
        ),
        "cycles": cycles,
        "grf": grf_comparison(sim, data),
        "substeps_natural": substep_signals(model, jax.tree.map(lambda x: x[:1], infos), [natural], cycles)[0],
        "substeps_2khz": substeps,
        "dt_halving": dt_table(substeps, substep_signals(fine, infos_fine, periods[1:], cycles)),
        "geometry": geometry_check(wearer, soles),
    }
    if policy_spec:
        report["controlled"] = controlled_oscillation(policy_spec, speeds_kmh=speeds_kmh, wearer=wearer)
    report["bounds"] = check_bounds(report)
    report["wall_clock_s"] = time.time() - start
    report["device"] = jax.devices()[0].device_kind
    (out_dir / "validation.json").write_text(json.dumps(report, indent=2))
    plot_grf(out_dir / "grf.png", sim, data)
    plot_com_accel(out_dir / "com_acceleration.png", sim, data)
    plot_substeps(out_dir / "substeps.png", model, natural_info, natural, cycles)
    plot_geometry(out_dir / "geometry.png", soles, wearer)
    return report


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=pathlib.Path, required=True)
    parser.add_argument("--cycles", type=int, default=4, help="gait cycles per run; the last is measured")
    parser.add_argument(
        "--policy",
        default="",
        help="an exported policy dir: also measure the oscillation under it and the oracle (the eval sweep)",
    )
    cli.add_verbose(parser)
    args = parser.parse_args(argv)
    if args.policy and not (pathlib.Path(args.policy) / policy_numpy.MANIFEST_NAME).is_file():
        parser.exit(2, f"error: --policy {args.policy}: no exported policy (policy.json) there\n")
    report = run(args.out, args.cycles, policy_spec=args.policy)
    for name, b in report["bounds"].items():
        print(f"{name:30s} {b['value']:9.4f}  limit {b['limit']:6.3f}  {'ok' if b['holds'] else 'MISSED'}")
    print(f"wrote {args.out}/validation.json and figures ({report['wall_clock_s']:.0f} s)")


if __name__ == "__main__":
    sys.exit(cli.run(main))
