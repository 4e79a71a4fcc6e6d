"""Policy export round trips: training params, policy.bin via numpy and policy.jax give
the same actions; integrity, format-version and missing-path errors; the CLI; every
manifest field hashed (an edit is refused by every loader) and validated (named
errors); --rehash of a format-1 manifest; the committed GPU export read here."""

import json
import shutil
import types

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
import pytest

from lehpa_mjx.infra import cli
from lehpa_mjx import export, policy_numpy
from lehpa_mjx.sim import constants
from lehpa_mjx.eval import policies
from lehpa_mjx.td3 import networks as td3_networks
from lehpa_mjx.td3 import checkpoint, learner

OBS = len(constants.OBSERVATION_NAMES)
ACT = len(constants.ACTION_JOINTS)
ATOL = 1e-6


pytestmark = pytest.mark.usefixtures("key_reuse_checks")  # tests/conftest.py


def _policy(seed, hidden=(16, 8)):
    """(config, networks, actor params, normaliser fed with non-standard observations)."""
    config = learner.TD3Config(actor_hidden=hidden, critic_hidden=(8, 8), seed=seed)
    networks = learner.make_networks_for(OBS, ACT, config)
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
    """A run directory of the loop before lehpa_mjx.training (policy/ + config.json), exported."""
    config, networks, params, normalizer = _policy(seed=0)
    run_dir = tmp_path_factory.mktemp("run")
    state = types.SimpleNamespace(learner=types.SimpleNamespace(actor_params=params), normalizer=normalizer)
    checkpoint.export_policy(run_dir / "policy", state)
    (run_dir / "config.json").write_text(json.dumps(config.to_dict()))
    out = tmp_path_factory.mktemp("exported")
    manifest = export.export(run_dir, out)
    return types.SimpleNamespace(
        config=config,
        networks=networks,
        params=params,
        normalizer=normalizer,
        run_dir=run_dir,
        out=out,
        manifest=manifest,
    )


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
        np.testing.assert_allclose(np.asarray(jax_policy.call(batch)), reference[: len(batch)], atol=ATOL, rtol=0)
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
    assert names == [
        "obs_mean",
        "obs_std",
        "obs_clip",
        "hidden_0/kernel",
        "hidden_0/bias",
        "hidden_1/kernel",
        "hidden_1/bias",
        "out/kernel",
        "out/bias",
    ]
    offsets = np.cumsum([0] + [t["size"] for t in m["tensors"]])
    assert [t["offset"] for t in m["tensors"]] == offsets[:-1].tolist()
    assert m["num_elements"] == offsets[-1]
    raw = np.fromfile(exported.out / "policy.bin", dtype="<f4")
    assert raw.size == m["num_elements"]
    p = exported.params["params"]
    for t, expected in zip(
        m["tensors"][3:],
        [
            p["hidden_0"]["kernel"],
            p["hidden_0"]["bias"],
            p["hidden_1"]["kernel"],
            p["hidden_1"]["bias"],
            p["out"]["kernel"],
            p["out"]["bias"],
        ],
    ):
        assert t["shape"] == list(expected.shape)
        np.testing.assert_array_equal(
            raw[t["offset"] : t["offset"] + t["size"]].reshape(t["shape"]), np.asarray(expected)
        )
    assert m["activations"] == ["relu", "relu", "tanh"]
    assert [layer["name"] for layer in m["layers"]] == ["hidden_0", "hidden_1", "out"]
    assert m["action_scale"] == pytest.approx(constants.ACTION_SCALE_RAD, rel=1e-12)
    assert m["action_joints"] == list(constants.ACTION_JOINTS)
    assert [(o["name"], o["unit"]) for o in m["observations"]] == list(
        zip(constants.OBSERVATION_NAMES, constants.OBSERVATION_UNITS)
    )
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
    """Full TrainState checkpoints: lehpa_mjx.training's (td3.checkpoint, two seeds on a
    leading axis, config.json with sections, here env.normalized_actions: the network's
    [-1, 1] times pi/10), and a run's of the loop before (one seed, orbax's single item,
    td3_config.json beside). Only the actor and normaliser are read."""
    config = learner.TD3Config(actor_hidden=(8, 8), critic_hidden=(8, 8), action_scale=1.0)
    networks = learner.make_networks_for(OBS, ACT, config)
    seeds = [_policy(seed=s, hidden=(8, 8))[2:] for s in (3, 4)]  # (params, normalizer) each

    def state(params, normalizer):
        learner_state = learner.LearnerState(
            actor_params=params,
            critic_params={"w": jnp.ones((2, 3))},
            target_actor_params=params,
            target_critic_params={},
            actor_opt_state={},
            critic_opt_state={},
            grad_updates=jnp.int32(5),
        )
        return learner.TrainState(
            learner=learner_state,
            normalizer=normalizer,
            buffer={"obs": jnp.zeros((16, OBS))},
            env_state={},
            episode_return=jnp.zeros(2),
            episode_length=jnp.zeros(2, jnp.int32),
            iteration=jnp.int32(10),
            rng=jnp.zeros(2, jnp.uint32),
        )

    seeded = jax.tree.map(lambda *xs: jnp.stack(xs), *[state(*s) for s in seeds])
    run_dir, legacy_dir = tmp_path / "run", tmp_path / "legacy"
    with checkpoint.manager(run_dir / "checkpoints", 2) as manager:
        for step in (20, 40):
            checkpoint.save(manager, step, seeded, {"wall_clock_s": 1.0})
    with checkpoint.manager(legacy_dir / "checkpoints", 2) as manager:
        manager.save(40, args=ocp.args.StandardSave(state(*seeds[0])))
    (run_dir / "config.json").write_text(json.dumps({"td3": config.to_dict(), "env": {"normalized_actions": True}}))
    (legacy_dir / "config.json").write_text(json.dumps({"env": {"normalized_actions": True}}))
    (legacy_dir / "td3_config.json").write_text(json.dumps(config.to_dict()))

    def reference(k, obs):
        params, normalizer = seeds[k]
        return constants.ACTION_SCALE_RAD * np.asarray(networks.policy(params, normalizer, jnp.asarray(obs)))

    for source, step, seed in ((run_dir, 40, 1), (run_dir / "checkpoints" / "20", 20, 0), (legacy_dir, 40, 0)):
        out = tmp_path / f"out_{source.name}_{seed}"
        manifest = export.export(source, out, seed=seed)
        assert manifest["source"]["kind"] == "checkpoint" and manifest["source"]["step"] == step
        assert export.learner_config(manifest["training_config"], manifest["td3_config"])[0] == config
        assert manifest["action_scale"] == pytest.approx(constants.ACTION_SCALE_RAD, rel=1e-12)
        obs = _observations(seeds[seed][1], 5)
        np.testing.assert_allclose(export.load_flat(out)(obs), reference(seed, obs), atol=ATOL, rtol=0)
    with pytest.raises(FileNotFoundError, match="step 30"):
        export.export(run_dir, tmp_path / "x", step=30)
    with pytest.raises(ValueError, match="holds seeds 0-1"):
        export.export(run_dir, tmp_path / "x", seed=2)
    with pytest.raises(ValueError, match="holds one seed"):
        export.export(legacy_dir, tmp_path / "x", seed=1)


