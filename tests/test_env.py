"""E2EDRL environment: reward Eq. (3)-(4) by hand, termination vs truncation, the
action clip and the PD torque limit, one trace per jit, the oracle against passive
mode (physics sanity), TD3 learning on the env, a Brax PPO run, config errors.

Kept small for a 2-core CI machine: one CoupledModel, few envs, short horizons,
each jitted function compiled once (module-scoped fixtures).
"""

import dataclasses
import functools
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lehpa_mjx.infra import cli
from lehpa_mjx import env as env_lib
from lehpa_mjx.sim import constants, physics
from lehpa_mjx import td3
from lehpa_mjx import train as train_lib
from lehpa_mjx import training

# Paper Table 3, written out here on purpose (not read from constants).
TABLE3_W = {"back": 0.4, "thigh": 0.15, "shank": 0.15}
TABLE3_K = {"T_pitch": 0.5, "F_S": 0.25, "F_V": 0.25, "F_n": 0.75, "F_t": 0.25}
TABLE3_DELTA = {"T_pitch": 4.5, "F_S": 250.0, "F_V": 300.0, "F_nT": 150.0, "F_tT": 50.0, "F_nS": 60.0, "F_tS": 6.0}
SHORT_HORIZON_STEPS = 3


def hand_reward(hei, delta):
    """Eq. (3)-(4) written out term by term; hei, delta in HEI_COMPONENTS order."""
    f = [h / d for h, d in zip(hei, delta)]
    back = math.exp(-(0.5 * f[0] ** 2 + 0.25 * f[1] ** 2 + 0.25 * f[2] ** 2))
    legs = [math.exp(-(0.75 * f[i] ** 2 + 0.25 * f[i + 1] ** 2)) for i in (3, 5, 7, 9)]
    return 0.4 * back + 0.15 * sum(legs)


pytestmark = pytest.mark.usefixtures("key_reuse_checks")  # tests/conftest.py


class CountingEnv(env_lib.ExoEnv):
    """Counts how often `step` is traced (Python calls under jit)."""

    step_traces = 0

    def step(self, state, action):
        type(self).step_traces += 1
        return super().step(state, action)


@pytest.fixture(scope="module")
def model():
    return physics.CoupledModel()


@pytest.fixture(scope="module")
def env(model):
    """A short time limit (3 policy steps), PD control, measured Delta."""
    horizon = SHORT_HORIZON_STEPS * constants.POLICY_DT_S
    return CountingEnv(env_lib.EnvConfig(horizon_s=horizon), model)


@pytest.fixture(scope="module")
def jit_step(env):
    return jax.jit(env.step)


@pytest.fixture(scope="module")
def start(env):
    return jax.jit(env.reset_to)(0.1, 1.1)


# --- reward --------------------------------------------------------------------------
def test_reward_matches_hand_computation_with_table3():
    paper_delta = [TABLE3_DELTA[k] for k in ("T_pitch", "F_S", "F_V")] + [
        TABLE3_DELTA[k] for _ in range(2) for k in ("F_nT", "F_tT", "F_nS", "F_tS")
    ]
    np.testing.assert_allclose(env_lib.load_delta("paper"), paper_delta)
    # Half of Delta on the back and right leg, zero on the left leg:
    hei = [0.5 * d for d in paper_delta[:7]] + [0.0] * 4
    expected = 0.4 * math.exp(-0.25 * (0.5 + 0.25 + 0.25)) + 0.15 * 2 * math.exp(-0.25 * (0.75 + 0.25)) + 0.3
    assert hand_reward(hei, paper_delta) == pytest.approx(expected, rel=1e-12)
    assert float(env_lib.reward(jnp.asarray(hei), paper_delta)) == pytest.approx(expected, rel=1e-6)
    # Arbitrary signed forces, and the five local terms of Eq. (4).
    rng = np.random.default_rng(0)
    for _ in range(5):
        hei = (rng.normal(size=11) * np.asarray(paper_delta)).tolist()
        assert float(env_lib.reward(jnp.asarray(hei), paper_delta)) == pytest.approx(
            hand_reward(hei, paper_delta), rel=1e-5
        )
    local = env_lib.local_rewards(jnp.zeros(11), paper_delta)
    np.testing.assert_allclose(local, np.ones(5))
    assert float(env_lib.reward(jnp.zeros(11), paper_delta)) == pytest.approx(1.0)


