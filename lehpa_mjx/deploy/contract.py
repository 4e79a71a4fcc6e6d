"""contract.json and CONTRACT.md: the interface of an exported policy, for a firmware engineer.

Everything a controller needs and nothing Python-specific: every observation (name,
unit, sign convention, sensor frame, position) and the history layout; the policy
rate and deadline; each action's joint, unit and limits; the low-level law between
two policy steps (target = increment + measured angle, the target's interpolation
and low-pass with their parameters, joint PD, the torque clip, its 2 kHz rate); what
to do on a non-finite input; the subject and exoskeleton the policy was trained for.
Written from policy.json alone (its training config gives the env's choices);
CONTRACT.md is contract.json in prose and tables. `LowLevelLaw` runs the law as
the contract states it (lehpa_mjx.sim2sim drives C MuJoCo with it).
"""

import dataclasses
import json
import math
import re
from typing import Any, Mapping, Optional

import numpy as np

from lehpa_mjx import env as env_lib
from lehpa_mjx.sim import constants, model as model_lib

CONTRACT_NAME = "contract.json"
MARKDOWN_NAME = "CONTRACT.md"
CONTRACT_FORMAT = "lehpa_mjx.contract"
CONTRACT_FORMAT_VERSION = 1
DEFAULT_SUBJECT = "subject01"  # the bundled gait (models/gait) where the manifest names none

# Frames: everything moves in the sagittal plane; x forward, z up, y to the wearer's left;
# a positive rotation about +y turns +z towards +x (a forward pitch).
SEGMENT_FRAME = (
    "the exo segment's own frame: origin at its proximal joint, z along the segment towards "
    "that joint (up when standing), x forward (anterior), both in the sagittal plane"
)
TRUNK_FRAME = "the exo trunk's frame: z up along the backboard, x forward (anterior), in the sagittal plane"
_JOINTS = {
    "hip": (
        "thigh relative to the exo trunk",
        "+ = flexion (the thigh swings forward)",
        "the thigh along the trunk's z",
    ),
    "knee": ("shank relative to the thigh", "+ = flexion (the foot moves backward)", "a straight leg"),
    "ankle": ("foot relative to the shank", "+ = dorsiflexion (toes up)", "the sole about square to the shank"),
}
_SIDES = {"r": "right", "l": "left"}
_SEGMENTS = {"T": "thigh", "S": "shank"}


def _signal(name: str) -> dict:
    """Quantity, sign, frame and sensor of one of the 25 signals (constants.OBSERVATION_NAMES)."""
    rate = name.endswith("_rate")
    base = name[: -len("_rate")] if rate else name
    if base == "exo_pitch":
        out = {
            "quantity": "pitch of the exo trunk (backboard) from the vertical",
            "sign": "+ = forward lean",
            "frame": "absolute: the trunk frame's z axis against gravity's vertical, about the lateral axis",
            "sensor": "inclinometer or IMU on the exo trunk",
        }
    elif base.split("_")[0] in _JOINTS:
        joint, side = base.split("_")
        what, sign, zero = _JOINTS[joint]
        out = {
            "quantity": f"{_SIDES[side]} exo {joint} angle: {what}",
            "sign": sign,
            "frame": f"joint angle about the lateral axis; 0 = {zero}",
            "sensor": f"{_SIDES[side]} {joint} joint encoder",
        }
    elif name == "T_pitch":
        return {
            "quantity": "torque of the back interface on the exo trunk, about the lateral axis",
            "sign": "+ turns the exo trunk forward (the sense of + exo_pitch)",
            "frame": "about the lateral axis (y)",
            "sensor": "torque sensor of the back interface",
        }
    elif name in ("F_S", "F_V"):
        along = "x (forward)" if name == "F_S" else "z (up along the backboard)"
        return {
            "quantity": f"force of the back interface on the exo trunk, along the trunk frame's {along}",
            "sign": "+ = forward" if name == "F_S" else "+ = up along the backboard",
            "frame": TRUNK_FRAME,
            "sensor": "load cell of the back interface",
        }
    else:
        hit = re.fullmatch(r"F_([nt])([RL])([TS])", name)
        if hit is None:
            raise ValueError(f"no description of observation {name!r}")
        kind, side, segment = hit.groups()
        side_name, segment_name = {"R": "right", "L": "left"}[side], _SEGMENTS[segment]
        normal = kind == "n"
        return {
            "quantity": (
                f"force of the {side_name} {segment_name} cuff on the exo {segment_name}, "
                + ("normal to the segment (its frame's x)" if normal else "along the segment (its frame's z)")
            ),
            "sign": "+ = forward (anterior)" if normal else "+ = towards the segment's proximal joint",
            "frame": SEGMENT_FRAME,
            "sensor": f"load cell of the {side_name} {segment_name} cuff",
        }
    if rate:
        angle = out["quantity"].split(":")[0]
        out = {
            "quantity": f"rate of the {angle} (its time derivative)",
            "sign": out["sign"].split(" (")[0] + " rate, the angle's sign",
            "frame": "the angle's",
            "sensor": ("gyroscope on the exo trunk" if base == "exo_pitch" else out["sensor"] + ", differentiated"),
        }
    return out


