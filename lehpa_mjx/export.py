"""Policy export: the trained actor and its observation normaliser, out of the training stack.

  python -m lehpa_mjx.export RUN_OR_CHECKPOINT_DIR --out DIR [--step N] [--seed K] [--config PATH]
                             [--dtype float16] [--platform cuda]
  python -m lehpa_mjx.export --regenerate DIR [DIR ...] [--dtype float16]
  python -m lehpa_mjx.export --rehash DIR [DIR ...]
  python -m lehpa_mjx.export DIR --latency [--n 2000] [--results-dir experiments/results]

DIR receives policy.bin (every parameter, flat float32 in BIN_ORDER), policy.json (the
manifest, `build_manifest`, its field_sha256 checked by every loader), policy.jax (the
jitted function, `jax.export`ed) and the deployment kit (lehpa_mjx.deploy): formats and
readers in docs/exports.md, the kit in docs/deploy.md. `--rehash DIR` adds field_sha256 to
a format_version 1 export, `--regenerate DIR` rewrites what policy.bin and policy.json
derive with this install, `DIR --latency` times the readers.
"""

import argparse
import contextlib
import dataclasses
import datetime
import json
import math
import os
import pathlib
import platform
import re
import sys
import tempfile
import time
import warnings
from typing import Any, Mapping, NamedTuple, Optional, Sequence, Union

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from lehpa_mjx import cli
from lehpa_mjx.sim import constants, subject as subject_lib
from lehpa_mjx import policy_numpy
from lehpa_mjx.deploy import bundle, c_source
from lehpa_mjx.policy_numpy import BIN_NAME, FORMAT_VERSION, MANIFEST_NAME, PolicyFileError, load_flat, sha256_file
from lehpa_mjx.td3 import networks as td3_networks
from lehpa_mjx.td3 import checkpoint as checkpoint_lib
from lehpa_mjx.td3 import learner as td3_learner

__all__ = [
    "FORMAT_VERSION",
    "PolicyFileError",
    "export",
    "export_params",
    "regenerate",
    "load_flat",
    "load_jax",
    "bench_latency",
    "main",
]

JAX_NAME = "policy.jax"
CONFIG_NAME = "config.json"
TD3_CONFIG_NAME = "td3_config.json"  # the learner's config, beside config.json in runs before lehpa_mjx.training
CONFIG_SEARCH_LEVELS = 3  # folders above SOURCE searched for config.json
NO_CLIP = float(np.finfo(np.float32).max)  # obs_clip of a policy without a normaliser
BIN_ORDER = "obs_mean, obs_std, obs_clip, then per layer in order: <layer>/kernel, <layer>/bias"
FORWARD = (
    "x = clip((obs - obs_mean) / obs_std, -obs_clip, obs_clip); for each layer: "
    "x = activation(x @ kernel + bias); action = action_scale * x"
)
FORWARD_MIRRORED = (
    FORWARD + "; with mirror: action = (action + the same of obs[:, "
    "mirror.observation_index])[:, mirror.action_index]) / 2"
)
DEFAULT_PLATFORMS = ("cpu",)  # the exoskeleton's embedded computer
UNDEPLOYED_FORMAT_VERSION = 3  # the manifest of an export without the deployment files (rehash's)
# The manifest fields that define the policy: --regenerate keeps them, and refuses where
# policy.bin and the training config give others.
POLICY_FIELDS = (
    "bin_file",
    "dtype",
    "byte_order",
    "num_elements",
    "sha256",
    "tensors",
    "normalizer",
    "layers",
    "activations",
    "observation_size",
    "action_size",
    "action_scale",
    "action_unit",
    "action_joints",
    "observations",
    "policy_dt_s",
    "mirror",
)

# The item folder of the TrainState inside checkpoints/<step>/: td3.checkpoint's (every seed
# on a leading axis), or orbax's single item of the runs before lehpa_mjx.training (one seed).
SEEDED_ITEM, UNSEEDED_ITEM = checkpoint_lib.STATE, "default"


# --- where the parameters are ------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class PolicySource:
    """An orbax tree holding the actor parameters and normaliser."""

    item_dir: pathlib.Path  # the orbax item folder (has _METADATA)
    kind: str  # "policy" (export_policy) or "checkpoint" (a full TrainState)
    step: Optional[int]  # env step of a checkpoint
    seeded: bool = False  # the arrays have a leading seed axis (lehpa_mjx.training)


def _is_item(path: pathlib.Path) -> bool:
    return (path / "_METADATA").is_file()


def _state_item(step_dir: pathlib.Path) -> Optional[pathlib.Path]:
    """The TrainState's item folder of checkpoints/<step>/, or None."""
    return next((step_dir / n for n in (SEEDED_ITEM, UNSEEDED_ITEM) if _is_item(step_dir / n)), None)


def _steps(checkpoints: pathlib.Path) -> list[int]:
    return sorted(
        int(p.name) for p in checkpoints.iterdir() if p.is_dir() and p.name.isdigit() and _state_item(p) is not None
    )


def _step_source(step_dir: pathlib.Path) -> PolicySource:
    item = _state_item(step_dir)
    assert item is not None
    return PolicySource(item, "checkpoint", int(step_dir.name), seeded=item.name == SEEDED_ITEM)


def resolve_source(path, step: Optional[int] = None) -> PolicySource:
    """The orbax tree a run, checkpoints, checkpoint-step or policy directory points at."""
    path = pathlib.Path(path)
    if not path.exists():
        raise FileNotFoundError(f"policy source {path} not found")
    if not path.is_dir():
        raise ValueError(f"policy source {path} is not a directory (a run, checkpoint or policy directory)")
    if step is not None:
        for checkpoints in (path / "checkpoints", path):
            if _state_item(checkpoints / str(step)) is not None:
                return _step_source(checkpoints / str(step))
        raise FileNotFoundError(f"no checkpoint of step {step} in {path} or {path / 'checkpoints'}")
    if _state_item(path) is not None and path.name.isdigit():  # checkpoints/<step>/
        return _step_source(path)
    if _is_item(path) and path.name in (SEEDED_ITEM, UNSEEDED_ITEM) and path.parent.name.isdigit():
        return _step_source(path.parent)
    if _is_item(path):  # a policy/ directory
        return PolicySource(path, "policy", None)
    if path.name != "checkpoints" and _is_item(path / "policy"):  # a run directory
        source = PolicySource(path / "policy", "policy", None)
        steps = _steps(path / "checkpoints") if (path / "checkpoints").is_dir() else []
        if steps and (
            (path / "checkpoints" / str(steps[-1])).stat().st_mtime > (path / "policy").stat().st_mtime + 1.0
        ):
            warnings.warn(
                f"{path / 'policy'} is older than checkpoint {steps[-1]} (interrupted "
                f"run?); exporting policy/, pass step={steps[-1]} for the checkpoint"
            )
        return source
    for checkpoints in (path / "checkpoints", path):
        if checkpoints.is_dir():
            steps = _steps(checkpoints)
            if steps:
                return _step_source(checkpoints / str(steps[-1]))
    raise ValueError(
        f"{path} holds no policy: expected a run directory (policy/ or "
        f"checkpoints/<step>/), a checkpoint directory or an export_policy directory"
    )


