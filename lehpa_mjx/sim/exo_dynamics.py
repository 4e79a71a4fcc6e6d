"""The exoskeleton's rigid-body terms for one substep: point positions and Jacobians,
mass matrix, bias forces and body frames (`ExoKinematics`).

Two implementations of the same quantities: `PlanarExo` (default,
`PhysicsConfig.exo_dynamics="planar"`), closed form for a planar chain read from the MJX
model's arrays, so that per-episode masses, inertias, lengths and cuff sites act as in
MuJoCo; and `mjx_kinematics` (`"mjx"`), MJX's general tree code, the reference the closed
form is tested against. Why: MJX's general code was most of a substep's GPU time for a
9-DOF chain whose every quantity is a sum of planar rotations (docs/history.md, 2026-12-21).
Planar identities (phi_b, omega_b: body b's world pitch and rate, linear in q, qd): a
point's Jacobian column for hinge v is sign_v (r_z, -r_x), r from the dof's body origin;
M = sum_b m_b Jc_b' Jc_b + I_yy,b jw_b jw_b' + armature; at qacc = 0 a point accelerates
by -sum_k omega_k^2 l_k over the links to it, so the bias is sum_b m_b Jc_b' (a_b - g).
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

EXO_DYNAMICS = ("planar", "mjx")


class ExoKinematics(NamedTuple):
    """An exo configuration's rigid-body terms, world (x, z) throughout."""

    points: jax.Array  # (n_points, 2) world x, z of the given sites
    point_jac: jax.Array  # (n_points, nv, 2) d point / d qvel
    mass_matrix: jax.Array  # (nv, nv) joint-space inertia, armature included
    bias: jax.Array  # (nv,) Coriolis, centrifugal and gravity forces (MuJoCo's qfrc_bias)
    body_rot: jax.Array  # (nbody, 2 world, 2 body) world (x, z) of each body's x and z axes


def rot_y(angle):
    """World (x, z) of body axes (x, z) for a rotation `angle` about +y: (..., 2, 2)."""
    c, s = jnp.cos(angle), jnp.sin(angle)
    # columns: body x axis -> (c, -s), body z axis -> (s, c)
    return jnp.stack([jnp.stack([c, s], -1), jnp.stack([-s, c], -1)], -2)


def _perp(r):
    """d/dphi of a world vector r (x, z) rotated about +y by phi: (r_z, -r_x)."""
    return jnp.stack([r[..., 1], -r[..., 0]], -1)


def dofs_moving(m: mujoco.MjModel) -> np.ndarray:
    """(nbody, nv) float32: 1 where dof v moves body b (a dof of b or of an ancestor)."""
    moves = np.zeros((m.nbody, m.nv), np.float32)
    for b in range(1, m.nbody):
        a = b
        while a > 0:
            moves[b, m.dof_bodyid == a] = 1.0
            a = m.body_parentid[a]
    return moves


