"""Hybrid inverse-forward dynamics of the coupled human and exoskeleton (docs/design.md).

One substep (dt = 0.5 ms), pure and jittable, vmapped over environments: the human's
joints follow the reference gait exactly and its root translation obeys
m a_com = sum F_HEI->human + m g (a_com = a_root + d^2/dt^2 c_rel(q_ref(t)), analytic);
the exoskeleton (root x, z, pitch and six joints) is forward dynamics of its MJCF
(`exo_dynamics`) under the actuators, the HEI straps (`hei.py`, equal and opposite; the
11 components on the exo, in its segment frames), the ground (`contact.py`: Hunt-Crossley
normal force and stick-slip friction at the exo contact points, or MuJoCo's soft contact
with `PhysicsConfig(contact="mujoco")`) and a stop at each exo knee. Integration:
semi-implicit Euler with every damper implicit, (M + theta dt D) dv = dt f (D = sum
J' C J), theta = 1/2 (`PhysicsConfig.damper_theta`); the reported forces are the ones
that acted (f - theta C J dv). Entry points: `CoupledModel`, `reset`, `substep`, `simulate`.
"""

import copy
import dataclasses
import hashlib
from typing import Callable, NamedTuple, Optional

import flax.struct
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from lehpa_mjx.sim import constants, contact, exo_dynamics, gait, hei, model as model_lib
from lehpa_mjx.sim.contact import GroundForces  # also physics.GroundForces, as before

CONTACT_MODES = ("penalty", "mujoco")
# CoupledModel attributes that `CoupledModel.varied` may replace per episode.
VARIED_FIELDS = frozenset(
    {
        "mjx_exo",
        "human",
        "hei_stiffness",
        "hei_damping",
        "back_torsion_stiffness",
        "back_torsion_damping",
        "friction_static",
        "friction_dynamic",
        "actuator_strength",
        "joint_damping_extra",
        "gait",
        "phase_modulation",
        "root_offset",
    }
)


@dataclasses.dataclass(frozen=True)
class PhysicsConfig:
    """Choices of the simulation core; the paper's coefficients are in constants."""

    # "penalty" (docs/design.md, Ground; default) or "mujoco": MuJoCo's soft contact with its
    # constraint solver, solref model.NATIVE_CONTACT_SOLREF (an acceleration-level
    # law, not the penalty law's N/m) and MuJoCo's pyramidal friction.
    contact: str = "penalty"
    # Stick anchor of the friction law (see module docstring), per contact point:
    # stiff enough that the elastic give of a loaded foot stays a few mm (with the
    # normal law's 2e4 N/m it reached 1 cm at push-off), soft enough for 2 kHz.
    friction_stiffness_n_per_m: float = 1e5
    friction_damping_ns_per_m: float = constants.GROUND_DAMPING_NS_PER_M
    gait_harmonics: int = gait.DEFAULT_HARMONICS
    dt_s: float = constants.PHYSICS_DT_S  # physics time step (validation halves it)
    # Weight of the end-of-substep velocity in every damper: 1/2 trapezoidal (the relative
    # velocity at the substep's start, like the positions and the human's velocity), 1
    # backward Euler (first order, numerically damped).
    damper_theta: float = 0.5
    # The exo's rigid-body terms: "planar", closed form (exo_dynamics.PlanarExo) and the
    # implicit step solved by exo_dynamics.TreeCholesky, or "mjx", MJX's general tree code
    # and jax.scipy's dense Cholesky (the code before the closed form; its reference).
    exo_dynamics: str = "planar"

    def __post_init__(self):
        if self.contact not in CONTACT_MODES:
            raise ValueError(f"contact={self.contact!r}; choose one of {CONTACT_MODES}")
        if self.exo_dynamics not in exo_dynamics.EXO_DYNAMICS:
            raise ValueError(f"exo_dynamics={self.exo_dynamics!r}; choose one of {exo_dynamics.EXO_DYNAMICS}")
        if self.friction_stiffness_n_per_m <= 0 or self.friction_damping_ns_per_m < 0:
            raise ValueError("friction stiffness must be > 0 and damping >= 0")
        if not 0 < self.dt_s <= 0.002:
            raise ValueError(f"PhysicsConfig.dt_s={self.dt_s}: choose a step in (0, 2 ms]")
        if not 0.5 <= self.damper_theta <= 1:  # below 1/2 a stiff damper is unstable
            raise ValueError(f"PhysicsConfig.damper_theta={self.damper_theta}: choose a value in [0.5, 1]")


