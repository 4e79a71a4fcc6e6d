"""The human reference gait: one right stride as a periodic Fourier series (docs/design.md).

Data: OpenSim gait10dof18musc, subject01 walking (models/gait/README.md). One right
stride runs from a right heel strike to the next (the right foot's vertical GRF rising
above 20 N); phase 0 = right heel strike, phase in cycles. The model joints,
`JOINT_NAMES`, in radians, come from OpenSim's IK columns by `SIGN_TABLE`: the trunk is
level on average (the stride mean of pelvis_tilt moves into both hips, so each thigh
keeps its world orientation) and OpenSim's knee_angle is negative in flexion. A MuJoCo
hinge whose qpos equals these angles has axis +y (trunk, knees) or -y (hips, ankles).
Other speeds stretch the 1.234 s stride in time, its length fixed (speed = stride / T);
phase = phase0 + t / T. The reference adds a small correction of the leg angles
(models/gait/reference_correction.json, lehpa_mjx.sim.reconcile) that makes them agree
with this model's segments and subject01's ground forces. `--out DIR`: reference_gait.png.
"""

import argparse
import json
import pathlib
import sys
from typing import Optional

from lehpa_mjx.infra import runtime

if __name__ == "__main__":  # before jax and mujoco load: their flags, GL backend and logging
    runtime.configure()

import flax.struct
import jax.numpy as jnp
import numpy as np

from lehpa_mjx.infra import cli
from lehpa_mjx.sim import constants, opensim, stride as stride_lib

JOINT_NAMES = stride_lib.JOINT_NAMES  # ("trunk_pitch", "hip_r", "knee_r", "ankle_r", "hip_l", "knee_l", "ankle_l")
NUM_JOINTS = len(JOINT_NAMES)

IK_FILE = "subject01_walk_IK.mot"
GRF_FILE = "subject01_walk_grf.mot"
CORRECTION_PATH = constants.GAIT_DIR / "reference_correction.json"  # lehpa_mjx.sim.reconcile

# Which GRF columns are which foot. OpenSim y is vertical. `ground_force_*` is
# the RIGHT foot and `1_ground_force_*` the LEFT: at the instant
# ground_force_vy rises above 20 N (0.618 s) the IK data show the right hip
# flexed (+13 deg), the right knee straight and the left hip extended
# (-28 deg), i.e. a right heel strike with the left leg trailing; at the rise
# of 1_ground_force_vy (1.247 s) the legs are the other way round. This is
# also the usual OpenSim external-loads setup for these files (ground_force_
# on calcn_r, 1_ground_force_ on calcn_l). `stride.extract` re-checks the hip
# part of this at load time, for every subject.
RIGHT_VERTICAL_GRF = "ground_force_vy"
LEFT_VERTICAL_GRF = "1_ground_force_vy"
CONTACT_THRESHOLD_N = 20.0  # subject01's feet are on the ground while their vertical GRF exceeds this

STRIDE_SAMPLES = 100  # phase grid of the resampled stride, k / 100, k = 0..99
# 8 harmonics: fit RMS error against the (drift-corrected) stride <= 0.23 deg
# for every joint; 6 would leave 0.68 deg at the right ankle, and more only
# adds small, high-frequency terms to the accelerations.
DEFAULT_HARMONICS = 8


@flax.struct.dataclass
class GaitSeries:
    """Truncated Fourier series of the joint angles over phase, radians.

    q(phase) = mean + sum_k cos[k-1] cos(2 pi k phase) + sin[k-1] sin(2 pi k phase).
    """

    mean: jnp.ndarray  # (7,)
    cos: jnp.ndarray  # (H, 7)
    sin: jnp.ndarray  # (H, 7)

    @property
    def n_harmonics(self) -> int:
        return self.cos.shape[0]


StrideData = stride_lib.Stride  # one stride of a trial over phase (lehpa_mjx.sim.stride)


