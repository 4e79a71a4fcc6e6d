"""Training over several devices (td3.make_train with a mesh): 4 CPU devices compute
what 1 computes for the same config, each device holds its shard, gradients are
all-reduced, a checkpoint resumes on another device count; replay blocks stay apart.

The 4-device runs need XLA_FLAGS=--xla_force_host_platform_device_count=4 before jax
starts its backends, and pytest runs every test file in one process: so they run
once in a subprocess (this file as a script, `_sharded_runs`), and the tests here
judge what it wrote.
"""

import json
import os
import pathlib
import re
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lehpa_mjx import train as train_lib  # the `make train` entry point
from lehpa_mjx import training
from lehpa_mjx.td3 import checkpoint, learner, replay

DEVICES = 4
CHUNKS, ITERATIONS = 3, 40  # 120 iterations of 8 envs; updates from iteration 8 on
# 1 vs 4 devices differ only in the order of floating-point sums (normaliser, loss
# means, gradients). Measured after 3 chunks (also for 4 devices, then 2 after the
# checkpoint): parameters, optimiser states and replay data within rtol 1e-5 plus
# 1.1e-8 absolute (1.2e-7 on test_td3's ChainEnv), losses within 3.5e-6 relative
# (8e-9 absolute); the bounds below leave 10x or more.
RTOL, ATOL = 1e-5, 1e-6
# Leaves split over the devices on their leading axis; all others are replicated.
SPLIT = (".buffer.data", ".env_state", ".episode_return", ".episode_length")
REPO_DIR = pathlib.Path(__file__).resolve().parents[1]


pytestmark = pytest.mark.usefixtures("key_reuse_checks")  # tests/conftest.py


def _config(**changes) -> learner.TD3Config:
    return learner.TD3Config(
        **{
            "num_envs": 8,
            "batch_size": 64,
            "buffer_capacity": 2048,
            "actor_learning_rate": 1e-3,
            "critic_learning_rate": 3e-3,
            "tau": 0.1,
            "warmup_steps": 64,
            "actor_hidden": (16, 16),
            "critic_hidden": (32, 32),
            "action_scale": 1.0,
            "data_shards": DEVICES,
            "seed": 1,
            **changes,
        }
    )


# --- the subprocess ------------------------------------------------------------------
def _leaves(tree) -> dict:
    """{path: numpy array}, typed keys as their key data."""
    out = {}
    for path, x in jax.tree_util.tree_leaves_with_path(tree):
        if jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
            x = jax.random.key_data(x)
        out[jax.tree_util.keystr(path)] = np.asarray(x)
    return out


def _layout(tree, seeded: bool = False) -> dict:
    """{path: global shape, replicated?, [(device id, index, shape) per addressable shard]};
    `seeded`: of a state with lehpa_mjx.training's leading seed axis, which is left out."""
    cut = 1 if seeded else 0

    def one(x):
        return {
            "shape": list(x.shape[cut:]),
            "replicated": x.sharding.is_fully_replicated,
            "shards": [
                (s.device.id, [(i.start, i.stop) for i in s.index[cut:]], list(s.data.shape[cut:]))
                for s in x.addressable_shards
            ],
        }

    return {jax.tree_util.keystr(p): one(x) for p, x in jax.tree_util.tree_leaves_with_path(tree)}


def _collectives(hlo: str) -> dict:
    """{op: the shapes, e.g. "f32[2,32,32]", of what each cross-device op of the HLO carries}."""
    ops = ("all-reduce", "all-gather", "all-to-all", "collective-permute", "reduce-scatter")
    out = {op: [] for op in ops}
    for result, op in re.findall(rf"= (.*?) ({'|'.join(ops)})\(", hlo):
        out[op] += re.findall(r"\w+\[[\d,]*\]", result)
    return out