@flax.struct.dataclass
class PhysicsState:
    """Everything that evolves, for one environment (add a leading axis to batch)."""

    exo_qpos: jax.Array  # (9,) root x, z (slide offsets, m), pitch, 6 joints (rad)
    exo_qvel: jax.Array  # (9,)
    human_root_pos: jax.Array  # (2,) world x, z of the hip centre, m
    human_root_vel: jax.Array  # (2,) m/s
    friction_anchor_x: jax.Array  # (n_contact,) stick anchors, world x, m
    substep: jax.Array  # () int32, substeps since reset (time is counted, never summed)
    time_s: jax.Array  # () time since reset, substep * dt
    period_s: jax.Array  # () gait cycle period
    phase0: jax.Array  # () gait phase at time 0, cycles (0 = right heel strike)


@flax.struct.dataclass
class SubstepInfo:
    """Signals at the start of a substep (before integration)."""

    hei: jax.Array  # (11,) constants.HEI_COMPONENTS, N and N m, on the exo
    foot_hei_n: jax.Array  # (4, 2) heel_r, toe_r, heel_l, toe_l forces on the exo (x, z)
    contact_x: jax.Array  # (n_contact,) world x of the exo contact points
    contact_z: jax.Array  # (n_contact,) world z (below 0: in the ground)
    contact_normal_n: jax.Array  # (n_contact,) normal ground force
    contact_friction_n: jax.Array  # (n_contact,) tangential ground force
    back_vertical_gap_m: jax.Array  # () exo back site z - human back site z
    exo_pitch_rad: jax.Array  # ()
    force_on_human_n: jax.Array  # (2,) sum of the HEI forces on the human, x and z


class Interaction(NamedTuple):
    """Forces on the exo at the start of a substep and what the implicit step needs."""

    qfrc: jax.Array  # (nv,) generalized force of every point and joint force
    damping: jax.Array  # (nv, nv) D = sum_p J_p' C_p J_p + joint dampers
    point_force: jax.Array  # (n_points, 2) world x, z: HEI sites, then contact points
    point_damping: jax.Array  # (n_points, 2) C_p, N s/m
    point_jac: jax.Array  # (n_points, nv, 2) world x, z
    joint_force: jax.Array  # (nv,) back torsion on the pitch, knee stops
    joint_damping: jax.Array  # (nv,)
    anchor_x: jax.Array  # (n_contact,) friction anchors after this substep
    human_sites: jax.Array  # (9, 2) world x, z of the human HEI sites
    human_q: tuple  # reference angles, rates and accelerations (7,) each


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
                pos.append(pos[p] + exo_dynamics.rot_y(phi[p]) @ self.body_pos[b])
        return jnp.stack(phi), jnp.stack(pos)

    def sites(self, root_pos, angles):
        """World (x, z) of the HEI sites (constants.HEI_SITES order) and the trunk angle."""
        phi, pos = self.bodies(root_pos, angles)
        rot = exo_dynamics.rot_y(phi[self.site_body])
        return pos[self.site_body] + jnp.einsum("sij,sj->si", rot, self.site_pos), phi[1]

    def com_offset(self, angles):
        """Centre of mass relative to the root (hip centre), (2,)."""
        phi, pos = self.bodies(jnp.zeros(2), angles)
        com = pos[1:] + jnp.einsum("bij,bj->bi", exo_dynamics.rot_y(phi[1:]), self.body_ipos[1:])
        return jnp.einsum("b,bi->i", self.body_mass[1:], com) / self.mass_kg

    def com_offset_accel(self, q, qd, qdd):
        """d^2/dt^2 of `com_offset` along q(t) with rate qd and acceleration qdd."""
        curve = lambda s: self.com_offset(q + s * qd + 0.5 * s * s * qdd)
        rate = lambda s: jax.jvp(curve, (s,), (jnp.ones(()),))[1]
        return jax.jvp(rate, (jnp.zeros(()),), (jnp.ones(()),))[1]


