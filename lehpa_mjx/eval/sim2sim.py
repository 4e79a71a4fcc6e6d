"""The closed loop in C MuJoCo: an exported policy walks the sweep on `mujoco.mj_step`.

The same MJCF as the MJX env, on the CPU in float64: the hybrid dynamics of sim.physics in
numpy against C MuJoCo's data (the wearer's sites and centre of mass, the exo's points,
Jacobians, mass matrix and bias forces from mj_step1; the HEI, ground and knee-stop laws
of sim.hei and sim.contact), the implicit trapezoidal damper step solved here and applied
as qfrc_applied so that mj_step2 integrates it; the low-level law of the export's
contract.json, the policy its C build or policy.onnx; lambda* of the sweep beside the MJX
sweep's over the same cycles (`python -m lehpa_mjx.sim2sim`). `DIFFERENCES` says where the
two implementations differ (docs/deploy.md).
"""

import dataclasses
import json
import time
from typing import Callable, NamedTuple, Optional

import mujoco
import numpy as np

from lehpa_mjx.infra import progress as progress_lib
from lehpa_mjx import env as env_lib, policy_numpy
from lehpa_mjx.export import jax_file
from lehpa_mjx.deploy import bundle, contract as contract_lib
from lehpa_mjx.eval import metrics, protocol
from lehpa_mjx.sim import constants, hei, physics

DEFAULT_CYCLES = 2  # measured cycles per speed (the MJX eval's 5 take about 2.5 times as long)
COM_STEP_S = 1e-3  # step of the central difference of the human's centre of mass along its motion
RUNTIMES = ("c", "onnx")
AGREEMENT_TOLERANCE = 0.02  # |lambda* C MuJoCo - lambda* MJX| over the same cycles

DIFFERENCES = (
    "arithmetic: float64 numpy and C MuJoCo here, float32 XLA in MJX",
    "exo rigid-body terms: C MuJoCo's general tree algorithms (mj_step1: kinematics, "
    "composite rigid body, recursive Newton-Euler; mj_jacSite) against MJX's closed form "
    "for the planar chain (sim.exo_dynamics.PlanarExo)",
    "implicit damper step: a dense float64 solve of (M + theta dt D) qacc = f - bias, then "
    "MuJoCo's own factorisation of M inside mj_step2 for the integration; MJX solves once, "
    "with the tree's float32 Cholesky",
    "human centre-of-mass acceleration: a central difference (step COM_STEP_S along the "
    "wearer's quadratic motion) of C MuJoCo's subtree centre of mass, against MJX's "
    "forward-mode derivatives of its own planar kinematics",
    "human site velocities: C MuJoCo's site Jacobians times the joint rates, against forward-mode derivatives in MJX",
    "reference gait: the same Fourier series evaluated in float64, time as substep x dt in float64 (MJX: float32)",
    "policy: the C build (float32, sequential sums, tanhf) or ONNX Runtime (its own matrix "
    "kernels), against the jnp forward pass at the highest matmul precision",
    "sweep schedule: each speed runs to the end of its own window; MJX runs every speed "
    "for the slowest speed's steps (the extra steps are neither measured nor counted)",
)


# --- the physics substep -------------------------------------------------------------------
def _full_mass_matrix(m: mujoco.MjModel, d: mujoco.MjData, out: np.ndarray) -> None:
    """The dense joint-space inertia into `out` (mj_fullM: MuJoCo 4 takes the data, 3 its qM)."""
    try:
        mujoco.mj_fullM(m, d, out)
    except TypeError:
        mujoco.mj_fullM(m, out, d.qM)


@dataclasses.dataclass
class State:
    """The numpy counterpart of physics.PhysicsState (float64)."""

    exo_qpos: np.ndarray  # (9,)
    exo_qvel: np.ndarray  # (9,)
    human_root_pos: np.ndarray  # (2,) world x, z of the hip centre
    human_root_vel: np.ndarray  # (2,)
    friction_anchor_x: np.ndarray  # (n_contact,)
    substep: int
    period_s: float
    phase0: float


class SubstepForces(NamedTuple):
    """What acted during one substep (the forces after the implicit dampers' share)."""

    hei: np.ndarray  # (11,) constants.HEI_COMPONENTS on the exo
    contact_normal_n: np.ndarray  # (n_contact,)
    force_on_human_n: np.ndarray  # (2,)