def _sharded_runs(out_dir: pathlib.Path) -> None:
    """1 and 4 devices, CHUNKS chunks each; then lehpa_mjx.training's loop on 4 devices
    for two chunks, checkpointed, resumed on 2 for the third. Writes runs.npz, report.json."""
    import test_td3  # the probe envs; tests/ is on sys.path (this script's folder)

    env, config = test_td3.BanditEnv(), _config()
    assert len(jax.devices()) == DEVICES, jax.devices()
    arrays, report = {}, {}
    for devices in (1, DEVICES):
        td3 = learner.make_train(env, config, learner.make_mesh(devices))
        ts = td3.init(jax.random.key(config.seed))
        if devices == DEVICES:
            report["layout_init"] = _layout(ts)
            report["collectives"] = _collectives(td3.train_chunk.lower(ts, ITERATIONS).compile().as_text())
        for chunk in range(CHUNKS):
            ts, metrics = td3.train_chunk(ts, ITERATIONS)
            for k, v in _leaves(metrics).items():
                arrays[f"{devices}/metrics/{chunk}/{k}"] = v
        if devices == DEVICES:
            report["layout"] = _layout(ts)
        arrays.update({f"{devices}/state/{k}": v for k, v in _leaves(ts).items()})

    run_dir, steps = out_dir / "run", ITERATIONS * config.num_envs

    def run(chunks, devices):
        return training.RunConfig(
            total_env_steps=chunks * steps, chunk_iterations=ITERATIONS, checkpoint_every_chunks=1, devices=devices
        )

    jax.config.update("jax_debug_key_reuse", False)  # the loop vmaps over seeds (tests/conftest.py)
    training.train(env, config, run(2, DEVICES), run_dir, progress=False)
    abstract = training.make_programs(env, config, run(2, DEVICES)).abstract_state
    report["layout_restored"] = _layout(checkpoint.load(run_dir, abstract).state, seeded=True)
    resumed = training.train(env, config, run(CHUNKS, 2), run_dir, resume=True, progress=False).state
    arrays.update({f"resumed/state/{k}": v[0] for k, v in _leaves(resumed).items()})

    try:
        learner.make_train(env, _config(data_shards=2), learner.make_mesh(DEVICES))
    except ValueError as err:
        report["mesh_error"] = str(err)
    np.savez(out_dir / "runs.npz", **arrays)
    (out_dir / "report.json").write_text(json.dumps(report))


