"""Leg and foot geometry calibrated to a subject's walk (docs/modelling-choices.md, Foot geometry).

The human's joints follow the reference gait exactly, so the height of each foot's
lowest sole point relative to the hip is fixed by the leg and foot geometry. A geometry
that the data do not support makes double support impossible or over-constrained: the
feet fight through the stiff ground and foot springs. This fit takes a stride's joint
angles and its measured pelvis path (IK pelvis_tx, pelvis_ty, pelvis_tilt) and asks, at
every phase: a loaded foot's lowest sole point lies at the floor, less the sinkage of a
loaded exo sole (`STANCE_SINKAGE_M`, scaled with the pair's weight); in double support
both feet's do; a swinging foot clears the floor by `SWING_CLEARANCE_M`. Free: thigh
length (shank = thigh x 0.246 / 0.245), ankle height, the sole's heel and toe ends, a
parabolic rise at each (heel rocker, toe spring), the sole's pitch about the ankle.
`python -m lehpa_mjx.sim.calibrate --out DIR` fits subject01 (model.FOOT_CALIBRATION
holds its result); an imported subject's fit is in its folder's calibration.json.
"""

import argparse
import json
import pathlib
import sys
from typing import Any, Optional

from lehpa_mjx.infra import runtime

if __name__ == "__main__":  # before jax and mujoco load: their flags, GL backend and logging
    runtime.configure()

import jax.numpy as jnp
import numpy as np
from scipy import interpolate, optimize

from lehpa_mjx.infra import cli
from lehpa_mjx.sim import constants, gait, model as model_lib, opensim, stride as stride_lib

SHANK_PER_THIGH = model_lib.STATURE_FRACTIONS["shank"] / model_lib.STATURE_FRACTIONS["thigh"]
# The hip joint centre in the pelvis frame (x forward, y up) of the generic models, and
# the statures they are scaled from: gait2392's (gait10dof18musc, gait2354/2392: knee_angle
# negative in flexion) and Rajagopal 2016's (AddBiomechanics, OpenCap: positive).
HIP_IN_PELVIS_M = {"gait2392": ((-0.0707, -0.0661), 1.80), "rajagopal": ((-0.0563, -0.0785), 1.70)}
FLOOR_M = -0.0075  # subject01's force plates' surface (centre-of-pressure height in the GRF file)
SWING_CLEARANCE_M = 0.008
# Penetration of the lowest contact site of a foot in single stance, measured in the
# simulation (passive, subject01's period, the default wearer): the pair's weight on the
# paper's 2e4 N/m points. Other pairs scale it by their mass.
STANCE_SINKAGE_M = 0.0057
SINKAGE_PAIR_MASS_KG = constants.DEFAULT_BODY_MASS_KG + model_lib.ExoDesign().mass_kg
MAX_FOOT_LENGTH_M = 0.30  # heel to toe, a shoe of the subject's size
N_PHASES = 200
SOLE_SAMPLES = 120
SUBJECT01_STATURE_M = 1.886  # the stature of subject01's fit (its thigh / 0.245): START's scale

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
# Starting point (and prior) in metres / rad at subject01's scale, and the prior's scale;
# another subject starts from these times its stature over subject01's.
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
    """Joint angles and the pelvis path over one stride, on a phase grid, and where the
    floor is: what the fit reads of a subject."""

    def __init__(
        self,
        stride: stride_lib.Stride,
        series: gait.GaitSeries,
        hip_in_pelvis_m=HIP_IN_PELVIS_M["gait2392"][0],
        floor_m: float = FLOOR_M,
        stance_sinkage_m: float = STANCE_SINKAGE_M,
        n_phases: int = N_PHASES,
        scale: float = 1.0,
    ):
        """`series`: the stride's angles as measured; `scale`: the subject's size against
        subject01's fit (START and its prior scale with it)."""
        self.phase = np.arange(n_phases) / n_phases
        self.angles = np.asarray(gait.angles_at_phase(series, jnp.asarray(self.phase, jnp.float32)), np.float64)
        self.period_s = stride.period_s
        # The stride's pelvis path (tx less its progression, ty, tilt), periodic, on this grid.
        pelvis = np.stack([np.interp(self.phase, stride.phase, p, period=1.0) for p in stride.pelvis.T], 1)
        self.pelvis_x, self.pelvis_z, self.pelvis_tilt = pelvis[:, 0], pelvis[:, 1], pelvis[:, 2]
        self.hip_in_pelvis_m, self.floor_m, self.stance_sinkage_m = hip_in_pelvis_m, floor_m, stance_sinkage_m
        self.scale = scale
        ev = stride.events
        self.stance = np.stack(
            [
                self.phase < ev["right_toe_off"],
                (self.phase < ev["left_toe_off"]) | (self.phase >= ev["left_heel_strike"]),
            ],
            1,
        )

    @classmethod
    def subject01(cls, n_phases: int = N_PHASES) -> "StrideKinematics":
        """subject01's walk: its stride read as the fit of model.FOOT_CALIBRATION read it,
        the pelvis straight from the IK samples (a treadmill trial: no progression)."""
        stride = gait.stride_data()
        kin = cls(stride, gait.load_reference_gait(corrected=False), n_phases=n_phases)  # the data as measured
        names, ik = gait.read_mot(constants.GAIT_DIR / gait.IK_FILE)
        t0, t1 = stride.heel_strike_s
        columns = [names.index(c) for c in ("pelvis_tx", "pelvis_ty", "pelvis_tilt")]
        pelvis = interpolate.CubicSpline(ik[:, 0], ik[:, columns], axis=0)(t0 + (t1 - t0) * kin.phase)
        kin.pelvis_x, kin.pelvis_z, kin.pelvis_tilt = pelvis[:, 0], pelvis[:, 1], np.deg2rad(pelvis[:, 2])
        return kin

    def sole_world(self, p: dict):
        """World (x, z) of SOLE_SAMPLES points along each foot's sole: two (n_phases, S) pairs."""
        j = {n: i for i, n in enumerate(gait.JOINT_NAMES)}
        ox, oz = _rot(-self.pelvis_tilt, *self.hip_in_pelvis_m)  # OpenSim tilt + = nose up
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
        return np.stack([z.min(1) for _, z in self.sole_world(p)], 1) - self.floor_m