def _item_tree(item_dir: pathlib.Path, checkpointer) -> dict:
    metadata = checkpointer.metadata(item_dir.absolute())
    tree = getattr(metadata, "item_metadata", metadata)
    return getattr(tree, "tree", tree)


def read_policy_params(source: PolicySource, seed: int = 0) -> tuple[dict, dict]:
    """(actor params, normaliser) as numpy trees; of a checkpoint only those leaves are read,
    of a checkpoint of several seeds seed `seed`'s."""
    try:
        with ocp.PyTreeCheckpointer() as checkpointer:
            tree = _item_tree(source.item_dir, checkpointer)
            if source.kind == "checkpoint":  # a TrainState: read learner.actor_params only
                wanted = {
                    "learner": {"actor_params": tree["learner"]["actor_params"]},
                    "normalizer": tree["normalizer"],
                }
            else:
                wanted = {"actor_params": tree["actor_params"], "normalizer": tree["normalizer"]}
            restored = checkpointer.restore(
                source.item_dir.absolute(),
                args=ocp.args.PyTreeRestore(
                    item=jax.tree.map(lambda m: np.zeros(m.shape, m.dtype), wanted),
                    restore_args=jax.tree.map(lambda m: ocp.RestoreArgs(restore_type=np.ndarray), wanted),
                    partial_restore=True,
                ),
            )
    except (KeyError, TypeError) as err:
        raise ValueError(
            f"{source.item_dir} is not a TD3 policy or checkpoint: no "
            f"actor_params/normalizer ({type(err).__name__}: {err})"
        ) from err
    except (OSError, ValueError) as err:
        raise ValueError(f"cannot read the orbax tree {source.item_dir}: {err}") from err
    actor = restored["learner"]["actor_params"] if source.kind == "checkpoint" else restored["actor_params"]
    normalizer = restored["normalizer"]
    if source.seeded:
        seeds = len(np.asarray(normalizer["count"]))
        if not 0 <= seed < seeds:
            raise ValueError(f"--seed {seed}: {source.item_dir} holds seeds 0-{seeds - 1}")
        actor, normalizer = jax.tree.map(lambda x: x[seed], (actor, normalizer))
    elif seed:
        raise ValueError(f"--seed {seed}: {source.item_dir} holds one seed")
    return actor, normalizer


def find_config(item_dir: pathlib.Path, config_path=None) -> tuple[pathlib.Path, dict, Optional[dict]]:
    """(path, config.json, td3_config.json or None): given, or the nearest above item_dir."""
    path: Optional[pathlib.Path]
    if config_path is not None:
        path = pathlib.Path(config_path)
        if not path.is_file():
            raise FileNotFoundError(f"training config {path} not found")
    else:
        candidates = [d / CONFIG_NAME for d in [item_dir, *item_dir.absolute().parents][: CONFIG_SEARCH_LEVELS + 1]]
        path = next((c for c in candidates if c.is_file()), None)
        if path is None:
            raise FileNotFoundError(
                f"no {CONFIG_NAME} for {item_dir}: looked in "
                f"{[str(c.parent) for c in candidates]}; pass the training config (--config)"
            )

    def read(p):
        try:
            values = json.loads(p.read_text())
        except (OSError, ValueError) as err:
            raise ValueError(f"training config {p} is unreadable: {err}") from err
        if not isinstance(values, dict):
            raise ValueError(f"training config {p} must hold a JSON object")
        return values

    td3_path = path.parent / TD3_CONFIG_NAME
    return path, read(path), (read(td3_path) if td3_path.is_file() and td3_path != path else None)


def learner_config(
    config: Mapping[str, Any], td3_config: Optional[Mapping[str, Any]] = None
) -> tuple[td3_learner.TD3Config, dict]:
    """(TD3Config, env section) of a run's config.json: a TD3Config's or a TrainConfig's (sections)."""
    if td3_config is not None:
        td3 = td3_learner.TD3Config.from_dict(td3_config)
    elif isinstance(config.get("td3"), Mapping):
        td3 = td3_learner.TD3Config.from_dict(config["td3"])
    else:
        td3 = td3_learner.TD3Config.from_dict(config)
    env = config.get("env", {}) if isinstance(config.get("env"), Mapping) else {}
    return td3, dict(env)


# --- flattening ------------------------------------------------------------------------
def _layer_names(params: Mapping[str, Any]) -> list[str]:
    hidden = sorted((k for k in params if re.fullmatch(r"hidden_\d+", k)), key=lambda k: int(k.split("_")[1]))
    if "out" not in params or set(params) != set(hidden) | {"out"}:
        raise ValueError(f"actor parameters must be hidden_<i> and out layers, got {sorted(params)}")
    return hidden + ["out"]


class PolicyLayout(NamedTuple):
    """Everything of an exported policy but the numbers in policy.bin."""

    shapes: list  # [(tensor name, shape)] in BIN_ORDER
    layers: list  # the manifest's layer objects
    action_scale_rad: float
    observation_names: tuple
    observation_units: tuple
    mirror: Optional[dict]  # {"observation_index", "action_index"}: the mirrored forward pass