def test_cli_export_then_bench(exported, tmp_path, capsys):
    out = tmp_path / "cli"
    assert export.main([str(exported.run_dir), "--out", str(out)]) == 0
    assert {p.name for p in out.iterdir()} == {
        "policy.bin",
        "policy.json",
        "policy.jax",
        "policy.onnx",
        "policy.h",
        "policy_main.c",
        "contract.json",
        "CONTRACT.md",
    }
    obs = _observations(exported.normalizer, 3)
    np.testing.assert_allclose(export.load_flat(out)(obs), _reference(exported, obs), atol=ATOL, rtol=0)
    assert export.main([str(out), "--latency", "--n", "20", "--results-dir", str(tmp_path)]) == 0
    (result_file,) = tmp_path.glob(f"export_latency_{out.name}_*.json")
    result = json.loads(result_file.read_text())
    assert result["device"] and result["date"] and not result["skipped"]
    assert set(result["latency_us"]) == {"numpy", "onnxruntime", "c", "c_native", "c_float16", "policy_jax"}
    assert result["c_footprint"]["float16"]["flash_bytes"] < result["c_footprint"]["float32"]["flash_bytes"]
    for reader, timing in result["latency_us"].items():
        assert 0 < timing["median_us"] <= timing["p99_us"], reader
    for reader, difference in result["max_abs_difference_to_numpy"].items():
        assert difference <= (1e-2 if reader == "c_float16" else 1e-5), reader
    assert result["jax_source"] == "policy.jax"
    assert "wrote" in capsys.readouterr().out