def test_measured_delta_is_the_passive_runs_and_ships_with_the_models(tmp_path):
    """The env reads models/delta_measured.json (package data), the copy of the committed
    passive run's measurement; bad files are named errors."""
    assert constants.DELTA_MEASURED_JSON.parent == constants.MODELS_DIR
    measured = json.loads((constants.RESULTS_DIR / "passive" / "passive.json").read_text())["delta_measured"]
    assert json.loads(constants.DELTA_MEASURED_JSON.read_text())["delta_measured"] == measured
    np.testing.assert_allclose(
        env_lib.load_delta("measured"), [measured[c] for c in constants.HEI_COMPONENTS], rtol=1e-6
    )
    with pytest.raises(FileNotFoundError, match="lehpa_mjx.sim.passive"):
        env_lib.load_delta("measured", tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="delta_measured"):
        env_lib.load_delta("measured", bad)
    bad.write_text(json.dumps({"delta_measured": {"T_pitch": 1.0}}))
    with pytest.raises(ValueError, match="F_S"):
        env_lib.load_delta("measured", bad)
    bad.write_text(json.dumps({"delta_measured": {c: -1.0 for c in constants.HEI_COMPONENTS}}))
    with pytest.raises(ValueError, match="> 0"):
        env_lib.load_delta("measured", bad)


def test_step_reward_is_eq3_on_the_final_hei(env, jit_step, start):
    assert start.obs.shape == (25,) and float(start.reward) == 0.0
    np.testing.assert_allclose(start.obs[14:], 0.0, atol=1e-3)  # same pose, no deflection
    state = jit_step(start, jnp.array([0.1, -0.1, 0.05, 0.0]))
    assert state.obs.shape == (env.observation_size,) and env.action_size == 4
    hei = np.asarray(state.obs[14:], np.float64)  # raw obs: HEI at the end of the step
    assert np.abs(hei).max() > 1.0  # the human walked on: forces are not trivially zero
    delta = json.loads(constants.DELTA_MEASURED_JSON.read_text())["delta_measured"]
    delta = [delta[c] for c in constants.HEI_COMPONENTS]
    assert float(state.reward) == pytest.approx(hand_reward(hei, delta), rel=1e-5)
    np.testing.assert_allclose(state.obs[:14], physics.exo_joint_state(state.pipeline_state.physics))


def test_rms_reward_is_eq3_on_the_substep_rms(env, model, start):
    """reward_hei="rms": Eq. (3) on sqrt(mean over the 80 substeps of F^2), Table 3 Delta."""
    rms_env = env_lib.ExoEnv(dataclasses.replace(env.config, reward_hei="rms", delta="paper"), model)
    state = jax.jit(rms_env.step)(start, jnp.array([0.1, -0.1, 0.05, 0.0]))
    hei_rms = np.sqrt(np.asarray(state.info["hei_sq_mean"], np.float64))
    paper_delta = env_lib.load_delta("paper").tolist()
    assert float(state.reward) == pytest.approx(hand_reward(hei_rms, paper_delta), rel=1e-5)
    # Not the end-of-step value: the force changed within the step.
    end_reward = hand_reward(np.asarray(state.obs[14:], np.float64), paper_delta)
    assert abs(float(state.reward) - end_reward) > 1e-3


