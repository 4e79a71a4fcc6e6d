"""MJCF of the wearer, the exoskeleton and the scene, generated with mujoco.MjSpec.

Everything moves in the sagittal x-z plane (x forward, z up); every hinge turns about the
world y axis. Signs, shared by both models and the reference gait: pitch + = forward lean
(hinge axis +y), hip + = flexion (-y), knee + = flexion (+y), ankle + = dorsiflexion (-y).
Each model's root is the trunk at the hip centre, on slides x and z and the pitch hinge.
Each thigh/shank/foot frame has its origin at its proximal joint, +z along the long axis
towards it and +x forward; the HEI components are taken on these axes (F_n along +x, F_t
along +z; the back's F_S along the exo trunk's +x, F_V along its +z). Wearer: stature
fractions (Drillis & Contini, via Winter) and de Leva (1996) segment parameters,
`models/anthropometry/`; only its segment masses and centres of mass enter the hybrid
dynamics. Exoskeleton: `ExoDesign`, the one place for its masses and dimensions.
`--stature M --mass KG --out DIR` writes human.xml, exo.xml and scene.xml (models/).
"""

import argparse
import csv
import dataclasses
import pathlib
import sys
from typing import Optional

from lehpa_mjx.infra import runtime

if __name__ == "__main__":  # before jax and mujoco load: their flags, GL backend and logging
    runtime.configure()

import mujoco
import numpy as np

from lehpa_mjx.infra import cli
from lehpa_mjx.sim import constants

ANTHROPOMETRY_CSV = constants.MODELS_DIR / "anthropometry" / "deleva1996_male.csv"

# Segment lengths and heights as fractions of stature H. Thigh and shank: Drillis
# & Contini, as tabulated by Winter (Biomechanics and Motor Control of Human
# Movement); the foot: calibrated to subject01's walk (`FOOT_CALIBRATION`).
STATURE_FRACTIONS = {
    "thigh": 0.245,
    "shank": 0.246,
    "hip_height": 0.530,
    "shoulder_height": 0.818,
    "foot_width": 0.055,
    "upper_arm": 0.186,
    "forearm": 0.146,
    "hand": 0.108,
}


@dataclasses.dataclass(frozen=True)
class FootCalibration:
    """Foot and sole geometry as fractions of stature, fitted to the reference gait
    (`python -m lehpa_mjx.sim.calibrate`): with subject01's joint angles and measured
    pelvis trajectory, the stance foot's lowest sole point stays on the floor and
    both feet's do in double support. The fit's subject stature is its thigh length
    / 0.245; every wearer is scaled from it by stature."""

    ankle_height: float = 0.02683  # human ankle centre above the human sole
    heel_behind_ankle: float = 0.03692  # heel end of the sole
    toe_ahead_of_ankle: float = 0.11581  # toe end of the sole (the exo plate runs heel to toe)
    heel_rocker_start: float = -0.03652  # the sole rises behind this point (x, ankle at 0) ...
    heel_rocker_rise: float = 0.00027  # ... parabolically, by this much at the heel end
    toe_rocker_start: float = -0.00712  # the sole rises ahead of this point ...
    toe_rocker_rise: float = 0.01092  # ... by this much at the toe end (a shoe's toe spring)
    sole_pitch_rad: float = 0.01466  # the sole is turned toes-up by this about the ankle (not scaled)

    @property
    def foot_length(self) -> float:
        return self.heel_behind_ankle + self.toe_ahead_of_ankle


FOOT_CALIBRATION = FootCalibration()
# The toe HEI attachment at the metatarsal heads (the ball of the foot), 0.72 of
# the foot length from the heel.
BALL_FRACTION = 0.72
HUMAN_HIP_HALF_WIDTH_FRACTION = 0.05  # of stature, lateral offset of each hip (visual)
NATIVE_CONTACT_RADIUS_M = 0.005  # sphere at each contact point, bottom on the sole
NATIVE_CONTACT_SOLREF = (0.01, 1.0)  # MuJoCo soft contact: 10 ms time constant, critically damped

_HINGE_AXIS = {  # see the module docstring
    "pitch": (0.0, 1.0, 0.0),
    "hip": (0.0, -1.0, 0.0),
    "knee": (0.0, 1.0, 0.0),
    "ankle": (0.0, -1.0, 0.0),
}


