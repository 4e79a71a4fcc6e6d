"""The deployment kit of every export: policy.onnx (ONNX Runtime) and policy.h (the system's
C compiler) give the numpy reader's actions; contract.json alone gives the env's torques;
the closed loop on C MuJoCo (lehpa_mjx.eval.sim2sim) follows MJX's per-substep forces;
--regenerate rewrites the derived files without changing an action; the committed
exports carry the kit and their policy.jax runs on this jax."""

import dataclasses
import json
import shutil
import subprocess
import types

import jax
import jax.numpy as jnp
import numpy as np
import onnx
import pytest

from lehpa_mjx.infra import cli
from lehpa_mjx import env as env_lib, export, policy_numpy
from lehpa_mjx.eval import sim2sim
from lehpa_mjx.deploy import bundle, c_source, contract as contract_lib, onnx_graph
from lehpa_mjx.sim import constants
from lehpa_mjx.td3 import learner
from lehpa_mjx.td3 import networks as td3_networks

# Every committed export (best, robust, paper, best_cpu so far), by its manifest.
COMMITTED = sorted(
    str(p.parent.relative_to(constants.RESULTS_DIR)) for p in constants.RESULTS_DIR.glob("**/policy.json")
)
ONNX_ATOL = 1e-6  # float32 round-off of a 512-wide layer, summed in another order
C_ATOL = 1e-5
KIT = {"policy.onnx", "policy.h", "policy_main.c", "contract.json", "CONTRACT.md"}

pytestmark = pytest.mark.usefixtures("key_reuse_checks")


def _export(out, seed: int, env_config: dict, mirror: bool, weights_dtype: str = "float32") -> dict:
    """A small random policy (normaliser fed with observations of mixed scales), exported."""
    names, _ = constants.observation_layout(
        env_config.get("observation_history", 1), env_config.get("observe_previous_action", False)
    )
    config = learner.TD3Config(actor_hidden=(24, 16), critic_hidden=(8, 8), seed=seed, mirror_actor=mirror)
    indices = (constants.mirror_index(names), constants.MIRROR_ACTION_INDEX) if mirror else None
    networks = learner.make_networks_for(len(names), len(constants.ACTION_JOINTS), config, indices)
    k_init, k_scale, k_obs = jax.random.split(jax.random.key(seed), 3)
    scale = 10.0 ** jax.random.uniform(k_scale, (len(names),), minval=-1.0, maxval=2.0)
    obs = 3.0 + scale * jax.random.normal(k_obs, (64, len(names)))
    normalizer = td3_networks.normalizer_update(td3_networks.normalizer_init(len(names)), obs)
    return export.export_params(
        out,
        networks.init_actor(k_init),
        normalizer,
        config,
        training_config={"td3": config.to_dict(), "env": env_config},
        env_config=env_config,
        weights_dtype=weights_dtype,
    )


@pytest.fixture(scope="module")
def exports(tmp_path_factory):
    """A plain policy on the 25 signals, and a mirrored one on a 2-step history with the last action."""
    plain, mirrored = tmp_path_factory.mktemp("plain"), tmp_path_factory.mktemp("mirrored")
    _export(plain, 0, {}, mirror=False)
    _export(mirrored, 1, {"observation_history": 2, "observe_previous_action": True}, mirror=True)
    return types.SimpleNamespace(plain=plain, mirrored=mirrored)


def _observations(flat, n, seed=0):
    """Observations around the normaliser's statistics (the inputs a policy meets)."""
    z = np.random.default_rng(seed).standard_normal((n, flat.observation_size))
    return (flat.obs_mean + flat.obs_std * z).astype(np.float32)


def _compiler_or_skip():
    try:
        return c_source.find_compiler()
    except c_source.CompilerNotFound as err:
        pytest.skip(f"no C compiler: {err}")