def test_a_config_recorded_before_the_ramp_loads_with_the_held_target():
    held = env_lib.EnvConfig(target_interpolation="hold", filter_cutoff_hz=8.0)
    old = {k: v for k, v in held.to_dict().items() if k != "target_interpolation"}
    assert env_lib.EnvConfig.from_dict(env_lib.recorded_env_dict(old)) == held
    assert env_lib.EnvConfig.from_dict(env_lib.recorded_env_dict(env_lib.EnvConfig().to_dict())) == env_lib.EnvConfig()
    assert env_lib.recorded_env_dict({}) == {}  # no record: the defaults
    with pytest.raises(ValueError, match="target_interpolation"):
        env_lib.EnvConfig(target_interpolation="linear")


# --- episode flags -----------------------------------------------------------------------
def test_time_limit_is_a_truncation_not_a_termination(jit_step, start):
    state = start
    for k in range(1, SHORT_HORIZON_STEPS + 1):
        state = jit_step(state, jnp.zeros(4))
        last = k == SHORT_HORIZON_STEPS
        assert int(state.pipeline_state.step) == k
        assert float(state.done) == float(last)
        assert float(state.info["truncation"]) == float(last)
        assert float(state.metrics["termination"]) == 0.0
    assert "steps" not in state.info  # Brax's EpisodeWrapper owns info["steps"]


@pytest.mark.parametrize("what", ["pitch", "gap", "nonfinite"])
def test_early_termination_is_not_a_truncation(jit_step, start, what):
    phys = start.pipeline_state.physics
    if what == "pitch":  # |exo trunk pitch| > pi/9
        phys = phys.replace(exo_qpos=phys.exo_qpos.at[env_lib.PITCH_INDEX].set(1.0))
    elif what == "gap":  # back vertical gap > 0.3 m
        phys = phys.replace(human_root_pos=phys.human_root_pos + jnp.array([0.0, 1.0]))
    else:
        phys = phys.replace(exo_qvel=phys.exo_qvel.at[3].set(jnp.nan))
    state = jit_step(start.replace(pipeline_state=start.pipeline_state.replace(physics=phys)), jnp.zeros(4))
    assert float(state.done) == 1.0
    assert float(state.info["truncation"]) == 0.0
    assert float(state.metrics["termination"]) == 1.0
    assert float(state.metrics["nonfinite"]) == float(what == "nonfinite")
    assert np.all(np.isfinite(state.obs)) and np.isfinite(float(state.reward))
    if what == "nonfinite":
        assert float(state.reward) == 0.0


