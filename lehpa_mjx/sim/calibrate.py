"""Foot geometry calibrated to subject01's walk (docs/modelling-choices.md, Foot geometry).

The human's joints follow the reference gait exactly, so the leg and foot geometry alone
fix where each foot's lowest sole point is; a geometry the data do not support makes
double support impossible or over-constrained. This fit takes subject01's joint angles
and measured pelvis trajectory (IK) and asks, at every phase of one stride: a loaded
foot's lowest sole point at the floor less the simulated sinkage (`STANCE_SINKAGE_M`),
both feet there in the data's double support, a swinging foot `SWING_CLEARANCE_M` clear.
Free: thigh length (shank = thigh x 0.246 / 0.245, Drillis & Contini), ankle height, the
sole's heel and toe ends, heel rocker, toe spring and pitch. The stature is the fitted
thigh / 0.245; model.FOOT_CALIBRATION holds the result as fractions of it.
`--out DIR` writes DIR/calibration.json: the fit, its residuals, the treadmill belt
speed under the stance foot and the stride.
"""

import argparse
import json
import pathlib
import sys
from typing import Any, Optional

import jax.numpy as jnp
import numpy as np
from scipy import interpolate, optimize

from lehpa_mjx import cli
from lehpa_mjx.sim import constants, gait, model as model_lib

SHANK_PER_THIGH = model_lib.STATURE_FRACTIONS["shank"] / model_lib.STATURE_FRACTIONS["thigh"]
HIP_IN_PELVIS_M = (-0.0707, -0.0661)  # OpenSim gait2392 hip joint centre in the pelvis frame (x fwd, y up)
FLOOR_M = -0.0075  # the force plates' surface (centre-of-pressure height in the GRF file)
SWING_CLEARANCE_M = 0.008
# Penetration of the lowest contact site of a foot in single stance, measured in
# the simulation (passive, subject01's period): the pair's weight on the paper's
# 2e4 N/m points.
STANCE_SINKAGE_M = 0.0057
MAX_FOOT_LENGTH_M = 0.30  # heel to toe, a shoe of the subject's size
N_PHASES = 200
SOLE_SAMPLES = 120

PARAMETERS = (
    "thigh",
    "ankle_height",
    "heel",
    "toe",
    "heel_rocker_start",
    "heel_rocker_rise",
    "toe_rocker_start",
    "toe_rocker_rise",
    "sole_pitch",
)
# Starting point (and prior) in metres / rad at the subject's scale, and the prior's scale.
START = {
    "thigh": 0.4536,
    "ankle_height": 0.0653,
    "heel": -0.0835,
    "toe": 0.2162,
    "heel_rocker_start": -0.0724,
    "heel_rocker_rise": 0.005,
    "toe_rocker_start": -0.0034,
    "toe_rocker_rise": 0.0176,
    "sole_pitch": 0.0206,
}
PRIOR_SCALE = {
    "thigh": 0.02,
    "ankle_height": 0.003,
    "heel": 0.02,
    "toe": 0.02,
    "heel_rocker_start": 0.03,
    "heel_rocker_rise": 0.02,
    "toe_rocker_start": 0.03,
    "toe_rocker_rise": 0.03,
    "sole_pitch": 0.006,
}
PRIOR_WEIGHT = 0.3
FLOOR_SCALE_M, DOUBLE_SUPPORT_SCALE_M, CLEARANCE_SCALE_M = 0.005, 0.001, 0.001


def _rot(phi, x, z):
    """World (x, z) of body (x, z) for a rotation phi about +y (+ turns +z towards +x)."""
    c, s = np.cos(phi), np.sin(phi)
    return c * x + s * z, -s * x + c * z


class StrideKinematics:
    """Joint angles and the pelvis trajectory over one stride, on a phase grid."""

    def __init__(self, n_phases: int = N_PHASES):
        stride = gait.stride_data()
        series = gait.load_reference_gait(corrected=False)  # the data as measured
        self.phase = np.arange(n_phases) / n_phases
        self.angles = np.asarray(gait.angles_at_phase(series, jnp.asarray(self.phase, jnp.float32)), np.float64)
        names, ik = gait.read_mot(constants.GAIT_DIR / gait.IK_FILE)
        t0, t1 = stride.heel_strike_s
        self.period_s = t1 - t0
        columns = [names.index(c) for c in ("pelvis_tx", "pelvis_ty", "pelvis_tilt")]
        pelvis = interpolate.CubicSpline(ik[:, 0], ik[:, columns], axis=0)(t0 + self.period_s * self.phase)
        self.pelvis_x, self.pelvis_z, self.pelvis_tilt = pelvis[:, 0], pelvis[:, 1], np.deg2rad(pelvis[:, 2])
        ev = stride.events
        self.stance = np.stack(
            [
                self.phase < ev["right_toe_off"],
                (self.phase < ev["left_toe_off"]) | (self.phase >= ev["left_heel_strike"]),
            ],
            1,
        )

    def sole_world(self, p: dict):
        """World (x, z) of SOLE_SAMPLES points along each foot's sole: two (n_phases, S) pairs."""
        j = {n: i for i, n in enumerate(gait.JOINT_NAMES)}
        ox, oz = _rot(-self.pelvis_tilt, *HIP_IN_PELVIS_M)  # OpenSim tilt + = nose up
        hip_x, hip_z = self.pelvis_x + ox, self.pelvis_z + oz
        x = np.linspace(p["heel"], p["toe"], SOLE_SAMPLES)
        z = (
            -p["ankle_height"]
            + p["heel_rocker_rise"]
            * np.clip((p["heel_rocker_start"] - x) / (p["heel_rocker_start"] - p["heel"]), 0, None) ** 2
            + p["toe_rocker_rise"]
            * np.clip((x - p["toe_rocker_start"]) / (p["toe"] - p["toe_rocker_start"]), 0, None) ** 2
        )
        out = []
        for side in constants.SIDES:
            thigh = self.angles[:, j["trunk_pitch"]] - self.angles[:, j[f"hip_{side}"]]
            shank = thigh + self.angles[:, j[f"knee_{side}"]]
            foot = shank - self.angles[:, j[f"ankle_{side}"]] - p["sole_pitch"]
            kx, kz = _rot(thigh, 0.0, -p["thigh"])
            ax, az = _rot(shank, 0.0, -p["thigh"] * SHANK_PER_THIGH)
            px, pz = _rot(foot[:, None], x[None], z[None])
            out.append(((hip_x + kx + ax)[:, None] + px, (hip_z + kz + az)[:, None] + pz))
        return out

    def lowest(self, p: dict):
        """Height of each foot's lowest sole point above the floor, (n_phases, 2) m."""
        return np.stack([z.min(1) for _, z in self.sole_world(p)], 1) - FLOOR_M


