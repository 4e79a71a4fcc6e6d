"""Floating-point work of the paper learner's updates, from XLA's cost analysis of the
traced loss gradients (batch 4096, paper networks 512/512; no device needed):

    python experiments/scripts/learner_flops.py

One iteration of the paper preset is K = 16 critic updates and K / policy_delay = 8 actor
updates (and target updates). Prints JSON: flops of each and of one iteration's updates.
"""

import json

from lehpa_mjx.infra import runtime

if __name__ == "__main__":  # before jax and mujoco load: their flags, GL backend and logging
    runtime.configure()

import jax
import jax.numpy as jnp

from lehpa_mjx import td3
from lehpa_mjx import training
from lehpa_mjx.td3 import losses as td3_losses
from lehpa_mjx.td3 import networks as td3_networks
from lehpa_mjx.td3 import replay

OBS, ACT = 25, 4


def flops(fn, *args) -> float:
    analysis = jax.jit(fn).lower(*args).cost_analysis()
    return float((analysis[0] if isinstance(analysis, list) else analysis)["flops"])


def main():
    _, config = training.load_config("paper")
    cfg = config.td3
    networks = td3.make_networks_for(OBS, ACT, cfg)
    losses = td3_losses.make_losses(
        networks, gamma=cfg.gamma, tau=cfg.tau, target_noise=cfg.target_noise, target_noise_clip=cfg.target_noise_clip
    )
    actor = networks.init_actor(jax.random.key(0))
    critic = networks.init_critic(jax.random.key(1))
    normalizer = td3_networks.normalizer_init(OBS)
    b = cfg.batch_size
    batch = replay.Transition(
        obs=jnp.zeros((b, OBS)),
        action=jnp.zeros((b, ACT)),
        reward=jnp.zeros((b,)),
        next_obs=jnp.zeros((b, OBS)),
        terminated=jnp.zeros((b,)),
    )
    critic_grad = jax.value_and_grad(losses.critic_loss, has_aux=True)
    actor_grad = jax.value_and_grad(losses.actor_loss)
    critic_flops = flops(critic_grad, critic, actor, critic, normalizer, batch, jax.random.key(2))
    actor_flops = flops(actor_grad, actor, critic, normalizer, batch)
    k = cfg.grad_updates_per_step
    per_iteration = k * critic_flops + (k // cfg.policy_delay) * actor_flops
    print(
        json.dumps(
            {
                "batch_size": b,
                "hidden": [list(cfg.actor_hidden), list(cfg.critic_hidden)],
                "critic_update_gradient_flops": critic_flops,
                "actor_update_gradient_flops": actor_flops,
                "grad_updates_per_step": k,
                "policy_delay": cfg.policy_delay,
                "updates_per_iteration_flops": per_iteration,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
