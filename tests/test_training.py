"""lehpa_mjx.training, the one host loop, on the probe envs of test_td3: an interrupted and
resumed run equals a straight one, checkpoints (corrupt, chosen, cadence), NaN, configs."""

import csv
import dataclasses
import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lehpa_mjx.infra import compile_cache, csv_log
from lehpa_mjx import training
from lehpa_mjx.td3 import checkpoint, learner
from test_td3 import ChainEnv, CountingEnv, NanEnv  # tests/ is on sys.path (rootdir conftest)

pytestmark = pytest.mark.usefixtures("no_key_reuse_checks")  # tests/conftest.py: vmapped seeds

SMALL = dict(
    num_envs=4,
    batch_size=16,
    buffer_capacity=256,
    warmup_steps=16,
    actor_hidden=(8, 8),
    critic_hidden=(8, 8),
    action_scale=1.0,
    seed=3,
)
CHUNK = 5  # iterations per chunk: 20 env steps of the 4 envs


def _run_config(**changes):
    return training.RunConfig(
        **{
            "total_env_steps": 3 * CHUNK * SMALL["num_envs"],
            "chunk_iterations": CHUNK,
            "checkpoint_every_chunks": 1,
            **changes,
        }
    )


def _abstract(env, config, seeds=1):
    return training.make_programs(env, config, _run_config(seeds=seeds)).abstract_state


@pytest.fixture(scope="module")
def straight_run(tmp_path_factory):
    """Three chunks of 5 iterations on ChainEnv, a checkpoint after each (env steps 20, 40, 60)."""
    env, config = ChainEnv(truncate=True), learner.TD3Config(**SMALL)
    run_dir = tmp_path_factory.mktemp("straight")
    jax.config.update("jax_debug_key_reuse", False)  # the module-scoped fixture runs first
    outcome = training.train(env, config, _run_config(), run_dir, progress=False)
    return env, config, run_dir, outcome.state


