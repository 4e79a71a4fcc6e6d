"""Policy export round trips: training params, policy.bin via numpy and policy.jax give
the same actions; integrity, format-version and missing-path errors; the CLI."""

import json
import shutil
import types

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
import pytest

from lehpa_mjx import constants, export, policy_numpy
from lehpa_mjx.td3 import networks as td3_networks
from lehpa_mjx.td3 import train

OBS = len(constants.OBSERVATION_NAMES)
ACT = len(constants.ACTION_JOINTS)
ATOL = 1e-6


@pytest.fixture(autouse=True)
def _key_reuse_checks():
    with jax.debug_key_reuse(True):
        yield


def _policy(seed, hidden=(16, 8)):
    """(config, networks, actor params, normaliser fed with non-standard observations)."""
    config = train.TD3Config(actor_hidden=hidden, critic_hidden=(8, 8), seed=seed)
    networks = train.make_networks_for(OBS, ACT, config)
    k_init, k_scale, k_obs = jax.random.split(jax.random.key(seed), 3)
    params = networks.init_actor(k_init)
    scale = 10.0 ** jax.random.uniform(k_scale, (OBS,), minval=-1.0, maxval=2.0)  # 0.1 .. 100
    obs = 3.0 + scale * jax.random.normal(k_obs, (64, OBS))
    normalizer = td3_networks.normalizer_update(td3_networks.normalizer_init(OBS), obs)
    return config, networks, params, normalizer


def _observations(normalizer, n, seed=1):
    """Raw observations around the normaliser's statistics, some past its clip."""
    std = np.sqrt(np.asarray(normalizer.summed_sq_dev) / np.asarray(normalizer.count))
    z = np.random.default_rng(seed).standard_normal((n, OBS)) * 4.0
    z[0, :3] = [30.0, -30.0, 12.0]  # |normalised| > NORMALIZED_OBS_CLIP
    return (np.asarray(normalizer.mean) + std * z).astype(np.float32)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """A run directory as td3.train writes it (policy/ + config.json), exported."""
    config, networks, params, normalizer = _policy(seed=0)
    run_dir = tmp_path_factory.mktemp("run")
    state = types.SimpleNamespace(learner=types.SimpleNamespace(actor_params=params),
                                  normalizer=normalizer)
    train.export_policy(run_dir / "policy", state)
    (run_dir / "config.json").write_text(json.dumps(config.to_dict()))
    out = tmp_path_factory.mktemp("exported")
    manifest = export.export(run_dir, out)
    return types.SimpleNamespace(config=config, networks=networks, params=params,
                                 normalizer=normalizer, run_dir=run_dir, out=out,
                                 manifest=manifest)


def _reference(e, obs):
    return np.asarray(e.networks.policy(e.params, e.normalizer, jnp.asarray(obs)))


def test_actions_agree_training_numpy_and_jax_export(exported):
    obs = _observations(exported.normalizer, 7)
    reference = _reference(exported, obs)  # (7, 4)
    assert reference.shape == (7, ACT) and np.std(reference) > 1e-3  # not a trivial policy
    flat = export.load_flat(exported.out)
    jax_policy = export.load_jax(exported.out)

    np.testing.assert_allclose(flat(obs), reference, atol=ATOL, rtol=0)
    assert flat(obs).dtype == np.float32
    np.testing.assert_allclose(flat(obs[3]), reference[3], atol=ATOL, rtol=0)  # (25,)
    assert flat(obs[3]).shape == (ACT,)
    for batch in (obs[:1], obs):  # batch sizes 1 and 7 through one exported function
        np.testing.assert_allclose(np.asarray(jax_policy.call(batch)), reference[:len(batch)],
                                   atol=ATOL, rtol=0)
    np.testing.assert_allclose(np.asarray(jax_policy(obs[3])), reference[3], atol=ATOL, rtol=0)
    assert jax_policy.exported.in_avals[0].shape[0] != 1  # the batch dimension is symbolic
    with pytest.raises(ValueError, match="obs must be"):
        flat(obs[:, :24])


