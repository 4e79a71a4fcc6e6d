"""Exports rewritten by this install from their own policy.bin and policy.json, the actions
unchanged: every derived file (`regenerate`), or field_sha256 added to an export of
format_version 1 (`rehash`); each refuses where the files do not give the manifest."""

import json
import math
import os
import pathlib
from typing import Any, Mapping, Optional

import numpy as np

from lehpa_mjx import policy_numpy
from lehpa_mjx.policy_numpy import MANIFEST_NAME, PolicyFileError, sha256_file
from lehpa_mjx.export import flatten, jax_file, manifest as manifest_lib, source as source_lib, write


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


def _policy_from_bin(path: pathlib.Path, bin_path: pathlib.Path, manifest: Mapping[str, Any], refusal: str):
    """(tensors [(name, array)] in BIN_ORDER, PolicyLayout) that policy.bin and the manifest's
    own training config give."""
    if not isinstance(manifest.get("training_config"), dict):
        raise PolicyFileError(
            f"{path}: field 'training_config' is missing: the files alone do "
            f"not give the layers and action scale; re-export the policy"
        )
    td3_config, env_config = source_lib.learner_config(manifest["training_config"], manifest.get("td3_config"))
    layout = flatten.policy_layout(td3_config, env_config)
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
    jax_bytes = jax_file.serialize_jax(dict(tensors), layout, platforms)
    fields = dict(
        bin_sha256=old["sha256"],
        jax_sha256="0" * 64,  # policy.jax's, once written
        training_config=old["training_config"],
        td3_config=old.get("td3_config"),
        source=old.get("source"),
        platforms=platforms,
        subject=manifest_lib.subject_record(manifest_lib.fields_env(old["training_config"], None)),
    )
    draft = manifest_lib.build_manifest(tensors, layout, **fields)
    _check_same(path, old, draft, manifest_lib.POLICY_FIELDS, "not regenerating")
    derived = {"deploy", "regenerated_utc", policy_numpy.HASH_FIELD}
    extra = {k: v for k, v in old.items() if k not in draft and k not in derived}  # newer optional fields
    extra.update(created_utc=old["created_utc"], regenerated_utc=manifest_lib.now_utc())
    (directory / jax_file.JAX_NAME).write_bytes(jax_bytes)
    fields["jax_sha256"] = sha256_file(directory / jax_file.JAX_NAME)
    return write.write_deployed(directory, tensors, layout, fields, extra, dtype)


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
    new = manifest_lib.build_manifest(
        tensors,
        layout,
        bin_sha256=old["sha256"],
        jax_sha256=old["jax_sha256"],
        training_config=old["training_config"],
        td3_config=old.get("td3_config"),
        source=old.get("source"),
        platforms=old.get("jax_platforms", jax_file.DEFAULT_PLATFORMS),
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