class _Interaction(NamedTuple):
    qfrc: np.ndarray  # (nv,) generalized force of every point and joint force
    damping: np.ndarray  # (nv, nv)
    point_force: np.ndarray  # (n_points, 2)
    point_damping: np.ndarray  # (n_points, 2)
    point_jac: np.ndarray  # (n_points, 2, nv) world x, z rows
    joint_force: np.ndarray  # (nv,)
    joint_damping: np.ndarray  # (nv,)
    anchor_x: np.ndarray  # (n_contact,)
    body_rot: np.ndarray  # (5, 2, 2) the HEI frames' x and z axes, world x, z
    back_gap_m: float
    human_q: tuple  # reference angles, rates, accelerations (7,) each


class CPhysics:
    """physics.CoupledModel's substep (penalty contact), in numpy on C MuJoCo's data."""

    def __init__(self, model: physics.CoupledModel):
        if model.config.contact != "penalty":
            raise ValueError("sim2sim implements the penalty contact law (PhysicsConfig.contact='penalty')")
        self.model = model
        self.m_exo, self.m_human = model.mj_exo, model.mj_human
        for name in ("dof_damping", "dof_armature", "jnt_stiffness"):
            if np.any(getattr(self.m_exo, name)):
                raise ValueError(f"sim2sim assumes an exo without MuJoCo's own {name}")
        self.d_exo, self.d_human, self.d_com = (
            mujoco.MjData(self.m_exo),
            mujoco.MjData(self.m_human),
            mujoco.MjData(self.m_human),
        )
        self.nv = self.m_exo.nv
        self.dt = float(self.m_exo.opt.timestep)
        self.theta = model.config.damper_theta
        self.point_ids = np.asarray(model.point_site_ids)
        self.n_hei, self.n_contact = model.n_hei, model.n_contact
        self.frame_body_ids = np.asarray(model.frame_body_ids)
        self.human_site_ids = np.array(
            [mujoco.mj_name2id(self.m_human, mujoco.mjtObj.mjOBJ_SITE, f"human_{s}") for s in constants.HEI_SITES]
        )
        self.human_root_body = 1
        self.human_slide_origin = np.asarray(self.m_human.body_pos[1, [0, 2]], np.float64)
        self.root_offset = np.asarray(model.root_offset, np.float64)
        self.human_mass_kg = float(self.m_human.body_subtreemass[1])
        self.gravity = np.asarray(self.m_exo.opt.gravity[[0, 2]], np.float64)
        self.hei_stiffness = np.asarray(model.hei_stiffness, np.float64)[:, None]
        self.hei_damping = np.asarray(model.hei_damping, np.float64)[:, None]
        self.pitch_dof, self.knee_dofs = model.pitch_dof, np.asarray(model.knee_dofs)
        self.actuator_dof = np.asarray(model.actuator_dof)
        series = model.gait
        self.gait_mean, self.gait_cos, self.gait_sin = (
            np.asarray(x, np.float64) for x in (series.mean, series.cos, series.sin)
        )
        self.gait_w = 2.0 * np.pi * np.arange(1, self.gait_cos.shape[0] + 1)
        self._jacs = np.zeros((len(self.point_ids), 3, self.nv))
        self._jac_human = np.zeros((len(self.human_site_ids), 3, self.m_human.nv))
        self._jac_rot = np.zeros((3, self.m_human.nv))
        self._mass = np.zeros((self.nv, self.nv))
        self._cached: Optional[tuple] = None  # (key of a state, its _Interaction)

    # --- the wearer ---------------------------------------------------------------------
    def reference(self, time_s: float, period_s: float, phase0: float):
        """The reference gait's angles, rates and accelerations (7,) each, rad (float64)."""
        phase = phase0 + time_s / period_s
        arg = (phase - np.floor(phase)) * self.gait_w
        c, s = np.cos(arg), np.sin(arg)
        q = self.gait_mean + c @ self.gait_cos + s @ self.gait_sin
        dq = (-self.gait_w * s) @ self.gait_cos + (self.gait_w * c) @ self.gait_sin
        ddq = -(self.gait_w**2 * c) @ self.gait_cos - (self.gait_w**2 * s) @ self.gait_sin
        return q, dq / period_s, ddq / period_s**2

    def _com_offset(self, angles) -> np.ndarray:
        d = self.d_com
        d.qpos[:2], d.qpos[2:] = 0.0, angles
        mujoco.mj_kinematics(self.m_human, d)
        mujoco.mj_comPos(self.m_human, d)
        return d.subtree_com[self.human_root_body, [0, 2]] - d.xpos[self.human_root_body, [0, 2]]

    def com_offset_accel(self, q, qd, qdd) -> np.ndarray:
        """d^2/dt^2 of the wearer's centre of mass relative to its hip centre along q(t)."""
        h = COM_STEP_S
        at = lambda s: self._com_offset(q + s * qd + 0.5 * s * s * qdd)
        return (at(h) - 2.0 * at(0.0) + at(-h)) / (h * h)

    def human_sites(self, root_pos, root_vel, q, qd):
        """World (x, z) of the wearer's HEI sites, their velocities, its trunk pitch and rate."""
        d, m = self.d_human, self.m_human
        d.qpos[:2], d.qpos[2:] = root_pos - self.human_slide_origin, q
        d.qvel[:2], d.qvel[2:] = root_vel, qd
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        pos = d.site_xpos[self.human_site_ids][:, [0, 2]].copy()
        for i, site in enumerate(self.human_site_ids):
            mujoco.mj_jacSite(m, d, self._jac_human[i], None, site)
        vel = self._jac_human[:, [0, 2], :] @ d.qvel
        rot = d.xmat[self.human_root_body].reshape(3, 3)
        mujoco.mj_jacBody(m, d, None, self._jac_rot, self.human_root_body)
        return pos, vel, float(np.arctan2(rot[0, 2], rot[0, 0])), float(self._jac_rot[1] @ d.qvel)

    # --- the exo -------------------------------------------------------------------------
    def _exo_terms(self, qpos, qvel):
        """mj_step1 at (qpos, qvel): points (n, 2), Jacobians (n, 2, nv), M, bias, frames."""
        d, m = self.d_exo, self.m_exo
        d.qpos[:], d.qvel[:] = qpos, qvel
        d.qfrc_applied[:], d.ctrl[:] = 0.0, 0.0
        mujoco.mj_step1(m, d)
        points = d.site_xpos[self.point_ids][:, [0, 2]].copy()
        for i, site in enumerate(self.point_ids):
            mujoco.mj_jacSite(m, d, self._jacs[i], None, site)
        jac = self._jacs[:, [0, 2], :]  # (n_points, 2, nv)
        _full_mass_matrix(m, d, self._mass)
        frames = d.xmat[self.frame_body_ids].reshape(-1, 3, 3)[:, [0, 2]][:, :, [0, 2]]
        return points, jac, self._mass.copy(), d.qfrc_bias.copy(), frames

    def interaction(self, state: State) -> _Interaction:
        """HEI, ground and knee-stop forces at the start of a substep (physics.interaction)."""
        key = (state.substep, state.exo_qpos.tobytes(), state.exo_qvel.tobytes(), state.human_root_pos.tobytes())
        if self._cached is not None and self._cached[0] == key:
            return self._cached[1]
        model = self.model
        q, qd, qdd = self.reference(state.substep * self.dt, state.period_s, state.phase0)
        h_sites, h_vel, h_pitch, h_pitch_rate = self.human_sites(state.human_root_pos, state.human_root_vel, q, qd)
        points, jac, mass, bias, frames = self._exo_terms(state.exo_qpos, state.exo_qvel)
        vel = jac @ state.exo_qvel  # (n_points, 2)
        n = self.n_hei
        f_hei = hei.strap_force(self.hei_stiffness, self.hei_damping, points[:n], h_sites, vel[:n], h_vel)
        torque_back = model.back_torque(state.exo_qpos, state.exo_qvel, h_pitch, h_pitch_rate)
        joint_force = -np.asarray(model.joint_damping_extra, np.float64) * state.exo_qvel
        joint_force[self.pitch_dof] += torque_back
        joint_damping = np.asarray(model.joint_damping_extra, np.float64).copy()
        joint_damping[self.pitch_dof] += model.back_torsion_damping
        stop, stop_damping = model.knee_stop_torque(state.exo_qpos, state.exo_qvel, xp=np)
        joint_force[self.knee_dofs] += stop
        joint_damping[self.knee_dofs] += stop_damping
        ground = model.ground_forces(points[n:], vel[n:], state.friction_anchor_x, xp=np)
        point_force = np.concatenate([f_hei, np.stack([ground.friction, ground.normal], -1)])
        point_damping = np.concatenate(
            [np.broadcast_to(self.hei_damping, (n, 2)), np.stack([ground.friction_damping, ground.normal_damping], -1)]
        )
        rows = jac.reshape(-1, self.nv)  # (2 n_points, nv): x, z of each point
        damping = rows.T @ (point_damping.reshape(-1, 1) * rows) + np.diag(joint_damping)
        qfrc = rows.T @ point_force.reshape(-1) + joint_force
        it = _Interaction(
            qfrc,
            damping,
            point_force,
            point_damping,
            jac,
            joint_force,
            joint_damping,
            np.asarray(ground.anchor_x),
            frames,
            float(points[0, 1] - h_sites[0, 1]),
            (q, qd, qdd),
        )
        self._cached = (key, it)
        self._mass_bias = (mass, bias)
        return it

    def hei_signals(self, it: _Interaction, point_force, joint_force) -> np.ndarray:
        """The 11 HEI components: back torque, then each interface's force in its exo frame."""
        comps = np.einsum("fwb,fw->fb", it.body_rot, point_force[:5])
        return np.concatenate([[joint_force[self.pitch_dof]], comps.reshape(-1)])

    def hei_and_back_gap(self, state: State):
        """The 11 HEI components of a state (before any velocity change) and the back's gap."""
        it = self.interaction(state)
        return self.hei_signals(it, it.point_force, it.joint_force), it.back_gap_m

    def substep(self, state: State, torque) -> tuple[State, SubstepForces]:
        """One physics step with the 4 motor torques (N m, ACTION_JOINTS): forces here,
        integration by mj_step2."""
        it = self.interaction(state)
        mass, bias = self._mass_bias
        limit = np.asarray(self.model.actuator_limit, np.float64)
        strength = np.asarray(self.model.actuator_strength, np.float64)
        motor = np.clip(np.asarray(torque, np.float64), -limit, limit) * strength
        actuator = np.zeros(self.nv)
        actuator[self.actuator_dof] = motor
        implicit = self.theta * self.dt * it.damping
        qacc = np.linalg.solve(mass + implicit, it.qfrc + actuator - bias)
        damper_dv = self.theta * self.dt * qacc
        d = self.d_exo  # still at this state: mj_step1 ran in interaction()
        d.qfrc_applied[:] = it.qfrc - implicit @ qacc
        d.ctrl[:] = motor
        mujoco.mj_step2(self.m_exo, d)
        point_force = it.point_force - it.point_damping * (it.point_jac @ damper_dv)
        joint_force = it.joint_force - it.joint_damping * damper_dv
        force_on_human = -point_force[: self.n_hei].sum(0)
        q, qd, qdd = it.human_q
        accel = force_on_human / self.human_mass_kg + self.gravity - self.com_offset_accel(q, qd, qdd)
        root_vel = state.human_root_vel + self.dt * accel
        new = State(
            exo_qpos=d.qpos.copy(),
            exo_qvel=d.qvel.copy(),
            human_root_pos=state.human_root_pos + self.dt * root_vel,
            human_root_vel=root_vel,
            friction_anchor_x=np.asarray(it.anchor_x, np.float64),
            substep=state.substep + 1,
            period_s=state.period_s,
            phase0=state.phase0,
        )
        forces = SubstepForces(
            self.hei_signals(it, point_force, joint_force), point_force[self.n_hei :, 1].copy(), force_on_human
        )
        return new, forces

    def reset(self, phase0: float, period_s: float) -> State:
        """Human and exo in the same pose and velocity, the lowest sole point on the floor
        and at rest (physics.CoupledModel.reset)."""
        q, qd, _ = self.reference(0.0, period_s, phase0)
        qpos = np.concatenate([np.zeros(2), q])
        qvel = np.concatenate([np.zeros(2), qd])
        points, jac, *_ = self._exo_terms(qpos, qvel)
        contact_z = points[self.n_hei :, 1]
        lowest = int(np.argmin(contact_z))
        root_slide = np.array([0.0, -contact_z[lowest]])
        root_vel = -jac[self.n_hei + lowest] @ qvel
        qpos[:2], qvel[:2] = root_slide, root_vel
        self._cached = None
        return State(
            exo_qpos=qpos,
            exo_qvel=qvel,
            human_root_pos=self.root_offset + root_slide,
            human_root_vel=root_vel,
            friction_anchor_x=points[self.n_hei :, 0].copy(),
            substep=0,
            period_s=float(period_s),
            phase0=float(phase0),
        )


