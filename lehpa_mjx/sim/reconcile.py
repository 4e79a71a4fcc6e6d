"""Reference joint angles reconciled with subject01's ground forces (docs/design.md, Fidelity).

With prescribed joints and a stiff ground, a millimetre by which the angles and this
model's segments disagree costs 0.1-0.4 body weights (docs/modelling-choices.md). As OpenSim's
residual reduction adjusts kinematics to forces, this fit adds a small smooth correction
dq(phase) to the six leg angles (the reference's harmonics) and solves with it for the
root's path over one stride, on the default wearer, so that: the simulation's ground law
(quasi-static on the phase grid) gives each exo foot subject01's measured vertical and
horizontal force, small forces included (square roots); Newton holds for the pair; a
swinging foot clears the floor by SWING_CLEARANCE_M and no knee is straighter than the
data's; dq stays small (PRIOR_SCALE_RAD). An outer loop refits with the exo's simulated
lag (`--iterations`). `--out DIR` writes reference_correction.json (`--install`: into
models/gait, where the gait adds it) and reconciliation.json.
"""

import argparse
import copy
import json
import pathlib
import sys
import time
from typing import Any, Optional

from lehpa_mjx.infra import runtime

if __name__ == "__main__":  # before jax and mujoco load: their flags, GL backend and logging
    runtime.configure()

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from scipy import optimize

from lehpa_mjx.infra import cli
from lehpa_mjx.sim import constants, exo_dynamics, gait, physics, subject as subject_lib, validation

N_PHASES = 400  # collocation grid over one stride
ROOT_HARMONICS = 24  # of the root trajectory (the correction uses the reference's)
SWING_CLEARANCE_M = 0.004
PRIOR_SCALE_RAD = np.deg2rad(1.0)
PRIOR_WEIGHT = 1.5
HARMONIC_PRIOR_SLOPE = 0.3  # the k-th harmonic's prior is (1 + 0.3 k) times stiffer
# Residual scales, fractions of the pair's weight.
NEWTON_SCALE_BW, VERTICAL_SCALE_BW, HORIZONTAL_SCALE_BW = 0.01, 0.03, 0.02
CLEARANCE_SCALE_M = 0.001
# No knee straighter than the data's own straightest (subject01 reaches 5.2 deg of
# hyperextension): a longer leg is the cheap way to fix a height, and a wrong one.
KNEE_LIMIT_SCALE_RAD = np.deg2rad(0.1)
# Square roots of small forces, so that lift-off and touchdown come when the data's
# do (the stance fraction counts a foot as loaded above gait.CONTACT_THRESHOLD_N).
ROOT_FORCE_FLOOR_N, ROOT_FORCE_SCALE = 25.0, 0.5
SIMULATED_CYCLES = 4  # the last is measured
UNLOADED_N = 1.0  # a measured foot force below this is swing
LEG_JOINTS = gait.JOINT_NAMES[1:]  # hips, knees, ankles; the trunk pitch is kept


