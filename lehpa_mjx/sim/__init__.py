"""The simulation of the coupled human and exoskeleton (docs/design.md), with its data.

constants (every number of the paper and of the design), model (the MJCF), gait (the
reference motion), contact and hei (the force laws), physics (one substep), passive
(the benchmark), randomize (per-episode variation), calibrate and reconcile (fits of
the foot geometry and the reference angles to subject01's walk), subject, opensim and
stride (any walker's data), validation and fidelity (the walk against its measured
ground forces), subject_import (a walker's data made into a subject). The MJCF, gait
data, anthropometry and measured Delta ship beside these modules (`constants.MODELS_DIR`).
"""