# --- one policy step, the env's -----------------------------------------------------------
class StepRecord(NamedTuple):
    """What one policy step gives (env.ExoEnv.step's counterparts)."""

    obs: np.ndarray  # (n_obs,) float32, the contract's layout
    hei_sq_mean: np.ndarray  # (11,) mean over the substeps of HEI^2
    terminated: bool
    hei: np.ndarray  # (substeps, 11) every substep's HEI
    torque_nm: np.ndarray  # (substeps, 4) the low-level law's torques
    increment: np.ndarray  # (4,) the action applied (rad, after the clip)


class CEnv:
    """env.ExoEnv's reset and step on CPhysics, the observation layout and the low-level
    law taken from an export's contract.json (`passive`: zero torque)."""

    def __init__(self, c_physics: CPhysics, contract, passive: bool = False):
        self.physics = c_physics
        self.law = contract_lib.LowLevelLaw(contract, passive=passive)
        history = contract["observation_history"]
        self.frames, self.previous_action = int(history["frames"]), bool(history["previous_action"])
        names = [o["name"] for o in contract["observations"]]
        if tuple(names[: len(constants.OBSERVATION_NAMES)]) != constants.OBSERVATION_NAMES:
            raise ValueError(
                f"the contract's observations start {names[:3]}..., not {constants.OBSERVATION_NAMES[:3]}..."
            )
        self.joint_dof = np.asarray(c_physics.model.actuator_dof)
        self.state: Optional[State] = None
        self.obs = np.zeros(len(names), np.float32)

    def _signals(self, state: State) -> tuple[np.ndarray, float]:
        hei_now, gap = self.physics.hei_and_back_gap(state)
        exo = np.stack([state.exo_qpos[2:], state.exo_qvel[2:]], -1).reshape(-1)
        return np.concatenate([exo, hei_now]), gap

    def _stacked(self, signals, increment) -> np.ndarray:
        parts = [signals]
        if self.frames > 1:
            parts.append(self.obs[: len(signals) * (self.frames - 1)])
        if self.previous_action:
            parts.append(increment)
        return np.concatenate(parts).astype(np.float32)

    def reset(self, phase0: float, period_s: float) -> np.ndarray:
        """Right heel strike at phase0 = 0 (physics reset); the first observation."""
        self.state = self.physics.reset(phase0, period_s)
        self.law.start(self.state.exo_qpos[self.joint_dof])
        signals, _ = self._signals(self.state)
        self.obs = np.tile(signals, self.frames).astype(np.float32)
        self.obs = self._stacked(signals, np.zeros(len(self.joint_dof)))
        return self.obs

    def step(self, action) -> StepRecord:
        """One policy step: the action through the low-level law at every substep."""
        state = self.state
        assert state is not None, "reset first"
        increment = self.law.new_action(action, state.exo_qpos[self.joint_dof])
        n = self.law.ticks
        hei_sub, torques = np.empty((n, len(constants.HEI_COMPONENTS))), np.empty((n, len(self.joint_dof)))
        for i in range(n):
            torques[i] = self.law.torque(i + 1, state.exo_qpos[self.joint_dof], state.exo_qvel[self.joint_dof])
            state, forces = self.physics.substep(state, torques[i])
            hei_sub[i] = forces.hei
        self.state = state
        signals, gap = self._signals(state)
        self.obs = self._stacked(signals, increment)
        hei_sq_mean = np.mean(hei_sub**2, axis=0)
        finite = bool(np.all(np.isfinite(self.obs)) and np.all(np.isfinite(hei_sq_mean)))
        pitch = state.exo_qpos[2]
        terminated = (
            not finite or abs(pitch) > constants.MAX_ABS_EXO_PITCH_RAD or abs(gap) > constants.MAX_BACK_VERTICAL_GAP_M
        )
        return StepRecord(self.obs, hei_sq_mean, terminated, hei_sub, torques, increment)