class PlanarExo:
    """Closed-form rigid-body terms of a planar exo model (module docstring). The tree's
    structure is read once from `mj_model` (host constants); every numeric field comes
    from the MJX model passed at call time (traced where it is randomised)."""

    def __init__(self, mj_model: mujoco.MjModel, site_ids):
        m = mj_model
        _check_planar(m, site_ids)
        self.nbody, self.nv = m.nbody, m.nv
        self.parent = np.asarray(m.body_parentid)
        self.site_ids = np.asarray(site_ids)
        self.site_body = np.asarray(m.site_bodyid[self.site_ids])
        # Per dof: its body, hinge sign (0 for a slide) and slide axis (world x, z; 0 for a hinge).
        self.dof_body = np.asarray(m.dof_bodyid)
        self.hinge_sign = np.zeros(m.nv)
        self.slide_axis = np.zeros((m.nv, 2))
        for j in range(m.njnt):
            v = m.jnt_dofadr[j]
            if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE:
                self.hinge_sign[v] = m.jnt_axis[j, 1]
            else:
                self.slide_axis[v] = m.jnt_axis[j, [0, 2]]
        self.body_dofs = [np.flatnonzero(self.dof_body == b) for b in range(m.nbody)]  # in joint order
        self.body_moved_by = dofs_moving(m)  # (nbody, nv)
        # The angular Jacobian of each body (constant: world pitch is linear in q).
        self.body_ang_jac = self.body_moved_by * self.hinge_sign  # (nbody, nv)

    def _chain(self, m: mjx.Model, qpos, qvel):
        """World pitch, pitch rate, origin and velocity-product acceleration (qacc = 0)
        of every body's origin; body 0 (world) fixed."""
        body_pos = m.body_pos[:, jnp.array([0, 2])]
        phi, omega = [jnp.zeros(())], [jnp.zeros(())]
        origin, accel = [jnp.zeros(2)], [jnp.zeros(2)]
        for b in range(1, self.nbody):
            p = self.parent[b]
            link = rot_y(phi[p]) @ body_pos[b]
            o = origin[p] + link
            hinges = [v for v in self.body_dofs[b] if self.hinge_sign[v] != 0]
            slides = [v for v in self.body_dofs[b] if self.hinge_sign[v] == 0]
            for v in slides:  # along world axes: a slide's parent is the world (_check_planar)
                o = o + jnp.asarray(self.slide_axis[v]) * qpos[v]
            phi.append(phi[p] + sum((self.hinge_sign[v] * qpos[v] for v in hinges), jnp.zeros(())))
            omega.append(omega[p] + sum((self.hinge_sign[v] * qvel[v] for v in hinges), jnp.zeros(())))
            origin.append(o)
            accel.append(accel[p] - omega[p] ** 2 * link)
        return jnp.stack(phi), jnp.stack(omega), jnp.stack(origin), jnp.stack(accel)

    def _jacobian(self, points, bodies, origin):
        """(n, nv, 2) Jacobians of world points fixed to `bodies` (host index array)."""
        r = points[:, None, :] - origin[self.dof_body][None, :, :]  # from each dof's axis
        columns = jnp.asarray(self.hinge_sign)[None, :, None] * _perp(r) + jnp.asarray(self.slide_axis)[None]
        return columns * jnp.asarray(self.body_moved_by[bodies])[:, :, None]

    def __call__(self, m: mjx.Model, qpos, qvel) -> ExoKinematics:
        phi, omega, origin, origin_accel = self._chain(m, qpos, qvel)
        rot = rot_y(phi)  # (nbody, 2, 2)
        xz = jnp.array([0, 2])
        site_pos = m.site_pos[self.site_ids][:, xz]
        points = origin[self.site_body] + jnp.einsum("sij,sj->si", rot[self.site_body], site_pos)
        point_jac = self._jacobian(points, self.site_body, origin)
        bodies = np.arange(1, self.nbody)
        com_link = jnp.einsum("bij,bj->bi", rot[1:], m.body_ipos[1:][:, xz])
        com = origin[1:] + com_link
        com_jac = self._jacobian(com, bodies, origin)  # (nbody - 1, nv, 2)
        com_accel = origin_accel[1:] - omega[1:, None] ** 2 * com_link
        mass = m.body_mass[1:]
        inertia_yy = m.body_inertia[1:, 1]
        ang_jac = jnp.asarray(self.body_ang_jac[1:])
        mass_matrix = (
            jnp.einsum("b,bvk,bwk->vw", mass, com_jac, com_jac)
            + jnp.einsum("b,bv,bw->vw", inertia_yy, ang_jac, ang_jac)
            + jnp.diag(m.dof_armature)
        )
        gravity = m.opt.gravity[xz]
        bias = jnp.einsum("bvk,b,bk->v", com_jac, mass, com_accel - gravity)
        return ExoKinematics(points, point_jac, mass_matrix, bias, rot)


def mjx_kinematics(m: mjx.Model, data0: mjx.Data, site_ids, site_dof_mask, qpos, qvel) -> ExoKinematics:
    """The same terms from MJX's general tree code (the reference for `PlanarExo`):
    kinematics, com, crb, rne, and the site Jacobians as mjx.jac computes them, with the
    dofs that move each site (`site_dof_mask`, (n_points, nv)) precomputed."""
    d = mjx.kinematics(m, data0.replace(qpos=qpos, qvel=qvel))
    d = mjx.com_pos(m, d)
    d = mjx.crb(m, d)
    d = mjx.com_vel(m, d)
    d = mjx.rne(m, d)
    points = d.site_xpos[site_ids]
    offset = points - d.subtree_com[1]  # cdof is about the com of the root subtree
    cdof = d.cdof  # (nv, 6) rotation, translation
    jacp = cdof[None, :, 3:] + jnp.cross(cdof[None, :, :3], offset[:, None, :])
    jacp = jacp * site_dof_mask[:, :, None]  # (n_points, nv, 3)
    xz = jnp.array([0, 2])
    body_rot = d.xmat[:, xz, :][:, :, xz]  # rows: world x, z; columns: body x, z axes
    return ExoKinematics(points[:, xz], jacp[:, :, xz], mjx.full_m(m, d), d.qfrc_bias, body_rot)


