"""Hybrid inverse-forward dynamics of the coupled human and exoskeleton (SPEC §2-4).

One substep (dt = 0.5 ms), pure and jittable, vmapped over environments:
  * the human's joint angles, rates and accelerations are the reference gait's at
    the current time (inverse-dynamics joints); its root translation (x, z)
    obeys the centre-of-mass equation  m a_com = sum F_HEI->human + m g,
    with a_com = a_root + d^2/dt^2 c_rel(q_ref(t)) taken analytically;
  * the exoskeleton (planar root x, z, pitch and six joints) is forward dynamics
    by MJX: mass matrix and bias forces from MuJoCo, the HEI and ground forces
    applied through site Jacobians, actuator torques as input;
  * HEI forces are explicit spring-dampers between site pairs (paper Table 2),
    equal and opposite; the 11 reported components are forces on the exo, in
    the exo segment frames;
  * ground contact is the penalty law of SPEC §4 at the exo contact points,
    normal spring-damper that never pulls, and stick-slip friction: a
    tangential spring-damper to a stick anchor, capped at mu_s N; beyond that
    the point slips with mu_k N and the anchor follows. (A velocity-regularised
    Coulomb law would creep centimetres per step, or be unstable at 2 kHz.)
    MuJoCo's own soft contact is selectable: `PhysicsConfig(contact="mujoco")`.
Integration: semi-implicit Euler, as MuJoCo's Euler integrator.

Public entry points: `CoupledModel` (built once), `reset`, `substep`,
`hei_components`, `hei_and_back_gap`, `exo_joint_state`, `simulate`.
"""

import dataclasses
import functools
from typing import Callable

import flax.struct
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from lehpa_mjx import constants, gait, model as model_lib

CONTACT_MODES = ("penalty", "mujoco")


@dataclasses.dataclass(frozen=True)
class PhysicsConfig:
    """Choices of the simulation core; the paper's coefficients are in constants."""

    contact: str = "penalty"  # "penalty" (SPEC §4, default) or "mujoco" (native soft contact)
    # Stick anchor of the friction law (see module docstring), per contact point:
    # stiff enough that the elastic give of a loaded foot stays a few mm (with the
    # normal law's 2e4 N/m it reached 1 cm at push-off), soft enough for 2 kHz.
    friction_stiffness_n_per_m: float = 1e5
    friction_damping_ns_per_m: float = constants.GROUND_DAMPING_NS_PER_M
    gait_harmonics: int = gait.DEFAULT_HARMONICS

    def __post_init__(self):
        if self.contact not in CONTACT_MODES:
            raise ValueError(f"contact={self.contact!r}; choose one of {CONTACT_MODES}")
        if self.friction_stiffness_n_per_m <= 0 or self.friction_damping_ns_per_m < 0:
            raise ValueError("friction stiffness must be > 0 and damping >= 0")


@flax.struct.dataclass
class PhysicsState:
    """Everything that evolves, for one environment (add a leading axis to batch)."""

    exo_qpos: jax.Array  # (9,) root x, z (slide offsets, m), pitch, 6 joints (rad)
    exo_qvel: jax.Array  # (9,)
    human_root_pos: jax.Array  # (2,) world x, z of the hip centre, m
    human_root_vel: jax.Array  # (2,) m/s
    friction_anchor_x: jax.Array  # (n_contact,) stick anchors, world x, m
    time_s: jax.Array  # () time since reset
    period_s: jax.Array  # () gait cycle period
    phase0: jax.Array  # () gait phase at time 0, cycles (0 = right heel strike)


@flax.struct.dataclass
class SubstepInfo:
    """Signals at the start of a substep (before integration)."""

    hei: jax.Array  # (11,) constants.HEI_COMPONENTS, N and N m, on the exo
    foot_hei_n: jax.Array  # (4, 2) heel_r, toe_r, heel_l, toe_l forces on the exo (x, z)
    contact_x: jax.Array  # (n_contact,) world x of the exo contact points
    contact_normal_n: jax.Array  # (n_contact,) normal ground force
    contact_friction_n: jax.Array  # (n_contact,) tangential ground force
    back_vertical_gap_m: jax.Array  # () exo back site z - human back site z
    exo_pitch_rad: jax.Array  # ()
    force_on_human_n: jax.Array  # (2,) sum of the HEI forces on the human, x and z


