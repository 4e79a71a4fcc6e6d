"""Every number of the paper and of the design (docs/design.md), in one place.

Paper: "End-to-End High-Level Control of Lower-Limb Exoskeleton for Human
Performance Augmentation Based on Deep Reinforcement Learning", IEEE Access
2023, doi 10.1109/ACCESS.2023.3317183. Table numbers below are the paper's.
"""

import math
import pathlib
import re

from lehpa_mjx.infra import paths

# --- files (lehpa_mjx.infra.paths) ---------------------------------------------
SIM_DIR = pathlib.Path(__file__).resolve().parent
PACKAGE_DIR = paths.PACKAGE_DIR
REPO_DIR = paths.REPO_DIR
IN_CHECKOUT = paths.IN_CHECKOUT
MODELS_DIR = paths.MODELS_DIR
CONFIGS_DIR = paths.CONFIGS_DIR
GAIT_DIR = MODELS_DIR / "gait"
SCENE_XML = MODELS_DIR / "scene.xml"
HUMAN_XML = MODELS_DIR / "human.xml"
EXO_XML = MODELS_DIR / "exo.xml"
# Delta measured on this model (the "measured" alternative of docs/design.md): a copy of
# passive.json's `delta_measured` (`python -m lehpa_mjx.sim.passive --out DIR` writes both).
DELTA_MEASURED_JSON = MODELS_DIR / "delta_measured.json"
RESULTS_DIR = paths.RESULTS_DIR
RUNS_DIR = paths.RUNS_DIR

# --- default wearer: GB 10000-1988 P50 Chinese adult male --------------------
DEFAULT_STATURE_M = 1.678
DEFAULT_BODY_MASS_KG = 59.0

GRAVITY_M_PER_S2 = 9.81

# --- timing (paper section III.C) ------------------------------------------
PHYSICS_DT_S = 0.5e-3  # 2 kHz simulation and joint PD
POLICY_DT_S = 0.040  # 25 Hz policy
SUBSTEPS_PER_POLICY_STEP = 80  # POLICY_DT_S / PHYSICS_DT_S
EPISODE_HORIZON_S = 5.0

# --- gait and walking speed (docs/design.md) -----------------------------------
# Walking speed = stride length / period: the reference stride is stretched in
# time, its length fixed. Subject01's stride, 1.45 m on the treadmill (the belt
# speed under the stance foot x the 1.234 s stride), over the stature of the
# calibrated model of that subject (1.886 m, `python -m lehpa_mjx.sim.calibrate`);
# each wearer's stride is this times stature (model.Wearer.stride_length_m).
STRIDE_LENGTH_PER_STATURE = 0.7675
DEFAULT_STRIDE_LENGTH_M = STRIDE_LENGTH_PER_STATURE * DEFAULT_STATURE_M  # 1.288 m
# (The paper's period range [0.696, 1.392] s and its label 2.8 km/h x 1.392 s / T
# belong to its own subject, stride about 1.08 m.)


def speed_kmh_from_period(period_s, stride_length_m=DEFAULT_STRIDE_LENGTH_M):
    """Walking speed of a gait cycle stretched to `period_s`: stride length / T, km/h."""
    return 3.6 * stride_length_m / period_s


def period_from_speed_kmh(speed_kmh, stride_length_m=DEFAULT_STRIDE_LENGTH_M):
    """Inverse of `speed_kmh_from_period`, s."""
    return 3.6 * stride_length_m / speed_kmh


# --- early termination (paper section III.C) -------------------------------
MAX_ABS_EXO_PITCH_RAD = math.pi / 9
MAX_BACK_VERTICAL_GAP_M = 0.3

# --- HEI models (paper Table 2 and section III.A.3) --------------------------
BACK_TORSION_STIFFNESS_NM_PER_RAD = 20.0
BACK_TORSION_DAMPING_NMS_PER_RAD = 0.5
BACK_STIFFNESS_N_PER_M = 4e3
BACK_DAMPING_NS_PER_M = 4e2
THIGH_STIFFNESS_N_PER_M = 1e4
THIGH_DAMPING_NS_PER_M = 5e2
SHANK_STIFFNESS_N_PER_M = 1e4
SHANK_DAMPING_NS_PER_M = 5e2
FOOT_STIFFNESS_N_PER_M = 5e5  # heel and toe alike
FOOT_DAMPING_NS_PER_M = 5e2