def _observation(index: int, name: str, unit: str) -> dict:
    """One observation entry: its place, the signal and how old it is."""
    hit = re.fullmatch(r"(.+)_t-(\d+)", name)
    entry: dict[str, Any] = {"index": index, "name": name, "unit": unit}
    if name.startswith("action_"):
        joint = name[len("action_") :]
        entry.update(
            signal=name,
            steps_ago=1,
            quantity=f"the last action applied to {joint} (its increment after the clip)",
            sign="the action's sign",
            frame="as the action",
            sensor="the controller's own record",
        )
        return entry
    signal, steps_ago = (hit[1], int(hit[2])) if hit else (name, 0)
    entry.update(signal=signal, steps_ago=steps_ago, **_signal(signal))
    return entry


def env_config_of(manifest: Mapping[str, Any]) -> env_lib.EnvConfig:
    """The env the policy was trained in (its training config's env section, as recorded)."""
    training = manifest.get("training_config") or {}
    env = training.get("env") if isinstance(training.get("env"), Mapping) else {}
    return env_lib.EnvConfig.from_dict(env_lib.recorded_env_dict(env or {}))


def _torque_limits(design: Mapping[str, Any], limit_nm: float) -> dict:
    return {
        joint: min(
            limit_nm, float(design["hip_torque_limit_nm" if joint.startswith("hip") else "knee_torque_limit_nm"])
        )
        for joint in constants.ACTION_JOINTS
    }