def residuals(v, kin: StrideKinematics):
    p = dict(zip(PARAMETERS, v))
    low = kin.lowest(p)
    both = kin.stance.all(1)
    r: list[Any]  # arrays and a list
    r = [
        np.where(kin.stance, low + STANCE_SINKAGE_M, 0.0).ravel() / FLOOR_SCALE_M,
        np.where(both, low[:, 0] - low[:, 1], 0.0) / DOUBLE_SUPPORT_SCALE_M,
        np.where(~kin.stance, np.minimum(low - SWING_CLEARANCE_M, 0.0), 0.0).ravel() / CLEARANCE_SCALE_M,
        [max(0.0, p["toe"] - p["heel"] - MAX_FOOT_LENGTH_M) / 0.001],
        PRIOR_WEIGHT * np.array([(p[k] - START[k]) / PRIOR_SCALE[k] for k in PARAMETERS]),
    ]
    return np.concatenate([np.ravel(x) for x in r])


def belt_speed_m_per_s(kin: StrideKinematics, p: dict) -> float:
    """Treadmill speed: minus the median velocity of the loaded sole point in stance."""
    speeds = []
    dt = kin.period_s / len(kin.phase)
    for k, (x, z) in enumerate(kin.sole_world(p)):
        idx = np.argmin(z, 1)
        rows = np.arange(len(kin.phase))
        v = (np.roll(x, -1, 0)[rows, idx] - np.roll(x, 1, 0)[rows, idx]) / (2 * dt)
        speeds.append(-np.median(v[kin.stance[:, k]]))
    return float(np.mean(speeds))


def fit(kin: Optional[StrideKinematics] = None) -> dict:
    kin = kin or StrideKinematics()
    v0 = np.array([START[k] for k in PARAMETERS])
    scale = np.array([PRIOR_SCALE[k] for k in PARAMETERS])
    lower, upper = v0 - 10 * scale, v0 + 10 * scale
    for k in ("heel_rocker_rise", "toe_rocker_rise"):
        lower[PARAMETERS.index(k)] = 0.0
    result = optimize.least_squares(residuals, v0, bounds=(lower, upper), x_scale=scale, diff_step=1e-3, args=(kin,))
    p = dict(zip(PARAMETERS, result.x.tolist()))
    low = kin.lowest(p)
    both = kin.stance.all(1)
    stature = p["thigh"] / model_lib.STATURE_FRACTIONS["thigh"]
    belt = belt_speed_m_per_s(kin, p)
    stride = belt * kin.period_s
    return {
        "parameters_m": p,
        "subject_stature_m": stature,
        "fractions_of_stature": {
            "ankle_height": (p["ankle_height"] - model_lib.ExoDesign().sole_thickness_m) / stature,
            "heel_behind_ankle": -p["heel"] / stature,
            "toe_ahead_of_ankle": p["toe"] / stature,
            "heel_rocker_start": p["heel_rocker_start"] / stature,
            "heel_rocker_rise": p["heel_rocker_rise"] / stature,
            "toe_rocker_start": p["toe_rocker_start"] / stature,
            "toe_rocker_rise": p["toe_rocker_rise"] / stature,
            "sole_pitch_rad": p["sole_pitch"],
        },
        "double_support_gap_max_m": float(np.abs(low[both, 0] - low[both, 1]).max()),
        "double_support_gap_rms_m": float(np.sqrt(np.mean((low[both, 0] - low[both, 1]) ** 2))),
        "stance_floor_residual_rms_m": float(np.sqrt(np.mean((low[kin.stance] + STANCE_SINKAGE_M) ** 2))),
        "swing_clearance_min_m": float(low[~kin.stance].min()),
        "belt_speed_m_per_s": belt,
        "stride_length_m": stride,
        "stride_length_per_stature": stride / stature,
        "period_s": kin.period_s,
        "cost": float(result.cost),
    }


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=pathlib.Path, required=True)
    cli.add_verbose(parser)
    args = parser.parse_args(argv)
    out = fit()
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "calibration.json").write_text(json.dumps(out, indent=2))
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    sys.exit(cli.run(main))