def test_every_export_writes_the_kit_and_hashes_it(exports):
    for directory in (exports.plain, exports.mirrored):
        manifest = policy_numpy.read_manifest(directory)
        assert manifest["format_version"] == policy_numpy.FORMAT_VERSION == 4
        assert set(manifest["deploy"]["files"]) == KIT and KIT <= {p.name for p in directory.iterdir()}
        for name in KIT:
            assert bundle.verified_path(directory, manifest, name).is_file()
        model = onnx.load(str(directory / "policy.onnx"))
        assert model.opset_import[0].version == onnx_graph.OPSET >= 17
        contract = json.loads((directory / "contract.json").read_text())
        assert contract["policy"]["files"]["policy.bin"] == manifest["sha256"]
        assert contract["policy"]["files"]["policy.h"] == manifest["deploy"]["files"]["policy.h"]
        assert (directory / "CONTRACT.md").read_text() == contract_lib.render_markdown(contract)


def test_onnx_matches_the_numpy_reader_on_10000_observations(exports):
    for directory in (exports.plain, exports.mirrored, *(constants.RESULTS_DIR / n for n in ("best", "robust"))):
        flat = export.load_flat(directory)
        obs = _observations(flat, 10_000)
        actions = bundle.OnnxPolicy(directory)(obs)
        assert actions.shape == (10_000, 4) and actions.dtype == np.float32
        np.testing.assert_allclose(actions, flat(obs), atol=ONNX_ATOL, rtol=0, err_msg=str(directory))
        np.testing.assert_allclose(bundle.OnnxPolicy(directory)(obs[0]), flat(obs[0]), atol=ONNX_ATOL, rtol=0)


def test_an_altered_kit_file_is_refused(exports, tmp_path):
    copy = shutil.copytree(exports.plain, tmp_path / "copy")
    (copy / "policy.onnx").write_bytes((copy / "policy.onnx").read_bytes()[:-1])
    with pytest.raises(policy_numpy.PolicyFileError, match="policy.onnx fails its integrity check"):
        bundle.OnnxPolicy(copy)


def _run_c(exe, text):
    return subprocess.run([str(exe)], input=text, capture_output=True, text=True, timeout=60)


def test_policy_h_compiles_strictly_and_matches_the_numpy_reader(exports, tmp_path):
    _compiler_or_skip()
    for directory in (exports.plain, exports.mirrored, constants.RESULTS_DIR / "robust"):
        flat = export.load_flat(directory)
        obs = _observations(flat, 1000)
        obs[0, 0] = flat.obs_mean[0] + 50 * flat.obs_std[0]  # past the normaliser's clip
        with bundle.CPolicy(directory) as c_policy:  # cc -std=c99 -O2 -Wall -Werror
            np.testing.assert_allclose(c_policy(obs), flat(obs), atol=C_ATOL, rtol=0, err_msg=str(directory))
    exe = c_source.build(exports.mirrored, tmp_path / "policy")
    n_obs = export.load_flat(exports.mirrored).observation_size
    for text, says in (
        (" ".join(["0"] * (n_obs - 1)) + " nan", f"error: observation 1, value {n_obs} is not finite"),
        ("1 2 x", "error: observation 1, value 3: not a number"),
        ("1 2 3", "error: observation 1, value 4: the input ends inside an observation"),
    ):
        done = _run_c(exe, text)
        assert done.returncode == 2 and done.stderr.count("\n") == 1 and done.stderr.startswith(says), done.stderr
    assert _run_c(exe, "").returncode == 0