class CoupledModel:
    """The coupled system, built once from a wearer, an exo design and the wearer's gait
    (`gait_series`: the reference series, default subject01's, lehpa_mjx.sim.subject has
    others); static under jit."""

    def __init__(
        self,
        wearer: model_lib.Wearer = model_lib.Wearer(),
        exo: model_lib.ExoDesign = model_lib.ExoDesign(),
        config: PhysicsConfig = PhysicsConfig(),
        gait_series: Optional[gait.GaitSeries] = None,
    ):
        self.wearer, self.exo_design, self.config = wearer, exo, config
        self.mj_human = model_lib.human_spec(wearer, exo).compile()
        self.mj_exo = model_lib.exo_spec(wearer, exo).compile()
        self.mj_exo.opt.timestep = config.dt_s
        if config.contact == "penalty":
            # The explicit penalty law replaces MuJoCo's constraint solver.
            self.mj_exo.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
        self.mjx_exo = mjx.put_model(self.mj_exo, impl="jax")
        self.mjx_data0 = mjx.make_data(self.mj_exo, impl="jax")
        self.human = HumanKinematics(self.mj_human)
        self.weight_n = constants.GRAVITY_M_PER_S2 * (
            self.human.mass_kg + float(self.mj_exo.body_subtreemass[0])
        )  # the pair's
        self.gait = gait.load_reference_gait(config.gait_harmonics) if gait_series is None else gait_series
        if self.gait.n_harmonics != config.gait_harmonics:
            raise ValueError(
                f"the gait series has {self.gait.n_harmonics} harmonics, PhysicsConfig.gait_harmonics "
                f"{config.gait_harmonics}"
            )
        self.dt = float(self.mj_exo.opt.timestep)
        self.gravity = jnp.asarray(self.mj_exo.opt.gravity[[0, 2]])
        self.root_offset = jnp.asarray(self.mj_exo.body_pos[1, [0, 2]])  # slide origin of both roots

        m = self.mj_exo
        site = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, n)
        body = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n)
        self.hei_site_ids = np.array([site(f"exo_{s}") for s in constants.HEI_SITES])
        n_contact = 2 * exo.contact_points_per_foot
        self.contact_site_ids = np.array(
            [site(f"exo_contact_{side}_{k}") for side in constants.SIDES for k in range(n_contact // 2)]
        )
        self.n_contact = n_contact
        self.knee_dofs = np.array(
            [
                m.jnt_dofadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"exo_knee_{side}")]
                for side in constants.SIDES
            ]
        )
        self.point_site_ids = np.concatenate([self.hei_site_ids, self.contact_site_ids])
        # Bodies whose axes give the HEI components: trunk, thigh_r, shank_r, thigh_l, shank_l.
        self.frame_body_ids = np.array(
            [body(n) for n in ("exo_trunk", "exo_thigh_r", "exo_shank_r", "exo_thigh_l", "exo_shank_l")]
        )
        # point_dof_mask[p, v]: dof v moves point p (its body or an ancestor), for MJX's Jacobians.
        self.point_dof_mask = exo_dynamics.dofs_moving(m)[m.site_bodyid[self.point_site_ids]]
        if config.exo_dynamics == "planar":
            self.planar_exo = exo_dynamics.PlanarExo(m, self.point_site_ids)
            self.tree_solve = exo_dynamics.TreeCholesky(m.dof_parentid)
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
        self.n_hei = len(self.hei_site_ids)
        # What domain randomisation varies per episode (lehpa_mjx.sim.randomize, `varied`);
        # the nominal values here, host constants, so that the nominal model stays
        # constant under jit (Python floats: exact in reconcile's float64 ground law).
        self.back_torsion_stiffness = constants.BACK_TORSION_STIFFNESS_NM_PER_RAD
        self.back_torsion_damping = constants.BACK_TORSION_DAMPING_NMS_PER_RAD
        self.friction_static = constants.FRICTION_STATIC
        self.friction_dynamic = constants.FRICTION_DYNAMIC
        self.actuator_strength = np.ones(len(self.actuator_dof), np.float32)  # applied / commanded torque
        self.joint_damping_extra = np.zeros(m.nv, np.float32)  # viscous joint friction, N m s/rad
        self.phase_modulation = None  # gait.PhaseModulation of the walking pace, or None (steady)

    def varied(self, **fields) -> "CoupledModel":
        """A shallow copy with some of the per-episode fields replaced (arrays, traced
        ones too, under jit/vmap): mjx_exo, human, hei_stiffness, hei_damping,
        back_torsion_*, friction_*, actuator_strength, joint_damping_extra, gait,
        phase_modulation, root_offset. Everything structural stays shared."""
        unknown = set(fields) - VARIED_FIELDS
        if unknown:
            raise ValueError(
                f"CoupledModel.varied: {sorted(unknown)} are not per-episode fields ({sorted(VARIED_FIELDS)})"
            )
        out = copy.copy(self)
        for name, value in fields.items():
            setattr(out, name, value)
        return out

    def fingerprint(self) -> str:
        """sha256 of what the model was built from and of its per-episode fields: the key of
        its programs' traced-program cache (lehpa_mjx.infra.compile_cache)."""
        digest = hashlib.sha256(repr((self.wearer, self.exo_design, self.config)).encode())
        for name in sorted(VARIED_FIELDS):
            field = getattr(self, name)
            if isinstance(field, HumanKinematics):  # host arrays, not a pytree
                field = sorted(vars(field).items())
            for leaf in jax.tree.leaves(field):
                digest.update(name.encode() + np.asarray(leaf).tobytes())
        return digest.hexdigest()

    # --- pieces of a substep ---------------------------------------------------
    def exo_kinematics(self, qpos, qvel) -> exo_dynamics.ExoKinematics:
        """The exo's points (HEI sites, then contact points), their Jacobians, M, the bias
        forces and the body frames at (qpos, qvel) (config.exo_dynamics decides how)."""
        if self.config.exo_dynamics == "planar":
            return self.planar_exo(self.mjx_exo, qpos, qvel)
        return exo_dynamics.mjx_kinematics(
            self.mjx_exo, self.mjx_data0, self.point_site_ids, self.point_dof_mask, qpos, qvel
        )

    def exo_acceleration(self, kin: exo_dynamics.ExoKinematics, qfrc, damping):
        """qacc with the dampers implicit: (M + theta dt D) qacc = qfrc - bias, M and bias
        of `kin`, theta = config.damper_theta; solved by the tree's Cholesky (planar) or
        jax.scipy's dense one (mjx, as before the closed form)."""
        mass_matrix = kin.mass_matrix + self.config.damper_theta * self.dt * damping
        if self.config.exo_dynamics == "planar":
            return self.tree_solve(mass_matrix, qfrc - kin.bias)
        return jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(mass_matrix), qfrc - kin.bias)

    def exo_integrate(self, kin: exo_dynamics.ExoKinematics, qpos, qvel, qfrc, damping=None):
        """Semi-implicit Euler step of the exo (MuJoCo's Euler integrator; `damping`
        (nv, nv), default none, is taken implicitly), `kin` the rigid-body terms at
        (qpos, qvel). Returns (qpos, qvel, qacc)."""
        damping = jnp.zeros((self.mj_exo.nv,) * 2) if damping is None else damping
        qacc = self.exo_acceleration(kin, qfrc, damping)
        qvel = qvel + self.dt * qacc
        return qpos + self.dt * qvel, qvel, qacc

    def actuator_qfrc(self, torque):
        """Joint-space force of the 4 motors (constants.ACTION_JOINTS), clipped to their limits."""
        torque = jnp.clip(torque, -self.actuator_limit, self.actuator_limit) * self.actuator_strength
        return jnp.zeros(self.mj_exo.nv).at[self.actuator_dof].add(torque)

    def ground_forces(self, pos, vel, anchor_x, xp=jnp) -> GroundForces:
        """contact.ground_forces with this model's sole and friction (docs/design.md, Ground);
        `xp` the array module (numpy in lehpa_mjx.sim2sim)."""
        return contact.ground_forces(
            pos,
            vel,
            anchor_x,
            rows=self.exo_design.contact_rows,  # coincident points per site
            friction_stiffness_n_per_m=self.config.friction_stiffness_n_per_m,
            friction_damping_ns_per_m=self.config.friction_damping_ns_per_m,
            friction_static=self.friction_static,
            friction_dynamic=self.friction_dynamic,
            xp=xp,
        )

    def foot_totals(self, point_forces):
        """Each exo foot's total of a per-contact-point force (..., n_contact) -> (..., 2):
        right, left (numpy or jnp)."""
        per_foot = self.n_contact // 2
        return (point_forces.reshape(point_forces.shape[:-1] + (2, per_foot))).sum(-1)

    def knee_stop_torque(self, qpos, qvel, xp=jnp):
        """One-sided knee stops (contact.knee_stop_torque): (torque (2,), damping (2,))."""
        return contact.knee_stop_torque(qpos[self.knee_dofs], qvel[self.knee_dofs], xp=xp)

    def back_torque(self, qpos, qvel, human_pitch, human_pitch_rate):
        """The back's torsional spring-damper on the exo trunk (hei.back_torsion_torque), N m."""
        return hei.back_torsion_torque(
            self.back_torsion_stiffness,
            self.back_torsion_damping,
            qpos[self.pitch_dof],
            human_pitch,
            qvel[self.pitch_dof],
            human_pitch_rate,
        )

    def interaction(self, state: PhysicsState, kin: exo_dynamics.ExoKinematics) -> "Interaction":
        """HEI, ground and knee-stop forces at the start of a substep, before the implicit
        correction (see `Interaction`)."""
        q, qd, qdd = self.human_joint_motion(state.time_s, state.period_s, state.phase0)
        (h_sites, h_pitch), (h_vel, h_pitch_rate) = jax.jvp(
            self.human.sites, (state.human_root_pos, q), (state.human_root_vel, qd)
        )
        n_hei = self.n_hei
        pos2, jac2 = kin.points, kin.point_jac  # (n_points, 2), (n_points, nv, 2)
        vel2 = jnp.einsum("pvk,v->pk", jac2, state.exo_qvel)
        # Linear HEI spring-dampers: force on the exo; the human gets the opposite.
        f_hei = hei.strap_force(
            self.hei_stiffness[:, None], self.hei_damping[:, None], pos2[:n_hei], h_sites, vel2[:n_hei], h_vel
        )
        point_damping = jnp.broadcast_to(self.hei_damping[:, None], (n_hei, 2))  # (n_hei, 2) x, z
        torque_back = self.back_torque(state.exo_qpos, state.exo_qvel, h_pitch, h_pitch_rate)
        joint_force = jnp.zeros(self.mj_exo.nv).at[self.pitch_dof].set(torque_back)
        # Viscous joint friction of the exo (zero unless randomised), implicit like every damper.
        joint_force = joint_force - self.joint_damping_extra * state.exo_qvel
        joint_damping = jnp.asarray(self.joint_damping_extra).at[self.pitch_dof].add(self.back_torsion_damping)
        stop, stop_damping = self.knee_stop_torque(state.exo_qpos, state.exo_qvel)
        joint_damping = joint_damping.at[self.knee_dofs].add(stop_damping)
        joint_force = joint_force.at[self.knee_dofs].add(stop)
        anchor = state.friction_anchor_x
        if self.config.contact == "penalty":
            ground = self.ground_forces(pos2[n_hei:], vel2[n_hei:], anchor)
            f_points = jnp.concatenate([f_hei, jnp.stack([ground.friction, ground.normal], -1)])
            point_damping = jnp.concatenate(
                [point_damping, jnp.stack([ground.friction_damping, ground.normal_damping], -1)]
            )
            anchor = ground.anchor_x
        else:
            f_points, jac2 = f_hei, jac2[:n_hei]
        # Generalized damping D = sum_p J_p' C_p J_p (C_p diagonal in world x, z) + joint dampers.
        damping = jnp.einsum("pvk,pk,pwk->vw", jac2, point_damping, jac2) + jnp.diag(joint_damping)
        qfrc = jnp.einsum("pvk,pk->v", jac2, f_points) + joint_force
        return Interaction(
            qfrc=qfrc,
            damping=damping,
            point_force=f_points,
            point_damping=point_damping,
            point_jac=jac2,
            joint_force=joint_force,
            joint_damping=joint_damping,
            anchor_x=anchor,
            human_sites=h_sites,
            human_q=(q, qd, qdd),
        )

    def hei_signals(self, kin: exo_dynamics.ExoKinematics, point_force, joint_force):
        """The 11 HEI components (constants.HEI_COMPONENTS) from the forces on the exo:
        back torque, then each interface's force in its exo segment frame."""
        axes = kin.body_rot[self.frame_body_ids]  # (5, 2 world, 2 body)
        comps = jnp.einsum("fwb,fw->fb", axes, point_force[:5])  # (5, [n or S, t or V])
        return jnp.concatenate([joint_force[self.pitch_dof][None], comps.reshape(-1)])

    def substep(self, state: PhysicsState, torque) -> tuple[PhysicsState, SubstepInfo]:
        """Advance one physics step with the 4 motor torques (N m, ACTION_JOINTS order)."""
        kin = self.exo_kinematics(state.exo_qpos, state.exo_qvel)
        it = self.interaction(state, kin)
        qfrc = it.qfrc + self.actuator_qfrc(torque)
        n_hei = self.n_hei
        if self.config.contact == "penalty":
            exo_qpos, exo_qvel, qacc = self.exo_integrate(kin, state.exo_qpos, state.exo_qvel, qfrc, it.damping)
            damper_dv = self.config.damper_theta * self.dt * qacc  # the dampers' velocity change
            # The forces that acted: the implicit dampers' share of the velocity change removed.
            point_force = it.point_force - it.point_damping * jnp.einsum("pvk,v->pk", it.point_jac, damper_dv)
            joint_force = it.joint_force - it.joint_damping * damper_dv
            normal, friction = point_force[n_hei:, 1], point_force[n_hei:, 0]
        else:
            dn = self.mjx_data0.replace(qpos=state.exo_qpos, qvel=state.exo_qvel, qfrc_applied=qfrc)
            dn = mjx.step(self.mjx_exo, dn)  # MuJoCo's own integrator: the applied forces are explicit
            point_force, joint_force = it.point_force, it.joint_force
            exo_qpos, exo_qvel = dn.qpos, dn.qvel
            normal = friction = jnp.zeros(self.n_contact)
        f_hei = point_force[:n_hei]
        force_on_human = -jnp.sum(f_hei, axis=0)
        # Human root: m (a_root + c_rel'') = F_HEI->human + m g.
        q, qd, qdd = it.human_q
        accel = force_on_human / self.human.mass_kg + self.gravity - self.human.com_offset_accel(q, qd, qdd)
        root_vel = state.human_root_vel + self.dt * accel
        substep = state.substep + 1
        new_state = state.replace(  # type: ignore[attr-defined]  # added by flax.struct.dataclass
            exo_qpos=exo_qpos,
            exo_qvel=exo_qvel,
            human_root_pos=state.human_root_pos + self.dt * root_vel,
            human_root_vel=root_vel,
            friction_anchor_x=it.anchor_x,
            substep=substep,
            time_s=substep.astype(jnp.float32) * self.dt,
        )
        pos2 = kin.points
        info = SubstepInfo(
            hei=self.hei_signals(kin, point_force, joint_force),
            foot_hei_n=f_hei[5:],
            contact_x=pos2[n_hei:, 0],
            contact_z=pos2[n_hei:, 1],
            contact_normal_n=normal,
            contact_friction_n=friction,
            back_vertical_gap_m=pos2[0, 1] - it.human_sites[0, 1],
            exo_pitch_rad=state.exo_qpos[self.pitch_dof],
            force_on_human_n=force_on_human,
        )
        return new_state, info

    # --- observation helpers -----------------------------------------------------
    def hei_and_back_gap(self, state: PhysicsState):
        """The 11 HEI components (constants.HEI_COMPONENTS) of a state, before any
        velocity change, and the vertical gap between the two sides of the back
        interface (exo - human, m), from one kinematics pass."""
        kin = self.exo_kinematics(state.exo_qpos, state.exo_qvel)
        it = self.interaction(state, kin)
        hei = self.hei_signals(kin, it.point_force, it.joint_force)
        return hei, kin.points[0, 1] - it.human_sites[0, 1]

    def hei_components(self, state: PhysicsState) -> jax.Array:
        """The 11 HEI components (constants.HEI_COMPONENTS) of a state."""
        return self.hei_and_back_gap(state)[0]

    def human_angles(self, state: PhysicsState) -> jax.Array:
        """The human's 7 joint angles (gait.JOINT_NAMES) at the state's time."""
        return self.human_joint_motion(state.time_s, state.period_s, state.phase0)[0]

    def human_joint_motion(self, time_s, period_s, phase0):
        """The human's joint angles, rates and accelerations (7,) each at `time_s`: the
        reference gait at a steady pace, or with `phase_modulation` where one is set."""
        if self.phase_modulation is None:
            return gait.angles_rates_accels(self.gait, time_s, period_s, phase0)
        return gait.modulated_angles_rates_accels(self.gait, time_s, period_s, phase0, self.phase_modulation)

    # --- reset -------------------------------------------------------------------
    def reset(self, phase0, period_s) -> PhysicsState:
        """Human and exo in the same pose and velocity, the lowest sole point on the
        floor and the stance foot (the lower one) at rest."""
        phase0 = jnp.asarray(phase0, jnp.float32)
        period_s = jnp.asarray(period_s, jnp.float32)
        q, qd, _ = self.human_joint_motion(jnp.zeros(()), period_s, phase0)
        qpos = jnp.concatenate([jnp.zeros(2), q])
        qvel = jnp.concatenate([jnp.zeros(2), qd])
        kin = self.exo_kinematics(qpos, qvel)
        points = kin.points
        n_hei = len(self.hei_site_ids)
        contact_z = points[n_hei:, 1]
        lowest = jnp.argmin(contact_z)
        lowest_vel = jnp.einsum("vk,v->k", kin.point_jac[n_hei + lowest], qvel)
        root_slide = jnp.array([0.0, -contact_z[lowest]])
        root_vel = -lowest_vel
        qpos = qpos.at[:2].set(root_slide)
        qvel = qvel.at[:2].set(root_vel)
        anchor = points[n_hei:, 0]
        return PhysicsState(
            exo_qpos=qpos,
            exo_qvel=qvel,
            human_root_pos=self.root_offset + root_slide,
            human_root_vel=root_vel,
            friction_anchor_x=anchor,
            substep=jnp.zeros((), jnp.int32),
            time_s=jnp.zeros(()),
            period_s=period_s,
            phase0=phase0,
        )


def exo_joint_state(state: PhysicsState):
    """The 14 exo signals of the observation (constants.EXO_SIGNALS): angle, rate pairs."""
    angles = state.exo_qpos[..., 2:]
    rates = state.exo_qvel[..., 2:]
    return jnp.stack([angles, rates], -1).reshape(*angles.shape[:-1], 14)


def simulate(
    model: CoupledModel, state: PhysicsState, n_substeps: int, torque_fn: Optional[Callable] = None, carry=None
):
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
