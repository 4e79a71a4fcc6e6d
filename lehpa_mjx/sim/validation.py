"""Physics fidelity measures of a simulated walk, from per-substep data (never decimated).

The library half of `python -m lehpa_mjx.validate` (which writes the report and its
figures), shared with the reconciliation fit (lehpa_mjx.sim.reconcile): each foot's
ground reaction force against a subject's measured one (`grf_comparison`), the
substep-to-substep oscillation and 1 kHz content of the forces (`oscillation`,
`alternation`), touchdown jumps, dt-halving, and the bounds they are held to (`BOUNDS`).
"""

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from lehpa_mjx.sim import constants, gait, physics

# The bounds of a subject's simulated walk against its own measurement (quantity -> limit),
# judged by lehpa_mjx.validate's `check_bounds`: every subject's (the GRF's shape and timing,
# the 1 kHz content, dt-halving) ...
BOUNDS = {
    "vertical_r": 0.95,  # each foot, at least
    "vertical_peak_error": 0.15,  # first and second peak of each foot, relative
    "stance_fraction_error": 0.03,  # absolute, against the measured stance fraction
    "double_support_error": 0.05,  # absolute, against the measured double-support fraction
    "pair_max_error_bw": 0.1,  # the pair's largest vertical force against the subject's, absolute
    "horizontal_r": 0.8,  # each foot, at least
    "alternation_foot_bw": 0.003,  # 1 kHz content (`alternation`), passive
    "alternation_hei_n": 0.2,
    "dt_rms_change": 0.02,  # |RMS(4 kHz) / RMS(2 kHz) - 1|, every component and speed
    "dt_max_change": 0.05,
    "dt_grf_peak_change": 0.05,
    # Under a controller (`--policy`: the oracle and the policy over the eval sweep's window)
    # chatter is judged by the 1 kHz content; the 20 ms residual is reported, not bounded: at
    # a 25 Hz policy step it carries the control signal's own content (docs/fidelity.md).
    "controlled_alternation_foot_bw": 0.003,
    "controlled_alternation_hei_n": 0.03,
}
# ... and subject01's further ones from the physics-fidelity work, reported for every
# subject beside them (an overground trial's braking and propulsive peaks, and its feet
# in double support, are less certain than a treadmill stride's).
SUPPLEMENTARY_BOUNDS = {
    "oscillation_foot_bw": 0.03,  # max over feet and speeds, residual about a 20 ms mean
    "oscillation_hei_n": 2.0,  # max over the 11 components and speeds (N, N m)
    "horizontal_peak_error": 0.30,  # braking and propulsive peaks, relative
    "double_support_height_gap_m": 0.01,  # lowest sole points of the two feet
}
# The reconciliation's target: every GRF bound of both.
GRF_BOUNDS = (
    "vertical_r",
    "vertical_peak_error",
    "stance_fraction_error",
    "double_support_error",
    "pair_max_error_bw",
    "horizontal_r",
    "horizontal_peak_error",
)
ALL_BOUNDS = {**BOUNDS, **SUPPLEMENTARY_BOUNDS}
SMOOTHING_WINDOW_S = 0.02  # moving mean for the oscillation residual
TOUCHDOWN_WINDOW_S = 0.03  # after each touchdown, for the largest single-substep jump
PHASE_GRID = 200  # samples per cycle of the resampled curves


@dataclasses.dataclass(frozen=True)
class FootForces:
    """One gait cycle from right heel strike, (n_samples, 2 feet: right, left), body weights."""

    phase: np.ndarray  # (n,) in [0, 1)
    vertical_bw: np.ndarray  # (n, 2)
    horizontal_bw: np.ndarray  # (n, 2), + forward (propulsive)
    com_accel_z: np.ndarray  # (n,) m/s^2, vertical acceleration of the human (subject) centre of mass
    weight_n: float  # the body weight of the normalisation
    threshold_n: float = (
        gait.CONTACT_THRESHOLD_N
    )  # a foot is loaded (in stance) above this: its subject's contact threshold


def measured_forces(phase, vertical_n, fore_aft_n, threshold_n: float) -> FootForces:
    """A subject's GRF over its stride (samples at `phase`, (n, 2) right, left), normalised
    by its body weight: the mean total vertical force over the stride."""
    weight = float(vertical_n.sum(1).mean())
    accel = (vertical_n.sum(1) / weight - 1.0) * constants.GRAVITY_M_PER_S2
    return FootForces(np.asarray(phase), vertical_n / weight, fore_aft_n / weight, accel, weight, threshold_n)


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


def simulated_forces(
    model: physics.CoupledModel, info, period_s: float, cycles: int, threshold_n: float = gait.CONTACT_THRESHOLD_N
) -> FootForces:
    """The pair's GRF per foot over its last cycle, over the pair's weight, from one
    environment's per-substep info; `threshold_n` the subject's contact threshold."""
    cut = lambda x: last_cycle(x, period_s, model.dt, cycles)
    vertical = per_foot_bw(model, cut(info.contact_normal_n))
    horizontal = per_foot_bw(model, cut(info.contact_friction_n))
    accel = cut(info.force_on_human_n)[:, 1] / model.human.mass_kg - constants.GRAVITY_M_PER_S2
    return FootForces(
        np.arange(len(vertical)) / len(vertical), vertical, horizontal, accel, model.weight_n, threshold_n
    )


def on_grid(forces: FootForces, n: int = PHASE_GRID) -> FootForces:
    """Resampled on n phases k / n (linear, periodic)."""
    grid = np.arange(n) / n
    interp = lambda y: np.interp(grid, forces.phase, y, period=1.0)
    along = lambda a: np.stack([interp(a[:, k]) for k in range(a.shape[1])], 1)
    return FootForces(
        grid,
        along(forces.vertical_bw),
        along(forces.horizontal_bw),
        interp(forces.com_accel_z),
        forces.weight_n,
        forces.threshold_n,
    )


def stance_mask(forces: FootForces):
    """(n, 2) bool: each foot loaded above its subject's contact threshold."""
    return forces.vertical_bw * forces.weight_n > forces.threshold_n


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
    stance_s, stance_d = stance_mask(sim), stance_mask(data)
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


def touchdown_jumps(vertical_bw, weight_n: float, dt: float, threshold_n: float = gait.CONTACT_THRESHOLD_N):
    """Largest single-substep change of each foot's vertical force in the
    TOUCHDOWN_WINDOW_S after each touchdown (BW), (2,)."""
    window = int(round(TOUCHDOWN_WINDOW_S / dt))
    stance = vertical_bw * weight_n > threshold_n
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


def simulated_sole_heights(model: physics.CoupledModel, info, period_s: float, cycles: int, n_phase: int = PHASE_GRID):
    """Lowest contact point of each exo foot over the last simulated cycle, world z
    (n_phase, 2) m, on the phase grid, from one environment's per-substep info."""
    z = last_cycle(np.asarray(info.contact_z), period_s, model.dt, cycles)
    per_foot = model.n_contact // 2
    lowest = np.stack([z[:, :per_foot].min(1), z[:, per_foot:].min(1)], 1)
    k = (np.arange(n_phase) * len(lowest)) // n_phase
    return np.arange(n_phase) / n_phase, lowest[k]
