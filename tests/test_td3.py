"""TD3 learner tests: hand-computed losses, replay buffer, probe environments with
known optimal Q, termination vs truncation, tracing, config (the host loop, its
checkpoints and resume: test_training.py)."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs import base as brax_base

from lehpa_mjx.td3 import losses as td3_losses
from lehpa_mjx.td3 import networks as td3_networks
from lehpa_mjx.td3 import replay
from lehpa_mjx.td3 import learner


pytestmark = pytest.mark.usefixtures("key_reuse_checks")  # tests/conftest.py


# --- probe environments (Brax API, unbatched) ----------------------------------------
class _ProbeEnv(brax_base.Env):
    obs_size = 1
    act_size = 1

    @property
    def observation_size(self):
        return self.obs_size

    @property
    def action_size(self):
        return self.act_size

    @property
    def backend(self):
        return "probe"

    def _state(self, obs, reward, done, info):
        return brax_base.State(
            pipeline_state=None, obs=obs, reward=jnp.float32(reward), done=jnp.float32(done), metrics={}, info=info
        )


class BanditEnv(_ProbeEnv):
    """One-step episodes, s ~ U(-1, 1), r = -(a - a*(s))^2 with a*(s) = 0.5 s, terminated.

    Optimal Q(s, a) = -(a - a*(s))^2, so Q(s, a*) = 0 and pi*(s) = 0.5 s.
    """

    def reset(self, rng):
        obs = jax.random.uniform(rng, (1,), minval=-1.0, maxval=1.0)
        return self._state(obs, 0.0, 0.0, {"truncation": jnp.float32(0.0)})

    def step(self, state, action):
        reward = -jnp.sum(jnp.square(action - 0.5 * state.obs))
        return self._state(state.obs, reward, 1.0, {"truncation": jnp.float32(0.0)})


class ChainEnv(_ProbeEnv):
    """Start in s = 0, then s = 1 forever; r = s (of the state left); episodes of 2 steps.

    truncate=True: the 2-step limit is a truncation, so Q(1) = 1 / (1 - gamma) and
    Q(0) = gamma Q(1). A learner bootstrapping from the reset obs instead of the true
    next obs would get Q(1) = 1 / (1 - gamma^2); one masking truncations, Q(1) = 1.
    truncate=False: the episode terminates, Q(1) = 1, Q(0) = gamma.
    """

    def __init__(self, truncate: bool):
        self.truncate = truncate

    def reset(self, rng):
        del rng
        return self._state(jnp.zeros((1,)), 0.0, 0.0, {"steps": jnp.int32(0), "truncation": jnp.float32(0.0)})

    def step(self, state, action):
        del action
        steps = state.info["steps"] + 1
        done = (steps >= 2).astype(jnp.float32)
        truncation = done if self.truncate else jnp.float32(0.0)
        return self._state(jnp.ones((1,)), state.obs[0], done, {"steps": steps, "truncation": truncation})


class HiddenContextChain(ChainEnv):
    """ChainEnv's 2-step terminating episodes with a context c ~ U(-1, 1) drawn at reset,
    paid as the reward of each step and shown only to the critic (info["privileged_obs"]).

    With gamma = 0.5, Q(s=0, c) = 1.5 c and Q(s=1, c) = c: a critic that sees c learns both;
    one that does not can only learn their means over c, 0. The target at s = 0 needs c at
    the next state, so this checks next_privileged as well.
    """

    privileged_observation_size = 1

    def __init__(self):
        super().__init__(truncate=False)

    def reset(self, rng):
        state = super().reset(rng)
        context = jax.random.uniform(rng, (1,), minval=-1.0, maxval=1.0)
        return state.replace(info={**state.info, "privileged_obs": context})

    def step(self, state, action):
        stepped = super().step(state, action)
        context = state.info["privileged_obs"]
        return stepped.replace(reward=context[0], info={**stepped.info, "privileged_obs": context})


class CountingEnv(ChainEnv):
    """Counts how often `step` is traced (cf. Brax sac/train_test.py)."""

    def __init__(self):
        super().__init__(truncate=True)
        self.step_traces = 0

    def step(self, state, action):
        self.step_traces += 1
        return super().step(state, action)


class NanEnv(_ProbeEnv):
    """A continuing env whose reward turns NaN from its 25th step on."""

    def reset(self, rng):
        del rng
        return self._state(jnp.zeros((1,)), 0.0, 0.0, {"truncation": jnp.float32(0.0)})

    def step(self, state, action):
        del action
        obs = state.obs + 1.0
        reward = jnp.where(obs[0] > 25.0, jnp.nan, 1.0)
        return self._state(obs, reward, 0.0, {"truncation": jnp.float32(0.0)})


TINY = dict(
    num_envs=8,
    batch_size=64,
    buffer_capacity=2048,
    actor_learning_rate=1e-3,
    critic_learning_rate=3e-3,
    tau=0.1,
    warmup_steps=64,
    actor_hidden=(16, 16),
    critic_hidden=(32, 32),
    action_scale=1.0,
)


def _train(env, config, chunks, iterations):
    td3 = learner.make_train(env, config)
    ts = td3.init(jax.random.key(config.seed))
    for _ in range(chunks):
        ts, metrics = td3.train_chunk(ts, iterations)
    return ts, jax.device_get(metrics)


def _q_and_action(config, env, ts, obs):
    networks = learner.make_networks_for(env.observation_size, env.action_size, config)
    obs = jnp.asarray(obs, jnp.float32)
    action = networks.policy(ts.learner.actor_params, ts.normalizer, obs)
    return np.asarray(networks.q(ts.learner.critic_params, ts.normalizer, obs, action)), np.asarray(action), networks


# --- hand-computed target and losses ------------------------------------------------
def _np_normalize(obs, data):
    mean, std = data.mean(0), data.std(0)
    return np.clip((obs - mean) / std, -10.0, 10.0)


def _np_actor(p, x, scale):
    h = np.maximum(x @ p["hidden_0"]["kernel"] + p["hidden_0"]["bias"], 0)
    h = np.maximum(h @ p["hidden_1"]["kernel"] + p["hidden_1"]["bias"], 0)
    return scale * np.tanh(h @ p["out"]["kernel"] + p["out"]["bias"])


def _np_critic(p, i, x, a):
    def dense(name, v):
        return v @ p[name]["kernel"][i] + p[name]["bias"][i]

    z = dense("state_1", np.maximum(dense("state_0", x), 0)) + dense("action", a)
    return dense("out", np.maximum(z, 0))[:, 0]


def _fill(params, rng, std):
    return jax.tree.map(lambda x: jnp.asarray(rng.normal(0.0, std, x.shape), jnp.float32), params)


def test_target_and_losses_match_hand_computation():
    scale, gamma, tau, noise_std, noise_clip = 0.8, 0.9, 0.1, 1.0, 0.3
    networks = td3_networks.make_networks(2, 1, scale, actor_hidden=(3, 3), critic_hidden=(3, 2))
    losses = td3_losses.make_losses(
        networks, gamma=gamma, tau=tau, target_noise=noise_std, target_noise_clip=noise_clip
    )
    rng = np.random.default_rng(0)
    actor = _fill(networks.init_actor(jax.random.key(0)), rng, 1.5)
    critic = _fill(networks.init_critic(jax.random.key(1)), rng, 1.0)
    target_actor = _fill(actor, rng, 1.5)
    target_critic = _fill(critic, rng, 1.0)
    seen = rng.normal(3.0, 2.0, (16, 2)).astype(np.float32)
    normalizer = td3_networks.normalizer_update(td3_networks.normalizer_init(2), jnp.asarray(seen))
    batch = replay.Transition(
        obs=jnp.asarray(rng.normal(3.0, 2.0, (4, 2)), jnp.float32),
        action=jnp.asarray(rng.uniform(-scale, scale, (4, 1)), jnp.float32),
        reward=jnp.asarray([1.0, -2.0, 0.5, 3.0], jnp.float32),
        next_obs=jnp.asarray(rng.normal(3.0, 2.0, (4, 2)), jnp.float32),
        terminated=jnp.asarray([0.0, 1.0, 0.0, 1.0], jnp.float32),
    )
    key = jax.random.key(42)
    noise = np.asarray(jax.random.normal(jax.random.clone(key), (4, 1), jnp.float32), np.float64)

    np_p = lambda tree: jax.tree.map(lambda x: np.asarray(x, np.float64), tree)["params"]
    pa, pc = np_p(actor), np_p(critic)["critics"]
    pta, ptc = np_p(target_actor), np_p(target_critic)["critics"]
    b = jax.tree.map(lambda x: np.asarray(x, np.float64), batch)
    s, s2 = _np_normalize(b.obs, seen), _np_normalize(b.next_obs, seen)
    eps = np.clip(noise_std * scale * noise, -noise_clip * scale, noise_clip * scale)
    a2 = np.clip(_np_actor(pta, s2, scale) + eps, -scale, scale)
    q2 = np.minimum(_np_critic(ptc, 0, s2, a2), _np_critic(ptc, 1, s2, a2))
    y = b.reward + gamma * (1.0 - b.terminated) * q2
    q1, q2_ = _np_critic(pc, 0, s, b.action), _np_critic(pc, 1, s, b.action)
    critic_loss = np.mean((q1 - y) ** 2) + np.mean((q2_ - y) ** 2)
    actor_loss = -np.mean(_np_critic(pc, 0, s, _np_actor(pa, s, scale)))
    assert np.abs(eps).max() == pytest.approx(noise_clip * scale)  # the clip is exercised

    got_y = losses.target_q(
        target_actor,
        target_critic,
        normalizer,
        batch.reward,
        batch.next_obs,
        batch.terminated,
        jnp.asarray(noise, jnp.float32),
    )
    np.testing.assert_allclose(got_y, y, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(got_y)[[1, 3]], [-2.0, 3.0])  # terminated: no bootstrap
    got_loss, aux = losses.critic_loss(critic, target_actor, target_critic, normalizer, batch, key)
    np.testing.assert_allclose(got_loss, critic_loss, rtol=1e-5)
    np.testing.assert_allclose(aux["q_mean"], np.mean([q1, q2_]), rtol=1e-5)
    np.testing.assert_allclose(losses.actor_loss(actor, critic, normalizer, batch), actor_loss, rtol=1e-5)
    for t, o, new in zip(
        jax.tree.leaves(target_actor), jax.tree.leaves(actor), jax.tree.leaves(losses.polyak(target_actor, actor))
    ):
        np.testing.assert_allclose(new, 0.9 * np.asarray(t) + 0.1 * np.asarray(o), rtol=1e-6)


# --- replay buffer ---------------------------------------------------------------------
def _transitions(values):
    v = jnp.asarray(values, jnp.float32)
    return replay.Transition(
        obs=v[:, None], action=-v[:, None], reward=v, next_obs=v[:, None] + 0.5, terminated=jnp.zeros_like(v)
    )


def test_replay_buffer_wraps_around_and_samples_only_filled_slots():
    buffer = replay.ReplayBuffer.create(5, 1, 1)
    assert buffer.capacity == 5
    keys = iter(jax.random.split(jax.random.key(0), 3))

    buffer = buffer.insert(_transitions([1, 2, 3]))
    assert (int(buffer.size), int(buffer.insert_index)) == (3, 3)
    sample = buffer.sample(next(keys), 300)
    assert set(np.asarray(sample.reward).tolist()) == {1.0, 2.0, 3.0}  # never an empty slot

    buffer = buffer.insert(_transitions([4, 5, 6]))
    assert (int(buffer.size), int(buffer.insert_index)) == (5, 1)
    np.testing.assert_array_equal(buffer.data.reward, [6, 2, 3, 4, 5])

    buffer = buffer.insert(_transitions([7, 8, 9]))
    assert (int(buffer.size), int(buffer.insert_index)) == (5, 4)
    np.testing.assert_array_equal(buffer.data.reward, [6, 7, 8, 9, 5])
    sample = buffer.sample(next(keys), 300)
    assert set(np.asarray(sample.reward).tolist()) == {5.0, 6.0, 7.0, 8.0, 9.0}
    np.testing.assert_array_equal(sample.obs[:, 0], sample.reward)  # fields stay aligned
    np.testing.assert_array_equal(sample.next_obs[:, 0], sample.reward + 0.5)
    np.testing.assert_array_equal(sample.action[:, 0], -sample.reward)
    with pytest.raises(ValueError, match="exceeds buffer capacity"):
        buffer.insert(_transitions(range(6)))


# --- probe environments with known optimal Q --------------------------------------------
def test_bandit_learns_optimal_action_and_q():
    config = learner.TD3Config(**{**TINY, "critic_hidden": (64, 64)}, grad_updates_per_step=4, gamma=0.9, seed=1)
    env = BanditEnv()
    ts, metrics = _train(env, config, chunks=2, iterations=300)
    obs = np.linspace(-0.9, 0.9, 7, dtype=np.float32)[:, None]
    _, action, networks = _q_and_action(config, env, ts, obs)
    np.testing.assert_allclose(action, 0.5 * obs, atol=0.06)  # pi*(s) = 0.5 s

    def q(offset):
        return np.asarray(
            networks.q(ts.learner.critic_params, ts.normalizer, jnp.asarray(obs), jnp.asarray(0.5 * obs + offset))
        )

    np.testing.assert_allclose(q(0.0), 0.0, atol=0.02)  # Q(s, a*) = 0
    for offset in (-0.3, 0.3):  # Q(s, a* +- 0.3) = -0.09
        np.testing.assert_allclose(q(offset), -0.09, atol=0.05)
    assert metrics["termination_rate"] == 1.0 and metrics["episode_length"] == 1.0


@pytest.mark.parametrize("truncate, q1, q0", [(True, 2.0, 1.0), (False, 1.0, 0.5)])
def test_truncation_bootstraps_and_termination_does_not(truncate, q1, q0):
    """gamma = 0.5: truncating chain Q(1) = 2, Q(0) = 1; terminating Q(1) = 1, Q(0) = 0.5."""
    config = learner.TD3Config(**TINY, gamma=0.5, seed=2)
    env = ChainEnv(truncate)
    ts, metrics = _train(env, config, chunks=2, iterations=150)
    q, _, _ = _q_and_action(config, env, ts, [[1.0], [0.0]])
    np.testing.assert_allclose(q[:, 0], q1, atol=0.1)  # both critics
    np.testing.assert_allclose(q[:, 1], q0, atol=0.1)
    assert metrics["termination_rate"] == (0.0 if truncate else 1.0)
    assert metrics["episode_length"] == 2.0 and metrics["episode_return"] == 1.0


def test_a_privileged_critic_learns_the_value_of_what_only_it_sees():
    config = learner.TD3Config(**TINY, gamma=0.5, seed=3)
    env = HiddenContextChain()
    ts, metrics = _train(env, config, chunks=2, iterations=150)
    networks = learner.make_networks_for(1, 1, config, privileged_size=1)
    context = np.linspace(-0.9, 0.9, 7, dtype=np.float32)[:, None]
    for s, value in ((0.0, 1.5), (1.0, 1.0)):
        obs = jnp.full_like(context, s)
        q = networks.q(ts.learner.critic_params, ts.normalizer, obs, jnp.zeros_like(obs), jnp.asarray(context))
        np.testing.assert_allclose(q, np.broadcast_to(value * context[:, 0], q.shape), atol=0.1)  # both critics
    stored = np.asarray(ts.buffer.data.privileged[: int(ts.buffer.size), 0])
    np.testing.assert_array_equal(stored, np.asarray(ts.buffer.data.next_privileged[: int(ts.buffer.size), 0]))
    assert stored.min() < -0.8 and stored.max() > 0.8 and metrics["episode_length"] == 2.0
    with pytest.raises(ValueError, match="1 privileged inputs; none given"):
        networks.q(ts.learner.critic_params, ts.normalizer, obs, jnp.zeros_like(obs))


# --- tracing, config ----------------------------------------------------------------------
def test_env_step_traced_once_across_chunks():
    env = CountingEnv()
    config = learner.TD3Config(**{**TINY, "warmup_steps": 16})
    td3 = learner.make_train(env, config)
    ts = td3.init(jax.random.key(0))
    for _ in range(3):
        ts, metrics = td3.train_chunk(ts, 4)
    assert env.step_traces == 1
    assert int(metrics["iteration"]) == 12
    # 2 warmup iterations, then K = 1 update per iteration; actor every 2nd update.
    assert int(metrics["grad_updates"]) == 10


def test_config_validation():
    with pytest.raises(ValueError, match="unknown TD3Config key.*'learning_rate'"):
        learner.TD3Config.from_dict({"learning_rate": 1e-3})
    with pytest.raises(ValueError, match=r"TD3Config\.gamma"):
        learner.TD3Config.from_dict({"gamma": 1.5})
    with pytest.raises(ValueError, match=r"TD3Config\.batch_size"):
        learner.TD3Config.from_dict({"batch_size": "64"})
    with pytest.raises(ValueError, match=r"TD3Config\.num_envs"):
        learner.TD3Config(num_envs=True)
    with pytest.raises(ValueError, match=r"TD3Config\.actor_hidden"):
        learner.TD3Config.from_dict({"actor_hidden": [64, 0]})
    with pytest.raises(ValueError, match=r"TD3Config\.num_envs.*buffer_capacity"):
        learner.TD3Config(num_envs=64, buffer_capacity=32)
    with pytest.raises(ValueError, match=r"unknown TD3Config key.*'preset'"):
        learner.TD3Config.from_dict({"preset": "paper"})  # named variants are JSON configs now
    config = learner.TD3Config.from_dict({"num_envs": 8, "tau": 1, "critic_hidden": [4, 4]})
    assert config.tau == 1.0 and isinstance(config.tau, float)
    assert config.critic_hidden == (4, 4) and config.num_envs == 8
    assert learner.TD3Config.from_dict(json.loads(json.dumps(config.to_dict()))) == config
    # The defaults are the paper's networks (docs/design.md, The learner).
    assert learner.TD3Config().actor_hidden == learner.TD3Config().critic_hidden == (512, 512)