def policy_layout(td3_config: td3_learner.TD3Config, env_config: Optional[Mapping[str, Any]] = None) -> PolicyLayout:
    """The PolicyLayout that a training config gives."""
    env_config = dict(env_config or {})
    obs_names, obs_units = constants.observation_layout(
        int(env_config.get("observation_history", 1)), bool(env_config.get("observe_previous_action", False))
    )
    mirror = (
        {
            "observation_index": list(constants.mirror_index(obs_names)),
            "action_index": list(constants.MIRROR_ACTION_INDEX),
        }
        if td3_config.mirror_actor
        else None
    )
    widths = [len(obs_names), *td3_config.actor_hidden, len(constants.ACTION_JOINTS)]
    names = [f"hidden_{i}" for i in range(len(td3_config.actor_hidden))] + ["out"]
    shapes: list[tuple[str, tuple[int, ...]]] = [
        ("obs_mean", (widths[0],)),
        ("obs_std", (widths[0],)),
        ("obs_clip", (1,)),
    ]
    layers = []
    for i, name in enumerate(names):
        shapes += [(f"{name}/kernel", (widths[i], widths[i + 1])), (f"{name}/bias", (widths[i + 1],))]
        layers.append(
            {
                "name": name,
                "kernel": f"{name}/kernel",
                "bias": f"{name}/bias",
                "in": widths[i],
                "out": widths[i + 1],
                "activation": "tanh" if name == "out" else "relu",
            }
        )
    # Network output times td3.action_scale is the env's action; with normalized_actions
    # the env multiplies that by pi/10 (env.py), so the exported action is in rad.
    action_scale = td3_config.action_scale * (
        constants.ACTION_SCALE_RAD if env_config.get("normalized_actions", False) else 1.0
    )
    return PolicyLayout(shapes, layers, float(action_scale), obs_names, obs_units, mirror)


def flatten_policy(
    actor_params, normalizer, td3_config: td3_learner.TD3Config, env_config: Optional[Mapping[str, Any]] = None
):
    """(tensors [(name, float32 array)] in BIN_ORDER, PolicyLayout).

    The normaliser is reduced to what it applies (td3.networks.normalize):
    obs_mean, obs_std, obs_clip. Without one it is the identity (0, 1, NO_CLIP), or
    the env's fixed scales where the run used `env.scale_observations`.
    """
    env_config = dict(env_config or {})
    params = actor_params["params"] if "params" in actor_params else actor_params
    names = _layer_names(params)
    layout = policy_layout(td3_config, env_config)
    obs_size = len(layout.observation_names)
    action_size = len(constants.ACTION_JOINTS)
    widths = [np.shape(params[n]["kernel"])[1] for n in names]
    in_size = np.shape(params[names[0]]["kernel"])[0]
    if in_size != obs_size or widths[-1] != action_size:
        raise ValueError(
            f"actor maps {in_size} -> {widths[-1]}; the exoskeleton policy of this "
            f"config maps {obs_size} observations to {action_size} actions"
        )
    if tuple(widths[:-1]) != tuple(td3_config.actor_hidden):
        raise ValueError(
            f"actor widths {widths[:-1]} differ from the config's actor_hidden "
            f"{list(td3_config.actor_hidden)}: wrong config.json?"
        )
    if env_config.get("scale_observations", False) and td3_config.normalize_observations:
        raise ValueError("config has env.scale_observations and td3.normalize_observations on")

    mean: Union[jax.Array, np.ndarray]  # jnp from the normaliser, else numpy
    std: Union[jax.Array, np.ndarray]
    if td3_config.normalize_observations:
        state = td3_networks.NormalizerState(
            count=jnp.asarray(normalizer["count"], jnp.float32),
            mean=jnp.asarray(normalizer["mean"], jnp.float32),
            summed_sq_dev=jnp.asarray(normalizer["summed_sq_dev"], jnp.float32),
        )
        mean, std = td3_networks.mean_and_std(state)  # what td3_networks.normalize applies
        clip = td3_networks.NORMALIZED_OBS_CLIP
    elif env_config.get("scale_observations", False):
        from lehpa_mjx import env as env_lib  # only here: it loads the MuJoCo model stack

        delta = env_lib.load_delta(env_config.get("delta", "measured"), env_config.get("delta_file") or None)
        mean, std, clip = np.zeros(obs_size), env_lib.observation_scale(delta), NO_CLIP
    else:
        mean, std, clip = np.zeros(obs_size), np.ones(obs_size), NO_CLIP
    f32 = lambda x: np.ascontiguousarray(np.asarray(x, np.float32))  # noqa: E731
    tensors = [("obs_mean", f32(mean)), ("obs_std", f32(std)), ("obs_clip", f32(clip))]  # (1,)
    for name in names:
        tensors += [(f"{name}/kernel", f32(params[name]["kernel"])), (f"{name}/bias", f32(params[name]["bias"]))]
    for (name, value), (_, shape) in zip(tensors, layout.shapes, strict=True):
        if value.shape != shape:
            raise ValueError(f"{name} has shape {value.shape}, the config gives {shape}")
        if not np.all(np.isfinite(value)):
            raise ValueError(f"non-finite values in {name}: refusing to export")
    return tensors, layout


def _policy_fn(
    tensors: Mapping[str, np.ndarray], layers, action_scale: float, mirror: Optional[Mapping[str, Sequence[int]]] = None
):
    """obs (b, n_obs) -> action (b, 4) in jnp, the constants closed over (baked in)."""
    consts = {k: jnp.asarray(v) for k, v in tensors.items()}
    activations = {"relu": jax.nn.relu, "tanh": jnp.tanh, "linear": lambda x: x}
    assert set(activations) == set(policy_numpy.ACTIVATIONS)  # the numpy loader's names

    def mlp(obs):
        x = jnp.clip((obs - consts["obs_mean"]) / consts["obs_std"], -consts["obs_clip"], consts["obs_clip"])
        for layer in layers:
            x = jnp.dot(x, consts[layer["kernel"]], precision=jax.lax.Precision.HIGHEST)
            x = activations[layer["activation"]](x + consts[layer["bias"]])
        return action_scale * x

    if mirror is None:
        return mlp
    obs_index, action_index = (np.asarray(mirror[k]) for k in ("observation_index", "action_index"))
    return lambda obs: 0.5 * (mlp(obs) + mlp(obs[..., obs_index])[..., action_index])


def serialize_jax(tensors, layout: PolicyLayout, platforms: Sequence[str] = DEFAULT_PLATFORMS) -> bytearray:
    """policy.jax: `jax.export` of the jitted policy with a symbolic batch dimension b."""
    (b,) = jax.export.symbolic_shape("b")
    obs_size = len(layout.observation_names)
    policy = _policy_fn(tensors, layout.layers, layout.action_scale_rad, layout.mirror)
    exported = jax.export.export(jax.jit(policy), platforms=tuple(platforms))(
        jax.ShapeDtypeStruct((b, obs_size), jnp.float32)
    )
    try:
        return exported.serialize()
    except ImportError as err:
        raise ImportError(f"policy.jax needs the 'flatbuffers' package (pip install flatbuffers): {err}") from err


