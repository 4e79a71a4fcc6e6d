"""policy.json, the manifest: everything a reader needs besides the numbers in policy.bin
(`build_manifest`; its last field, field_sha256, hashes every other one), and the record of
the walkers a policy was trained on (`subject_record`)."""

import datetime
import pathlib
import platform
from typing import Any, Mapping, Optional, Sequence

import jax
import numpy as np

from lehpa_mjx.sim import constants, subject as subject_lib
from lehpa_mjx import policy_numpy
from lehpa_mjx.policy_numpy import BIN_NAME, FORMAT_VERSION
from lehpa_mjx.export import flatten, jax_file


FORWARD = (
    "x = clip((obs - obs_mean) / obs_std, -obs_clip, obs_clip); for each layer: "
    "x = activation(x @ kernel + bias); action = action_scale * x"
)


FORWARD_MIRRORED = (
    FORWARD + "; with mirror: action = (action + the same of obs[:, "
    "mirror.observation_index])[:, mirror.action_index]) / 2"
)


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


def now_utc() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def build_manifest(
    tensors,
    layout: flatten.PolicyLayout,
    *,
    bin_sha256: str,
    jax_sha256: str,
    training_config,
    td3_config=None,
    source=None,
    platforms: Sequence[str] = jax_file.DEFAULT_PLATFORMS,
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
        "bin_order": flatten.BIN_ORDER,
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
        "jax_file": jax_file.JAX_NAME,
        "jax_sha256": jax_sha256,
        "jax_platforms": list(platforms),
        "jax_input": {"shape": ["b", len(layout.observation_names)], "dtype": "float32"},
        "training_config": training_config,
        "td3_config": td3_config,
        "source": source,
        "created_utc": now_utc(),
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