@dataclasses.dataclass(frozen=True)
class Wearer:
    """The human: stature and body mass (default GB 10000-1988 P50 male), the thigh's
    and shank's lengths relative to the stature fractions (1 = Drillis & Contini's), the
    foot's geometry and the stride as fractions of stature (default subject01's, as
    calibrated; an imported subject has its own, lehpa_mjx.sim.subject)."""

    stature_m: float = constants.DEFAULT_STATURE_M
    body_mass_kg: float = constants.DEFAULT_BODY_MASS_KG
    thigh_scale: float = 1.0
    shank_scale: float = 1.0
    foot: FootCalibration = FOOT_CALIBRATION
    stride_length_per_stature: float = constants.STRIDE_LENGTH_PER_STATURE

    def __post_init__(self):
        if not 1.2 <= self.stature_m <= 2.2:
            raise ValueError(f"stature_m={self.stature_m} outside [1.2, 2.2] m")
        if not 30.0 <= self.body_mass_kg <= 150.0:
            raise ValueError(f"body_mass_kg={self.body_mass_kg} outside [30, 150] kg")
        for name in ("thigh_scale", "shank_scale"):
            if not 0.8 <= getattr(self, name) <= 1.2:
                raise ValueError(f"{name}={getattr(self, name)} outside [0.8, 1.2]")
        if not 0.4 <= self.stride_length_per_stature <= 1.2:
            raise ValueError(f"stride_length_per_stature={self.stride_length_per_stature} outside [0.4, 1.2]")
        if not isinstance(self.foot, FootCalibration):
            raise ValueError(f"foot must be a FootCalibration, got {type(self.foot).__name__}")

    def length(self, name: str) -> float:
        """A segment length (STATURE_FRACTIONS, the thigh and shank times their scales)
        or foot dimension (FootCalibration), m."""
        if name in STATURE_FRACTIONS:
            scale = {"thigh": self.thigh_scale, "shank": self.shank_scale}.get(name, 1.0)
            return STATURE_FRACTIONS[name] * self.stature_m * scale
        return getattr(self.foot, name) * self.stature_m

    @property
    def stride_length_m(self) -> float:
        """Stride of the reference gait on this wearer: its subject's, scaled by stature."""
        return self.stride_length_per_stature * self.stature_m


@dataclasses.dataclass(frozen=True)
class ExoDesign:
    """Masses and dimensions of the exoskeleton (the paper's CAD values are not
    published; these are plausible values for a load-carrying LEHPA).

    Thigh and shank lengths always match the wearer's; positions are in the
    trunk frame at the hip centre (x forward, z up).
    """

    # Backboard, waist, payload, control unit and battery as one body.
    trunk_mass_kg: float = 30.0
    trunk_com_m: tuple = (-0.08, 0.20)  # payload close behind the wearer's back
    trunk_radius_of_gyration_m: float = 0.20
    thigh_mass_kg: float = 3.0
    shank_mass_kg: float = 2.5
    foot_mass_kg: float = 1.5
    link_com_fraction: float = 0.5  # thigh/shank centre of mass, from the proximal joint
    link_radius_of_gyration_fraction: float = 0.3  # of link length
    sole_thickness_m: float = 0.01  # exo foot plate under the wearer's sole
    back_cuff_m: tuple = (-0.12, 0.25)  # back interface on the wearer's back
    thigh_cuff_fraction: float = 0.5  # of thigh length below the hip
    shank_cuff_fraction: float = 0.5  # of shank length below the knee
    # Contact points along the sole, heel to toe, denser at the rocker ends; the ground law's
    # two rows (left and right edge of the sole) stand at the same x and z in this
    # planar model, so each site carries both rows' points (physics scales its
    # force by `contact_rows`). The sole's shape is the wearer's (Wearer.foot).
    contact_points_per_foot: int = 10
    contact_rows: int = 2
    hip_torque_limit_nm: float = 150.0
    knee_torque_limit_nm: float = 150.0
    lateral_offset_m: float = 0.06  # exo legs outside the wearer's legs (visual only)

    @property
    def mass_kg(self) -> float:
        return self.trunk_mass_kg + 2 * (self.thigh_mass_kg + self.shank_mass_kg + self.foot_mass_kg)


def load_deleva() -> dict:
    """de Leva (1996) male table: name -> dict(mass, com, rg_sag) fractions."""
    with open(ANTHROPOMETRY_CSV, newline="") as f:
        rows = {r["Segment"]: r for r in csv.DictReader(f)}
    return {
        name: {"mass": float(r["Mass"]), "com": float(r["CM Long"]), "rg": float(r["Rg Sag"])}
        for name, r in rows.items()
    }


