"""Writing an export: policy.bin, policy.jax, the deployment kit (lehpa_mjx.deploy) and,
last and atomically, policy.json, from in-memory parameters (`export_params`) or from a
run, checkpoint or policy directory (`export`)."""

import json
import os
import pathlib
from typing import Any, Mapping, Optional, Sequence

import numpy as np

from lehpa_mjx import policy_numpy
from lehpa_mjx.deploy import bundle
from lehpa_mjx.policy_numpy import BIN_NAME, MANIFEST_NAME, sha256_file
from lehpa_mjx.td3 import networks as td3_networks
from lehpa_mjx.td3 import learner as td3_learner
from lehpa_mjx.export import flatten, jax_file, manifest as manifest_lib, source as source_lib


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
    platforms: Sequence[str] = jax_file.DEFAULT_PLATFORMS,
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
    tensors, layout = flatten.flatten_policy(actor_params, normalizer, td3_config, env_config)
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    flat = np.concatenate([v.reshape(-1) for _, v in tensors]).astype(policy_numpy.DTYPE)
    flat.tofile(out_dir / BIN_NAME)
    (out_dir / jax_file.JAX_NAME).write_bytes(jax_file.serialize_jax(dict(tensors), layout, platforms))
    fields = dict(
        bin_sha256=sha256_file(out_dir / BIN_NAME),
        jax_sha256=sha256_file(out_dir / jax_file.JAX_NAME),
        training_config=dict(training_config) if training_config is not None else td3_config.to_dict(),
        td3_config=td3_config_json,
        source=source,
        platforms=platforms,
        subject=manifest_lib.subject_record(manifest_lib.fields_env(training_config, env_config)),
    )
    return write_deployed(out_dir, tensors, layout, fields, {}, weights_dtype)


def write_deployed(
    out_dir: pathlib.Path, tensors, layout: flatten.PolicyLayout, fields, extra, weights_dtype: str
) -> dict:
    """The deployment kit from a draft manifest of `fields`, then policy.json naming its
    files (written last, atomically: an interrupted export leaves no manifest naming files
    that are not there); returns the manifest."""
    draft = manifest_lib.build_manifest(tensors, layout, **fields, extra=extra)
    deploy = bundle.write_bundle(out_dir, dict(tensors), draft, weights_dtype)
    manifest = manifest_lib.build_manifest(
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
    platforms: Sequence[str] = jax_file.DEFAULT_PLATFORMS,
    weights_dtype: str = "float32",
) -> dict:
    """Exports the policy of a run, checkpoint or policy directory; returns the manifest."""
    src = source_lib.resolve_source(source, step)
    config_file, config, td3_json = source_lib.find_config(src.item_dir, config_path)
    td3_config, env_config = source_lib.learner_config(config, td3_json)
    actor_params, normalizer = source_lib.read_policy_params(src, seed)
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