def _check_planar(m: mujoco.MjModel, site_ids) -> None:
    """Raise ValueError where the model breaks an assumption of `PlanarExo`."""
    identity = np.array([1.0, 0, 0, 0])
    problems = []
    if not np.allclose(m.body_quat, identity) or not np.allclose(m.body_iquat, identity):
        problems.append("a body or inertial frame is rotated (body_quat / body_iquat not identity)")
    if not np.allclose(m.site_quat[np.asarray(site_ids)], identity):
        problems.append("a site frame is rotated")
    if not np.allclose(m.jnt_pos, 0):
        problems.append("a joint axis is off its body's origin (jnt_pos != 0)")
    for j in range(m.njnt):
        b, kind, axis = m.jnt_bodyid[j], m.jnt_type[j], m.jnt_axis[j]
        if kind == mujoco.mjtJoint.mjJNT_HINGE:
            if not np.allclose(np.abs(axis), [0, 1, 0]):
                problems.append(f"joint {j}: a hinge not about +-y")
            later = [k for k in range(j + 1, m.njnt) if m.jnt_bodyid[k] == b]
            if later:
                problems.append(f"joint {j}: a hinge followed by another joint of its body")
        elif kind == mujoco.mjtJoint.mjJNT_SLIDE:
            if not (np.allclose(np.abs(axis), [1, 0, 0]) or np.allclose(np.abs(axis), [0, 0, 1])):
                problems.append(f"joint {j}: a slide not along x or z")
            if m.body_parentid[b] != 0:
                problems.append(f"joint {j}: a slide below the root (its axis would turn)")
        else:
            problems.append(f"joint {j}: type {kind} (only hinges and slides)")
    if problems:
        raise ValueError("PlanarExo: not a planar chain: " + "; ".join(problems) + ' (use exo_dynamics="mjx")')


class TreeCholesky:
    """x = A^-1 b for a symmetric positive-definite A with the sparsity of a kinematic
    tree's joint space: A[v, w] != 0 only where dof v is an ancestor of dof w or w of v
    (M, and every J' C J of points on the tree, have it). Cholesky with the dofs taken
    leaves first, MuJoCo's order for its L'DL: no fill-in, so the factor keeps that
    pattern and the zeros are skipped. Unrolled into elementwise operations, so that XLA
    fuses it over a batch into a few kernels; jax.scipy's cho_factor and cho_solve took
    three batched library calls per substep (bench profile's integrate stage)."""

    def __init__(self, dof_parent):
        n = len(dof_parent)
        ancestors = []
        for v in range(n):
            chain, a = set(), v
            while a >= 0:
                chain.add(a)
                a = int(dof_parent[a])
            ancestors.append(chain)
        self.order = np.arange(n)[::-1]  # leaves first
        dof = self.order
        coupled = np.array(
            [[dof[i] in ancestors[dof[j]] or dof[j] in ancestors[dof[i]] for j in range(n)] for i in range(n)]
        )
        # Symbolic factorisation: L[i, j] (i > j) is nonzero where A is or fill-in makes it.
        nonzero = np.tril(coupled)
        for j in range(n):
            for i in range(j + 1, n):
                nonzero[i, j] |= any(nonzero[i, k] and nonzero[j, k] for k in range(j))
        self.nonzero = nonzero  # (n, n) lower triangle of the factor, in `order`

    def __call__(self, a, b):
        """A^-1 b for one (n, n) matrix and (n,) vector (vmap for a batch)."""
        n, nz, dof = len(self.order), self.nonzero, self.order
        low: dict[tuple[int, int], jax.Array] = {}
        for j in range(n):
            diag = a[dof[j], dof[j]] - sum((low[j, k] ** 2 for k in range(j) if nz[j, k]), jnp.zeros(()))
            low[j, j] = jnp.sqrt(diag)
            for i in range(j + 1, n):
                if nz[i, j]:
                    dot = sum((low[i, k] * low[j, k] for k in range(j) if nz[i, k] and nz[j, k]), jnp.zeros(()))
                    low[i, j] = (a[dof[i], dof[j]] - dot) / low[j, j]
        y: list[jax.Array] = []
        for i in range(n):  # L y = P b
            y.append((b[dof[i]] - sum((low[i, k] * y[k] for k in range(i) if nz[i, k]), jnp.zeros(()))) / low[i, i])
        x: list = [None] * n
        for i in reversed(range(n)):  # L' x = y
            x[i] = (y[i] - sum((low[k, i] * x[k] for k in range(i + 1, n) if nz[k, i]), jnp.zeros(()))) / low[i, i]
        return jnp.stack(x)[np.argsort(self.order)]