def read_mot(path) -> tuple[tuple[str, ...], np.ndarray]:
    """An OpenSim .mot/.sto file's (column names, (rows, columns) float64 table)."""
    table = opensim.read_table(path)
    return table.names, table.values


def _paths(ik_path, grf_path) -> tuple[pathlib.Path, pathlib.Path]:
    ik = pathlib.Path(ik_path) if ik_path is not None else constants.GAIT_DIR / IK_FILE
    grf = pathlib.Path(grf_path) if grf_path is not None else constants.GAIT_DIR / GRF_FILE
    return ik, grf


def stride_data(ik_path=None, grf_path=None, n_samples: int = STRIDE_SAMPLES) -> StrideData:
    """The stride of a trial (default subject01's, its one complete right stride),
    resampled to `n_samples` phases in [0, 1), with subject01's contact threshold."""
    ik_file, grf_file = _paths(ik_path, grf_path)
    grf = opensim.read_grf(grf_file)
    return stride_lib.extract(opensim.read_coordinates(ik_file), grf, CONTACT_THRESHOLD_N, n_samples)


def fourier_design(phase, n_harmonics: int) -> np.ndarray:
    """[1, cos(2 pi k phase), sin(2 pi k phase)], k = 1..H: (N, 1 + 2H)."""
    arg = 2.0 * np.pi * np.outer(phase, np.arange(1, n_harmonics + 1))
    return np.concatenate([np.ones((len(phase), 1)), np.cos(arg), np.sin(arg)], axis=1)


def fit_series(phase, angles_rad, n_harmonics: int) -> GaitSeries:
    """Least-squares truncated Fourier series through (phase, angles) samples."""
    if not 2 * n_harmonics + 1 <= len(phase):
        raise ValueError(f"{n_harmonics} harmonics need at least {2 * n_harmonics + 1} samples")
    coeffs, *_ = np.linalg.lstsq(fourier_design(phase, n_harmonics), angles_rad, rcond=None)
    h = n_harmonics
    return GaitSeries(
        mean=jnp.asarray(coeffs[0], jnp.float32),
        cos=jnp.asarray(coeffs[1 : h + 1], jnp.float32),
        sin=jnp.asarray(coeffs[h + 1 :], jnp.float32),
    )


def load_reference_gait(
    n_harmonics: int = DEFAULT_HARMONICS, ik_path=None, grf_path=None, corrected: bool = True
) -> GaitSeries:
    """The reference gait series fitted to the first right stride of the data files,
    plus, for subject01's own files and `corrected`, the reconciled correction of the
    leg angles (CORRECTION_PATH; its harmonics up to `n_harmonics`)."""
    stride = stride_data(ik_path, grf_path)
    series = fit_series(stride.phase, stride.angles_rad, n_harmonics)
    if corrected and ik_path is None and grf_path is None and CORRECTION_PATH.exists():
        series = add_correction(series, json.loads(CORRECTION_PATH.read_text()))
    return series


def add_correction(series: GaitSeries, correction: dict) -> GaitSeries:
    """`series` plus a correction of some joints ({"joints", "mean_rad", "cos_rad" (H, J),
    "sin_rad" (H, J)}, as lehpa_mjx.sim.reconcile writes it), harmonics beyond the
    series' dropped."""
    try:
        columns = [JOINT_NAMES.index(j) for j in correction["joints"]]
        h = min(series.n_harmonics, len(correction["cos_rad"]))
        mean = np.zeros(NUM_JOINTS)
        cos, sin = np.zeros((series.n_harmonics, NUM_JOINTS)), np.zeros((series.n_harmonics, NUM_JOINTS))
        mean[columns] = correction["mean_rad"]
        cos[:h, columns] = np.asarray(correction["cos_rad"])[:h]
        sin[:h, columns] = np.asarray(correction["sin_rad"])[:h]
    except (KeyError, ValueError, TypeError) as e:
        raise ValueError(f"malformed gait correction ({e!r}); regenerate it with `python -m lehpa_mjx.sim.reconcile`")
    dtype = series.mean.dtype
    return GaitSeries(
        mean=series.mean + jnp.asarray(mean, dtype),
        cos=series.cos + jnp.asarray(cos, dtype),
        sin=series.sin + jnp.asarray(sin, dtype),
    )


