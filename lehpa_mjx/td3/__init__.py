"""Pure-JAX TD3 (Fujimoto et al. 2018) for any Brax-API environment.

networks.py: actor, twin critic, observation normaliser. replay.py: circular
buffer pytree. losses.py: `make_losses`. learner.py: `TD3Config`, `make_train`
(pure, jittable `init` / `train_chunk`, over the devices of a `make_mesh`).
checkpoint.py: checkpoints of a run (save, restore with fallback) and the actor-only
policy tree. The host loop is lehpa_mjx.training.
"""

from lehpa_mjx.td3 import checkpoint
from lehpa_mjx.td3.checkpoint import CheckpointError
from lehpa_mjx.td3.learner import (
    TD3,
    LearnerState,
    TD3Config,
    TrainState,
    make_mesh,
    make_networks_for,
    make_train,
)

__all__ = [
    "TD3",
    "CheckpointError",
    "LearnerState",
    "TD3Config",
    "TrainState",
    "checkpoint",
    "make_mesh",
    "make_networks_for",
    "make_train",
]
