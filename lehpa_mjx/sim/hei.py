"""The human-exoskeleton interaction laws (paper Table 2), as pure functions.

Every strap is a linear spring-damper between a point (or, at the back, the pitch) of
the human and one of the exoskeleton. Signs: the force on the exoskeleton; the human
gets the opposite (equal and opposite by construction).
"""


def strap_force(stiffness, damping, exo_pos, human_pos, exo_vel, human_vel):
    """Force on the exo of linear spring-dampers (N): -k (x_exo - x_human) - c (v_exo - v_human).
    Broadcasts: per-strap k, c (n, 1) against positions (n, 2)."""
    return -stiffness * (exo_pos - human_pos) - damping * (exo_vel - human_vel)


def back_torsion_torque(stiffness, damping, exo_pitch, human_pitch, exo_pitch_rate, human_pitch_rate):
    """Torque on the exo trunk of the back's torsional spring-damper (N m)."""
    return -stiffness * (exo_pitch - human_pitch) - damping * (exo_pitch_rate - human_pitch_rate)