def test_float16_kernels_halve_the_flash_and_keep_the_arithmetic(exports, tmp_path):
    """--dtype float16: the kernels stored as halves; the actions are those of the numpy
    forward pass on the rounded kernels; flash and RAM of both dtypes."""
    _compiler_or_skip()
    half = tmp_path / "half"
    half.mkdir()
    for name in ("policy.bin", "policy.json"):
        shutil.copy(exports.mirrored / name, half / name)
    assert export.main(["--regenerate", str(half), "--dtype", "float16"]) == 0
    manifest = policy_numpy.read_manifest(half)
    assert (
        manifest["deploy"]["c_weights_dtype"] == "float16"
        and "uint16_t lehpa_policy_kernel_0" in (half / "policy.h").read_text()
    )
    tensors = policy_numpy.load_tensors(half, manifest)
    for layer in manifest["layers"]:
        tensors[layer["kernel"]] = tensors[layer["kernel"]].astype(np.float16).astype(np.float32)
    rounded = policy_numpy.FlatPolicy(tensors, manifest)
    obs = _observations(rounded, 500)
    with bundle.CPolicy(half) as c_policy:
        np.testing.assert_allclose(c_policy(obs), rounded(obs), atol=C_ATOL, rtol=0)
    full, small = c_source.footprint(exports.mirrored), c_source.footprint(half)
    kernels = sum(t["size"] for t in manifest["tensors"] if t["name"].endswith("/kernel"))
    assert full["constants_bytes"] - small["constants_bytes"] >= 2 * kernels - 64  # 4 -> 2 bytes a kernel value
    assert small["flash_bytes"] < full["flash_bytes"]
    assert 0 < small["ram_bytes"] <= full["ram_bytes"] + 64


def test_the_half_conversion_is_exact_for_every_finite_half(exports, tmp_path):
    """policy.h's float16 -> float of all 63 488 finite bit patterns, against numpy's."""
    _compiler_or_skip()
    manifest, tensors = bundle.read_policy(exports.plain)
    (tmp_path / "policy.h").write_text(c_source.header_text(tensors, manifest, "float16"))
    (tmp_path / "halves.c").write_text(
        '#include <stdio.h>\n#include "policy.h"\nint main(void) {\n    unsigned long i;\n'
        '    for (i = 0; i < 65536ul; ++i) printf("%.9g\\n", (double)lehpa_policy__half((uint16_t)i));\n'
        "    return 0;\n}\n"
    )
    exe = c_source.build(tmp_path, tmp_path / "halves", sources=("halves.c",))
    got = np.array(_run_c(exe, "").stdout.split(), np.float64).astype(np.float32)
    want = np.arange(65536, dtype=np.uint32).astype(np.uint16).view(np.float16).astype(np.float32)
    finite = np.isfinite(want)
    assert finite.sum() == 63488
    np.testing.assert_array_equal(got[finite], want[finite])
    assert np.signbit(got[0x8000]) and got[0x0001] == np.float32(2.0**-24)


def test_regenerate_rewrites_the_derived_files_and_keeps_the_actions(exports, tmp_path):
    copy = tmp_path / "copy"
    copy.mkdir()
    for name in ("policy.bin", "policy.json"):
        shutil.copy(exports.mirrored / name, copy / name)
    before = json.loads((copy / "policy.json").read_text())
    assert cli.run(export.main, ["--regenerate", str(copy)]) == 0
    after = policy_numpy.read_manifest(copy)
    for field in export.POLICY_FIELDS + ("created_utc", "training_config", "source"):
        assert after.get(field) == before.get(field), field
    assert after["regenerated_utc"] and after["deploy"]["files"] == before["deploy"]["files"] | {
        "policy.h": after["deploy"]["files"]["policy.h"]
    }
    obs = _observations(export.load_flat(copy), 8)
    np.testing.assert_array_equal(export.load_flat(copy)(obs), export.load_flat(exports.mirrored)(obs))
    assert export.load_jax(copy, fallback=False).source.name == "policy.jax"
    assert (copy / "policy.bin").read_bytes() == (exports.mirrored / "policy.bin").read_bytes()