# --- ground (paper section III.A.4) ----------------------------------------
GROUND_STIFFNESS_N_PER_M = 2e4  # per contact point
GROUND_DAMPING_NS_PER_M = 4e2  # per contact point
# Hunt-Crossley normal law (docs/design.md, Ground: no force step at touchdown): the damping
# grows with penetration d, lambda d, and equals the paper's 4e2 N s/m at 1 cm,
# about a loaded point's penetration in single stance.
GROUND_HC_REFERENCE_PENETRATION_M = 0.01
GROUND_HC_DAMPING_NS_PER_M2 = GROUND_DAMPING_NS_PER_M / GROUND_HC_REFERENCE_PENETRATION_M
FRICTION_STATIC = 0.9
FRICTION_DYNAMIC = 0.7

# --- exoskeleton knee stop (not in the paper) --------------------------------
# A one-sided stop just past the wearer's reference range: subject01's knee
# reaches 5.2 deg of hyperextension (OpenSim knee_angle +5.2), so a stop at 0
# would load the shank cuff in every stance. Torque k e + lambda e e', e the
# angle past the stop, continuous at contact.
EXO_KNEE_STOP_RAD = math.radians(-6.0)
EXO_KNEE_STOP_STIFFNESS_NM_PER_RAD = 1000.0
EXO_KNEE_STOP_DAMPING_NMS_PER_RAD2 = 150.0

# --- action (paper section II.A) -------------------------------------------
ACTION_SCALE_RAD = math.pi / 10  # largest angle increment per policy step

# --- the 11 HEI components of the state (paper Table 1, Fig. 3) -------------
HEI_COMPONENTS = (
    "T_pitch",
    "F_S",
    "F_V",
    "F_nRT",
    "F_tRT",
    "F_nRS",
    "F_tRS",
    "F_nLT",
    "F_tLT",
    "F_nLS",
    "F_tLS",
)
HEI_UNITS = ("N m",) + ("N",) * 10

# --- reward (paper Eq. (3)-(4), Table 3) -------------------------------------
# Interfaces i = 1..5: back, right thigh, right shank, left thigh, left shank.
REWARD_INTERFACES = ("back", "right_thigh", "right_shank", "left_thigh", "left_shank")
REWARD_WEIGHTS = (0.4, 0.15, 0.15, 0.15, 0.15)  # w_i
# Components of each interface, as indices into HEI_COMPONENTS.
REWARD_COMPONENTS = ((0, 1, 2), (3, 4), (5, 6), (7, 8), (9, 10))
# Exponent weights k_ij, one per HEI component (Table 3).
REWARD_EXPONENT_WEIGHTS = (0.5, 0.25, 0.25, 0.75, 0.25, 0.75, 0.25, 0.75, 0.25, 0.75, 0.25)
# The paper's normalisation terms Delta_ij (Table 3): the named alternative
# "paper" to Delta measured on this model ("measured", 0.9 x passive max).
PAPER_DELTA = (4.5, 250.0, 300.0, 150.0, 50.0, 60.0, 6.0, 150.0, 50.0, 60.0, 6.0)
DELTA_FRACTION_OF_PASSIVE_MAX = 0.9