def _rot_y(angle):
    """World (x, z) of body axes (x, z) for a rotation `angle` about +y: (..., 2, 2)."""
    c, s = jnp.cos(angle), jnp.sin(angle)
    # columns: body x axis -> (c, -s), body z axis -> (s, c)
    return jnp.stack([jnp.stack([c, s], -1), jnp.stack([-s, c], -1)], -2)


class HumanKinematics:
    """Planar forward kinematics of the human, read from its compiled MjModel."""

    def __init__(self, mj_human: mujoco.MjModel):
        nb = mj_human.nbody
        self.parent = np.asarray(mj_human.body_parentid)
        self.body_pos = np.asarray(mj_human.body_pos[:, [0, 2]])
        self.body_ipos = np.asarray(mj_human.body_ipos[:, [0, 2]])
        self.body_mass = np.asarray(mj_human.body_mass)
        self.mass_kg = float(self.body_mass[1:].sum())
        # Each body but the root has one hinge; the root's hinge is the pitch.
        self.hinge_sign = np.zeros(nb)
        self.hinge_index = np.zeros(nb, dtype=int)  # index into the 7 joint angles
        for j in range(mj_human.njnt):
            if mj_human.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE:
                b = mj_human.jnt_bodyid[j]
                self.hinge_sign[b] = mj_human.jnt_axis[j, 1]
                self.hinge_index[b] = mj_human.jnt_qposadr[j] - 2
        names = [f"human_{s}" for s in constants.HEI_SITES]
        ids = [mujoco.mj_name2id(mj_human, mujoco.mjtObj.mjOBJ_SITE, n) for n in names]
        if min(ids) < 0:
            raise ValueError(f"human model lacks one of the sites {names}")
        self.site_body = np.asarray(mj_human.site_bodyid[ids])
        self.site_pos = np.asarray(mj_human.site_pos[ids][:, [0, 2]])

    def bodies(self, root_pos, angles):
        """World angle (nbody,) and origin (nbody, 2) of every body; world body 0 unused."""
        phi = [jnp.zeros(())]
        pos = [jnp.zeros(2)]
        for b in range(1, len(self.parent)):
            p = self.parent[b]
            phi.append(phi[p] + self.hinge_sign[b] * angles[self.hinge_index[b]])
            if p == 0:
                pos.append(root_pos)
            else:
                pos.append(pos[p] + _rot_y(phi[p]) @ self.body_pos[b])
        return jnp.stack(phi), jnp.stack(pos)

    def sites(self, root_pos, angles):
        """World (x, z) of the HEI sites (constants.HEI_SITES order) and the trunk angle."""
        phi, pos = self.bodies(root_pos, angles)
        rot = _rot_y(phi[self.site_body])
        return pos[self.site_body] + jnp.einsum("sij,sj->si", rot, self.site_pos), phi[1]

    def com_offset(self, angles):
        """Centre of mass relative to the root (hip centre), (2,)."""
        phi, pos = self.bodies(jnp.zeros(2), angles)
        com = pos[1:] + jnp.einsum("bij,bj->bi", _rot_y(phi[1:]), self.body_ipos[1:])
        return jnp.einsum("b,bi->i", self.body_mass[1:], com) / self.mass_kg

    def com_offset_accel(self, q, qd, qdd):
        """d^2/dt^2 of `com_offset` along q(t) with rate qd and acceleration qdd."""
        curve = lambda s: self.com_offset(q + s * qd + 0.5 * s * s * qdd)
        rate = lambda s: jax.jvp(curve, (s,), (jnp.ones(()),))[1]
        return jax.jvp(rate, (jnp.zeros(()),), (jnp.ones(()),))[1]