def test_regenerate_refuses_what_the_files_do_not_give(exports, tmp_path, capsys):
    missing = tmp_path / "nowhere"
    assert cli.run(export.main, ["--regenerate", str(missing)]) == 2
    assert capsys.readouterr().err.strip() == f"error: exported policy directory {missing} not found"
    wrong = shutil.copytree(exports.plain, tmp_path / "wrong")
    manifest = json.loads((wrong / "policy.json").read_text())
    manifest["training_config"]["td3"]["action_scale"] = 0.5  # the config no longer gives the recorded scale
    manifest[policy_numpy.HASH_FIELD] = policy_numpy.field_hashes(manifest)
    (wrong / "policy.json").write_text(json.dumps(manifest))
    assert cli.run(export.main, ["--regenerate", str(wrong)]) == 2
    err = capsys.readouterr().err
    assert "field 'action_scale' is" in err and err.strip().endswith("not regenerating")


# --- the committed exports ------------------------------------------------------------------
@pytest.mark.parametrize("name", COMMITTED)
def test_committed_exports_carry_the_kit_and_their_policy_jax_runs_here(name):
    """Every committed policy.jax is read and called by this jax (no fallback to policy.bin),
    and gives the numpy reader's actions; the kit is there and hashed."""
    directory = constants.RESULTS_DIR / name
    manifest = policy_numpy.read_manifest(directory)
    assert set(manifest["deploy"]["files"]) == KIT
    for file in KIT:
        bundle.verified_path(directory, manifest, file)
    jax_policy = export.load_jax(directory, fallback=False)
    assert jax_policy.source.name == "policy.jax" and jax_policy.exported is not None
    flat = export.load_flat(directory)
    obs = _observations(flat, 16)
    np.testing.assert_allclose(np.asarray(jax_policy(obs)), flat(obs), atol=1e-6, rtol=0)


# --- the low-level law and the closed loop against MJX ------------------------------------------
STEPS = 25  # 1 s of walking at 4.2 km/h
SPEED_KMH = 4.2


@pytest.fixture(scope="module")
def mjx_walk():
    """best at 4.2 km/h from right heel strike in the MJX env, every substep recorded."""
    directory = constants.RESULTS_DIR / "best"
    policy_fn, manifest = export.load_jnp(directory)
    config = dataclasses.replace(
        contract_lib.env_config_of(manifest),
        randomization=None,
        time_limit=False,
        record_substep_hei=True,
        record_substep_physics=True,
    )
    env = env_lib.ExoEnv(config)
    period = float(np.float32(constants.period_from_speed_kmh(SPEED_KMH, env.model.wearer.stride_length_m)))

    def rollout(state):
        def body(s, _):
            action = policy_fn(s.obs[None])[0]
            s = env.step(s, action)
            phys = s.info["physics_substeps"]
            return s, (action, s.obs, s.info["hei_substeps"], s.info["substep_torque_nm"], phys.exo_qpos, phys.exo_qvel)

        return jax.lax.scan(body, state, None, length=STEPS)

    start = env.reset_to(jnp.zeros(()), jnp.float32(period))
    _, out = jax.jit(rollout)(start)
    action, obs, hei, torque, qpos, qvel = (np.asarray(x) for x in out)
    contract = json.loads((directory / "contract.json").read_text())
    return types.SimpleNamespace(
        directory=directory,
        env=env,
        period=period,
        obs0=np.asarray(start.obs),
        qpos0=np.asarray(start.pipeline_state.physics.exo_qpos),
        qvel0=np.asarray(start.pipeline_state.physics.exo_qvel),
        action=action,
        obs=obs,
        hei=hei,
        torque=torque,
        qpos=qpos,
        qvel=qvel,
        contract=contract,
    )