# --- manifest integrity and validation ----------------------------------------------------
def _edit_manifest(src, dst, edit, rehash=False):
    """A copy of an export with policy.json edited; `rehash`: its field_sha256 recomputed, as
    a manifest written by another exporter would be, so only the validation can refuse it."""
    out = shutil.copytree(src, dst)
    manifest = json.loads((out / "policy.json").read_text())
    edit(manifest)
    if rehash:
        manifest[policy_numpy.HASH_FIELD] = policy_numpy.field_hashes(manifest)
    (out / "policy.json").write_text(json.dumps(manifest, indent=2))
    return out


def _loaders():
    return (export.load_flat, export.load_jax, export.load_jnp, lambda d: policies.load_policy(str(d)))


@pytest.mark.parametrize(
    "field, edit",
    [
        ("action_scale", lambda m: m.update(action_scale=2 * m["action_scale"])),
        ("layers", lambda m: m["layers"][0].update(activation="tanh")),
        ("normalizer", lambda m: m["normalizer"].update(std="obs_mean")),
    ],
)
def test_edited_manifest_is_refused_by_every_loader(exported, tmp_path, field, edit):
    out = _edit_manifest(exported.out, tmp_path / "copy", edit)
    for load in _loaders():
        with pytest.raises(
            policy_numpy.PolicyFileError, match=rf"copy/policy.json: field '{field}' was changed after export"
        ):
            load(out)


def test_added_or_removed_field_is_refused(exported, tmp_path):
    added = _edit_manifest(exported.out, tmp_path / "added", lambda m: m.update(note="x"))
    with pytest.raises(policy_numpy.PolicyFileError, match="field 'note' was added after export"):
        export.load_flat(added)
    removed = _edit_manifest(exported.out, tmp_path / "removed", lambda m: m.pop("action_unit"))
    with pytest.raises(policy_numpy.PolicyFileError, match="field 'action_unit' was removed"):
        export.load_flat(removed)


def _swap_kernel_shape(m):
    m["tensors"][3]["shape"] = m["tensors"][3]["shape"][::-1]  # hidden_0/kernel (25, 16)


@pytest.mark.parametrize(
    "edit, message",
    [
        (
            lambda m: m["layers"][1].update(activation="swish"),
            r"field 'layers\[1\].activation' is an unknown activation 'swish'; known: \['linear', ",
        ),
        (
            _swap_kernel_shape,
            r"field 'layers\[0\].kernel' names tensor 'hidden_0/kernel' of shape "
            r"\[16, 25\]; expected \[25, 16\]",
        ),
        (
            lambda m: m["tensors"][0].update(shape=[24]),
            r"field 'tensors\[0\].size' must be the "
            r"product of shape \[24\]",
        ),
        (lambda m: m.update(action_scale="0.3"), "field 'action_scale' must be a finite number > 0"),
        (lambda m: m.update(bin_file="../policy.bin"), "field 'bin_file' must be a file name"),
        (lambda m: m["layers"].pop(), r"field 'layers' must end in action_size = 4 outputs, got 8"),
    ],
)
def test_invalid_fields_are_named_errors(exported, tmp_path, edit, message):
    out = _edit_manifest(exported.out, tmp_path / "copy", edit, rehash=True)
    for load in (export.load_flat, export.load_jax):
        with pytest.raises(policy_numpy.PolicyFileError, match="copy/policy.json: " + message):
            load(out)


def _legacy(m):
    """A manifest as format_version 1 wrote it: no field_sha256."""
    m.pop(policy_numpy.HASH_FIELD)
    m["format_version"] = 1