def _point_mass_inertia(parts):
    """Combine (mass, (x, z), own sagittal inertia) parts: mass, CoM, inertia about CoM."""
    mass = sum(p[0] for p in parts)
    com = sum(p[0] * np.asarray(p[1]) for p in parts) / mass
    inertia = sum(p[2] + p[0] * float(np.sum((np.asarray(p[1]) - com) ** 2)) for p in parts)
    return mass, com, inertia


def human_segments(wearer: Wearer) -> dict:
    """Mass (kg), CoM (x, z in the body frame, m) and sagittal inertia (kg m^2) of
    the human's trunk (head-arms-trunk with pelvis), thigh, shank and foot."""
    table = load_deleva()
    h, m = wearer.stature_m, wearer.body_mass_kg
    hip_z = wearer.length("hip_height")
    shoulder_z = wearer.length("shoulder_height")

    def part(name, top_z, length, x=0.0):
        """A segment hanging down from top_z (CoM fraction measured from the top)."""
        p = table[name]
        mass = p["mass"] * m
        z = top_z - p["com"] * length - hip_z
        return mass, (x, z), mass * (p["rg"] * length) ** 2

    neck_head = h - shoulder_z  # vertex to cervicale
    trunk_len = shoulder_z - hip_z  # cervicale to mid-hip
    elbow_z = shoulder_z - wearer.length("upper_arm")
    wrist_z = elbow_z - wearer.length("forearm")
    hat_parts = [
        part("Head 2", h, neck_head),  # VERT-CERV
        part("Trunk 2", shoulder_z, trunk_len),  # CERV-MIDH
    ] + 2 * [
        part("Upper arm", shoulder_z, wearer.length("upper_arm")),
        part("Forearm", elbow_z, wearer.length("forearm")),
        part("Hand", wrist_z, wearer.length("hand")),
    ]
    trunk = _point_mass_inertia(hat_parts)

    def limb(name, length):
        p = table[name]
        mass = p["mass"] * m
        return mass, np.array([0.0, -p["com"] * length]), mass * (p["rg"] * length) ** 2

    foot_len = wearer.length("foot_length")
    ankle_h = wearer.length("ankle_height")
    foot = table["Foot"]
    foot_mass = foot["mass"] * m
    foot_com = np.array([foot["com"] * foot_len - wearer.length("heel_behind_ankle"), -0.5 * ankle_h])
    return {
        "trunk": trunk,
        "thigh": limb("Thigh", wearer.length("thigh")),
        "shank": limb("Shank", wearer.length("shank")),
        "foot": (foot_mass, foot_com, foot_mass * (foot["rg"] * foot_len) ** 2),
    }


def sole_profile(wearer: Wearer, exo: "ExoDesign", x) -> np.ndarray:
    """Height of the exo sole's underside at x (foot frame before the sole pitch, m):
    flat at the plate's underside, rising parabolically at the heel and toe ends."""
    c, h = wearer.foot, wearer.stature_m
    heel, toe = -c.heel_behind_ankle * h, c.toe_ahead_of_ankle * h
    heel_start, toe_start = c.heel_rocker_start * h, c.toe_rocker_start * h
    rise = (
        c.heel_rocker_rise * h * np.clip((heel_start - x) / (heel_start - heel), 0, None) ** 2
        + c.toe_rocker_rise * h * np.clip((x - toe_start) / (toe - toe_start), 0, None) ** 2
    )
    return -wearer.length("ankle_height") - exo.sole_thickness_m + rise


def sole_points(wearer: Wearer, exo: "ExoDesign", n: Optional[int] = None) -> np.ndarray:
    """The exo foot's contact points in its body frame, (n, 2) x, z, heel to toe:
    cosine-spaced (denser at the rocker ends), on `sole_profile`, turned by the sole pitch."""
    n = n or exo.contact_points_per_foot
    heel, toe = -wearer.length("heel_behind_ankle"), wearer.length("toe_ahead_of_ankle")
    x = heel + (toe - heel) * 0.5 * (1 - np.cos(np.pi * np.arange(n) / (n - 1)))
    z = sole_profile(wearer, exo, x)
    # Toes-up by the sole pitch: a rotation of -pitch about +y (+ turns +z towards +x).
    c, s = np.cos(-wearer.foot.sole_pitch_rad), np.sin(-wearer.foot.sole_pitch_rad)
    return np.stack([c * x + s * z, -s * x + c * z], axis=1)


def _xz(x, z, y=0.0):
    return [float(x), float(y), float(z)]