def residuals(v, kin: StrideKinematics):
    p = dict(zip(PARAMETERS, v))
    low = kin.lowest(p)
    both = kin.stance.all(1)
    r: list[Any]  # arrays and a list
    r = [
        np.where(kin.stance, low + kin.stance_sinkage_m, 0.0).ravel() / FLOOR_SCALE_M,
        np.where(both, low[:, 0] - low[:, 1], 0.0) / DOUBLE_SUPPORT_SCALE_M,
        np.where(~kin.stance, np.minimum(low - SWING_CLEARANCE_M, 0.0), 0.0).ravel() / CLEARANCE_SCALE_M,
        [max(0.0, p["toe"] - p["heel"] - MAX_FOOT_LENGTH_M * kin.scale) / 0.001],
        PRIOR_WEIGHT
        * np.array(
            [(p[k] - _start(k, kin.scale)) / (PRIOR_SCALE[k] * _length_scale(k, kin.scale)) for k in PARAMETERS]
        ),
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


def _length_scale(name: str, scale: float) -> float:
    return 1.0 if name == "sole_pitch" else scale  # an angle does not scale


def _start(name: str, scale: float) -> float:
    return START[name] * _length_scale(name, scale)


def fit(kin: Optional[StrideKinematics] = None) -> dict:
    """The fit (module docstring) of `kin` (default subject01's walk): the parameters, the
    stature they imply (thigh / 0.245) and the foot as fractions of it, the residuals."""
    kin = kin or StrideKinematics.subject01()
    v0 = np.array([_start(k, kin.scale) for k in PARAMETERS])
    scale = np.array([PRIOR_SCALE[k] * _length_scale(k, kin.scale) for k in PARAMETERS])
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
        "fractions_of_stature": foot_fractions(p, stature),
        "double_support_gap_max_m": float(np.abs(low[both, 0] - low[both, 1]).max()),
        "double_support_gap_rms_m": float(np.sqrt(np.mean((low[both, 0] - low[both, 1]) ** 2))),
        "stance_floor_residual_rms_m": float(np.sqrt(np.mean((low[kin.stance] + kin.stance_sinkage_m) ** 2))),
        "swing_clearance_min_m": float(low[~kin.stance].min()),
        "belt_speed_m_per_s": belt,
        "stride_length_m": stride,
        "stride_length_per_stature": stride / stature,
        "period_s": kin.period_s,
        "cost": float(result.cost),
    }


def foot_fractions(p: dict, stature_m: float) -> dict:
    """model.FootCalibration's fields of fitted parameters `p`, as fractions of `stature_m`."""
    return {
        "ankle_height": (p["ankle_height"] - model_lib.ExoDesign().sole_thickness_m) / stature_m,
        "heel_behind_ankle": -p["heel"] / stature_m,
        "toe_ahead_of_ankle": p["toe"] / stature_m,
        "heel_rocker_start": p["heel_rocker_start"] / stature_m,
        "heel_rocker_rise": p["heel_rocker_rise"] / stature_m,
        "toe_rocker_start": p["toe_rocker_start"] / stature_m,
        "toe_rocker_rise": p["toe_rocker_rise"] / stature_m,
        "sole_pitch_rad": p["sole_pitch"],
    }


def fit_subject(
    stride: stride_lib.Stride,
    coords: opensim.Coordinates,
    height_m: float,
    mass_kg: float,
    floor_m: Optional[float] = None,
) -> dict:
    """The fit of an imported stride at a given stature and mass: the generic model's hip
    offset (by the file's knee convention) scaled to the stature, the floor at the force
    plates' surface (0 where the GRF file has no centre of pressure), the sinkage scaled to
    the pair's mass. Adds the Wearer's leg scale (thigh and shank alike) and foot."""
    family = "rajagopal" if coords.knee_flexion_sign > 0 else "gait2392"
    offset, generic_stature = HIP_IN_PELVIS_M[family]
    pair_mass = mass_kg + model_lib.ExoDesign().mass_kg
    kin = StrideKinematics(
        stride,
        gait.fit_series(stride.phase, stride.angles_rad, gait.DEFAULT_HARMONICS),
        hip_in_pelvis_m=tuple(np.asarray(offset) * height_m / generic_stature),
        floor_m=0.0 if floor_m is None else floor_m,
        stance_sinkage_m=STANCE_SINKAGE_M * pair_mass / SINKAGE_PAIR_MASS_KG,
        scale=height_m / SUBJECT01_STATURE_M,
    )
    out = fit(kin)
    out["skeleton_family"] = family
    out["height_m"] = height_m
    out["leg_scale"] = out["parameters_m"]["thigh"] / (model_lib.STATURE_FRACTIONS["thigh"] * height_m)
    out["foot_fractions_of_height"] = foot_fractions(out["parameters_m"], height_m)
    return out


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