def build_contract(manifest: Mapping[str, Any], files: Mapping[str, str]) -> dict:
    """contract.json of a validated manifest; `files` {file name: SHA-256} of the policy's
    files that the contract names (policy.bin, policy.onnx, policy.h, policy_main.c)."""
    config = env_config_of(manifest)
    n_signals = len(constants.OBSERVATION_NAMES)
    history = config.observation_history
    randomization = config.randomization
    latency = tuple(randomization.action_latency_s) if randomization is not None else (0.0, 0.0)
    dt = constants.PHYSICS_DT_S
    ticks = config.substeps_per_step
    design = dict(manifest.get("exo_design") or {})
    if not design:
        design = dataclasses.asdict(model_lib.ExoDesign())
        design["powered_joints"] = list(constants.ACTION_JOINTS)
    limits = _torque_limits(design, config.torque_limit_nm)
    subject = manifest.get("subject") or {"name": DEFAULT_SUBJECT, "sha256": None, "source": "the bundled default"}
    wearer = model_lib.Wearer()
    alpha = 1.0 - math.exp(-2.0 * math.pi * config.filter_cutoff_hz * dt) if config.filter_cutoff_hz > 0 else 1.0
    ramp = config.target_interpolation == "ramp"
    return {
        "format": CONTRACT_FORMAT,
        "format_version": CONTRACT_FORMAT_VERSION,
        "policy": {
            "files": dict(files),
            "observation_size": manifest["observation_size"],
            "action_size": manifest["action_size"],
            "computation": (
                "x = clip((obs - mean) / std, -clip, clip); each layer x = activation(x W + b); "
                "action = scale x"
                + (
                    "; mirror: action = (action(obs) + P_a action(P_o obs)) / 2 with the "
                    "left-right permutations P_o, P_a"
                    if manifest.get("mirror") is not None
                    else ""
                )
                + f"; finally each increment clipped to +-{constants.ACTION_SCALE_RAD:.9g} rad"
            ),
            "layers": [[layer["in"], layer["out"], layer["activation"]] for layer in manifest["layers"]],
            "mirror": manifest.get("mirror") is not None,
            "arithmetic": "float32",
        },
        "conventions": {
            "plane": "sagittal: x forward, z up, y to the wearer's left",
            "rotation": "a positive angle about +y turns +z towards +x (a forward pitch)",
            "forces": "every HEI value is the force or torque the wearer's interface exerts on the exoskeleton",
            "units": "SI: rad, rad/s, N, N m; no scaling (the policy normalises internally)",
        },
        "timing": {
            "policy_rate_hz": 1.0 / config.policy_dt_s,
            "policy_period_s": config.policy_dt_s,
            "observation_instant": "at the end of a policy period, after its last low-level tick",
            "action_takes_effect": "from the next low-level tick: the new target's interpolation starts there",
            "deadline_s": max(latency[1], dt),
            "deadline_meaning": (
                "the longest the new target may take from the observation instant to reach the "
                "low-level controller: the action latency the policy was trained with, and at least "
                "one low-level tick"
            ),
            "trained_action_latency_s": list(latency),
            "on_missed_deadline": "keep the previous step's interpolation at its end (hold the last target)",
        },
        "observations": [_observation(i, o["name"], o["unit"]) for i, o in enumerate(manifest["observations"])],
        "observation_history": {
            "frames": history,
            "frame_size": n_signals,
            "layout": (
                f"frame k (k = 0..{history - 1}) is the {n_signals} signals sampled k policy periods ago, "
                f"at indices {n_signals}k..{n_signals}k+{n_signals - 1}, newest first"
            ),
            "previous_action": config.observe_previous_action,
            "previous_action_layout": (
                f"indices {n_signals * history}..{n_signals * history + len(constants.ACTION_JOINTS) - 1}: "
                "the increments applied in the last period (after the clip), in the actions' order"
                if config.observe_previous_action
                else None
            ),
            "at_start": "every older frame a copy of the first frame, the previous action zero",
        },
        "actions": [
            {
                "index": i,
                "joint": joint,
                "unit": "rad",
                "meaning": f"increment of the {joint} target angle, joint angles' sign convention",
                "min": -constants.ACTION_SCALE_RAD,
                "max": constants.ACTION_SCALE_RAD,
                "torque_limit_nm": limits[joint],
            }
            for i, joint in enumerate(manifest["action_joints"])
        ],
        "low_level": {
            "rate_hz": 1.0 / dt,
            "dt_s": dt,
            "ticks_per_policy_step": ticks,
            "control": config.control,
            "target": (
                "theta_d = clip(action, min, max) + theta, theta the joint angle measured at the observation instant"
            ),
            "interpolation": {
                "kind": config.target_interpolation,
                "formula": (
                    "u_i = theta_d_prev + (i / N) (theta_d - theta_d_prev) at tick i = 1..N of the policy "
                    "period (N ticks), theta_d_prev the previous period's target"
                    if ramp
                    else "u_i = theta_d at every tick of the policy period"
                ),
                "ticks": ticks,
            },
            "low_pass": {
                "cutoff_hz": config.filter_cutoff_hz,
                "alpha": alpha,
                "formula": "y <- y + alpha (u_i - y) at every tick; alpha = 1 - exp(-2 pi cutoff dt), 1 without",
            },
            "pd": {
                "p_nm_per_rad": config.pd_p_nm_per_rad,
                "d_nms_per_rad": config.pd_d_nms_per_rad,
                "formula": "tau = P (y - theta) - D theta_dot, theta and theta_dot measured at the tick",
                "note": "D damps the joint's absolute rate, not the error's",
            },
            "torque_clip_nm": limits,
            "torque_clip": "tau = clip(tau, -limit, limit) per joint, then applied until the next tick",
            "initial": "theta_d_prev = y = the measured joint angles when the controller starts",
            "passive": "zero torque on every joint (the benchmark the policy is judged against)",
        },
        "non_finite_input": {
            "detect": (
                "any observation value NaN or infinite: lehpa_policy_act returns "
                "LEHPA_POLICY_NONFINITE_INPUT (1) with zero increments; policy_main exits with code 2"
            ),
            "do": (
                "do not apply that step's action: the low-level controller ends its current "
                "interpolation and holds the last finite target; a joint whose own angle or rate is "
                "not finite gets zero torque; if the next observation is not finite either, zero torque "
                "on every joint (passive) until the controller is restarted from its initial state"
            ),
            "why": "the policy never saw such an input: the simulation ends an episode whose state is not finite",
        },
        "trained_for": {
            "subject": subject,
            "wearer": {"stature_m": wearer.stature_m, "body_mass_kg": wearer.body_mass_kg},
            "exo_design": design,
            "walking_speeds_kmh": [round(v, 3) for v in config.speed_range_kmh],
            "randomization": dataclasses.asdict(randomization) if randomization is not None else None,
        },
    }