def test_rehash_restores_a_legacy_manifest_and_refuses_an_edited_one(exported, tmp_path, capsys):
    legacy = _edit_manifest(exported.out, tmp_path / "legacy", _legacy)
    with pytest.raises(
        policy_numpy.PolicyFileError,
        match="format_version 1 has no field_sha256; run `python -m lehpa_mjx.export --rehash",
    ):
        export.load_flat(legacy)
    assert export.main(["--rehash", str(legacy)]) == 0
    assert "rehashed" in capsys.readouterr().out
    assert json.loads((legacy / "policy.json").read_text()) == exported.manifest  # as exported
    obs = _observations(exported.normalizer, 4)
    np.testing.assert_array_equal(export.load_flat(legacy)(obs), export.load_flat(exported.out)(obs))
    assert export.main(["--rehash", str(legacy)]) == 0  # rerunnable

    edited = _edit_manifest(exported.out, tmp_path / "edited", lambda m: (_legacy(m), m.update(action_scale=1.0)))
    assert cli.run(export.main, ["--rehash", str(edited)]) == 2
    assert (
        "field 'action_scale' is 1.0, policy.bin and the training config give "
        f"{constants.ACTION_SCALE_RAD}: not rehashing"
    ) in capsys.readouterr().err


def test_committed_best_loads_here_as_the_eval_loads_it():
    """experiments/results/best (trained on the GPU machine, its derived files regenerated on
    the CPU): the eval's loader, the numpy reader and policy.jax give the same actions."""
    best = constants.RESULTS_DIR / "best"
    manifest = policy_numpy.read_manifest(best)
    for name in ("best_cpu", "paper"):  # every committed export carries the field hashes (format 2 on)
        assert policy_numpy.read_manifest(constants.RESULTS_DIR / name)["format_version"] >= 2
    eval_fn, identity, _ = policies.load_policy(str(best))
    assert identity["sha256"] == manifest["sha256"]
    flat = export.load_flat(best)
    jax_policy = export.load_jax(best)
    obs = (flat.obs_mean + flat.obs_std * np.random.default_rng(0).standard_normal((8, OBS))).astype(np.float32)
    reference = flat(obs)
    assert np.std(reference) > 1e-3
    np.testing.assert_allclose(np.asarray(eval_fn(jnp.asarray(obs))), reference, atol=ATOL, rtol=0)
    np.testing.assert_allclose(np.asarray(jax_policy(obs)), reference, atol=ATOL, rtol=0)


def test_an_unreadable_policy_jax_runs_policy_bin_and_says_so(exported, tmp_path, capfd):
    """A policy.jax this jax cannot read (as jax 0.11's StableHLO 1.18 is to jax 0.10; here
    bytes that are not an artefact, their hash recorded): load_jax runs policy.bin with one
    line on stderr, or refuses with fallback=False."""
    out = shutil.copytree(exported.out, tmp_path / "copy")
    (out / "policy.jax").write_bytes(b"not a jax.export artefact")
    manifest = json.loads((out / "policy.json").read_text())
    manifest["jax_sha256"] = policy_numpy.sha256_file(out / "policy.jax")
    manifest[policy_numpy.HASH_FIELD] = policy_numpy.field_hashes(manifest)
    (out / "policy.json").write_text(json.dumps(manifest))
    capfd.readouterr()
    jax_policy = export.load_jax(out)
    assert jax_policy.source.name == "policy.bin" and jax_policy.exported is None
    obs = _observations(exported.normalizer, 4)
    np.testing.assert_allclose(np.asarray(jax_policy(obs)), _reference(exported, obs), atol=ATOL, rtol=0)
    (line,) = capfd.readouterr().err.strip().splitlines()  # MLIR's diagnostics only with --verbose
    assert line.startswith("warning: ") and "cannot be read by jax" in line and "running" in line
    with pytest.raises(policy_numpy.PolicyFileError, match="cannot be read by jax"):
        export.load_jax(out, fallback=False)