# --- writing -------------------------------------------------------------------------------
def _now_utc() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def build_manifest(
    tensors,
    layout: PolicyLayout,
    *,
    bin_sha256: str,
    jax_sha256: str,
    training_config,
    td3_config=None,
    source=None,
    platforms: Sequence[str] = DEFAULT_PLATFORMS,
    deploy: Optional[Mapping[str, Any]] = None,
    subject: Optional[Mapping[str, Any]] = None,
    extra: Optional[Mapping[str, Any]] = None,
) -> dict:
    """policy.json: everything a reader needs besides the numbers in policy.bin; its last
    field, field_sha256, hashes every other one (policy_numpy.check_field_hashes).
    `subject`: the walker it was trained on (`subject_record`; format_version 4).
    `deploy`: the deployment files' field (bundle.write_bundle; format_version 4, else 3);
    `extra`: fields set last (created_utc kept by --regenerate, regenerated_utc, ...)."""
    entries, offset = [], 0
    for name, value in tensors:
        entries.append({"name": name, "shape": list(value.shape), "offset": offset, "size": int(value.size)})
        offset += int(value.size)
    manifest = {
        "format": "lehpa_mjx.policy",
        "format_version": FORMAT_VERSION if deploy is not None else UNDEPLOYED_FORMAT_VERSION,
        "bin_file": BIN_NAME,
        "dtype": "float32",
        "byte_order": "little",
        "num_elements": offset,
        "sha256": bin_sha256,
        "bin_order": BIN_ORDER,
        "kernel_layout": "(in, out), C order: y = x @ kernel + bias",
        "tensors": entries,
        "forward": FORWARD if layout.mirror is None else FORWARD_MIRRORED,
        "normalizer": {"mean": "obs_mean", "std": "obs_std", "clip": "obs_clip"},
        "layers": list(layout.layers),
        "activations": [layer["activation"] for layer in layout.layers],
        "observation_size": len(layout.observation_names),
        "action_size": len(constants.ACTION_JOINTS),
        "action_scale": layout.action_scale_rad,
        "action_unit": "rad",
        "action_meaning": (
            "joint angle increment; joint target = increment + current exo "
            "joint angle (SPEC section 5), one action per 40 ms (25 Hz)"
        ),
        "action_joints": list(constants.ACTION_JOINTS),
        "observations": [{"name": n, "unit": u} for n, u in zip(layout.observation_names, layout.observation_units)],
        "policy_dt_s": constants.POLICY_DT_S,
        "jax_file": JAX_NAME,
        "jax_sha256": jax_sha256,
        "jax_platforms": list(platforms),
        "jax_input": {"shape": ["b", len(layout.observation_names)], "dtype": "float32"},
        "training_config": training_config,
        "td3_config": td3_config,
        "source": source,
        "created_utc": _now_utc(),
        "versions": {"jax": jax.__version__, "numpy": np.__version__, "python": platform.python_version()},
    }
    if layout.mirror is not None:  # absent: no mirror, as in format_version 2
        manifest["mirror"] = dict(layout.mirror)
    if deploy is not None:
        manifest["deploy"] = dict(deploy)
    if subject is not None:
        manifest["subject"] = dict(subject)
    manifest.update(extra or {})
    manifest[policy_numpy.HASH_FIELD] = policy_numpy.field_hashes(manifest)
    return manifest


def export_params(
    out_dir,
    actor_params,
    normalizer,
    td3_config: td3_learner.TD3Config,
    *,
    training_config: Optional[Mapping[str, Any]] = None,
    env_config: Optional[Mapping[str, Any]] = None,
    td3_config_json=None,
    source: Optional[Mapping[str, Any]] = None,
    platforms: Sequence[str] = DEFAULT_PLATFORMS,
    weights_dtype: str = "float32",
) -> dict:
    """Writes policy.bin, policy.jax, the deployment kit and policy.json of in-memory
    parameters; returns the manifest.

    `normalizer`: a td3 NormalizerState or a dict with count, mean, summed_sq_dev.
    `training_config` defaults to `td3_config.to_dict()`. `weights_dtype`: of policy.h's
    kernels ("float32" or "float16").
    """
    if isinstance(normalizer, td3_networks.NormalizerState):
        normalizer = {"count": normalizer.count, "mean": normalizer.mean, "summed_sq_dev": normalizer.summed_sq_dev}
    tensors, layout = flatten_policy(actor_params, normalizer, td3_config, env_config)
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    flat = np.concatenate([v.reshape(-1) for _, v in tensors]).astype(policy_numpy.DTYPE)
    flat.tofile(out_dir / BIN_NAME)
    (out_dir / JAX_NAME).write_bytes(serialize_jax(dict(tensors), layout, platforms))
    fields = dict(
        bin_sha256=sha256_file(out_dir / BIN_NAME),
        jax_sha256=sha256_file(out_dir / JAX_NAME),
        training_config=dict(training_config) if training_config is not None else td3_config.to_dict(),
        td3_config=td3_config_json,
        source=source,
        platforms=platforms,
        subject=subject_record(fields_env(training_config, env_config)),
    )
    return _write_deployed(out_dir, tensors, layout, fields, {}, weights_dtype)


def fields_env(training_config: Optional[Mapping[str, Any]], env_config: Optional[Mapping[str, Any]]) -> Mapping:
    """The env section a policy was trained with (its training config's, else `env_config`)."""
    if training_config is not None and isinstance(training_config.get("env"), Mapping):
        return training_config["env"]
    return env_config or {}


def subject_record(env: Mapping[str, Any]) -> dict:
    """What policy.json records of the walkers in `env` (an env config dict): the subject's
    name and SHA-256 (lehpa_mjx.sim.subject), and those of the training pool's subjects; a
    subject not found here keeps its name with no hash."""

    def identity(spec: str) -> dict:
        try:
            return subject_lib.load(spec).identity()
        except subject_lib.SubjectError:
            return {"name": pathlib.Path(spec).name, "sha256": None}

    record = identity(str(env.get("subject", "")))
    pool = (env.get("randomization") or {}).get("subjects") or ()
    if pool:
        record["pool"] = [identity(str(spec)) for spec in pool]
    return record