def test_normalizer_is_applied_not_identity(exported):
    tensors = policy_numpy.load_tensors(exported.out)
    assert np.max(np.abs(tensors["obs_mean"])) > 1.0
    assert np.max(tensors["obs_std"]) > 10.0 and np.min(tensors["obs_std"]) < 1.0
    assert tensors["obs_clip"] == np.float32(td3_networks.NORMALIZED_OBS_CLIP)


def test_bin_order_and_manifest(exported):
    m = exported.manifest
    assert m == json.loads((exported.out / "policy.json").read_text())
    assert m["format_version"] == export.FORMAT_VERSION
    names = [t["name"] for t in m["tensors"]]
    assert names == ["obs_mean", "obs_std", "obs_clip", "hidden_0/kernel", "hidden_0/bias",
                     "hidden_1/kernel", "hidden_1/bias", "out/kernel", "out/bias"]
    offsets = np.cumsum([0] + [t["size"] for t in m["tensors"]])
    assert [t["offset"] for t in m["tensors"]] == offsets[:-1].tolist()
    assert m["num_elements"] == offsets[-1]
    raw = np.fromfile(exported.out / "policy.bin", dtype="<f4")
    assert raw.size == m["num_elements"]
    p = exported.params["params"]
    for t, expected in zip(m["tensors"][3:], [p["hidden_0"]["kernel"], p["hidden_0"]["bias"],
                                              p["hidden_1"]["kernel"], p["hidden_1"]["bias"],
                                              p["out"]["kernel"], p["out"]["bias"]]):
        assert t["shape"] == list(expected.shape)
        np.testing.assert_array_equal(
            raw[t["offset"]:t["offset"] + t["size"]].reshape(t["shape"]), np.asarray(expected))
    assert m["activations"] == ["relu", "relu", "tanh"]
    assert [layer["name"] for layer in m["layers"]] == ["hidden_0", "hidden_1", "out"]
    assert m["action_scale"] == pytest.approx(constants.ACTION_SCALE_RAD, rel=1e-12)
    assert m["action_joints"] == list(constants.ACTION_JOINTS)
    assert [(o["name"], o["unit"]) for o in m["observations"]] == list(
        zip(constants.OBSERVATION_NAMES, constants.OBSERVATION_UNITS))
    assert m["sha256"] == policy_numpy.sha256_file(exported.out / "policy.bin")
    assert m["training_config"] == exported.config.to_dict()
    assert m["source"]["kind"] == "policy"


@pytest.mark.parametrize("damage", ["truncate", "alter"])
def test_damaged_bin_fails_hash_check(exported, tmp_path, damage):
    out = shutil.copytree(exported.out, tmp_path / "copy")
    data = bytearray((out / "policy.bin").read_bytes())
    if damage == "truncate":
        data = data[:-4]
    else:
        data[100] ^= 0x01
    (out / "policy.bin").write_bytes(bytes(data))
    with pytest.raises(policy_numpy.PolicyFileError) as err:
        export.load_flat(out)
    message = str(err.value)
    assert "policy.bin" in message and exported.manifest["sha256"] in message
    assert policy_numpy.sha256_file(out / "policy.bin") in message


def test_unknown_format_version_is_an_error(exported, tmp_path):
    out = shutil.copytree(exported.out, tmp_path / "copy")
    manifest = json.loads((out / "policy.json").read_text())
    manifest["format_version"] = 999
    (out / "policy.json").write_text(json.dumps(manifest))
    for load in (export.load_flat, export.load_jax):
        with pytest.raises(ValueError, match="unknown format_version 999"):
            load(out)