def _set_inertial(body, mass, com_xz, inertia_yy):
    body.mass = float(mass)
    body.ipos = _xz(*com_xz)
    # Planar model: only the y-axis inertia acts; the others are kept positive.
    body.inertia = [float(inertia_yy), float(inertia_yy), float(inertia_yy)]
    body.explicitinertial = True


def _add_visual(body, rgba, **kwargs):
    """A geom that never collides and carries no mass (inertias are explicit)."""
    return body.add_geom(contype=0, conaffinity=0, group=1, rgba=rgba, mass=0, **kwargs)


def _add_root(body, prefix):
    body.add_joint(name=f"{prefix}_root_x", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[1, 0, 0])
    body.add_joint(name=f"{prefix}_root_z", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 0, 1])
    body.add_joint(name=f"{prefix}_pitch", type=mujoco.mjtJoint.mjJNT_HINGE, axis=list(_HINGE_AXIS["pitch"]))


def _hinge(body, prefix, kind, side):
    body.add_joint(name=f"{prefix}_{kind}_{side}", type=mujoco.mjtJoint.mjJNT_HINGE, axis=list(_HINGE_AXIS[kind]))


def standing_hip_height(wearer: Wearer, exo: ExoDesign) -> float:
    """Hip-centre height when the exo sole's lowest point touches the floor with all joints at zero."""
    return wearer.length("thigh") + wearer.length("shank") - sole_points(wearer, exo)[:, 1].min()


def _add_human(parent, wearer: Wearer, exo: ExoDesign):
    seg = human_segments(wearer)
    thigh, shank = wearer.length("thigh"), wearer.length("shank")
    foot_len, ankle_h = wearer.length("foot_length"), wearer.length("ankle_height")
    heel_x = -wearer.length("heel_behind_ankle")
    skin = [0.85, 0.65, 0.55, 0.6]
    trunk = parent.add_body(name="human_trunk", pos=_xz(0, standing_hip_height(wearer, exo)))
    _add_root(trunk, "human")
    _set_inertial(trunk, *seg["trunk"])
    trunk_len = wearer.length("shoulder_height") - wearer.length("hip_height")
    _add_visual(
        trunk, skin, type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.09, 0, 0], fromto=[0, 0, 0.05, 0, 0, trunk_len]
    )
    _add_visual(trunk, skin, type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.1, 0, 0], pos=_xz(0, trunk_len + 0.13))
    trunk.add_site(name="human_back", pos=_xz(*exo.back_cuff_m), size=[0.015, 0, 0])
    for side, sign in (("r", -1.0), ("l", 1.0)):
        y = sign * HUMAN_HIP_HALF_WIDTH_FRACTION * wearer.stature_m
        th = trunk.add_body(name=f"human_thigh_{side}", pos=[0, y, 0])
        _hinge(th, "human", "hip", side)
        _set_inertial(th, *seg["thigh"])
        _add_visual(th, skin, type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.06, 0, 0], fromto=[0, 0, 0, 0, 0, -thigh])
        th.add_site(name=f"human_thigh_{side}", pos=_xz(0, -exo.thigh_cuff_fraction * thigh), size=[0.015, 0, 0])
        sh = th.add_body(name=f"human_shank_{side}", pos=_xz(0, -thigh))
        _hinge(sh, "human", "knee", side)
        _set_inertial(sh, *seg["shank"])
        _add_visual(sh, skin, type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.045, 0, 0], fromto=[0, 0, 0, 0, 0, -shank])
        sh.add_site(name=f"human_shank_{side}", pos=_xz(0, -exo.shank_cuff_fraction * shank), size=[0.015, 0, 0])
        ft = sh.add_body(name=f"human_foot_{side}", pos=_xz(0, -shank))
        _hinge(ft, "human", "ankle", side)
        _set_inertial(ft, *seg["foot"])
        _add_visual(
            ft,
            skin,
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[foot_len / 2, 0.04, ankle_h / 2],
            pos=_xz(heel_x + foot_len / 2, -ankle_h / 2),
        )
        ft.add_site(name=f"human_heel_{side}", pos=_xz(heel_x, -ankle_h), size=[0.012, 0, 0])
        ft.add_site(name=f"human_toe_{side}", pos=_xz(heel_x + BALL_FRACTION * foot_len, -ankle_h), size=[0.012, 0, 0])
    return trunk