# --- action clip, PD torque limit, tracing ------------------------------------------------
def test_action_is_clipped_and_torque_limited(env, jit_step, start):
    big = jit_step(start, jnp.array([10.0, -10.0, 10.0, -10.0]))
    at_limit = jit_step(start, constants.ACTION_SCALE_RAD * jnp.array([1.0, -1.0, 1.0, -1.0]))
    for a, b in zip(jax.tree.leaves(big.pipeline_state), jax.tree.leaves(at_limit.pipeline_state)):
        np.testing.assert_array_equal(a, b)
    # P pi/10 = 126 N m > 100 N m: the PD saturates at the limit and never exceeds it.
    limit = env.config.torque_limit_nm
    assert env.config.pd_p_nm_per_rad * constants.ACTION_SCALE_RAD > limit
    assert float(big.metrics["max_abs_torque_nm"]) == pytest.approx(limit, rel=1e-6)
    small = jit_step(start, jnp.full(4, 0.01, jnp.float32))
    assert 0.0 < float(small.metrics["max_abs_torque_nm"]) < limit
    # The ramp (no low-pass by default) ends the step at increment + angle, the next ramp's start.
    assert env.config.target_interpolation == "ramp" and env.filter_alpha == 1.0
    theta0 = start.pipeline_state.physics.exo_qpos[env.joint_dof]
    target = theta0 + constants.ACTION_SCALE_RAD * jnp.array([1.0, -1.0, 1.0, -1.0])
    np.testing.assert_allclose(big.pipeline_state.filtered_target, target, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(big.pipeline_state.previous_target, big.pipeline_state.filtered_target)
    # The ramp starts at the previous step's target: from another start the torques differ.
    elsewhere = start.replace(
        pipeline_state=start.pipeline_state.replace(previous_target=theta0 + jnp.array([0.2, 0.0, 0.0, 0.0]))
    )
    moved = jit_step(elsewhere, jnp.full(4, 0.01, jnp.float32))
    assert abs(float(moved.metrics["max_abs_torque_nm"]) - float(small.metrics["max_abs_torque_nm"])) > 2.0
    np.testing.assert_allclose(moved.pipeline_state.filtered_target, theta0 + 0.01, rtol=1e-6, atol=1e-6)


def test_observation_history_and_previous_action(env, model, jit_step, start):
    """obs = this step's 25 signals, those of the 2 steps before (the reset's repeated at
    first), the last action (clipped, rad); the motion is the plain env's. The mirror
    swaps the legs in every frame and in the action."""
    config = dataclasses.replace(env.config, observation_history=3, observe_previous_action=True)
    stacked = env_lib.ExoEnv(config, model)
    names = config.observation_names
    assert stacked.observation_size == len(names) == 3 * 25 + 4
    obs_index, action_index = stacked.mirror_indices
    assert [names[i] for i in obs_index][names.index("F_tRS_t-2")] == "F_tLS_t-2"
    assert [names[i] for i in obs_index][names.index("action_knee_l")] == "action_knee_r"
    assert [names[i] for i in obs_index][names.index("exo_pitch_t-1")] == "exo_pitch_t-1"
    assert action_index == (2, 3, 0, 1)
    first = jax.jit(stacked.reset_to)(0.1, 1.1)
    np.testing.assert_array_equal(first.obs, jnp.concatenate([start.obs] * 3 + [jnp.zeros(4)]))
    action = jnp.array([0.05, -1.0, 0.0, 0.02])  # knee_r past the clip
    step = jax.jit(stacked.step)
    one = step(first, action)
    two = step(one, -action)
    plain = jit_step(jit_step(start, action), -action)
    np.testing.assert_array_equal(two.obs[:25], plain.obs)
    np.testing.assert_array_equal(two.obs[25:50], one.obs[:25])
    np.testing.assert_array_equal(two.obs[50:75], start.obs)
    clipped = jnp.clip(-action, -constants.ACTION_SCALE_RAD, constants.ACTION_SCALE_RAD)
    np.testing.assert_array_equal(two.obs[75:], clipped)
    with pytest.raises(ValueError, match="scale_observations scales the 25 signals only"):
        dataclasses.replace(config, scale_observations=True)


def _rollout_fn(env, policy, n_steps):
    """Jitted: states (batched) -> per-step metrics, ignoring done (no auto-reset)."""

    def run(state):
        def body(s, _):
            s = jax.vmap(env.step)(s, policy(s))
            return s, (s.metrics["hei_abs_mean"], s.metrics["joint_error_rad"], s.metrics["termination"])

        return jax.lax.scan(body, state, None, length=n_steps)[1]

    return jax.jit(run)


def test_oracle_tracks_the_human_better_than_passive(env, model):
    starts = jax.jit(jax.vmap(env.reset_to))(jnp.array([0.0, 0.25, 0.5, 0.75]), jnp.array([0.8, 1.0, 1.2, 1.39]))
    before = CountingEnv.step_traces
    oracle_run = _rollout_fn(env, env.oracle_policy, 25)  # 1 s
    oracle = oracle_run(starts)
    assert CountingEnv.step_traces == before + 1  # traced once for the scan
    oracle_run(starts)
    assert CountingEnv.step_traces == before + 1  # and not again
    passive_env = env_lib.ExoEnv(dataclasses.replace(env.config, control="passive"), model)
    passive = _rollout_fn(passive_env, passive_env.passive_policy, 25)(starts)
    (hei_o, err_o, term_o), (hei_p, err_p, term_p) = oracle, passive
    assert float(term_o.sum()) == 0.0 and float(term_p.sum()) == 0.0
    assert float(hei_o.mean()) < 0.9 * float(hei_p.mean()), (hei_o.mean(), hei_p.mean())
    assert float(err_o.mean()) < float(err_p.mean()), (err_o.mean(), err_p.mean())


# --- learners ----------------------------------------------------------------------------
def test_td3_improves_over_random_warmup(model):
    """Tiny TD3 (16 envs, 64-unit networks): the mean reward per step and the
    termination rate after ~9k env steps beat those of the random warm-up."""
    CountingEnv.step_traces = 0
    env = CountingEnv(env_lib.EnvConfig(), model)
    config = td3.TD3Config(
        num_envs=16,
        batch_size=128,
        buffer_capacity=20_000,
        warmup_steps=800,
        grad_updates_per_step=4,
        actor_hidden=(64, 64),
        critic_hidden=(64, 64),
    )
    learner = td3.make_train(env, config)
    ts = learner.init(jax.random.key(0))
    ts, warmup = learner.train_chunk(ts, 50)  # all random actions
    assert CountingEnv.step_traces == 1  # the whole iteration is one trace of env.step
    late = []
    for _ in range(11):
        ts, m = learner.train_chunk(ts, 50)
        late.append(jax.device_get(m))
    assert CountingEnv.step_traces == 1
    assert not any(bool(m["nonfinite"]) for m in late)
    terminations = lambda m: float(m["termination_rate"] * m["episodes"]) if m["episodes"] else 0.0
    assert float(warmup["termination_rate"]) > 0.5  # random increments knock the exo over
    # Early updates dip below the warm-up (the critic is still wrong); the last
    # three chunks, averaged against chunk-to-chunk noise, must beat it.
    final_reward = np.mean([float(m["reward_mean"]) for m in late[-3:]])
    assert final_reward > float(warmup["reward_mean"]) + 0.05, (
        warmup["reward_mean"],
        [float(m["reward_mean"]) for m in late],
    )
    assert sum(terminations(m) for m in late[-3:]) < terminations(warmup)


def test_a_step_keeps_the_metric_keys_it_was_given(jit_step, start):
    """Brax's convention (its EvalWrapper adds metrics["reward"]): a key the env does not write
    passes through a step unchanged, so a wrapper's state tree stays the same."""
    given = start.replace(metrics={**start.metrics, "reward": jnp.float32(7.0)})
    after = jit_step(given, jnp.zeros(4))
    assert set(after.metrics) == set(given.metrics)
    assert float(after.metrics["reward"]) == 7.0
    assert float(after.metrics["termination"]) in (0.0, 1.0)


@pytest.mark.slow  # 70 s on the CPU; test_a_step_keeps_the_metric_keys_it_was_given covers what they need
def test_brax_ppo_and_sac_run_with_evaluations_on(model):
    """Brax's agents at their evaluation settings (PPO's run_evals=True; SAC evaluates always),
    tiny: the evaluator's wrapped state keeps its tree from step to step."""
    from brax.training.agents.ppo import networks as ppo_networks
    from brax.training.agents.ppo import train as ppo
    from brax.training.agents.sac import networks as sac_networks
    from brax.training.agents.sac import train as sac

    env, episode_length = env_lib.brax_training_env(env_lib.EnvConfig(substeps_per_step=8, horizon_s=0.32), model)
    assert not env.config.time_limit and env.config.normalized_actions
    runs = {
        "ppo": lambda progress_fn: ppo.train(
            environment=env,
            num_timesteps=64,
            episode_length=4,
            num_envs=4,
            unroll_length=4,
            batch_size=4,
            num_minibatches=2,
            num_updates_per_batch=1,
            num_evals=2,
            num_eval_envs=2,
            run_evals=True,
            network_factory=functools.partial(
                ppo_networks.make_ppo_networks, policy_hidden_layer_sizes=(8,), value_hidden_layer_sizes=(8,)
            ),
            progress_fn=progress_fn,
            seed=0,
        ),
        "sac": lambda progress_fn: sac.train(
            environment=env,
            num_timesteps=64,
            episode_length=4,
            num_envs=4,
            batch_size=4,
            min_replay_size=8,
            max_replay_size=64,
            grad_updates_per_step=1,
            num_evals=2,
            num_eval_envs=2,
            network_factory=functools.partial(sac_networks.make_sac_networks, hidden_layer_sizes=(8,)),
            progress_fn=progress_fn,
            seed=0,
        ),
    }
    for name, train in runs.items():
        progress = []
        _, params, _ = train(lambda step, m: progress.append((step, m)))
        assert [step for step, _ in progress] == [0, 64], name
        assert all(np.isfinite(float(m["eval/episode_reward"])) for _, m in progress), name
        for v in jax.tree.leaves(params):
            assert np.all(np.isfinite(np.asarray(v))), name


def test_brax_episode_wrapper_truncates_at_its_episode_length(model):
    env, _ = env_lib.brax_training_env(env_lib.EnvConfig(), model)
    wrapped = env_lib.wrap_for_brax(env, episode_length=2)
    state = jax.jit(wrapped.reset)(jax.random.split(jax.random.PRNGKey(0), 2))

    step = jax.jit(wrapped.step)
    flags = []
    for _ in range(2):
        state = step(state, jnp.zeros((2, 4)))
        flags.append((state.done, state.info["truncation"], state.info["steps"]))
    (d1, t1, s1), (d2, t2, s2) = flags
    np.testing.assert_array_equal(d1, 0.0)
    np.testing.assert_array_equal(t1, 0.0)
    np.testing.assert_array_equal(s1, 1.0)  # counted once per step, not twice
    np.testing.assert_array_equal(d2, 1.0)
    np.testing.assert_array_equal(t2, 1.0)  # a time limit, so PPO may bootstrap there
    with pytest.raises(ValueError, match="time_limit"):
        env_lib.wrap_for_brax(env_lib.ExoEnv(env_lib.EnvConfig(), model))


# --- configs --------------------------------------------------------------------------
def test_config_errors_are_clear(capsys):
    with pytest.raises(ValueError, match=r"unknown EnvConfig key\(s\) \['bogus'\]"):
        env_lib.EnvConfig.from_dict({"bogus": 1})
    with pytest.raises(ValueError, match="EnvConfig.pd_p_nm_per_rad"):
        env_lib.EnvConfig(pd_p_nm_per_rad=-1.0)
    with pytest.raises(ValueError, match="EnvConfig.control"):
        env_lib.EnvConfig(control="torque")
    with pytest.raises(ValueError, match="EnvConfig.delta"):
        env_lib.EnvConfig.from_dict({"delta": "guess"})
    with pytest.raises(ValueError, match="EnvConfig.time_limit"):
        env_lib.EnvConfig(time_limit=1)
    with pytest.raises(ValueError, match=r"unknown config section\(s\) \['envs'\]"):
        training.TrainConfig.from_dict({"envs": {}})
    with pytest.raises(ValueError, match=r"unknown TD3Config key\(s\) \['lr'\]"):
        training.TrainConfig.from_dict({"td3": {"lr": 1e-3}})
    with pytest.raises(ValueError, match=r"unknown RunConfig key\(s\) \['steps'\]"):
        training.TrainConfig.from_dict({"run": {"steps": 10}})
    with pytest.raises(ValueError, match="td3.action_scale"):
        training.TrainConfig.from_dict({"env": {"normalized_actions": True}})
    # The entry point fails before building or compiling anything: one line, exit code 2.
    assert cli.run(train_lib.main, ["--config", '{"env": {"bogus": 1}}']) == 2
    assert "bogus" in capsys.readouterr().err
    with pytest.raises(FileNotFoundError, match="known names"):
        training.load_config("no_such_config")
    for name in ("cpu", "gpu", "paper", "best"):
        _, config = training.load_config(name)
        assert config.env.delta == ("paper" if name == "best" else "measured")
        assert config.env.horizon_steps == 125
        assert config.env.substeps_per_step == constants.SUBSTEPS_PER_POLICY_STEP
    assert training.load_config("paper")[1].td3.actor_hidden == (512, 512)