# --- evaluation (paper section IV, Eq. (6)-(10)) ----------------------------
EVAL_SPEEDS_KMH = (2.8, 3.5, 4.2, 4.9, 5.6)
# Training covers the sweep's periods (default wearer), 5 % wider on each side.
PERIOD_MIN_S = 0.95 * 3.6 * DEFAULT_STRIDE_LENGTH_M / max(EVAL_SPEEDS_KMH)  # 0.78 s
PERIOD_MAX_S = 1.05 * 3.6 * DEFAULT_STRIDE_LENGTH_M / min(EVAL_SPEEDS_KMH)  # 1.73 s
EVAL_SPEED_WEIGHTS = (0.15, 0.25, 0.3, 0.2, 0.1)  # mu, Eq. (8)
EVAL_CYCLES = 5
PAPER_GLOBAL_RATIO = 0.65
# Paper Table 4: lambda at the five speeds, then the weighted average.
PAPER_TABLE4 = {
    "T_pitch": (0.40, 0.28, 0.24, 0.42, 0.51, 0.33),
    "F_S": (0.58, 0.57, 0.66, 0.68, 0.60, 0.62),
    "F_V": (0.41, 0.29, 0.19, 0.32, 0.44, 0.30),
    "F_nRT": (0.63, 0.51, 0.44, 0.66, 0.76, 0.56),
    "F_tRT": (0.67, 0.53, 0.45, 0.48, 0.60, 0.52),
    "F_nRS": (1.32, 1.35, 1.03, 0.91, 0.95, 1.12),
    "F_tRS": (1.11, 0.98, 0.89, 1.00, 1.14, 0.99),
}

# --- observation (paper section II.A): 14 exo signals + 11 HEI --------------
EXO_SIGNALS = (
    "exo_pitch",
    "exo_pitch_rate",
    "hip_r",
    "hip_r_rate",
    "knee_r",
    "knee_r_rate",
    "ankle_r",
    "ankle_r_rate",
    "hip_l",
    "hip_l_rate",
    "knee_l",
    "knee_l_rate",
    "ankle_l",
    "ankle_l_rate",
)
EXO_SIGNAL_UNITS = ("rad", "rad/s") * 7
OBSERVATION_NAMES = EXO_SIGNALS + HEI_COMPONENTS
OBSERVATION_UNITS = EXO_SIGNAL_UNITS + HEI_UNITS
ACTION_JOINTS = ("hip_r", "knee_r", "hip_l", "knee_l")


# --- left-right mirror: the legs walk the same stride half a cycle apart ------
def mirrored_name(name: str) -> str:
    """The other leg's signal of the same kind (hip_r_rate <-> hip_l_rate, F_nRT <->
    F_nLT); the trunk's and the back's signals are their own mirror images."""
    hei = re.fullmatch(r"(F_[nt])([RL])([TS])(.*)", name)
    if hei:
        return hei[1] + {"R": "L", "L": "R"}[hei[2]] + hei[3] + hei[4]
    return "_".join({"r": "l", "l": "r"}.get(part, part) for part in name.split("_"))


def mirror_index(names) -> tuple[int, ...]:
    """i -> the index of names[i]'s mirror image: x[mirror_index(names)] is x mirrored."""
    names = tuple(names)
    return tuple(names.index(mirrored_name(n)) for n in names)


MIRROR_ACTION_INDEX = mirror_index(ACTION_JOINTS)


def observation_layout(history: int = 1, previous_action: bool = False):
    """(names, units) of an observation: the 25 signals of this step, then those of
    `history - 1` earlier steps (suffix _t-k, k policy steps ago), then with
    `previous_action` the last action (prefix action_, rad)."""
    names = list(OBSERVATION_NAMES)
    units = list(OBSERVATION_UNITS)
    for k in range(1, history):
        names += [f"{n}_t-{k}" for n in OBSERVATION_NAMES]
        units += list(OBSERVATION_UNITS)
    if previous_action:
        names += [f"action_{j}" for j in ACTION_JOINTS]
        units += ["rad"] * len(ACTION_JOINTS)
    return tuple(names), tuple(units)


# --- model names (MJCF generated by lehpa_mjx.sim.model) -------------------------
SIDES = ("r", "l")
# HEI spring-damper attachments, one site on each of the human and the exo:
# "human_<name>" and "exo_<name>".
HEI_SITES = ("back", "thigh_r", "shank_r", "thigh_l", "shank_l", "heel_r", "toe_r", "heel_l", "toe_l")