def fit_rms_error_rad(series: GaitSeries, stride: StrideData, raw: bool = False) -> np.ndarray:
    """RMS of series minus data over the stride, per joint, (7,) rad; `raw`: before gap removal."""
    data = stride.raw_angles_rad if raw else stride.angles_rad
    fitted = np.asarray(angles_at_phase(series, jnp.asarray(stride.phase, jnp.float32)))
    return np.sqrt(np.mean((fitted - data) ** 2, axis=0))


def _series_terms(series: GaitSeries, phase):
    """Returns (w (H,), cos(w phase) (..., H), sin(w phase) (..., H)), w = 2 pi k rad/cycle."""
    dtype = series.mean.dtype
    phase = jnp.asarray(phase, dtype)
    phase = phase - jnp.floor(phase)  # in [0, 1): keeps float32 arguments small
    w = 2.0 * jnp.pi * jnp.arange(1, series.n_harmonics + 1, dtype=dtype)
    arg = phase[..., None] * w
    return w, jnp.cos(arg), jnp.sin(arg)


def angles_at_phase(series: GaitSeries, phase) -> jnp.ndarray:
    """Joint angles (..., 7) rad at `phase` (cycles, any real, period 1; any shape)."""
    _, c, s = _series_terms(series, phase)
    return series.mean + c @ series.cos + s @ series.sin


def angles_rates_accels(series: GaitSeries, time_s, period_s, phase0):
    """Angles (rad), rates (rad/s) and accelerations (rad/s^2) of the gait at `time_s`.

    phase = phase0 + time_s / period_s; qd = f'(phase) / T, qdd = f''(phase) / T^2,
    differentiated analytically. Scalar arguments give (7,) each; period_s is
    meant to lie in [constants.PERIOD_MIN_S, constants.PERIOD_MAX_S] (not clipped).
    """
    period_s = jnp.asarray(period_s, series.mean.dtype)
    q, dq_dphase, d2q_dphase2 = _over_phase(series, phase0 + time_s / period_s)
    period = period_s[..., None]
    return q, dq_dphase / period, d2q_dphase2 / period**2


def _over_phase(series: GaitSeries, phase):
    """Angles (rad), d/dphase (rad/cycle) and d2/dphase2 (rad/cycle^2) at `phase`."""
    w, c, s = _series_terms(series, phase)
    q = series.mean + c @ series.cos + s @ series.sin
    dq_dphase = (s * -w) @ series.cos + (c * w) @ series.sin
    d2q_dphase2 = (c * -(w**2)) @ series.cos + (s * -(w**2)) @ series.sin
    return q, dq_dphase, d2q_dphase2


@flax.struct.dataclass
class PhaseModulation:
    """A walking pace that varies in time (domain randomisation): the phase rate is
    (1 / T) (1 + sum_k a_k sin(2 pi f_k t + p_k)), so speed (stride / period) varies by
    the same factor; e.g. a slow speed change and a stride-to-stride jitter."""

    amplitude: jnp.ndarray  # (K,) fraction of the mean pace (sum of |a_k| < 1)
    frequency_hz: jnp.ndarray  # (K,) > 0
    phase_rad: jnp.ndarray  # (K,)


def modulated_phase(time_s, period_s, phase0, modulation: PhaseModulation):
    """(phase (cycles), its rate (1/s), its acceleration (1/s^2)) at `time_s`, the
    integral of the modulated rate in closed form (phase0 at time 0)."""
    a, f, p = modulation.amplitude, modulation.frequency_hz, modulation.phase_rad
    omega = 2.0 * jnp.pi * f
    arg = omega * time_s + p
    phase = phase0 + (time_s + jnp.sum(a * (jnp.cos(p) - jnp.cos(arg)) / omega)) / period_s
    rate = (1.0 + jnp.sum(a * jnp.sin(arg))) / period_s
    accel = jnp.sum(a * omega * jnp.cos(arg)) / period_s
    return phase, rate, accel


