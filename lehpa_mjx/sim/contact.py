"""The exoskeleton's contact laws (docs/design.md, Ground), as pure functions of the state.

Ground: at each contact point a Hunt-Crossley normal force k d + lambda d d'
(continuous at touchdown, never pulling) and stick-slip friction: a tangential
spring-damper towards the point's stick anchor, capped at mu_s N; beyond the cap
the point slips at mu_k N and its anchor follows. Knee stop: the same normal law
on the knee angle past the stop. Each law also returns its damping (the force's
derivative with respect to velocity, >= 0), which the implicit step takes.
Both laws take `xp`, the array module (jax.numpy, or numpy for lehpa_mjx.sim2sim's
float64 step against C MuJoCo), so that one law serves both.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp

from lehpa_mjx.sim import constants


class GroundForces(NamedTuple):
    """Per contact point (n_contact,): forces on the exo and their velocity derivatives."""

    normal: jax.Array  # N, >= 0
    friction: jax.Array  # N, world x
    anchor_x: jax.Array  # stick anchors after this substep, m
    normal_damping: jax.Array  # -d(normal)/d(vz), N s/m
    friction_damping: jax.Array  # -d(friction)/d(vx), N s/m


def ground_forces(
    pos,
    vel,
    anchor_x,
    *,
    rows,
    friction_stiffness_n_per_m,
    friction_damping_ns_per_m,
    friction_static,
    friction_dynamic,
    xp=jnp,
) -> GroundForces:
    """The penalty law at points pos, vel (n, 2: world x, z; m, m/s) with stick anchors
    anchor_x (n,); `rows` coincident points stand behind each site (ExoDesign)."""
    penetration = xp.maximum(-pos[:, 1], 0.0)
    in_contact = penetration > 0
    normal_damping = rows * constants.GROUND_HC_DAMPING_NS_PER_M2 * penetration  # N s/m, 0 at touchdown
    normal = rows * constants.GROUND_STIFFNESS_N_PER_M * penetration - normal_damping * vel[:, 1]
    pushing = in_contact & (normal > 0)
    normal = xp.where(pushing, normal, 0.0)  # never pulls
    anchor_x = xp.where(in_contact, anchor_x, pos[:, 0])
    stiffness, damping = rows * friction_stiffness_n_per_m, rows * friction_damping_ns_per_m
    stick = -stiffness * (pos[:, 0] - anchor_x) - damping * vel[:, 0]
    slipping = xp.abs(stick) > friction_static * normal
    slip = xp.sign(stick) * friction_dynamic * normal
    friction = xp.where(slipping, slip, stick)
    # A slipping point's anchor moves so that its spring holds the kinetic force.
    new_anchor = xp.where(slipping, pos[:, 0] + slip / stiffness, anchor_x)
    friction_damping = xp.where(in_contact & ~slipping, damping, 0.0)
    return GroundForces(normal, friction, new_anchor, xp.where(pushing, normal_damping, 0.0), friction_damping)


def knee_stop_torque(angle_rad, rate_rad_per_s, xp=jnp):
    """One-sided stops at constants.EXO_KNEE_STOP_RAD: (torque, d(torque)/d(rate) >= 0),
    zero until the knee passes its stop."""
    past = xp.maximum(constants.EXO_KNEE_STOP_RAD - angle_rad, 0.0)
    damping = constants.EXO_KNEE_STOP_DAMPING_NMS_PER_RAD2 * past
    torque = constants.EXO_KNEE_STOP_STIFFNESS_NM_PER_RAD * past - damping * rate_rad_per_s
    return xp.where(past > 0, xp.maximum(torque, 0.0), 0.0), xp.where(torque > 0, damping, 0.0)