@pytest.fixture(scope="module")
def sharded(tmp_path_factory):
    """(arrays, report) of `_sharded_runs` in a subprocess with 4 CPU devices."""
    out_dir = tmp_path_factory.mktemp("sharded")
    env = dict(
        os.environ,
        JAX_PLATFORMS="cpu",
        XLA_FLAGS=f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={DEVICES}".strip(),
        PYTHONPATH=os.pathsep.join(filter(None, (str(REPO_DIR), os.environ.get("PYTHONPATH")))),
    )
    done = subprocess.run(
        [sys.executable, __file__, str(out_dir)], env=env, capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stderr[-4000:]
    return (dict(np.load(out_dir / "runs.npz")), json.loads((out_dir / "report.json").read_text()))


def _run(arrays, prefix) -> dict:
    return {k[len(prefix) :]: v for k, v in arrays.items() if k.startswith(prefix)}


def _assert_close(got: dict, want: dict):
    assert got.keys() == want.keys()
    for k, w in want.items():
        if np.issubdtype(w.dtype, np.floating):
            np.testing.assert_allclose(got[k], w, rtol=RTOL, atol=ATOL, err_msg=k)
        else:  # counters, keys, episode lengths
            np.testing.assert_array_equal(got[k], w, err_msg=k)


# --- the tests -----------------------------------------------------------------------
def test_four_devices_compute_what_one_does(sharded):
    arrays, _ = sharded
    one, four = _run(arrays, "1/"), _run(arrays, f"{DEVICES}/")
    _assert_close(four, one)
    last = f"metrics/{CHUNKS - 1}/"
    assert one[last + "['grad_updates']"] > 0 and np.isfinite(one[last + "['critic_loss']"])
    # The replay data are not all equal across shards (each group of envs its own).
    rewards = one["state/.buffer.data.reward"].reshape(DEVICES, -1)
    assert len({float(r.sum()) for r in rewards}) == DEVICES


def test_each_device_holds_its_shard_and_the_learner_is_replicated(sharded):
    _, report = sharded
    for name in ("layout_init", "layout", "layout_restored"):
        layout = report[name]
        assert any(p.startswith(".buffer.data") for p in layout)
        assert any(p.startswith(".env_state") for p in layout)
        for path, leaf in layout.items():
            shape, shards = leaf["shape"], leaf["shards"]
            assert sorted(device for device, _, _ in shards) == list(range(DEVICES)), (name, path)
            if path.startswith(SPLIT):
                rows = shape[0] // DEVICES
                for device, index, shard_shape in shards:
                    assert shard_shape == [rows] + shape[1:], (name, path)
                    assert index[0] == [device * rows, (device + 1) * rows], (name, path)
            else:
                assert leaf["replicated"], (name, path)
                assert all(shard_shape == shape for _, _, shard_shape in shards), (name, path)


def test_gradients_are_all_reduced_and_no_device_gathers_another_s_data(sharded):
    """Each device samples its own blocks and computes the loss on its part of the batch:
    the gradients (critic kernels (2, 32, 32), actor (16, 16)) are all-reduced, never the
    batch (64, ...), which a sample gathered across devices would all-reduce instead."""
    _, report = sharded
    collectives = report["collectives"]
    reduced = collectives.pop("all-reduce")
    assert not any(collectives.values()), collectives
    assert {"f32[2,32,32]", "f32[16,16]"} <= set(reduced), reduced
    batch = _config().batch_size
    assert not [s for s in reduced if re.match(rf"\w+\[{batch}[,\]]", s)], reduced


def test_checkpoint_of_four_devices_resumes_on_two(sharded):
    arrays, _ = sharded
    _assert_close(_run(arrays, "resumed/state/"), _run(arrays, "1/state/"))


def test_mesh_size_must_divide_data_shards(sharded):
    _, report = sharded
    assert "TD3Config.data_shards (2) must be a multiple of the mesh's 4 devices" in report["mesh_error"]


def test_data_shards_must_divide_the_sizes_and_devices_the_shards():
    with pytest.raises(ValueError, match=r"TD3Config\.num_envs \(6\).*data_shards \(4\)"):
        _config(num_envs=6)
    with pytest.raises(ValueError, match=r"TD3Config\.batch_size \(30\).*data_shards \(4\)"):
        _config(batch_size=30)
    with pytest.raises(ValueError, match=r"TD3Config\.buffer_capacity \(2046\).*data_shards"):
        _config(buffer_capacity=2046)
    with pytest.raises(ValueError, match=f"{len(jax.devices()) + 1} devices asked for"):
        learner.make_mesh(len(jax.devices()) + 1)
    with pytest.raises(ValueError, match=r"td3\.data_shards \(2\) must be a multiple of run\.dev"):
        training.TrainConfig.from_dict({"td3": {"data_shards": 2}, "run": {"devices": 4}})
    with pytest.raises(ValueError, match=r"td3\.data_shards \(1\) must be a multiple of run\.dev"):
        train_lib.main(["--config", "cpu", "--devices", "3"])  # before anything compiles


def test_replay_shards_fill_and_sample_their_own_blocks():
    buffer = replay.ReplayBuffer.create(8, 1, 1, shards=2)
    assert (buffer.capacity, buffer.shard_capacity) == (8, 4)
    values = jnp.arange(1.0, 5.0)
    buffer = buffer.insert(
        replay.Transition(
            obs=values[:, None],
            action=-values[:, None],
            reward=values,
            next_obs=values[:, None],
            terminated=jnp.zeros(4),
        )
    )
    assert (int(buffer.size), int(buffer.insert_index)) == (2, 2)  # per block
    np.testing.assert_array_equal(buffer.data.reward, [1, 2, 0, 0, 3, 4, 0, 0])
    sample = buffer.sample(jax.random.key(0), 200)
    assert set(np.asarray(sample.reward[:100]).tolist()) == {1.0, 2.0}  # block 0
    assert set(np.asarray(sample.reward[100:]).tolist()) == {3.0, 4.0}  # block 1
    np.testing.assert_array_equal(sample.action[:, 0], -sample.reward)
    with pytest.raises(ValueError, match="not divisible by 2 shards"):
        buffer.sample(jax.random.key(1), 3)


if __name__ == "__main__":
    with jax.debug_key_reuse(True):
        _sharded_runs(pathlib.Path(sys.argv[1]))