def _add_exo(parent, wearer: Wearer, exo: ExoDesign):
    thigh, shank = wearer.length("thigh"), wearer.length("shank")
    foot_len, ankle_h = wearer.length("foot_length"), wearer.length("ankle_height")
    foot_w = wearer.length("foot_width")
    heel_x = -wearer.length("heel_behind_ankle")
    sole_z = -ankle_h - exo.sole_thickness_m
    metal = [0.3, 0.35, 0.45, 1.0]
    trunk = parent.add_body(name="exo_trunk", pos=_xz(0, standing_hip_height(wearer, exo)))
    _add_root(trunk, "exo")
    _set_inertial(trunk, exo.trunk_mass_kg, exo.trunk_com_m, exo.trunk_mass_kg * exo.trunk_radius_of_gyration_m**2)
    _add_visual(
        trunk,
        metal,
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[0.08, 0.16, 0.2],
        pos=_xz(exo.trunk_com_m[0] - 0.1, exo.trunk_com_m[1]),
    )
    trunk.add_site(name="exo_back", pos=_xz(*exo.back_cuff_m), size=[0.02, 0, 0], rgba=[1, 0.2, 0.2, 1])
    hip_y = HUMAN_HIP_HALF_WIDTH_FRACTION * wearer.stature_m + exo.lateral_offset_m
    _add_visual(trunk, metal, type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.02, 0, 0], fromto=[0, -hip_y, 0, 0, hip_y, 0])
    for side, sign in (("r", -1.0), ("l", 1.0)):

        def link(parent, segment, joint, pos, length, mass, cuff_fraction):
            """A thigh or shank: hinge at its top, a rod's inertia, the cuff site."""
            body = parent.add_body(name=f"exo_{segment}_{side}", pos=pos)
            _hinge(body, "exo", joint, side)
            _set_inertial(
                body,
                mass,
                (0, -exo.link_com_fraction * length),
                mass * (exo.link_radius_of_gyration_fraction * length) ** 2,
            )
            _add_visual(
                body, metal, type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.02, 0, 0], fromto=[0, 0, 0, 0, 0, -length]
            )
            body.add_site(
                name=f"exo_{segment}_{side}",
                pos=_xz(0, -cuff_fraction * length, -sign * exo.lateral_offset_m),
                size=[0.02, 0, 0],
                rgba=[1, 0.2, 0.2, 1],
            )
            return body

        th = link(trunk, "thigh", "hip", [0, sign * hip_y, 0], thigh, exo.thigh_mass_kg, exo.thigh_cuff_fraction)
        sh = link(th, "shank", "knee", _xz(0, -thigh), shank, exo.shank_mass_kg, exo.shank_cuff_fraction)
        ft = sh.add_body(name=f"exo_foot_{side}", pos=_xz(0, -shank))
        _hinge(ft, "exo", "ankle", side)
        foot_inertia = exo.foot_mass_kg * foot_len**2 / 12
        _set_inertial(
            ft, exo.foot_mass_kg, (heel_x + 0.5 * foot_len, sole_z + 0.5 * exo.sole_thickness_m), foot_inertia
        )
        # The plate sits under the wearer's foot, centred on the exo leg's plane.
        _add_visual(
            ft,
            metal,
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[foot_len / 2, foot_w / 2 + exo.lateral_offset_m / 2, exo.sole_thickness_m / 2],
            pos=_xz(heel_x + foot_len / 2, sole_z + exo.sole_thickness_m / 2, -sign * exo.lateral_offset_m / 2),
        )
        ft.add_site(
            name=f"exo_heel_{side}",
            pos=_xz(heel_x, -ankle_h, -sign * exo.lateral_offset_m),
            size=[0.012, 0, 0],
            rgba=[1, 0.2, 0.2, 1],
        )
        ft.add_site(
            name=f"exo_toe_{side}",
            pos=_xz(heel_x + BALL_FRACTION * foot_len, -ankle_h, -sign * exo.lateral_offset_m),
            size=[0.012, 0, 0],
            rgba=[1, 0.2, 0.2, 1],
        )
        for k, (x, z) in enumerate(sole_points(wearer, exo)):
            name = f"exo_contact_{side}_{k}"
            pos = _xz(x, z, -sign * exo.lateral_offset_m)
            ft.add_site(name=name, pos=pos, size=[0.006, 0, 0], rgba=[0.1, 0.8, 0.1, 1])
            # Collides only when MuJoCo's native contact is selected (the default
            # penalty path disables the constraint solver). MuJoCo's soft contact
            # is acceleration-level: solref is (time constant, damping ratio), not
            # the penalty law's N/m per point (see physics.PhysicsConfig).
            ft.add_geom(
                name=name,
                type=mujoco.mjtGeom.mjGEOM_SPHERE,
                size=[NATIVE_CONTACT_RADIUS_M, 0, 0],
                pos=[pos[0], pos[1], pos[2] + NATIVE_CONTACT_RADIUS_M],
                contype=1,
                conaffinity=0,
                condim=3,
                mass=0,
                group=3,
                friction=[constants.FRICTION_STATIC, 0.005, 0.0001],
                solref=list(NATIVE_CONTACT_SOLREF),
            )
    return trunk