def _write_deployed(out_dir: pathlib.Path, tensors, layout: PolicyLayout, fields, extra, weights_dtype: str) -> dict:
    """The deployment kit from a draft manifest of `fields`, then policy.json naming its
    files (written last, atomically: an interrupted export leaves no manifest naming files
    that are not there); returns the manifest."""
    draft = build_manifest(tensors, layout, **fields, extra=extra)
    deploy = bundle.write_bundle(out_dir, dict(tensors), draft, weights_dtype)
    manifest = build_manifest(
        tensors, layout, **fields, deploy=deploy, extra={"created_utc": draft["created_utc"], **extra}
    )
    policy_numpy.validate_manifest(manifest, out_dir / MANIFEST_NAME)
    path = out_dir / MANIFEST_NAME
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(manifest, indent=2) + "\n")
    os.replace(tmp, path)
    return manifest


def export(
    source,
    out_dir,
    *,
    step: Optional[int] = None,
    seed: int = 0,
    config_path=None,
    platforms: Sequence[str] = DEFAULT_PLATFORMS,
    weights_dtype: str = "float32",
) -> dict:
    """Exports the policy of a run, checkpoint or policy directory; returns the manifest."""
    src = resolve_source(source, step)
    config_file, config, td3_json = find_config(src.item_dir, config_path)
    td3_config, env_config = learner_config(config, td3_json)
    actor_params, normalizer = read_policy_params(src, seed)
    return export_params(
        out_dir,
        actor_params,
        normalizer,
        td3_config,
        training_config=config,
        env_config=env_config,
        td3_config_json=td3_json,
        platforms=platforms,
        weights_dtype=weights_dtype,
        source={
            "path": str(pathlib.Path(source).absolute()),
            "item": str(src.item_dir.absolute()),
            "kind": src.kind,
            "step": src.step,
            "seed": seed if src.seeded else None,
            "config": str(config_file.absolute()),
        },
    )


# --- reading policy.jax ------------------------------------------------------------------------
class JaxPolicy:
    """`policy(obs) -> action` of policy.jax, or of policy.bin where this jax cannot read
    policy.jax (load_jax); (25,) or (n, 25) float32."""

    def __init__(
        self,
        call,
        observation_size: int,
        device: jax.Device,
        source: pathlib.Path,
        exported: Optional[jax.export.Exported] = None,
    ):
        self.call = call  # jitted (b, 25) -> (b, 4)
        self.observation_size = observation_size
        self.device = device
        self.source = source  # the file the policy runs from: policy.jax or policy.bin
        self.exported = exported  # None when running from policy.bin

    def __call__(self, obs) -> jax.Array:
        x = np.asarray(obs, np.float32)
        if x.ndim not in (1, 2) or x.shape[-1] != self.observation_size:
            raise ValueError(
                f"obs must be ({self.observation_size},) or (n, {self.observation_size}), got shape {x.shape}"
            )
        x = jax.device_put(x if x.ndim == 2 else x[None], self.device)
        out = self.call(x)
        return out if np.ndim(obs) == 2 else out[0]


def _device_for(platforms: Sequence[str]) -> jax.Device:
    """A local device of one of the platforms policy.jax was exported for."""
    for name in platforms:
        try:
            return jax.devices(name)[0]
        except RuntimeError:
            continue
    raise RuntimeError(
        f"policy.jax was exported for {list(platforms)}; no such device here (re-export with --platform)"
    )


def _first_line(err: BaseException) -> str:
    return (str(err).strip().splitlines() or [type(err).__name__])[0][:200]


@contextlib.contextmanager
def _native_stderr_to(sink):
    """File descriptor 2 into `sink` (a binary file) for the block: MLIR prints its
    diagnostics there, past sys.stderr."""
    sys.stderr.flush()
    saved = os.dup(2)
    os.dup2(sink.fileno(), 2)
    try:
        yield
    finally:
        sys.stderr.flush()
        os.dup2(saved, 2)
        os.close(saved)


def load_jax(directory, fallback: bool = True) -> JaxPolicy:
    """The policy.jax of an exported directory, its hash checked against policy.json.

    jax.export artefacts load on the same or a newer jax, not always on an older one
    (jax 0.11 writes StableHLO 1.18, which jax 0.10 cannot read). Then, with `fallback`,
    the same policy runs from policy.bin (one line on stderr says so; MLIR's diagnostics
    only with --verbose); else PolicyFileError.
    """
    directory = pathlib.Path(directory)
    manifest = policy_numpy.read_manifest(directory)
    path = directory / manifest["jax_file"]
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found (named by {directory / MANIFEST_NAME})")
    actual = sha256_file(path)
    if actual != manifest["jax_sha256"]:
        raise PolicyFileError(
            f"{path} fails its integrity check (truncated or altered?): SHA-256 "
            f"is {actual}, {directory / MANIFEST_NAME} expects "
            f"{manifest['jax_sha256']}"
        )
    device = _device_for(manifest["jax_platforms"])
    with tempfile.TemporaryFile() as diagnostics:
        try:
            with _native_stderr_to(diagnostics):
                exported = jax.export.deserialize(bytearray(path.read_bytes()))
                exported.mlir_module()  # reads the StableHLO: a newer jax's fails here, not mid-rollout
            err = None
        except Exception as caught:  # noqa: BLE001 (any reason this jax cannot read it)
            err = caught
            diagnostics.seek(0)
            if cli.verbose_requested():  # MLIR's own lines ("unregistered operation ...")
                sys.stderr.write(diagnostics.read().decode(errors="replace"))
    if err is not None:
        message = (
            f"{path} (jax {manifest['versions'].get('jax')}) cannot be read by jax "
            f"{jax.__version__}: {_first_line(err)}"
        )
        if not fallback:
            raise PolicyFileError(message) from err
        bin_path = directory / manifest["bin_file"]
        print(
            f"warning: {message}; running {bin_path} instead (the same policy, from its flat parameters)",
            file=sys.stderr,
            flush=True,
        )
        fn, _ = load_jnp(directory)
        return JaxPolicy(jax.jit(fn), manifest["observation_size"], device, bin_path)
    return JaxPolicy(jax.jit(exported.call), exported.in_avals[0].shape[-1], device, path, exported)