def _assert_same_state(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        if jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
            x, y = jax.random.key_data(x), jax.random.key_data(y)
        np.testing.assert_array_equal(x, y)


def _rows(run_dir, skip=("wall_clock_s", "steps_per_s")):
    return [{k: v for k, v in r.items() if k not in skip} for r in csv.DictReader((run_dir / "log.csv").open())]


def test_one_seed_is_the_unbatched_learner(straight_run):
    """The loop's N = 1 seed computes what td3.make_train's unvmapped chunk computes."""
    env, config, _, straight = straight_run
    td3 = learner.make_train(env, config)
    ts = td3.init(jax.random.key(config.seed))
    for _ in range(3):
        ts, _ = td3.train_chunk(ts, CHUNK)
    for x, y in zip(jax.tree.leaves(ts), jax.tree.leaves(straight), strict=True):
        if jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
            x, y = jax.random.key_data(x), jax.random.key_data(y)
        np.testing.assert_allclose(np.asarray(y)[0], np.asarray(x), rtol=2e-5, atol=1e-6)


def test_each_of_two_vmapped_seeds_is_its_one_seed_run(straight_run):
    """Seed k of the loop's vmapped seeds computes what a one-seed run from seed + k does
    (one seed runs unbatched: training.over_seeds)."""
    env, config, _, straight = straight_run
    programs = training.make_programs(env, config, _run_config(seeds=2))
    state = programs.compile_init().result()
    chunk = programs.compile_chunk(CHUNK).compiled.result()
    for _ in range(3):
        state, _ = chunk(state)
    second = training.make_programs(env, dataclasses.replace(config, seed=config.seed + 1), _run_config())
    other = second.compile_init().result()
    other_chunk = second.compile_chunk(CHUNK).compiled.result()
    for _ in range(3):
        other, _ = other_chunk(other)
    for k, one_seed in enumerate((straight, other)):
        for x, y in zip(jax.tree.leaves(state), jax.tree.leaves(one_seed), strict=True):
            if jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
                x, y = jax.random.key_data(x), jax.random.key_data(y)
            np.testing.assert_allclose(np.asarray(x)[k], np.asarray(y)[0], rtol=2e-5, atol=1e-6)


def test_interrupt_then_resume_continues_exactly(tmp_path, straight_run):
    env, config, straight_dir, straight = straight_run

    def interrupt_after_first_chunk(env_steps):
        if env_steps == CHUNK * config.num_envs:
            raise KeyboardInterrupt

    run_dir, run = tmp_path / "resumed", _run_config(checkpoint_every_chunks=2)
    outcome = training.train(env, config, run, run_dir, progress=False, on_chunk=interrupt_after_first_chunk)
    assert outcome.stopped_by == "interrupted (Ctrl-C)" and outcome.env_steps == 20
    assert sorted(int(p.name) for p in (run_dir / "checkpoints").iterdir()) == [20]  # the Ctrl-C one
    with pytest.raises(ValueError, match="has checkpoints"):
        training.train(env, config, run, run_dir, progress=False)
    resumed = training.train(env, config, run, run_dir, resume=True, progress=False).state
    # The cadence of the whole run (chunk 2), not of the resume (its chunk 2 is the run's 3rd).
    assert sorted(int(p.name) for p in (run_dir / "checkpoints").iterdir()) == [20, 40, 60]
    assert int(resumed.iteration[0]) == int(straight.iteration[0]) == 15
    _assert_same_state(straight, resumed)
    rows = _rows(run_dir)
    assert rows == _rows(straight_dir)
    assert [int(r["env_steps"]) for r in rows] == [20, 40, 60]


class KeyedCountingEnv(CountingEnv):
    """A CountingEnv whose traced programs are kept, as ExoEnv's are (compile_cache)."""

    def program_key(self):
        return "the probe chain env, truncating"


def test_a_second_run_reads_its_traced_programs_and_computes_the_same(tmp_path, straight_run, monkeypatch):
    """The traced init and chunk are kept (compile_cache.trace) and read back by a second
    run, which traces no env step and ends in the straight run's state and log."""
    _, config, straight_dir, straight = straight_run
    monkeypatch.setattr(compile_cache, "traced_dir", lambda: tmp_path / "traced")
    for name in ("first", "second"):
        env = KeyedCountingEnv()
        outcome = training.train(env, config, _run_config(), tmp_path / name, progress=False)
        _assert_same_state(straight, outcome.state)
        assert _rows(tmp_path / name) == _rows(straight_dir)
        assert (env.step_traces > 0) == (name == "first")
    assert sorted(p.name.split("-")[0] for p in (tmp_path / "traced").iterdir()) == ["chunk", "init"]


def test_a_fresh_run_never_overwrites_another_run(tmp_path, straight_run):
    """training.run (make train) refuses a directory with checkpoints before it writes
    anything, so that run's config.json, which a resume reads, stays as it was."""
    _, _, straight_dir, _ = straight_run
    run_dir = shutil.copytree(straight_dir, tmp_path / "run")
    (run_dir / "config.json").write_text('{"the": "old run"}')
    with pytest.raises(ValueError, match="has checkpoints: resume it"):
        training.run(training.TrainConfig(), run_dir, progress=False)
    assert (run_dir / "config.json").read_text() == '{"the": "old run"}'


def _two_checkpoints(straight_dir, tmp_path):
    """A copy of the straight run stopped after its second checkpoint: steps 20 and 40."""
    run_dir = shutil.copytree(straight_dir, tmp_path / "run")
    shutil.rmtree(run_dir / "checkpoints" / "60")
    return run_dir


def test_resume_falls_back_past_a_corrupt_checkpoint(tmp_path, straight_run, capsys):
    """The newest of two checkpoints truncated (a partly written file): the resume names the
    step and the file, sets it aside, and continues exactly from the older one."""
    env, config, straight_dir, straight = straight_run
    run_dir = _two_checkpoints(straight_dir, tmp_path)
    data = max((run_dir / "checkpoints" / "40" / checkpoint.STATE / "d").iterdir(), key=lambda f: f.stat().st_size)
    data.write_bytes(data.read_bytes()[: data.stat().st_size // 2])

    abstract = _abstract(env, config)
    restored = checkpoint.load(run_dir, abstract)  # read only: nothing moved
    assert restored.step == 20 and int(restored.state.iteration[0]) == 5
    err = capsys.readouterr().err
    assert f"warning: checkpoint 40 is corrupt or partial: {data}: OUT_OF_RANGE" in err
    assert f"using checkpoint 20, the newest intact one in {run_dir / 'checkpoints'}" in err
    with pytest.raises(checkpoint.CheckpointError, match=f"checkpoint 40 is corrupt or partial: {data}"):
        checkpoint.load(run_dir, abstract, step=40)

    resumed = training.train(env, config, _run_config(), run_dir, resume=True, progress=False).state
    err = capsys.readouterr().err
    assert f"checkpoint 40 is corrupt or partial: {data}" in err
    assert f"moved checkpoint 40 to {run_dir / 'checkpoints' / '40.corrupt'}" in err
    assert f"resuming from checkpoint 20, the newest intact one in {run_dir / 'checkpoints'}" in err
    _assert_same_state(straight, resumed)
    assert _rows(run_dir) == _rows(straight_dir)
    assert sorted(p.name for p in (run_dir / "checkpoints").iterdir()) == ["20", "40", "40.corrupt", "60"]


def test_resume_from_a_chosen_step(tmp_path, straight_run, capsys):
    """resume_step (make train RESUME=DIR STEP=N) continues exactly from that checkpoint;
    the newer ones are set aside, as orbax saves no step below its latest."""
    env, config, straight_dir, straight = straight_run
    run_dir = _two_checkpoints(straight_dir, tmp_path)
    with pytest.raises(FileNotFoundError, match=r"no checkpoint of step 30 .* saved steps: \[20, 40\]"):
        training.train(env, config, _run_config(), run_dir, resume=True, resume_step=30, progress=False)
    resumed = training.train(env, config, _run_config(), run_dir, resume=True, resume_step=20, progress=False).state
    assert f"moved checkpoint 40 to {run_dir / 'checkpoints' / '40.rolled_back'}" in capsys.readouterr().err
    _assert_same_state(straight, resumed)
    assert _rows(run_dir) == _rows(straight_dir)
    assert sorted(p.name for p in (run_dir / "checkpoints").iterdir()) == ["20", "40", "40.rolled_back", "60"]


def test_nan_stops_training_and_keeps_last_good_checkpoint(tmp_path, capsys):
    config = learner.TD3Config(**SMALL)
    run = training.RunConfig(total_env_steps=10_000, chunk_iterations=10, checkpoint_every_chunks=1)
    outcome = training.train(NanEnv(), config, run, tmp_path, progress=False)
    # Chunks end at 10 and 20 iterations; the reward is NaN in the third chunk.
    assert outcome.state is None and "non-finite" in outcome.stopped_by
    out = capsys.readouterr().out
    assert f"last good checkpoint: {20 * config.num_envs}" in out
    assert out.count(" env steps/s") == 2  # without the bar, a line per chunk that finished
    steps = sorted(int(p.name) for p in (tmp_path / "checkpoints").iterdir())
    assert steps == [10 * config.num_envs, 20 * config.num_envs]
    assert int(checkpoint.load(tmp_path, _abstract(NanEnv(), config)).state.iteration[0]) == 20


def test_csv_log_leaves_nothing_to_report_empty(tmp_path):
    """A mean over no finished episode (nan) is written as an empty field, not "nan"."""
    log = csv_log.CsvLog(tmp_path / "log.csv", ["env_steps", "episode_return", "critic_loss"])
    log.write({"env_steps": 16, "episode_return": float("nan"), "critic_loss": np.float32(0.5)})
    log.write({"env_steps": 32, "episode_return": np.float32("nan"), "critic_loss": 0.25})
    log.close()
    rows = list(csv.DictReader((tmp_path / "log.csv").open()))
    assert [r["episode_return"] for r in rows] == ["", ""]
    assert [float(r["critic_loss"]) for r in rows] == [0.5, 0.25]


def test_run_config_and_recorded_configs():
    with pytest.raises(ValueError, match=r"RunConfig\.seeds"):
        training.RunConfig(seeds=0)
    with pytest.raises(ValueError, match="both 0 never stops"):
        training.RunConfig(total_env_steps=0)
    assert training.RunConfig(time_budget_s=60).time_budget_s == 60.0
    # A run section of the loops before this one: the rollout's keys dropped, cycles renamed.
    old = {"run": {"eval_envs": 16, "eval_seed": 1, "eval_sweep_cycles": 1, "eval_every_chunks": 25}}
    config = training.TrainConfig.from_recorded(old)
    assert config.run.eval_cycles == 1 and config.run.eval_every_chunks == 25
    with pytest.raises(ValueError, match="unknown RunConfig key"):
        training.TrainConfig.from_dict(old)
    assert training.TrainConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config


def test_train_cli_step_needs_resume(capsys):
    from lehpa_mjx import train as train_cli

    with pytest.raises(SystemExit):
        train_cli.main(["--step", "20"])
    assert "--step N needs --resume RUN_DIR" in capsys.readouterr().err