def test_the_contract_alone_gives_the_envs_torques(mjx_walk):
    """The low-level law written from contract.json's words and numbers (the joints' places
    in the observation, the ramp, the low-pass, P, D, the clip), on the env's own measured
    angles and rates, gives the torques the env applied over every substep of a step."""
    c, w = mjx_walk.contract, mjx_walk
    low = c["low_level"]
    joints = [a["joint"] for a in c["actions"]]
    names = [o["name"] for o in c["observations"]]
    angle_at = [names.index(j) for j in joints]  # the joint angles in the observation
    rate_at = [names.index(f"{j}_rate") for j in joints]
    dof = [2 + constants.EXO_SIGNALS[::2].index(j) for j in joints]  # exo qpos/qvel of the angle
    lo, hi = np.array([a["min"] for a in c["actions"]]), np.array([a["max"] for a in c["actions"]])
    limit = np.array([low["torque_clip_nm"][j] for j in joints])
    n, alpha = low["ticks_per_policy_step"], low["low_pass"]["alpha"]
    assert low["interpolation"]["kind"] == "ramp" and low["dt_s"] == constants.PHYSICS_DT_S
    obs = np.concatenate([w.obs0[None], w.obs])  # obs[k]: the observation the k-th action answered
    targets = [obs[0, angle_at]]  # theta_d_prev = y = the angles at the start
    for k in range(STEPS):
        targets.append(np.clip(w.action[k], lo, hi) + obs[k, angle_at])
    filtered = targets[0]
    for k in range(STEPS):
        theta = np.concatenate([[w.qpos0 if k == 0 else w.qpos[k - 1, -1]], w.qpos[k, :-1]])[:, dof]
        theta_dot = np.concatenate([[w.qvel0 if k == 0 else w.qvel[k - 1, -1]], w.qvel[k, :-1]])[:, dof]
        assert np.allclose(theta[0], obs[k, angle_at]) and np.allclose(theta_dot[0], obs[k, rate_at])
        for i in range(1, n + 1):
            u = targets[k] + (i / n) * (targets[k + 1] - targets[k])
            filtered = filtered + alpha * (u - filtered)
            tau = np.clip(
                low["pd"]["p_nm_per_rad"] * (filtered - theta[i - 1]) - low["pd"]["d_nms_per_rad"] * theta_dot[i - 1],
                -limit,
                limit,
            )
            np.testing.assert_allclose(tau, w.torque[k, i - 1], atol=2e-3, rtol=1e-5, err_msg=f"step {k}, tick {i}")
    assert np.abs(w.torque).max() > 20  # the law is exercised, the clip too
    assert np.isclose(np.abs(w.torque).max(), limit.max())


def test_sim2sim_follows_mjx_substep_by_substep(mjx_walk):
    """The same 1 s on C MuJoCo (numpy dynamics, mj_step2 integrating), the policy through
    its C build (ONNX Runtime without a compiler): the same observations, actions, torques
    and per-substep HEI to float32's round-off growing over 2000 substeps."""
    w = mjx_walk
    c_env = sim2sim.CEnv(sim2sim.CPhysics(w.env.model), w.contract)
    try:
        c_source.find_compiler()
        policy = bundle.CPolicy(w.directory)
    except c_source.CompilerNotFound:
        policy = bundle.OnnxPolicy(w.directory)
    obs = c_env.reset(0.0, w.period)
    np.testing.assert_allclose(obs, w.obs0, atol=1e-3, rtol=1e-5)
    try:
        records = []
        for _ in range(STEPS):
            records.append(c_env.step(policy(obs)))
            obs = records[-1].obs
    finally:
        getattr(policy, "close", lambda: None)()
    hei = np.stack([r.hei for r in records])
    torque = np.stack([r.torque_nm for r in records])
    np.testing.assert_allclose(np.stack([r.increment for r in records]), w.action, atol=1e-3)
    np.testing.assert_allclose(torque, w.torque, atol=0.5)
    np.testing.assert_allclose(hei, w.hei, atol=0.5)  # N and N m; measured 0.07 at most
    assert np.abs(w.hei).max() > 40 and not any(r.terminated for r in records)
    rms = lambda x: np.sqrt(np.mean(x**2, axis=(0, 1)))
    np.testing.assert_allclose(rms(hei), rms(w.hei), rtol=2e-3, atol=0.01)