def test_missing_or_unusable_paths_are_clear_errors(tmp_path):
    missing = tmp_path / "nowhere"
    for load in (export.load_flat, export.load_jax):
        with pytest.raises(FileNotFoundError, match="nowhere"):
            load(missing)
    with pytest.raises(FileNotFoundError, match="nowhere"):
        export.export(missing, tmp_path / "out")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="empty holds no policy"):
        export.export(tmp_path / "empty", tmp_path / "out")
    with pytest.raises(FileNotFoundError, match="policy.json"):
        export.load_flat(tmp_path / "empty")
    (tmp_path / "empty" / "_METADATA").write_text("garbage")  # looks like orbax, is not
    (tmp_path / "empty" / "config.json").write_text("{}")
    with pytest.raises(ValueError, match="empty is not a TD3 policy"):
        export.export(tmp_path / "empty", tmp_path / "out")


def test_checkpoint_directory_of_a_train_run(tmp_path):
    """A full TrainState checkpoint (lehpa_mjx.train layout: config.json with sections and
    td3_config.json, here with env.normalized_actions: the network's [-1, 1] times pi/10);
    only the actor and normaliser are read."""
    config, networks, params, normalizer = _policy(seed=3, hidden=(8, 8))
    config = train.TD3Config(actor_hidden=(8, 8), critic_hidden=(8, 8), action_scale=1.0)
    networks = train.make_networks_for(OBS, ACT, config)
    learner = train.LearnerState(actor_params=params, critic_params={"w": jnp.ones((2, 3))},
                                 target_actor_params=params, target_critic_params={},
                                 actor_opt_state={}, critic_opt_state={},
                                 grad_updates=jnp.int32(5))
    state = train.TrainState(learner=learner, normalizer=normalizer,
                             buffer={"obs": jnp.zeros((16, OBS))}, env_state={},
                             episode_return=jnp.zeros(2), episode_length=jnp.zeros(2, jnp.int32),
                             iteration=jnp.int32(10), rng=jnp.zeros(2, jnp.uint32))
    run_dir = tmp_path / "run"
    with train._checkpoint_manager(run_dir / "checkpoints", 2) as manager:
        for step in (20, 40):
            manager.save(step, args=ocp.args.StandardSave(state))
    (run_dir / "config.json").write_text(json.dumps(
        {"td3": config.to_dict(), "env": {"normalized_actions": True}}))
    (run_dir / "td3_config.json").write_text(json.dumps(config.to_dict()))
    obs = _observations(normalizer, 5)
    reference = constants.ACTION_SCALE_RAD * np.asarray(
        networks.policy(params, normalizer, jnp.asarray(obs)))
    for source, step in ((run_dir, 40), (run_dir / "checkpoints" / "20", 20)):
        manifest = export.export(source, tmp_path / f"out{step}")
        assert manifest["source"]["kind"] == "checkpoint" and manifest["source"]["step"] == step
        assert manifest["td3_config"] == config.to_dict()
        assert manifest["action_scale"] == pytest.approx(constants.ACTION_SCALE_RAD, rel=1e-12)
        np.testing.assert_allclose(export.load_flat(tmp_path / f"out{step}")(obs), reference,
                                   atol=ATOL, rtol=0)
    with pytest.raises(FileNotFoundError, match="step 30"):
        export.export(run_dir, tmp_path / "x", step=30)


def test_cli_export_then_bench(exported, tmp_path, capsys):
    out = tmp_path / "cli"
    assert export.main([str(exported.run_dir), "--out", str(out)]) == 0
    assert {p.name for p in out.iterdir()} == {"policy.bin", "policy.json", "policy.jax"}
    obs = _observations(exported.normalizer, 3)
    np.testing.assert_allclose(export.load_flat(out)(obs), _reference(exported, obs),
                               atol=ATOL, rtol=0)
    assert export.main(["--bench", str(out), "--n", "20", "--results-dir", str(tmp_path)]) == 0
    (result_file,) = tmp_path.glob("export_latency_*.json")
    result = json.loads(result_file.read_text())
    assert result["device"] and result["date"]
    assert result["numpy_matches_jax_1e-6"]
    for loader in ("numpy_loader", "jax_export"):
        assert 0 < result[loader]["median_us"] <= result[loader]["p99_us"]
    assert "wrote" in capsys.readouterr().out