def test_committed_robust_export_mirrors_its_79_inputs_here():
    """experiments/results/robust (GPU, format_version 4 since --regenerate): the 3-step history and the last
    action, and its mirror; numpy and jnp readers agree and mirroring the observation
    mirrors the action (the equivariance survives export, on this CPU install)."""
    robust = constants.RESULTS_DIR / "robust"
    manifest = policy_numpy.read_manifest(robust)
    names, _ = constants.observation_layout(3, True)
    assert manifest["format_version"] == 4 and manifest["observation_size"] == len(names) == 79
    assert [o["name"] for o in manifest["observations"]] == list(names)
    assert manifest["mirror"]["observation_index"] == list(constants.mirror_index(names))
    flat = export.load_flat(robust)
    jnp_policy, _ = export.load_jnp(robust)
    obs = (flat.obs_mean + flat.obs_std * np.random.default_rng(1).standard_normal((8, 79))).astype(np.float32)
    reference = flat(obs)
    assert np.std(reference) > 1e-3
    np.testing.assert_allclose(np.asarray(jnp_policy(jnp.asarray(obs))), reference, atol=ATOL, rtol=0)
    mirrored = flat(obs[:, manifest["mirror"]["observation_index"]])
    np.testing.assert_allclose(mirrored, reference[:, manifest["mirror"]["action_index"]], atol=ATOL, rtol=0)


def test_mirrored_policy_with_history_round_trips_and_is_equivariant(tmp_path):
    """A mirror-equivariant actor on a 2-step history with the last action: the three
    readers give the training policy's actions, and mirroring the observation mirrors
    the action (the manifest's mirror is the env's)."""
    env_config = {"observation_history": 2, "observe_previous_action": True}
    names, _ = constants.observation_layout(2, True)
    mirror = (constants.mirror_index(names), constants.MIRROR_ACTION_INDEX)
    config = learner.TD3Config(actor_hidden=(16, 8), critic_hidden=(8, 8), mirror_actor=True)
    with pytest.raises(ValueError, match="mirror_actor needs an env with a left-right mirror"):
        learner.make_networks_for(len(names), ACT, config)
    with pytest.raises(ValueError, match="action_index must be a self-inverse permutation"):
        learner.make_networks_for(len(names), ACT, config, (mirror[0], (1, 2, 3, 0)))
    networks = learner.make_networks_for(len(names), ACT, config, mirror)
    k_init, k_obs = jax.random.split(jax.random.key(3))
    params = networks.init_actor(k_init)
    obs = 2.0 + 5.0 * jax.random.normal(k_obs, (64, len(names)))
    normalizer = td3_networks.normalizer_update(td3_networks.normalizer_init(len(names)), obs)
    out = tmp_path / "export"
    manifest = export.export_params(
        out,
        params,
        normalizer,
        config,
        training_config={"td3": config.to_dict(), "env": env_config},
        env_config=env_config,
    )
    assert manifest["observation_size"] == 54 and manifest["observations"][25]["name"] == "exo_pitch_t-1"
    assert manifest["observations"][-4]["name"] == "action_hip_r"
    assert manifest["mirror"] == {"observation_index": list(mirror[0]), "action_index": [2, 3, 0, 1]}
    x = np.asarray(obs[:7])
    reference = np.asarray(networks.policy(params, normalizer, jnp.asarray(x)))
    plain = np.asarray(networks.actor.apply(params, td3_networks.normalize(normalizer, x)))
    assert np.max(np.abs(reference - plain)) > 1e-3  # the mirror term changes the action
    jnp_policy, _ = export.load_jnp(out)
    for policy in (export.load_flat(out), export.load_jax(out), jnp_policy):
        np.testing.assert_allclose(np.asarray(policy(x)), reference, atol=ATOL, rtol=0)
        np.testing.assert_allclose(
            np.asarray(policy(x[:, mirror[0]])), reference[:, list(mirror[1])], atol=ATOL, rtol=0
        )
        np.testing.assert_allclose(np.asarray(policy(x[0])), reference[0], atol=ATOL, rtol=0)
    bad = _edit_manifest(out, tmp_path / "bad", lambda m: m["mirror"].update(action_index=[1, 2, 3, 0]), rehash=True)
    with pytest.raises(policy_numpy.PolicyFileError, match="mirror.action_index"):
        export.load_flat(bad)