def _add_actuators(spec, exo: ExoDesign):
    """Motors on the exo hips and knees, in constants.ACTION_JOINTS order."""
    for name in constants.ACTION_JOINTS:
        limit = exo.hip_torque_limit_nm if name.startswith("hip") else exo.knee_torque_limit_nm
        spec.add_actuator(
            name=f"exo_{name}",
            target=f"exo_{name}",
            trntype=mujoco.mjtTrn.mjTRN_JOINT,
            gear=[1, 0, 0, 0, 0, 0],
            ctrllimited=True,
            ctrlrange=[-limit, limit],
        )


def _new_spec(name: str):
    spec = mujoco.MjSpec()
    spec.modelname = name
    spec.compiler.degree = False
    spec.option.timestep = constants.PHYSICS_DT_S
    spec.option.gravity = [0, 0, -constants.GRAVITY_M_PER_S2]
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_EULER
    return spec


def _add_floor(spec):
    spec.worldbody.add_geom(
        name="floor",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[0, 0, 0.05],
        contype=0,
        conaffinity=1,
        rgba=[0.8, 0.8, 0.8, 1],
    )
    spec.worldbody.add_light(name="sun", pos=[0, -1, 3], dir=[0, 0.3, -1], type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL)


def human_spec(wearer: Wearer = Wearer(), exo: ExoDesign = ExoDesign()) -> mujoco.MjSpec:
    spec = _new_spec("human")
    _add_human(spec.worldbody, wearer, exo)
    return spec


def exo_spec(wearer: Wearer = Wearer(), exo: ExoDesign = ExoDesign()) -> mujoco.MjSpec:
    """The exoskeleton and the floor: the model MJX simulates."""
    spec = _new_spec("exo")
    _add_floor(spec)
    _add_exo(spec.worldbody, wearer, exo)
    _add_actuators(spec, exo)
    return spec


def scene_spec(wearer: Wearer = Wearer(), exo: ExoDesign = ExoDesign()) -> mujoco.MjSpec:
    """Human, exoskeleton and floor together, for viewing."""
    spec = _new_spec("lehpa_scene")
    _add_floor(spec)
    _add_human(spec.worldbody, wearer, exo)
    _add_exo(spec.worldbody, wearer, exo)
    _add_actuators(spec, exo)
    spec.worldbody.add_camera(
        name="side", pos=[0, -3.2, 1.0], xyaxes=[1, 0, 0, 0, 0, 1], mode=mujoco.mjtCamLight.mjCAMLIGHT_TRACKCOM
    )
    return spec


def write_models(out_dir: pathlib.Path, wearer: Wearer = Wearer(), exo: ExoDesign = ExoDesign()) -> dict:
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {}
    for name, make in (("human", human_spec), ("exo", exo_spec), ("scene", scene_spec)):
        spec = make(wearer, exo)
        spec.compile()
        path = out_dir / f"{name}.xml"
        header = (
            f"<!-- Generated by `python -m lehpa_mjx.sim.model` for stature {wearer.stature_m} m, "
            f"body mass {wearer.body_mass_kg} kg. Do not edit by hand. -->\n"
        )
        path.write_text(header + spec.to_xml())
        paths[name] = path
    return paths


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--stature", type=float, default=constants.DEFAULT_STATURE_M, help="m")
    parser.add_argument("--mass", type=float, default=constants.DEFAULT_BODY_MASS_KG, help="kg")
    parser.add_argument(
        "--out",
        type=pathlib.Path,
        default=constants.RUNS_DIR / "models",
        help="default runs/models; --out models replaces the committed MJCF",
    )
    cli.add_verbose(parser)
    args = parser.parse_args(argv)
    for name, path in write_models(args.out, Wearer(args.stature, args.mass)).items():
        print(f"wrote {path}")


if __name__ == "__main__":
    sys.exit(cli.run(main))