# --- the sweep -------------------------------------------------------------------------------
class SpeedResult(NamedTuple):
    rms: np.ndarray  # (11,) Eq. (6) over the window
    terminated: bool
    steps: int


def run_speed(env: CEnv, policy: Optional[Callable], period_s: float, cycles: int, warmup_cycles: int, bar=None):
    """One speed of the sweep from right heel strike: warm-up, then the measured window
    (eval.protocol's, rounded to whole policy steps); `policy` None is passive mode."""
    dt = constants.POLICY_DT_S
    start = protocol.steps_for(period_s, warmup_cycles, dt)
    stop = protocol.steps_for(period_s, warmup_cycles + cycles, dt)
    obs = env.reset(0.0, period_s)
    sq, terminated = [], False
    for k in range(1, stop + 1):
        action = np.zeros(len(env.joint_dof)) if policy is None else policy(obs)
        record = env.step(action)
        obs = record.obs
        terminated |= record.terminated
        if k > start:
            sq.append(record.hei_sq_mean)
        if bar is not None:
            bar.update(1)
        if not np.all(np.isfinite(obs)):
            break
    return SpeedResult(np.sqrt(np.mean(sq, axis=0)), terminated, stop)


def _lambda_summary(rms_policy, rms_passive, terminated) -> dict:
    ratios, weighted, global_ratio = metrics.ratios_and_global(rms_policy, rms_passive)
    return {
        "global_ratio": global_ratio,
        "weighted_ratio": dict(zip(constants.HEI_COMPONENTS, weighted.tolist())),
        "ratios": ratios.tolist(),
        "rms_policy": np.asarray(rms_policy).tolist(),
        "rms_passive": np.asarray(rms_passive).tolist(),
        "terminated": [bool(t) for t in terminated],
    }