def modulated_angles_rates_accels(series: GaitSeries, time_s, period_s, phase0, modulation: PhaseModulation):
    """`angles_rates_accels` at a varying pace (`PhaseModulation`), scalar time: (7,) each;
    qd = f'(phase) phase', qdd = f''(phase) phase'^2 + f'(phase) phase''."""
    dtype = series.mean.dtype
    phase, rate, accel = modulated_phase(
        jnp.asarray(time_s, dtype), jnp.asarray(period_s, dtype), jnp.asarray(phase0, dtype), modulation
    )
    q, dq_dphase, d2q_dphase2 = _over_phase(series, phase)
    return q, dq_dphase * rate, d2q_dphase2 * rate**2 + dq_dphase * accel


def plot_reference_gait(
    path,
    n_harmonics: int = DEFAULT_HARMONICS,
    stride: Optional[StrideData] = None,
    reference: Optional[GaitSeries] = None,
    figure_title: str = "",
) -> pathlib.Path:
    """Draw one gait cycle, series as lines and data as dots, degrees, to `path` (PNG):
    `stride` and its `reference` series (with its correction; default subject01's)."""
    from matplotlib.figure import Figure
    from matplotlib import lines, patches

    stride = stride_data() if stride is None else stride
    series = fit_series(stride.phase, stride.angles_rad, n_harmonics)
    rms_deg = np.rad2deg(fit_rms_error_rad(series, stride))
    fine = np.linspace(0.0, 1.0, 501)
    fitted_deg = np.rad2deg(np.asarray(angles_at_phase(series, jnp.asarray(fine, jnp.float32))))
    if reference is None:
        reference = load_reference_gait(n_harmonics)  # with the reconciled correction, where there is one
    reference_deg = np.rad2deg(np.asarray(angles_at_phase(reference, jnp.asarray(fine, jnp.float32))))
    data_deg = np.rad2deg(stride.angles_rad)
    pct, fine_pct = 100.0 * stride.phase, 100.0 * fine
    j = JOINT_NAMES.index
    right, left = "tab:green", "tab:red"

    fig = Figure(figsize=(11, 8))
    axes = fig.subplots(2, 2, sharex=True)
    panels = (
        (axes[0, 0], "Trunk", "Trunk pitch [deg]\n(+ forward lean)", (("trunk_pitch", "k"),)),
        (axes[0, 1], "Hip", "Hip [deg]\n(+ flexion, - extension)", (("hip_r", right), ("hip_l", left))),
        (axes[1, 0], "Knee", "Knee [deg]\n(+ flexion)", (("knee_r", right), ("knee_l", left))),
        (
            axes[1, 1],
            "Ankle",
            "Ankle [deg]\n(+ dorsiflexion, - plantarflexion)",
            (("ankle_r", right), ("ankle_l", left)),
        ),
    )
    event_labels = {"left_toe_off": "LTO", "left_heel_strike": "LHS", "right_toe_off": "RTO"}
    for ax, title, ylabel, curves in panels:
        ax.axvspan(100.0 * stride.events["right_toe_off"], 100.0, color="0.93", zorder=0)
        for name in event_labels:
            ax.axvline(100.0 * stride.events[name], color="0.5", lw=0.8, ls=":")
        for joint, color in curves:
            ax.plot(fine_pct, fitted_deg[:, j(joint)], color=color, lw=1.8)
            ax.plot(fine_pct, reference_deg[:, j(joint)], color=color, lw=1.2, ls="--")
            ax.plot(pct, data_deg[:, j(joint)], "o", color=color, ms=2.8, alpha=0.55, mec="none")
        errors = ", ".join(f"{joint.split('_')[-1].upper()} {rms_deg[j(joint)]:.2f}" for joint, _ in curves)
        ax.set_title(
            f"{title}  (fit RMS error {errors} deg)"
            if len(curves) > 1
            else f"{title}  (fit RMS error {rms_deg[j(curves[0][0])]:.2f} deg)",
            fontsize=10,
            pad=14,
        )
        ax.axhline(0.0, color="0.3", lw=0.6)
        ax.set_ylabel(ylabel)
        ax.set_xlim(0.0, 100.0)
        ax.grid(alpha=0.3)
        top = ax.get_ylim()[1]
        for name, label in event_labels.items():
            ax.text(100.0 * stride.events[name], top, label, ha="center", va="bottom", fontsize=7.5, color="0.35")
    for ax in axes[1]:
        ax.set_xlabel("% of gait cycle (0 = right heel strike)")
    handles = [
        lines.Line2D([], [], color=right, lw=1.8, label="right leg"),
        lines.Line2D([], [], color=left, lw=1.8, label="left leg"),
        lines.Line2D([], [], color="0.3", lw=1.2, ls="--", label="reconciled reference (lehpa_mjx.sim.reconcile)"),
        lines.Line2D([], [], color="k", lw=1.8, label="trunk"),
        lines.Line2D([], [], color="0.4", lw=1.8, label=f"Fourier series, {series.n_harmonics} harmonics"),
        lines.Line2D(
            [], [], color="0.4", ls="none", marker="o", ms=4, alpha=0.6, label="data (resampled, end mismatch removed)"
        ),
        patches.Patch(color="0.93", label="right swing"),
    ]
    fig.legend(handles=handles, loc="lower center", ncol=4, fontsize=8.5, frameon=False)
    t0, t1 = stride.heel_strike_s
    fast, slow = constants.PERIOD_MIN_S, constants.PERIOD_MAX_S
    fig.suptitle(
        (
            figure_title
            or f"Reference gait: OpenSim subject01 walk, one right stride {t0:.3f}-{t1:.3f} s ({t1 - t0:.3f} s)"
        )
        + "\n"
        "LTO / LHS / RTO: left toe-off, left heel strike, right toe-off (vertical GRF crossing the contact "
        "threshold)"
        + (
            ""
            if figure_title
            else f". In simulation the cycle is stretched to T = {fast:.3f}-{slow:.3f} s "
            f"({constants.speed_kmh_from_period(fast):.1f}-{constants.speed_kmh_from_period(slow):.1f} km/h "
            f"with the default wearer's {constants.DEFAULT_STRIDE_LENGTH_M:.2f} m stride)"
        ),
        fontsize=9.5,
    )
    fig.tight_layout(rect=(0, 0.06, 1, 0.96))
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    return path


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--out", type=pathlib.Path, default=constants.RUNS_DIR / "gait", help="output folder (default runs/gait)"
    )
    parser.add_argument("--harmonics", type=int, default=DEFAULT_HARMONICS)
    cli.add_verbose(parser)
    args = parser.parse_args(argv)
    stride = stride_data()
    series = fit_series(stride.phase, stride.angles_rad, args.harmonics)
    rms = np.rad2deg(fit_rms_error_rad(series, stride))
    rms_raw = np.rad2deg(fit_rms_error_rad(series, stride, raw=True))
    t0, t1 = stride.heel_strike_s
    print(f"right stride {t0:.4f} s to {t1:.4f} s ({t1 - t0:.4f} s), {series.n_harmonics} harmonics")
    print(f"{'joint':12s} {'fit RMS deg':>11s} {'vs raw deg':>10s} {'end gap deg':>11s}")
    for k, name in enumerate(JOINT_NAMES):
        print(f"{name:12s} {rms[k]:11.3f} {rms_raw[k]:10.3f} {np.rad2deg(stride.end_gap_rad[k]):11.3f}")
    print("events (phase):", {k: round(v, 3) for k, v in stride.events.items()})
    print(plot_reference_gait(args.out / "reference_gait.png", args.harmonics))


if __name__ == "__main__":
    sys.exit(cli.run(main))