def to_json(contract: Mapping[str, Any]) -> str:
    return json.dumps(contract, indent=2) + "\n"


def _md_table(header, rows) -> str:
    out = ["| " + " | ".join(header) + " |", "| " + " | ".join("---" for _ in header) + " |"]
    out += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(out) + "\n"


def render_markdown(contract: Mapping[str, Any]) -> str:
    """CONTRACT.md: the same content as contract.json, for reading."""
    t, low, hist, nf, trained = (
        contract["timing"],
        contract["low_level"],
        contract["observation_history"],
        contract["non_finite_input"],
        contract["trained_for"],
    )
    pol = contract["policy"]
    signals = [o for o in contract["observations"] if o["steps_ago"] == 0 or o["signal"].startswith("action_")]
    parts = [
        "# Policy interface contract\n\n",
        "Generated by `python -m lehpa_mjx.export` with `contract.json` (the same content, "
        "for programs); do not edit.\n\n",
        "## Files\n\n",
        _md_table(["file", "SHA-256"], [[f"`{k}`", f"`{v}`"] for k, v in pol["files"].items()]),
        f"\n`lehpa_policy_act(obs, action)` of `policy.h` (or `policy.onnx`, input `obs` "
        f"(b, {pol['observation_size']}), output `action` (b, {pol['action_size']})): {pol['computation']}. "
        f"Layers (in, out, activation): {pol['layers']}; {pol['arithmetic']}.\n\n",
        "## Conventions\n\n",
        "".join(f"- {k}: {v}\n" for k, v in contract["conventions"].items()),
        "\n## Timing\n\n",
        f"- policy: {t['policy_rate_hz']:g} Hz (every {t['policy_period_s'] * 1e3:g} ms); "
        f"observation {t['observation_instant']}; the action takes effect {t['action_takes_effect']}.\n",
        f"- deadline: {t['deadline_s'] * 1e3:g} ms ({t['deadline_meaning']}; trained action latency "
        f"{t['trained_action_latency_s'][0] * 1e3:g}-{t['trained_action_latency_s'][1] * 1e3:g} ms). "
        f"Missed: {t['on_missed_deadline']}.\n",
        "\n## Observations\n\n",
        f"{pol['observation_size']} values, raw SI units. {hist['layout']}."
        + (f" Then {hist['previous_action_layout']}." if hist["previous_action"] else "")
        + f" At start: {hist['at_start']}.\n\n",
        _md_table(
            ["index", "name", "unit", "quantity", "sign", "frame", "sensor"],
            [
                [o["index"], f"`{o['name']}`", o["unit"], o["quantity"], o["sign"], o["frame"], o["sensor"]]
                for o in signals
            ],
        ),
        "\n## Actions\n\n",
        _md_table(
            ["index", "joint", "unit", "meaning", "min", "max", "torque limit (N m)"],
            [
                [
                    a["index"],
                    a["joint"],
                    a["unit"],
                    a["meaning"],
                    f"{a['min']:.6g}",
                    f"{a['max']:.6g}",
                    a["torque_limit_nm"],
                ]
                for a in contract["actions"]
            ],
        ),
        "\n## Low-level law\n\n",
        f"At {low['rate_hz']:g} Hz (dt = {low['dt_s'] * 1e3:g} ms, {low['ticks_per_policy_step']} ticks per "
        f"policy period), control `{low['control']}`:\n\n",
        f"1. target: {low['target']};\n",
        f"2. interpolation `{low['interpolation']['kind']}`: {low['interpolation']['formula']};\n",
        f"3. low-pass (cutoff {low['low_pass']['cutoff_hz']:g} Hz, alpha {low['low_pass']['alpha']:.6g}): "
        f"{low['low_pass']['formula']};\n",
        f"4. PD: {low['pd']['formula']}, P = {low['pd']['p_nm_per_rad']:g} N m/rad, "
        f"D = {low['pd']['d_nms_per_rad']:g} N m s/rad ({low['pd']['note']});\n",
        f"5. {low['torque_clip']}: " + ", ".join(f"{j} {v:g} N m" for j, v in low["torque_clip_nm"].items()) + ".\n\n",
        f"Initially {low['initial']}. Passive mode: {low['passive']}.\n",
        "\n## Non-finite input\n\n",
        f"- detect: {nf['detect']};\n- do: {nf['do']};\n- why: {nf['why']}.\n",
        "\n## Trained for\n\n",
        f"- subject: {trained['subject'].get('name')}"
        + (
            f" (SHA-256 {trained['subject']['sha256']})"
            if trained["subject"].get("sha256")
            else " (the bundled default)"
        )
        + "\n",
        f"- wearer: stature {trained['wearer']['stature_m']} m, body mass {trained['wearer']['body_mass_kg']} kg\n",
        f"- walking speeds: {trained['walking_speeds_kmh'][0]}-{trained['walking_speeds_kmh'][1]} km/h\n",
        f"- randomisation: {'none' if trained['randomization'] is None else json.dumps(trained['randomization'])}\n",
        "- exoskeleton design:\n\n",
        _md_table(["field", "value"], [[k, json.dumps(v)] for k, v in trained["exo_design"].items()]),
    ]
    return "".join(parts)