def load_jnp(directory, kernel_dtype: str = "float32"):
    """(policy(obs) in jnp, manifest) from policy.bin (hash checked): traceable, so it can
    run inside a jitted, vmapped rollout on any backend (policy.jax is CPU-only).
    `kernel_dtype` "float16": the layers' kernels rounded to half precision, as policy.h
    of --dtype float16 stores them (the arithmetic stays float32)."""
    manifest = policy_numpy.read_manifest(directory)
    tensors = policy_numpy.load_tensors(directory, manifest)
    if kernel_dtype not in c_source.WEIGHTS_DTYPES:
        raise ValueError(f"kernel_dtype={kernel_dtype!r}; choose one of {c_source.WEIGHTS_DTYPES}")
    if kernel_dtype == "float16":
        for layer in manifest["layers"]:
            tensors[layer["kernel"]] = tensors[layer["kernel"]].astype(np.float16).astype(np.float32)
    return _policy_fn(tensors, manifest["layers"], float(manifest["action_scale"]), manifest.get("mirror")), manifest


def _first_difference(a, b, where: str):
    """(path, a's value, b's value) of the first place two JSON values differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        for key in sorted(set(a) | set(b)):
            if a.get(key) != b.get(key):
                return _first_difference(a.get(key), b.get(key), f"{where}.{key}")
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for i, (x, y) in enumerate(zip(a, b)):
            if x != y:
                return _first_difference(x, y, f"{where}[{i}]")
    return where, a, b


# --- adding field_sha256 to an earlier export, regenerating the derived files ----------------
def _policy_from_bin(path: pathlib.Path, bin_path: pathlib.Path, manifest: Mapping[str, Any], refusal: str):
    """(tensors [(name, array)] in BIN_ORDER, PolicyLayout) that policy.bin and the manifest's
    own training config give."""
    if not isinstance(manifest.get("training_config"), dict):
        raise PolicyFileError(
            f"{path}: field 'training_config' is missing: the files alone do "
            f"not give the layers and action scale; re-export the policy"
        )
    td3_config, env_config = learner_config(manifest["training_config"], manifest.get("td3_config"))
    layout = policy_layout(td3_config, env_config)
    flat = np.fromfile(bin_path, dtype=policy_numpy.DTYPE)
    sizes = [math.prod(shape) for _, shape in layout.shapes]
    if flat.size != sum(sizes):
        raise PolicyFileError(
            f"{bin_path} holds {flat.size} float32 values; the training config's actor gives {sum(sizes)}: {refusal}"
        )
    offsets = np.cumsum([0, *sizes])
    tensors = [
        (name, flat[a:b].reshape(shape)) for (name, shape), a, b in zip(layout.shapes, offsets[:-1], offsets[1:])
    ]
    return tensors, layout


def _check_same(path, old: Mapping[str, Any], new: Mapping[str, Any], fields, refusal: str) -> None:
    """PolicyFileError naming the first of `fields` where the manifest differs from what
    policy.bin and the training config give."""
    for field in fields:
        if old.get(field) != new.get(field):
            where, was, given = _first_difference(old.get(field), new.get(field), field)
            raise PolicyFileError(
                f"{path}: field {where!r} is {json.dumps(was)[:80]}, policy.bin and the training "
                f"config give {json.dumps(given)[:80]}: {refusal}"
            )


def regenerate(directory, weights_dtype: Optional[str] = None) -> dict:
    """Rewrites every file an export derives from policy.bin and policy.json with this
    install: policy.jax (this jax, the manifest's platforms), the deployment kit and the
    manifest (format_version 4, its hashes, `versions` of this install, `regenerated_utc`;
    created_utc, source and training config kept). Only where policy.bin (its SHA-256
    checked) and the manifest's own training config give every policy field of the
    manifest (POLICY_FIELDS), so the actions do not change; policy.bin is not rewritten.
    `weights_dtype` of policy.h's kernels: default the export's (float32 before format 4).
    Rerunnable. Returns the new manifest."""
    directory = pathlib.Path(directory)
    path = directory / MANIFEST_NAME
    old = policy_numpy.read_manifest(directory)
    policy_numpy.load_tensors(directory, old)  # policy.bin's size and SHA-256
    tensors, layout = _policy_from_bin(path, directory / old["bin_file"], old, "not regenerating")
    platforms = tuple(old["jax_platforms"])
    dtype = weights_dtype or (old.get("deploy") or {}).get("c_weights_dtype", "float32")
    jax_bytes = serialize_jax(dict(tensors), layout, platforms)
    fields = dict(
        bin_sha256=old["sha256"],
        jax_sha256="0" * 64,  # policy.jax's, once written
        training_config=old["training_config"],
        td3_config=old.get("td3_config"),
        source=old.get("source"),
        platforms=platforms,
        subject=subject_record(fields_env(old["training_config"], None)),
    )
    draft = build_manifest(tensors, layout, **fields)
    _check_same(path, old, draft, POLICY_FIELDS, "not regenerating")
    derived = {"deploy", "regenerated_utc", policy_numpy.HASH_FIELD}
    extra = {k: v for k, v in old.items() if k not in draft and k not in derived}  # newer optional fields
    extra.update(created_utc=old["created_utc"], regenerated_utc=_now_utc())
    (directory / JAX_NAME).write_bytes(jax_bytes)
    fields["jax_sha256"] = sha256_file(directory / JAX_NAME)
    return _write_deployed(directory, tensors, layout, fields, extra, dtype)


def rehash(directory) -> dict:
    """Adds field_sha256 to the policy.json of an export written before format_version 2.

    Only where the files alone give the policy: policy.bin and policy.jax must match their
    recorded SHA-256, and every policy field (tensor layout, layers, activations, action
    scale, observations, ...) must be what build_manifest writes for policy.bin and the
    manifest's own training config. policy.bin and policy.jax are left as they are, so the
    actions do not change; created_utc and versions keep naming the export that wrote them.
    Rerunnable: an already hashed manifest is checked the same way and rewritten unchanged.
    """
    directory = pathlib.Path(directory)
    path = directory / MANIFEST_NAME
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: not an exported policy directory")
    try:
        old = json.loads(path.read_text())
    except ValueError as err:
        raise PolicyFileError(f"{path} is not valid JSON: {err}") from err
    known_versions = (*policy_numpy.UNHASHED_FORMAT_VERSIONS, *policy_numpy.SUPPORTED_FORMAT_VERSIONS)
    if not isinstance(old, dict) or old.get("format_version") not in known_versions:
        raise PolicyFileError(f"{path}: not a lehpa_mjx policy manifest of format_version {list(known_versions)}")
    if policy_numpy.HASH_FIELD in old:
        policy_numpy.check_field_hashes(old, path)
    files = {}
    for field, name_field in (("sha256", "bin_file"), ("jax_sha256", "jax_file")):
        file = directory / str(old.get(name_field))
        if not file.is_file() or sha256_file(file) != old.get(field):
            raise PolicyFileError(
                f"{file} is missing or fails its {field} in {path}: not rehashing; re-export the policy from its run"
            )
        files[field] = file
    tensors, layout = _policy_from_bin(path, files["sha256"], old, "not rehashing")
    new = build_manifest(
        tensors,
        layout,
        bin_sha256=old["sha256"],
        jax_sha256=old["jax_sha256"],
        training_config=old["training_config"],
        td3_config=old.get("td3_config"),
        source=old.get("source"),
        platforms=old.get("jax_platforms", DEFAULT_PLATFORMS),
        deploy=old.get("deploy"),
        subject=old.get("subject"),
        extra={k: old[k] for k in ("created_utc", "versions", "regenerated_utc") if k in old},
    )
    if old["format_version"] in policy_numpy.SUPPORTED_FORMAT_VERSIONS:
        new["format_version"] = old["format_version"]
    fields = sorted((set(old) | set(new)) - {"format_version", policy_numpy.HASH_FIELD})
    _check_same(path, old, new, fields, "not rehashing")
    new[policy_numpy.HASH_FIELD] = policy_numpy.field_hashes(new)
    policy_numpy.validate_manifest(new, path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(new, indent=2) + "\n")
    os.replace(tmp, path)
    return new


# --- latency ---------------------------------------------------------------------------------
def cpu_name() -> str:
    """The CPU's model name (/proc/cpuinfo), else platform's."""
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def cpu_slug(name: Optional[str] = None) -> str:
    """'Intel(R) Xeon(R) Processor' -> 'intel_xeon_processor'."""
    name = re.sub(r"\((r|tm)\)|@.*$", "", (name or cpu_name()).lower())
    return re.sub(r"[^a-z0-9]+", "_", name).strip("_") or "unknown"


def _timings_us(fn, inputs, warmup: int) -> dict:
    for x in inputs[:warmup]:
        fn(x)
    times = np.empty(len(inputs))
    for i, x in enumerate(inputs):
        start = time.perf_counter_ns()
        fn(x)
        times[i] = (time.perf_counter_ns() - start) * 1e-3
    return _stats_us(times)


def _stats_us(times) -> dict:
    return {
        "median_us": float(np.median(times)),
        "p99_us": float(np.percentile(times, 99)),
        "mean_us": float(np.mean(times)),
        "min_us": float(np.min(times)),
        "max_us": float(np.max(times)),
        "n": len(times),
    }


def _agreement(actions, reference) -> float:
    return float(np.max(np.abs(np.asarray(actions, np.float64) - reference)))


def _c_latency(directory: pathlib.Path, manifest, obs, reference, warmup: int, latency: dict, agreement: dict) -> dict:
    """The C builds' latencies and agreement (into `latency`, `agreement`): policy.h as
    exported ("c"; "c_native" with -O3 -march=native) and with float16 kernels
    ("c_float16"); returns each dtype's c_source.footprint (flash, RAM)."""
    tensors = policy_numpy.load_tensors(directory, manifest)
    footprint = {}
    with tempfile.TemporaryDirectory(prefix="lehpa_latency_") as tmp:
        for dtype in c_source.WEIGHTS_DTYPES:
            folder = pathlib.Path(tmp) / dtype
            folder.mkdir()
            (folder / c_source.HEADER_NAME).write_text(c_source.header_text(tensors, manifest, dtype))
            footprint[dtype] = c_source.footprint(folder)
            if dtype == "float32":
                builds = [("c", c_source.CFLAGS), ("c_native", (c_source.CFLAGS[0], "-O3", "-march=native"))]
                exported = bundle.verified_path(directory, manifest, c_source.HEADER_NAME)
                if exported.read_text() != (folder / c_source.HEADER_NAME).read_text():
                    raise PolicyFileError(f"{exported} is not policy.bin's float32 header: regenerate the export")
            else:
                builds = [("c_float16", c_source.CFLAGS)]
            for name, flags in builds:
                warm = obs[:warmup]
                ns, first = c_source.time_calls(folder, np.concatenate([warm, obs]), flags)
                latency[name] = {**_stats_us(ns[len(warm) :] * 1e-3), "flags": list(flags)}
                agreement[name] = _agreement(first[len(warm) :], reference[:, 0])
    return footprint


def bench_latency(directory, n: int = 2000, warmup: int = 100) -> dict:
    """Single-observation latency (us) of every reader of an export on this CPU.

    numpy: `load_flat(directory)(obs)`, obs (n_obs,). ONNX Runtime: policy.onnx's session,
    one thread, `run` on a (1, n_obs) array. C: policy.h's lehpa_policy_act built with
    c_source.CFLAGS, timed inside C (clock_gettime around each call; "c_native" with -O3
    -march=native, "c_float16" of half-precision kernels beside it; `c_footprint` the flash
    and RAM of both dtypes). jax: the deserialised policy.jax's `.call`, jitted, on a (1,
    n_obs) numpy obs, `.block_until_ready()` (policy.bin's jnp function where this jax cannot
    read policy.jax: `jax_source` says which). Observations are drawn around the
    normaliser's mean, one per call; a reader that cannot run here (no onnxruntime, no C
    compiler) is named in `skipped`.
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    directory = pathlib.Path(directory)
    flat = load_flat(directory)
    manifest = flat.manifest
    if "cpu" not in manifest["jax_platforms"]:
        raise ValueError(f"{directory / JAX_NAME} is not exported for the CPU ({manifest['jax_platforms']})")
    rng = np.random.default_rng(0)
    obs = (flat.obs_mean + flat.obs_std * rng.standard_normal((n, flat.observation_size))).astype(np.float32)
    reference = flat(obs).astype(np.float64)
    latency, agreement, skipped, versions = {}, {}, {}, {"numpy": np.__version__, "python": platform.python_version()}
    latency["numpy"] = _timings_us(flat, list(obs), warmup)
    try:
        onnx_policy = bundle.OnnxPolicy(directory, threads=1)
        run = onnx_policy.session.run
        latency["onnxruntime"] = _timings_us(lambda x: run(None, {"obs": x}), [o[None] for o in obs], warmup)
        agreement["onnxruntime"] = _agreement(onnx_policy(obs), reference)
        versions["onnxruntime"] = sys.modules["onnxruntime"].__version__
    except ImportError as err:
        skipped["onnxruntime"] = str(err)
    footprint = {}
    try:
        versions["cc"] = c_source.compiler_version()
        footprint = _c_latency(directory, manifest, obs, reference, warmup, latency, agreement)
    except c_source.CompilerNotFound as err:
        skipped["c"] = str(err)
    jax_policy = load_jax(directory)
    call = jax_policy.call
    with jax.default_device(jax.devices("cpu")[0]):
        latency["policy_jax"] = _timings_us(lambda x: call(x).block_until_ready(), [o[None] for o in obs], warmup)
        agreement["policy_jax"] = _agreement(call(obs), reference)
    versions["jax"] = jax.__version__
    params = sum(t["size"] for t in manifest["tensors"] if "/" in t["name"])
    return {
        "device": cpu_name(),
        "cpu_count": os.cpu_count(),
        "load_average_1m": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "platform": platform.platform(),
        "date": _now_utc(),
        "policy_dir": str(directory.absolute()),
        "policy_sha256": manifest["sha256"],
        "network": [manifest["observation_size"]] + [layer["out"] for layer in manifest["layers"]],
        "activations": manifest["activations"],
        "mirror": manifest.get("mirror") is not None,
        "parameters": int(params),
        "latency_us": latency,
        "max_abs_difference_to_numpy": agreement,
        "c_footprint": footprint,
        "skipped": skipped,
        "jax_source": jax_policy.source.name,
        "budget_us": constants.POLICY_DT_S * 1e6,
        "versions": versions,
        "method": (
            f"one observation per call, {n} calls after {warmup} warm-up calls, each timed alone: "
            "perf_counter_ns around each Python call (numpy, ONNX Runtime with one thread, "
            "jax.jit(Exported.call) with .block_until_ready()), clock_gettime(CLOCK_MONOTONIC) "
            "around lehpa_policy_act inside C; the mirror's second pass included"
        ),
    }


def write_latency_result(result: Mapping[str, Any], results_dir=constants.RUNS_DIR / "export_bench") -> pathlib.Path:
    """<results_dir>/export_latency_<policy dir name>_<cpu>.json."""
    results_dir = pathlib.Path(results_dir)
    results_dir.mkdir(parents=True, exist_ok=True)
    name = re.sub(r"[^A-Za-z0-9_]+", "_", pathlib.Path(result.get("policy_dir", "policy")).name)
    path = results_dir / f"export_latency_{name}_{cpu_slug(result.get('device'))}.json"
    path.write_text(json.dumps(dict(result), indent=2) + "\n")
    return path


# --- command line ------------------------------------------------------------------------
def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m lehpa_mjx.export",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "source",
        nargs="?",
        type=pathlib.Path,
        help="run, checkpoints, checkpoints/<step> or policy directory (with --latency: an exported directory)",
    )
    parser.add_argument("--out", type=pathlib.Path, help="directory for the exported files")
    parser.add_argument("--step", type=int, help="export checkpoints/<step> of a run directory")
    parser.add_argument("--seed", type=int, default=0, help="the seed of a checkpoint of several (default 0)")
    parser.add_argument("--config", type=pathlib.Path, help="training config.json (default: found)")
    parser.add_argument(
        "--platform", action="append", dest="platforms", help="policy.jax platform (repeatable; default cpu)"
    )
    parser.add_argument(
        "--dtype",
        choices=c_source.WEIGHTS_DTYPES,
        help="policy.h's kernels (default float32; --regenerate: the export's)",
    )
    parser.add_argument(
        "--regenerate",
        type=pathlib.Path,
        nargs="+",
        metavar="DIR",
        help="rewrite policy.jax, the deployment kit and the manifest's hashes of exports from their "
        "policy.bin and policy.json, with this install",
    )
    parser.add_argument(
        "--rehash",
        type=pathlib.Path,
        nargs="+",
        metavar="DIR",
        help="add field_sha256 to exports written before format_version 2 "
        "(checked against their policy.bin and training config)",
    )
    parser.add_argument(
        "--latency", action="store_true", help="time single-observation inference of the exported SOURCE"
    )
    parser.add_argument("--bench", type=pathlib.Path, metavar="DIR", help="the same as DIR --latency")
    parser.add_argument("--n", type=int, default=2000, help="timed calls per reader (--latency)")
    parser.add_argument(
        "--results-dir",
        type=pathlib.Path,
        default=constants.RUNS_DIR / "export_bench",
        help="where --latency writes export_latency_<DIR>_<cpu>.json (default runs/export_bench)",
    )
    cli.add_verbose(parser)
    args = parser.parse_args(argv)
    latency_dir = args.bench if args.bench is not None else (args.source if args.latency else None)
    if args.latency and args.source is None:
        parser.error("--latency needs the exported DIR")
    if args.source is None and latency_dir is None and args.rehash is None and args.regenerate is None:
        parser.error("give SOURCE --out DIR to export, --regenerate DIR, --rehash DIR or DIR --latency")
    for directory in args.rehash or ():
        manifest = rehash(directory)
        print(
            f"rehashed {directory / MANIFEST_NAME}: {len(manifest[policy_numpy.HASH_FIELD])} "
            f"fields hashed; {BIN_NAME} and {JAX_NAME} unchanged"
        )
    for directory in args.regenerate or ():
        manifest = regenerate(directory, args.dtype)
        print(
            f"regenerated {directory}/ from {BIN_NAME} (sha256 {manifest['sha256'][:16]}.., unchanged): "
            f"{JAX_NAME} (jax {jax.__version__}), {', '.join(manifest['deploy']['files'])}, {MANIFEST_NAME}"
        )
    if args.source is not None and not args.latency:
        if args.out is None:
            parser.error("SOURCE needs --out DIR")
        manifest = export(
            args.source,
            args.out,
            step=args.step,
            seed=args.seed,
            config_path=args.config,
            platforms=tuple(args.platforms or DEFAULT_PLATFORMS),
            weights_dtype=args.dtype or "float32",
        )
        src = manifest["source"]
        print(
            f"exported {src['kind']} {src['item']} -> {args.out}/ ({BIN_NAME}: "
            f"{manifest['num_elements']} float32, sha256 {manifest['sha256'][:16]}..; "
            f"{MANIFEST_NAME}; {JAX_NAME}; {', '.join(manifest['deploy']['files'])})"
        )
    if latency_dir is not None:
        result = bench_latency(latency_dir, n=args.n)
        path = write_latency_result(result, args.results_dir)
        print(json.dumps(result, indent=2))
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main))