def c_sweep(directory, runtime: str, speeds_kmh, cycles: int, warmup_cycles: int, progress: bool = True) -> dict:
    """lambda* of an export walked on C MuJoCo: passive mode and the policy at each speed."""
    manifest = policy_numpy.read_manifest(directory)
    contract = json.loads(bundle.verified_path(directory, manifest, contract_lib.CONTRACT_NAME).read_text())
    env_config = dataclasses.replace(contract_lib.env_config_of(manifest), randomization=None)
    model = env_lib.ExoEnv(env_config).model
    c_physics = CPhysics(model)
    periods = [float(np.float32(constants.period_from_speed_kmh(v, model.wearer.stride_length_m))) for v in speeds_kmh]
    total = 2 * sum(protocol.steps_for(p, warmup_cycles + cycles, constants.POLICY_DT_S) for p in periods)
    policy = bundle.CPolicy(directory) if runtime == "c" else bundle.OnnxPolicy(directory)
    start = time.time()
    results: dict[str, list[SpeedResult]] = {"passive": [], "policy": []}
    try:
        with progress_lib.bar(total, "sim2sim", "step", progress) as bar:
            for period in periods:
                for name, fn, passive in (("passive", None, True), ("policy", policy, False)):
                    env = CEnv(c_physics, contract, passive=passive)
                    results[name].append(run_speed(env, fn, period, cycles, warmup_cycles, bar))
    finally:
        if isinstance(policy, bundle.CPolicy):
            policy.close()
    elapsed = time.time() - start
    summary = _lambda_summary(
        [r.rms for r in results["policy"]],
        [r.rms for r in results["passive"]],
        [r.terminated for r in results["policy"]],
    )
    substeps = 2 * sum(r.steps for r in results["policy"]) * contract["low_level"]["ticks_per_policy_step"]
    summary.update(wall_clock_s=elapsed, substeps=substeps, us_per_substep=1e6 * elapsed / substeps)
    return summary


def mjx_sweep(directory, speeds_kmh, cycles: int, warmup_cycles: int, kernel_dtype: str = "float32") -> dict:
    """The same sweep in MJX (eval.protocol.run_sweep) of policy.bin's jnp policy."""
    policy_fn, manifest = jax_file.load_jnp(directory, kernel_dtype)
    env_config = contract_lib.env_config_of(manifest)
    start = time.time()
    result = protocol.run_sweep(policy_fn, env_config, tuple(speeds_kmh), cycles, warmup_cycles, progress=True)
    summary = _lambda_summary(result.rms[2], result.rms[0], result.terminated[2])
    summary["wall_clock_s"] = time.time() - start
    return summary