class CoupledModel:
    """The coupled system, built once from a wearer and an exo design; static under jit."""

    def __init__(self, wearer: model_lib.Wearer = model_lib.Wearer(),
                 exo: model_lib.ExoDesign = model_lib.ExoDesign(),
                 config: PhysicsConfig = PhysicsConfig()):
        self.wearer, self.exo_design, self.config = wearer, exo, config
        self.mj_human = model_lib.human_spec(wearer, exo).compile()
        self.mj_exo = model_lib.exo_spec(wearer, exo).compile()
        if config.contact == "penalty":
            # The explicit penalty law replaces MuJoCo's constraint solver.
            self.mj_exo.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
        self.mjx_exo = mjx.put_model(self.mj_exo, impl="jax")
        self.mjx_data0 = mjx.make_data(self.mj_exo, impl="jax")
        self.human = HumanKinematics(self.mj_human)
        self.weight_n = constants.GRAVITY_M_PER_S2 * (self.human.mass_kg + float(self.mj_exo.body_subtreemass[0]))  # the pair's
        self.gait = gait.load_reference_gait(config.gait_harmonics)
        self.dt = float(self.mj_exo.opt.timestep)
        self.gravity = jnp.asarray(self.mj_exo.opt.gravity[[0, 2]])
        self.root_offset = jnp.asarray(self.mj_exo.body_pos[1, [0, 2]])  # slide origin of both roots

        m = self.mj_exo
        site = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, n)
        body = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n)
        self.hei_site_ids = np.array([site(f"exo_{s}") for s in constants.HEI_SITES])
        n_contact = 2 * 2 * exo.contact_points_per_row
        self.contact_site_ids = np.array(
            [site(f"exo_contact_{side}_{k}") for side in constants.SIDES for k in range(n_contact // 2)])
        self.n_contact = n_contact
        self.point_site_ids = np.concatenate([self.hei_site_ids, self.contact_site_ids])
        # Bodies whose axes give the HEI components: trunk, thigh_r, shank_r, thigh_l, shank_l.
        self.frame_body_ids = np.array([body(n) for n in (
            "exo_trunk", "exo_thigh_r", "exo_shank_r", "exo_thigh_l", "exo_shank_l")])
        # dof_mask[p, v]: dof v moves point p (its body or an ancestor), for the Jacobians.
        ancestors = lambda b: {b} | (ancestors(m.body_parentid[b]) if b > 0 else set())
        point_bodies = m.site_bodyid[self.point_site_ids]
        self.point_dof_mask = np.array(
            [[m.dof_bodyid[v] in ancestors(b) for v in range(m.nv)] for b in point_bodies], dtype=np.float32)
        self.actuator_dof = np.array([m.jnt_dofadr[m.actuator_trnid[a, 0]] for a in range(m.nu)])
        self.actuator_limit = np.asarray(m.actuator_ctrlrange[:, 1])
        self.pitch_dof = 2
        # Spring-damper coefficients of the 9 linear HEI pairs (constants.HEI_SITES order).
        kinds = [s.split("_")[0] for s in constants.HEI_SITES]
        coeff = {
            "back": (constants.BACK_STIFFNESS_N_PER_M, constants.BACK_DAMPING_NS_PER_M),
            "thigh": (constants.THIGH_STIFFNESS_N_PER_M, constants.THIGH_DAMPING_NS_PER_M),
            "shank": (constants.SHANK_STIFFNESS_N_PER_M, constants.SHANK_DAMPING_NS_PER_M),
            "heel": (constants.FOOT_STIFFNESS_N_PER_M, constants.FOOT_DAMPING_NS_PER_M),
            "toe": (constants.FOOT_STIFFNESS_N_PER_M, constants.FOOT_DAMPING_NS_PER_M),
        }
        self.hei_stiffness = np.array([coeff[k][0] for k in kinds])
        self.hei_damping = np.array([coeff[k][1] for k in kinds])

    # --- pieces of a substep ---------------------------------------------------
    def human_signals(self, state: PhysicsState):
        """Reference angles, and the human sites' world positions and velocities."""
        q, qd, qdd = gait.angles_rates_accels(self.gait, state.time_s, state.period_s, state.phase0)
        (sites, pitch), (site_vel, pitch_rate) = jax.jvp(
            self.human.sites, (state.human_root_pos, q), (state.human_root_vel, qd))
        return q, qd, qdd, sites, site_vel, pitch, pitch_rate

    def exo_kinematics(self, qpos, qvel):
        """MJX position and velocity stage: data with M, bias forces, and point Jacobians."""
        d = self.mjx_data0.replace(qpos=qpos, qvel=qvel)
        m = self.mjx_exo
        d = mjx.kinematics(m, d)
        d = mjx.com_pos(m, d)
        d = mjx.crb(m, d)
        d = mjx.com_vel(m, d)
        d = mjx.rne(m, d)
        # Jacobians of the HEI and contact points (as mjx.jac, masks precomputed).
        points = d.site_xpos[self.point_site_ids]
        offset = points - d.subtree_com[1]  # cdof is about the com of the root subtree (exo_trunk)
        cdof = d.cdof  # (nv, 6) rotation, translation
        jacp = cdof[None, :, 3:] + jnp.cross(cdof[None, :, :3], offset[:, None, :])
        jacp = jacp * self.point_dof_mask[:, :, None]  # (n_points, nv, 3)
        return d, points, jacp

    def exo_acceleration(self, d, qfrc):
        """qacc = M^-1 (qfrc - bias), M and bias from MuJoCo."""
        mass_matrix = mjx.full_m(self.mjx_exo, d)
        return jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(mass_matrix), qfrc - d.qfrc_bias)

    def exo_integrate(self, d, qpos, qvel, qfrc):
        """Semi-implicit Euler step of the exo (as MuJoCo's Euler integrator without
        dof damping), `d` holding M and the bias forces at (qpos, qvel)."""
        qvel = qvel + self.dt * self.exo_acceleration(d, qfrc)
        return qpos + self.dt * qvel, qvel

    def actuator_qfrc(self, torque):
        """Joint-space force of the 4 motors (constants.ACTION_JOINTS), clipped to their limits."""
        torque = jnp.clip(torque, -self.actuator_limit, self.actuator_limit)
        return jnp.zeros(self.mj_exo.nv).at[self.actuator_dof].add(torque)

    def ground_forces(self, pos, vel, anchor_x):
        """Penalty normal force and stick-slip friction at the contact points, SPEC §4."""
        penetration = -pos[:, 1]
        in_contact = penetration > 0
        normal = constants.GROUND_STIFFNESS_N_PER_M * penetration - constants.GROUND_DAMPING_NS_PER_M * vel[:, 1]
        normal = jnp.where(in_contact, jnp.maximum(normal, 0.0), 0.0)  # never pulls
        cfg = self.config
        anchor_x = jnp.where(in_contact, anchor_x, pos[:, 0])
        stick = -cfg.friction_stiffness_n_per_m * (pos[:, 0] - anchor_x) - cfg.friction_damping_ns_per_m * vel[:, 0]
        slipping = jnp.abs(stick) > constants.FRICTION_STATIC * normal
        slip = jnp.sign(stick) * constants.FRICTION_DYNAMIC * normal
        friction = jnp.where(slipping, slip, stick)
        # A slipping point's anchor moves so that its spring holds the kinetic force.
        new_anchor = jnp.where(slipping, pos[:, 0] + slip / cfg.friction_stiffness_n_per_m, anchor_x)
        return normal, friction, new_anchor

    def interaction(self, state: PhysicsState, d, points, jacp):
        """HEI and ground forces: exo generalized force, force on the human, the signals."""
        q, qd, qdd, h_sites, h_vel, h_pitch, h_pitch_rate = self.human_signals(state)
        n_hei = len(self.hei_site_ids)
        pos2 = points[:, [0, 2]]
        vel2 = jnp.einsum("pvk,v->pk", jacp, state.exo_qvel)[:, [0, 2]]
        # Linear HEI spring-dampers: force on the exo; the human gets the opposite.
        deflection = pos2[:n_hei] - h_sites
        deflection_rate = vel2[:n_hei] - h_vel
        f_hei = -self.hei_stiffness[:, None] * deflection - self.hei_damping[:, None] * deflection_rate
        # Back torsion on the pitch difference.
        torque_back = (-constants.BACK_TORSION_STIFFNESS_NM_PER_RAD * (state.exo_qpos[self.pitch_dof] - h_pitch)
                       - constants.BACK_TORSION_DAMPING_NMS_PER_RAD * (state.exo_qvel[self.pitch_dof] - h_pitch_rate))
        f_points = f_hei
        info_ground = None
        if self.config.contact == "penalty":
            normal, friction, new_anchor = self.ground_forces(
                pos2[n_hei:], vel2[n_hei:], state.friction_anchor_x)
            f_points = jnp.concatenate([f_hei, jnp.stack([friction, normal], -1)])
            info_ground = (normal, friction, new_anchor)
        f3 = jnp.stack([f_points[:, 0], jnp.zeros(f_points.shape[0]), f_points[:, 1]], -1)
        qfrc = jnp.einsum("pvk,pk->v", jacp[: f3.shape[0]], f3)
        qfrc = qfrc.at[self.pitch_dof].add(torque_back)
        # Components in the exo segment frames (x axis: sagittal/normal, z axis: vertical/along).
        axes = d.xmat[self.frame_body_ids][:, [0, 2], :][:, :, [0, 2]]  # (5, 2 world, 2 body)
        comps = jnp.einsum("fwb,fw->fb", axes, f_hei[:5])  # (5, [n or S, t or V])
        hei = jnp.concatenate([torque_back[None], comps.reshape(-1)])
        force_on_human = -jnp.sum(f_hei, axis=0)
        return qfrc, force_on_human, hei, f_hei[5:], (q, qd, qdd), h_sites, info_ground, pos2

    def substep(self, state: PhysicsState, torque) -> tuple[PhysicsState, SubstepInfo]:
        """Advance one physics step with the 4 motor torques (N m, ACTION_JOINTS order)."""
        d, points, jacp = self.exo_kinematics(state.exo_qpos, state.exo_qvel)
        qfrc, force_on_human, hei, foot_hei, (q, qd, qdd), h_sites, ground, pos2 = self.interaction(
            state, d, points, jacp)
        qfrc = qfrc + self.actuator_qfrc(torque)
        n_hei = len(self.hei_site_ids)
        if self.config.contact == "penalty":
            exo_qpos, exo_qvel = self.exo_integrate(d, state.exo_qpos, state.exo_qvel, qfrc)
            normal, friction, anchor = ground
        else:
            dn = self.mjx_data0.replace(qpos=state.exo_qpos, qvel=state.exo_qvel, qfrc_applied=qfrc)
            dn = mjx.step(self.mjx_exo, dn)
            exo_qpos, exo_qvel = dn.qpos, dn.qvel
            normal = friction = jnp.zeros(self.n_contact)
            anchor = state.friction_anchor_x
        # Human root: m (a_root + c_rel'') = F_HEI->human + m g.
        accel = force_on_human / self.human.mass_kg + self.gravity - self.human.com_offset_accel(q, qd, qdd)
        root_vel = state.human_root_vel + self.dt * accel
        new_state = state.replace(
            exo_qpos=exo_qpos, exo_qvel=exo_qvel,
            human_root_pos=state.human_root_pos + self.dt * root_vel, human_root_vel=root_vel,
            friction_anchor_x=anchor, time_s=state.time_s + self.dt)
        info = SubstepInfo(
            hei=hei, foot_hei_n=foot_hei, contact_x=pos2[n_hei:, 0], contact_normal_n=normal,
            contact_friction_n=friction, back_vertical_gap_m=pos2[0, 1] - h_sites[0, 1],
            exo_pitch_rad=state.exo_qpos[self.pitch_dof], force_on_human_n=force_on_human)
        return new_state, info

    # --- observation helpers -----------------------------------------------------
    def hei_and_back_gap(self, state: PhysicsState):
        """The 11 HEI components (constants.HEI_COMPONENTS) of a state and the vertical
        gap between the two sides of the back interface (exo - human, m), from one
        kinematics pass."""
        d, points, jacp = self.exo_kinematics(state.exo_qpos, state.exo_qvel)
        out = self.interaction(state, d, points, jacp)
        hei, human_sites, points2 = out[2], out[5], out[7]
        return hei, points2[0, 1] - human_sites[0, 1]

    def hei_components(self, state: PhysicsState) -> jax.Array:
        """The 11 HEI components (constants.HEI_COMPONENTS) of a state."""
        return self.hei_and_back_gap(state)[0]

    def human_angles(self, state: PhysicsState) -> jax.Array:
        """The human's 7 joint angles (gait.JOINT_NAMES) at the state's time."""
        return gait.angles_rates_accels(self.gait, state.time_s, state.period_s, state.phase0)[0]

    # --- reset -------------------------------------------------------------------
    def reset(self, phase0, period_s) -> PhysicsState:
        """Human and exo in the same pose and velocity, the lowest sole point on the
        floor and the stance foot (the lower one) at rest."""
        phase0 = jnp.asarray(phase0, jnp.float32)
        period_s = jnp.asarray(period_s, jnp.float32)
        q, qd, _ = gait.angles_rates_accels(self.gait, jnp.zeros(()), period_s, phase0)
        qpos = jnp.concatenate([jnp.zeros(2), q])
        qvel = jnp.concatenate([jnp.zeros(2), qd])
        _, points, jacp = self.exo_kinematics(qpos, qvel)
        n_hei = len(self.hei_site_ids)
        contact_z = points[n_hei:, 2]
        lowest = jnp.argmin(contact_z)
        lowest_vel = jnp.einsum("vk,v->k", jacp[n_hei + lowest], qvel)[jnp.array([0, 2])]
        root_slide = jnp.array([0.0, -contact_z[lowest]])
        root_vel = -lowest_vel
        qpos = qpos.at[:2].set(root_slide)
        qvel = qvel.at[:2].set(root_vel)
        anchor = points[n_hei:, 0]
        return PhysicsState(
            exo_qpos=qpos, exo_qvel=qvel, human_root_pos=self.root_offset + root_slide,
            human_root_vel=root_vel, friction_anchor_x=anchor, time_s=jnp.zeros(()),
            period_s=period_s, phase0=phase0)


def exo_joint_state(state: PhysicsState):
    """The 14 exo signals of the observation (constants.EXO_SIGNALS): angle, rate pairs."""
    angles = state.exo_qpos[..., 2:]
    rates = state.exo_qvel[..., 2:]
    return jnp.stack([angles, rates], -1).reshape(*angles.shape[:-1], 14)


def simulate(model: CoupledModel, state: PhysicsState, n_substeps: int,
             torque_fn: Callable = None, carry=None):
    """Run `n_substeps` with torques from `torque_fn(state, carry) -> (torque, carry)`
    (default: passive, zero torque), under lax.scan; returns (state, carry, infos)."""
    if torque_fn is None:
        torque_fn = lambda s, c: (jnp.zeros(len(constants.ACTION_JOINTS)), c)

    def body(c, _):
        s, extra = c
        torque, extra = torque_fn(s, extra)
        s, info = model.substep(s, torque)
        return (s, extra), info

    (state, carry), infos = jax.lax.scan(body, (state, carry), None, length=n_substeps)
    return state, carry, infos