class LowLevelLaw:
    """The low-level law of a contract (its `low_level` and `actions`), in numpy: between
    two policy steps, `torque(i, theta, theta_dot)` at tick i = 1..N."""

    def __init__(self, contract: Mapping[str, Any], passive: bool = False):
        low = contract["low_level"]
        self.passive = passive or low["control"] == "passive"
        self.ramp = low["interpolation"]["kind"] == "ramp"
        self.ticks = int(low["ticks_per_policy_step"])
        self.alpha = float(low["low_pass"]["alpha"])
        self.p, self.d = float(low["pd"]["p_nm_per_rad"]), float(low["pd"]["d_nms_per_rad"])
        joints = [a["joint"] for a in contract["actions"]]
        self.limit = np.array([low["torque_clip_nm"][j] for j in joints])
        self.action_min = np.array([a["min"] for a in contract["actions"]])
        self.action_max = np.array([a["max"] for a in contract["actions"]])
        self.previous: Optional[np.ndarray] = None
        self.target: Optional[np.ndarray] = None
        self.filtered: Optional[np.ndarray] = None

    def start(self, theta) -> None:
        """The initial state at the measured joint angles."""
        self.previous = self.target = self.filtered = np.array(theta, np.float64)

    def new_action(self, action, theta) -> np.ndarray:
        """A policy step's action (rad) with the angles measured with its observation; returns
        the increment applied (after the clip)."""
        increment = np.clip(np.asarray(action, np.float64), self.action_min, self.action_max)
        self.previous, self.target = self.target, np.asarray(theta, np.float64) + increment
        return increment

    def torque(self, tick: int, theta, theta_dot) -> np.ndarray:
        """The joint torques (N m) at tick `tick` (1..N) of the period."""
        if self.passive:
            return np.zeros_like(self.limit)
        assert self.previous is not None and self.target is not None and self.filtered is not None
        start = self.previous if self.ramp else self.target
        u = start + (tick / self.ticks) * (self.target - start)
        self.filtered = self.filtered + self.alpha * (u - self.filtered)
        tau = self.p * (self.filtered - np.asarray(theta)) - self.d * np.asarray(theta_dot)
        return np.clip(tau, -self.limit, self.limit)