class StrideFit:
    """The collocation problem on one stride: unknowns, residuals, and what they give."""

    def __init__(
        self,
        model: physics.CoupledModel,
        period_s: float,
        series: gait.GaitSeries,
        measured: validation.FootForces,
        n_phases: int = N_PHASES,
    ):
        """`series`: the angles as measured; `measured`: the subject's ground forces."""
        self.model, self.period_s, self.series = model, period_s, series
        self.n_phases = n_phases
        self.n_harmonics = series.n_harmonics
        self.phase = np.arange(self.n_phases) / self.n_phases
        self.q_reference = np.asarray(gait.angles_at_phase(series, jnp.asarray(self.phase, jnp.float32)), np.float64)
        # [1, cos k, sin k] on the grid, the coefficient layout of a GaitSeries (and of the unknowns)
        self.design_q = gait.fourier_design(self.phase, self.n_harmonics)
        self.design_root = gait.fourier_design(self.phase, ROOT_HARMONICS)
        self.weight_n = model.weight_n
        self.mass_kg = model.weight_n / constants.GRAVITY_M_PER_S2
        measured = validation.on_grid(measured, self.n_phases)
        self.target_vertical_n = measured.vertical_bw * self.weight_n  # (N, 2 feet)
        self.target_horizontal_n = measured.horizontal_bw * self.weight_n
        self.swing = self.target_vertical_n < UNLOADED_N
        self.knees = [gait.JOINT_NAMES.index(f"knee_{side}") for side in constants.SIDES]
        self.straightest_knee_rad = self.q_reference[:, self.knees].min()
        self.frequency = np.fft.rfftfreq(self.n_phases, d=1.0 / self.n_phases)  # harmonics of the stride
        self.n_correction = len(LEG_JOINTS) * (1 + 2 * self.n_harmonics)
        self.n_unknowns = self.n_correction + 2 * ROOT_HARMONICS + (1 + 2 * ROOT_HARMONICS) + 1
        # The exo's lag behind the wearer, measured in simulation (outer loop).
        self.site_offset_m = np.zeros((self.n_phases, model.n_contact, 2))
        self.com_offset_m = np.zeros((self.n_phases, 2))
        # Private copies of the model's host index arrays: a trace under enable_x64 must not
        # share numpy constants with the float32 physics (jax caches their conversion).
        self._planar = exo_dynamics.PlanarExo(model.mj_exo, np.array(model.point_site_ids))
        self._human = copy.deepcopy(model.human)
        with jax.enable_x64():
            self._evaluate_fn = jax.jit(self._evaluate)
            self._residuals_fn = jax.jit(self._residuals)
            self._jacobian_fn = jax.jit(jax.jacfwd(self._residuals))

    # --- pieces ---------------------------------------------------------------
    def time_derivative(self, y, order: int = 1):
        """d^order y / dt^order of a periodic signal on the grid (axis 0), spectrally."""
        factor = (2j * np.pi * self.frequency / self.period_s) ** order
        spectrum = jnp.fft.rfft(y, axis=0) * factor.reshape((-1,) + (1,) * (y.ndim - 1))
        return jnp.fft.irfft(spectrum, n=self.n_phases, axis=0)

    def low_pass(self, y):
        """y (axis 0 on the grid) without harmonics above ROOT_HARMONICS."""
        keep = (self.frequency <= ROOT_HARMONICS).reshape((-1,) + (1,) * (y.ndim - 1))
        return np.fft.irfft(np.fft.rfft(y, axis=0) * keep, n=self.n_phases, axis=0)

    def unpack(self, v):
        """(correction coefficients (6, 1 + 2H), angles (N, 7), root x (N,), root z (N,), speed m/s)."""
        a = v[: self.n_correction].reshape(len(LEG_JOINTS), 1 + 2 * self.n_harmonics)
        q = jnp.asarray(self.q_reference).at[:, 1:].add(self.design_q @ a.T)
        b = v[self.n_correction :]
        hr = ROOT_HARMONICS
        speed = b[-1]
        root_x = self.design_root[:, 1:] @ b[: 2 * hr] + speed * self.period_s * self.phase  # mean x is free: none
        root_z = self.design_root @ b[2 * hr : -1]
        return a, q, root_x, root_z, speed

    def pack_root(self, root_x, root_z, speed):
        """Root unknowns from a trajectory on the grid (least squares on the basis)."""
        periodic_x = root_x - speed * self.period_s * self.phase
        bx = np.linalg.lstsq(self.design_root[:, 1:], periodic_x - periodic_x.mean(), rcond=None)[0]
        bz = np.linalg.lstsq(self.design_root, root_z, rcond=None)[0]
        return np.concatenate([bx, bz, [speed]])

    def kinematics(self, q, lag):
        """Contact sites (N, n_contact, 2) and the pair's centre of mass (N, 2), both
        relative to the root slides at zero, exo in the wearer's pose plus its `lag`
        (site offsets (N, n_contact, 2), centre-of-mass offset (N, 2))."""
        m = self.model
        qpos = jnp.concatenate([jnp.zeros((len(q), 2)), q], 1)
        points, exo_com = jax.vmap(lambda x: self._planar.positions(m.mjx_exo, x))(qpos)
        human_com = m.root_offset + jax.vmap(self._human.com_offset)(q)  # (N, 2) the roots at the slides' zero
        exo_mass = m.mjx_exo.body_mass[1:]
        weighted = self._human.mass_kg * human_com + jnp.einsum("b,nbk->nk", exo_mass, exo_com)
        return points[:, m.n_hei :] + lag[0], weighted / self.mass_kg + lag[1]

    def _ground_over_stride(self, pos, vel, previous_z, stride_m):
        """The simulation's ground law at each grid phase, two strides round so that
        the friction anchors are periodic (shifted back one stride at each wrap); a
        point that touches down between two samples anchors where it crossed the
        floor. Returns (normal, friction) (N, n)."""

        def step(anchor, k):
            i = k % self.n_phases
            wrap = jnp.where(i == 0, stride_m, 0.0)
            anchor = anchor - wrap
            p, v, z_before = pos[i], vel[i], previous_z[i]
            x_before = pos[(k - 1) % self.n_phases, :, 0] - wrap
            touchdown = (p[:, 1] < 0) & (z_before >= 0)
            s = z_before / jnp.where(touchdown, z_before - p[:, 1], 1.0)
            anchor = jnp.where(touchdown, x_before + s * (p[:, 0] - x_before), anchor)
            forces = self.model.ground_forces(p, v, anchor)
            return forces.anchor_x, (forces.normal, forces.friction)

        _, (normal, friction) = jax.lax.scan(step, pos[-1, :, 0], jnp.arange(2 * self.n_phases))
        return normal[self.n_phases :], friction[self.n_phases :]

    def ground(self, sites, root_x, root_z, speed):
        """Per-point normal and friction forces (N, n_contact) along the stride."""
        drift = speed * self.period_s * self.phase
        x = sites[..., 0] + root_x[:, None]
        z = sites[..., 1] + root_z[:, None]
        velocity = jnp.stack([self.time_derivative(x - drift[:, None]) + speed, self.time_derivative(z)], -1)
        return self._ground_over_stride(jnp.stack([x, z], -1), velocity, jnp.roll(z, 1, 0), speed * self.period_s)

    # --- the problem ------------------------------------------------------------
    @property
    def lag(self) -> tuple:
        """The exo's lag behind the wearer (measured in simulation by the outer loop)."""
        return (jnp.asarray(self.site_offset_m, jnp.float64), jnp.asarray(self.com_offset_m, jnp.float64))

    def evaluate(self, v) -> dict:
        """The stride the unknowns `v` give (host arrays, float64)."""
        with jax.enable_x64():
            return jax.tree.map(np.asarray, self._evaluate_fn(jnp.asarray(v, jnp.float64), self.lag))

    def _evaluate(self, v, lag) -> dict:
        a, q, root_x, root_z, speed = self.unpack(v)
        sites, com = self.kinematics(q, lag)
        normal, friction = self.ground(sites, root_x, root_z, speed)
        vertical, horizontal = self.model.foot_totals(normal), self.model.foot_totals(friction)
        com_accel = self.time_derivative(com + jnp.stack([root_x - speed * self.period_s * self.phase, root_z], 1), 2)
        newton = jnp.stack([horizontal.sum(1), vertical.sum(1) - self.weight_n], 1) - self.mass_kg * com_accel
        z = sites[..., 1] + root_z[:, None]
        lowest = jnp.stack([z[:, : self.model.n_contact // 2].min(1), z[:, self.model.n_contact // 2 :].min(1)], 1)
        return dict(
            coefficients=a,
            q=q,
            root_x=root_x,
            root_z=root_z,
            speed=speed,
            vertical_n=vertical,
            horizontal_n=horizontal,
            newton_n=newton,
            lowest_m=lowest,
        )

    def residuals(self, v) -> np.ndarray:
        """The fit's residuals at `v` (host float64)."""
        with jax.enable_x64():
            return np.asarray(self._residuals_fn(jnp.asarray(v, jnp.float64), self.lag))

    def jacobian(self, v) -> np.ndarray:
        """d residuals / d v at `v`, exact (forward-mode autodiff), (n_residuals, n_unknowns)."""
        with jax.enable_x64():
            return np.asarray(self._jacobian_fn(jnp.asarray(v, jnp.float64), self.lag))

    def _residuals(self, v, lag):
        e = self._evaluate(v, lag)
        h = self.n_harmonics
        stiffer = 1 + HARMONIC_PRIOR_SLOPE * np.concatenate([[0.0], np.arange(1, h + 1), np.arange(1, h + 1)])
        w = self.weight_n
        return jnp.concatenate(
            [
                (
                    jnp.where(self.swing, jnp.minimum(e["lowest_m"] - SWING_CLEARANCE_M, 0.0), 0.0) / CLEARANCE_SCALE_M
                ).ravel(),
                (jnp.minimum(e["q"][:, self.knees] - self.straightest_knee_rad, 0.0) / KNEE_LIMIT_SCALE_RAD).ravel(),
                (e["newton_n"] / (NEWTON_SCALE_BW * w)).ravel(),
                ((e["vertical_n"] - self.target_vertical_n) / (VERTICAL_SCALE_BW * w)).ravel(),
                ((e["horizontal_n"] - self.target_horizontal_n) / (HORIZONTAL_SCALE_BW * w)).ravel(),
                (
                    (
                        jnp.sqrt(jnp.maximum(e["vertical_n"], 0.0) + ROOT_FORCE_FLOOR_N)
                        - jnp.sqrt(self.target_vertical_n + ROOT_FORCE_FLOOR_N)
                    )
                    / ROOT_FORCE_SCALE
                ).ravel(),
                (PRIOR_WEIGHT * e["coefficients"] / PRIOR_SCALE_RAD * stiffer[None]).ravel(),
            ]
        )

    def solve(self, v0, max_evaluations: int, tolerance: float = 1e-8):
        scale = np.concatenate(
            [
                np.full(self.n_correction, 0.5 * PRIOR_SCALE_RAD),
                np.full(self.n_unknowns - self.n_correction - 1, 0.002),
                [0.01],
            ]
        )
        return optimize.least_squares(
            self.residuals,
            v0,
            jac=self.jacobian,
            x_scale=scale,
            max_nfev=max_evaluations,
            ftol=tolerance,
            xtol=tolerance,
            gtol=tolerance,
        )

    def coefficients(self, correction: dict):
        """The correction unknowns of a correction dict (the inverse of `correction`)."""
        h = self.n_harmonics
        a = np.zeros((len(LEG_JOINTS), 1 + 2 * h))
        a[:, 0] = correction["mean_rad"]
        a[:, 1 : h + 1] = np.asarray(correction["cos_rad"]).T
        a[:, h + 1 :] = np.asarray(correction["sin_rad"]).T
        return a.ravel()

    def correction(self, v) -> dict:
        """The correction in the form gait.add_correction reads (and the file holds)."""
        a = np.asarray(v[: self.n_correction]).reshape(len(LEG_JOINTS), 1 + 2 * self.n_harmonics)
        h = self.n_harmonics
        return {
            "joints": list(LEG_JOINTS),
            "n_harmonics": h,
            "period_s": self.period_s,
            "mean_rad": a[:, 0].tolist(),
            "cos_rad": a[:, 1 : h + 1].T.tolist(),
            "sin_rad": a[:, h + 1 :].T.tolist(),
        }


def passive_rollout(model: physics.CoupledModel, series: gait.GaitSeries, period_s: float, cycles: int):
    """Passive run from right heel strike with the reference `series`: per substep the
    exo qpos, the human root and the SubstepInfo (host arrays). The series is an
    argument of the program, so every iteration's is the same program (the
    persistent compilation cache compiles it once)."""

    def run(series):
        m = copy.copy(model)  # the same model reading the traced series
        m.gait = series
        state = m.reset(jnp.zeros(()), jnp.asarray(period_s, jnp.float32))

        def body(s, _):
            s_next, info = m.substep(s, jnp.zeros(len(constants.ACTION_JOINTS)))
            return s_next, (s.exo_qpos, s.human_root_pos, info)

        return jax.lax.scan(body, state, None, length=int(np.ceil(cycles * period_s / model.dt)))[1]

    return jax.tree.map(np.asarray, jax.jit(run)(series))


def measured_lag(fit: StrideFit, q, exo_qpos, human_root):
    """The exo's lag behind the wearer's pose over the last simulated cycle, on the
    grid: contact sites (N, n, 2) and the pair's centre of mass (N, 2), low-passed."""
    m = fit.model
    k = np.round(((SIMULATED_CYCLES - 1) + fit.phase) * fit.period_s / m.dt).astype(int)
    exo = mujoco.MjData(m.mj_exo)
    sites, com = np.zeros((fit.n_phases, m.n_contact, 2)), np.zeros((fit.n_phases, 2))
    offset = np.asarray(m.root_offset)
    for i in range(fit.n_phases):
        poses = []
        for qpos in (np.concatenate([human_root[k[i]] - offset, q[i]]), exo_qpos[k[i]]):
            exo.qpos[:] = qpos
            mujoco.mj_kinematics(m.mj_exo, exo)
            poses.append(
                (
                    exo.site_xpos[m.contact_site_ids][:, [0, 2]].copy(),
                    (m.mj_exo.body_mass[:, None] * exo.xipos).sum(0)[[0, 2]] / fit.mass_kg,
                )
            )
        sites[i], com[i] = poses[1][0] - poses[0][0], poses[1][1] - poses[0][1]
    return fit.low_pass(sites), fit.low_pass(com)


def simulated_grf(model: physics.CoupledModel, info, period_s: float, measured: validation.FootForces) -> dict:
    """The GRF measures of a rollout's last cycle against the subject's."""
    sim = validation.simulated_forces(model, info, period_s, SIMULATED_CYCLES, measured.threshold_n)
    return validation.grf_comparison(sim, measured)


def reconcile(
    model: physics.CoupledModel,
    period: float,
    series: gait.GaitSeries,
    measured: validation.FootForces,
    iterations: int = 3,
    evaluations_per_fit: int = 30,
    start: Optional[dict] = None,
    log=print,
    stop_within_bounds: bool = False,
    n_phases: int = N_PHASES,
    tolerance: float = 1e-8,
) -> dict:
    """Fit the correction (see the module docstring) of `series` (the angles as measured)
    on `model` at the stride's `period` to the subject's `measured` forces, from `start`
    (a correction, as the file holds it) or from none; returns {"correction", "report"},
    the correction that of the iteration whose simulated GRF misses the bounds least;
    `stop_within_bounds`: stop at the first iteration that meets them all."""
    fit = StrideFit(model, period, series, measured, n_phases)
    grf = lambda info: _grf_summary(simulated_grf(model, info, period, measured))
    v_correction = np.zeros(fit.n_correction) if start is None else fit.coefficients(start)
    first = series if start is None else gait.add_correction(series, start)
    rollout = passive_rollout(model, first, period, SIMULATED_CYCLES)
    history: list[dict[str, Any]] = [{"iteration": 0, "grf": grf(rollout[2])}]
    log(f"{'IK angles as measured' if start is None else 'start'}: {history[0]['grf']}")
    # The root starts on its simulated trajectory.
    root = rollout[1][-int(round(period / model.dt)) - 1 :] - np.asarray(model.root_offset)
    speed = float(root[-1, 0] - root[0, 0]) / period
    grid = np.arange(len(root) - 1) / (len(root) - 1)
    v = np.concatenate(
        [
            v_correction,
            fit.pack_root(
                np.interp(fit.phase, grid, root[:-1, 0] - root[0, 0]), np.interp(fit.phase, grid, root[:-1, 1]), speed
            ),
        ]
    )
    q = fit.evaluate(v)["q"]
    best: tuple[float, Optional[dict], int] = (bound_excess(history[0]["grf"]), None, 0)
    for it in range(1, iterations + 1):
        clock = time.time()
        fit.site_offset_m, fit.com_offset_m = measured_lag(fit, q, rollout[0], rollout[1])
        solution = fit.solve(v, evaluations_per_fit, tolerance)
        v = solution.x
        e = fit.evaluate(v)
        q = e["q"]
        rollout = passive_rollout(model, gait.add_correction(series, fit.correction(v)), period, SIMULATED_CYCLES)
        correction = np.rad2deg(q - fit.q_reference)[:, 1:]
        entry: dict[str, Any]
        entry = {
            "iteration": it,
            "cost": float(solution.cost),
            "wall_clock_s": time.time() - clock,
            "fit_vertical_r": [_corr(e["vertical_n"][:, k], fit.target_vertical_n[:, k]) for k in range(2)],
            "fit_horizontal_r": [_corr(e["horizontal_n"][:, k], fit.target_horizontal_n[:, k]) for k in range(2)],
            "fit_newton_rms_bw": float(np.sqrt(np.mean(e["newton_n"] ** 2)) / fit.weight_n),
            "speed_m_per_s": float(e["speed"]),
            "correction_rms_deg": dict(zip(LEG_JOINTS, np.sqrt(np.mean(correction**2, 0)).tolist())),
            "correction_max_deg": dict(zip(LEG_JOINTS, np.abs(correction).max(0).tolist())),
            "grf": grf(rollout[2]),
        }
        entry["bound_excess"] = bound_excess(entry["grf"])
        history.append(entry)
        if entry["bound_excess"] <= best[0]:  # as good as the start is kept: it is the newer fit
            best = (entry["bound_excess"], fit.correction(v), it)
        log(
            f"iteration {it}: {entry['grf']} (correction RMS up to "
            f"{max(entry['correction_rms_deg'].values()):.1f} deg, {entry['wall_clock_s']:.0f} s)"
        )
        if stop_within_bounds and entry["bound_excess"] == 0:
            break
    if best[1] is None:
        raise RuntimeError("every iteration missed the GRF bounds by more than the start did; nothing written")
    report = {
        "iterations": history,
        "kept_iteration": best[2],
        "bound_excess": best[0],
        "settings": {
            "n_phases": fit.n_phases,
            "root_harmonics": ROOT_HARMONICS,
            "prior_scale_deg": float(np.rad2deg(PRIOR_SCALE_RAD)),
            "prior_weight": PRIOR_WEIGHT,
            "swing_clearance_m": SWING_CLEARANCE_M,
            "evaluations_per_fit": evaluations_per_fit,
            "started_from_a_correction": start is not None,
        },
    }
    return {"correction": best[1], "report": report}


def bound_excess(grf: dict) -> float:
    """How far a _grf_summary misses the GRF bounds (validation.BOUNDS): the sum of each
    miss over its bound (0 when all hold)."""
    b = validation.ALL_BOUNDS
    misses = (
        [max(0.0, 1 - r / b["vertical_r"]) for r in grf["vertical_r"]]
        + [max(0.0, abs(e) / b["vertical_peak_error"] - 1) for e in grf["peak_error"]]
        + [
            max(0.0, grf["pair_max_error_bw"] / b["pair_max_error_bw"] - 1),
            max(0.0, grf["double_support_error"] / b["double_support_error"] - 1),
        ]
        + [max(0.0, e / b["stance_fraction_error"] - 1) for e in grf["stance_fraction_error"]]
        + [max(0.0, 1 - r / b["horizontal_r"]) for r in grf["horizontal_r"]]
        + [max(0.0, abs(e) / b["horizontal_peak_error"] - 1) for e in grf["horizontal_peak_error"]]
    )
    return float(sum(misses))


def _corr(a, b):
    return float(np.corrcoef(a, b)[0, 1])


def _grf_summary(grf: dict) -> dict:
    """The issue's GRF measures, compact: per foot r, peak errors; the pair's maximum."""
    feet = grf["feet"]
    return {
        "vertical_r": [round(feet[f]["vertical_r"], 4) for f in feet],
        "peak_error": [round(e, 3) for f in feet for e in feet[f]["peak_error"].values()],
        "horizontal_r": [round(feet[f]["horizontal_r"], 4) for f in feet],
        "horizontal_peak_error": [round(e, 3) for f in feet for e in feet[f]["horizontal_peak_error"].values()],
        "stance_fraction": [round(feet[f]["stance_fraction_sim"], 3) for f in feet],
        "stance_fraction_error": [
            round(abs(feet[f]["stance_fraction_sim"] - feet[f]["stance_fraction_measured"]), 3) for f in feet
        ],
        "double_support": round(grf["double_support_sim"], 3),
        "double_support_error": round(abs(grf["double_support_sim"] - grf["double_support_measured"]), 3),
        "pair_max_bw": round(grf["pair_max_bw_sim"], 3),
        "pair_max_error_bw": round(abs(grf["pair_max_bw_sim"] - grf["pair_max_bw_measured"]), 3),
    }


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=pathlib.Path, required=True)
    parser.add_argument("--iterations", type=int, default=3, help="fit-then-simulate rounds (default 3)")
    parser.add_argument("--evaluations", type=int, default=30, help="residual evaluations per fit (default 30)")
    parser.add_argument("--start", type=pathlib.Path, help="a reference_correction.json to start from")
    parser.add_argument("--subject", default="", help="a subject folder or bundled name (default subject01)")
    parser.add_argument(
        "--install",
        action="store_true",
        help=f"also write the correction to {gait.CORRECTION_PATH} (subject01's data; the default subject only)",
    )
    cli.add_verbose(parser)
    args = parser.parse_args(argv)
    if args.iterations < 1:
        parser.error("--iterations must be >= 1")
    walker = subject_lib.load(args.subject)
    if args.install and not walker.is_default:
        parser.error("--install writes subject01's correction; an imported subject's is part of its folder (re-import)")
    start = None
    if args.start is not None:
        try:
            start = json.loads(args.start.read_text())
        except (OSError, ValueError) as e:
            parser.error(f"--start {args.start}: {e}")
    try:
        result = reconcile(
            physics.CoupledModel(walker.wearer, gait_series=walker.raw_series()),
            walker.period_s,
            walker.raw_series(),
            walker.measured_forces(),
            args.iterations,
            args.evaluations,
            start,
        )
    except RuntimeError as e:
        parser.exit(1, f"reconcile: {e}\n")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / gait.CORRECTION_PATH.name).write_text(json.dumps(result["correction"], indent=1))
    (args.out / "reconciliation.json").write_text(json.dumps(result["report"], indent=2))
    if args.install:
        gait.CORRECTION_PATH.write_text(json.dumps(result["correction"], indent=1))
    print(f"wrote {args.out}" + (f" and {gait.CORRECTION_PATH}" if args.install else ""))


if __name__ == "__main__":
    sys.exit(cli.run(main))
