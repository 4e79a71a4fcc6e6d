"""TD3 losses (Fujimoto et al. 2018): clipped double-Q target with target policy
smoothing, deterministic policy gradient on Q1, Polyak target update.

Noise scales are fractions of the action bound `a_max = networks.action_scale`,
so the same config works for any action scale.
"""

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from lehpa_mjx.td3 import networks as td3_networks
from lehpa_mjx.td3 import replay


class TD3Losses(NamedTuple):
    # (target_actor, target_critic, normalizer, reward, next_obs, terminated, noise[, next_privileged]) -> (batch,)
    target_q: Callable
    critic_loss: Callable  # (critic, target_actor, target_critic, normalizer, batch, rng) -> (loss, aux)
    actor_loss: Callable  # (actor, critic, normalizer, batch) -> loss
    polyak: Callable  # (target, online) -> target


def make_losses(
    networks: td3_networks.TD3Networks,
    *,
    gamma: float,
    tau: float,
    target_noise: float,
    target_noise_clip: float,
) -> TD3Losses:
    """Pure TD3 loss functions closed over the networks and hyper-parameters.

    Args:
      gamma: discount.
      tau: Polyak rate, target <- (1 - tau) target + tau online.
      target_noise: std of the target-smoothing noise, as a fraction of a_max.
      target_noise_clip: the noise is clipped to +-target_noise_clip * a_max.
    """
    a_max = networks.action_scale

    def target_q(
        target_actor_params, target_critic_params, normalizer, reward, next_obs, terminated, noise, next_privileged=None
    ):
        """y = r + gamma (1 - terminated) min_i Q_i'(s', clip(pi'(s') + eps, -a_max, a_max)).

        `noise` is standard normal of the action's shape; eps = clip(target_noise * a_max * noise,
        -target_noise_clip * a_max, target_noise_clip * a_max). Only termination masks the
        bootstrap; a truncated transition bootstraps from its true `next_obs`.
        """
        eps = jnp.clip(target_noise * a_max * noise, -target_noise_clip * a_max, target_noise_clip * a_max)
        next_action = networks.policy(target_actor_params, normalizer, next_obs)
        next_action = jnp.clip(next_action + eps, -a_max, a_max)
        next_q = jnp.min(networks.q(target_critic_params, normalizer, next_obs, next_action, next_privileged), axis=0)
        return reward + gamma * (1.0 - terminated) * next_q

    def critic_loss(
        critic_params, target_actor_params, target_critic_params, normalizer, batch: replay.Transition, rng
    ):
        """MSE(Q1, y) + MSE(Q2, y), y held fixed. Returns (loss, {"q_mean", "target_mean"})."""
        noise = jax.random.normal(rng, batch.action.shape, batch.action.dtype)
        y = jax.lax.stop_gradient(
            target_q(
                target_actor_params,
                target_critic_params,
                normalizer,
                batch.reward,
                batch.next_obs,
                batch.terminated,
                noise,
                batch.next_privileged,
            )
        )
        q = networks.q(critic_params, normalizer, batch.obs, batch.action, batch.privileged)  # (2, batch)
        loss = jnp.sum(jnp.mean(jnp.square(q - y[None]), axis=1))
        return loss, {"q_mean": jnp.mean(q), "target_mean": jnp.mean(y)}

    def actor_loss(actor_params, critic_params, normalizer, batch: replay.Transition):
        """-mean Q1(s, pi(s))."""
        action = networks.policy(actor_params, normalizer, batch.obs)
        return -jnp.mean(networks.q(critic_params, normalizer, batch.obs, action, batch.privileged)[0])

    def polyak(target_params, online_params):
        return jax.tree.map(lambda t, o: (1.0 - tau) * t + tau * o, target_params, online_params)

    return TD3Losses(target_q=target_q, critic_loss=critic_loss, actor_loss=actor_loss, polyak=polyak)
