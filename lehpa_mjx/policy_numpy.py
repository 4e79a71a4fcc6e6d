"""The exported high-level policy in plain numpy: policy.bin + policy.json -> action.

Self-contained (numpy and the standard library only), so this one file can be copied into
the exoskeleton's controller. Written by `lehpa_mjx.export`; the format: docs/exports.md.
Forward pass: x = clip((obs - obs_mean) / obs_std, -obs_clip, obs_clip), then x =
activation(x @ kernel + bias) per layer, action = action_scale * x (rad); with a `mirror`,
the mean of that action and the mirror image of the mirrored observation's. n_obs is 25
(docs/design.md) unless the observations list earlier steps (_t-k) and the last action.

    policy = load_flat("exported/")
    action = policy(obs)  # obs (n_obs,) or (n, n_obs) -> (4,) or (n, 4) float32

Every field is hashed (`field_sha256`) and validated: an edited one is refused, named.
"""

import hashlib
import json
import math
import pathlib
import re
from typing import TypeGuard

import numpy as np

FORMAT_VERSION = 4  # 4: the deployment files' hashes; 3: the optional mirror; 2: field_sha256; 1 none
SUPPORTED_FORMAT_VERSIONS = (2, 3, FORMAT_VERSION)
UNHASHED_FORMAT_VERSIONS = (1,)  # readable after `python -m lehpa_mjx.export --rehash DIR`
BIN_NAME = "policy.bin"
MANIFEST_NAME = "policy.json"
HASH_FIELD = "field_sha256"
DTYPE = np.dtype("<f4")  # little-endian float32


class PolicyFileError(ValueError):
    """policy.bin or policy.json is corrupt, altered or of an unknown format."""


def _relu(x):
    return np.maximum(x, np.float32(0.0))


def _linear(x):
    return x


ACTIVATIONS = {"relu": _relu, "tanh": np.tanh, "linear": _linear}


def sha256_file(path) -> str:
    """Hex SHA-256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def field_sha256(value) -> str:
    """Hex SHA-256 of a manifest field's canonical JSON (sorted keys, no spaces, ASCII)."""
    text = json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False)
    return hashlib.sha256(text.encode("ascii")).hexdigest()


def field_hashes(manifest: dict) -> dict:
    """{field: field_sha256(value)} for every field of a manifest but `field_sha256` itself."""
    return {k: field_sha256(v) for k, v in manifest.items() if k != HASH_FIELD}


def check_field_hashes(manifest: dict, path) -> None:
    """PolicyFileError naming the first field added, removed or changed since export."""
    recorded = manifest.get(HASH_FIELD)
    if not isinstance(recorded, dict):
        raise PolicyFileError(
            f"{path}: field {HASH_FIELD!r} is missing or not an object: "
            f"cannot verify the manifest; re-export the policy"
        )
    actual = field_hashes(manifest)
    for name in sorted(set(recorded) - set(actual)):
        raise PolicyFileError(
            f"{path}: field {name!r} was removed after export ({HASH_FIELD} lists it); re-export the policy"
        )
    for name in sorted(set(actual) - set(recorded)):
        raise PolicyFileError(
            f"{path}: field {name!r} was added after export (not in {HASH_FIELD}); re-export the policy"
        )
    for name in sorted(actual):
        if actual[name] != recorded[name]:
            raise PolicyFileError(
                f"{path}: field {name!r} was changed after export (its SHA-256 "
                f"differs from {HASH_FIELD}); re-export the policy"
            )


def read_manifest(directory) -> dict:
    """policy.json of `directory`: format version, field hashes and every field checked."""
    directory = pathlib.Path(directory)
    path = directory / MANIFEST_NAME
    if not directory.is_dir():
        raise FileNotFoundError(f"exported policy directory {directory} not found")
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: not an exported policy directory")
    try:
        manifest = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as err:
        raise PolicyFileError(f"{path} is not valid JSON: {err}") from err
    if not isinstance(manifest, dict):
        raise PolicyFileError(f"{path} must hold a JSON object, got {type(manifest).__name__}")
    version = manifest.get("format_version")
    if version in UNHASHED_FORMAT_VERSIONS:
        raise PolicyFileError(
            f"{path}: format_version {version} has no {HASH_FIELD}; run `python -m "
            f"lehpa_mjx.export --rehash {directory}` to check it against its training config "
            f"and add the hashes, or re-export the policy"
        )
    if version not in SUPPORTED_FORMAT_VERSIONS:
        raise PolicyFileError(
            f"{path}: unknown format_version {version!r}; this loader reads {list(SUPPORTED_FORMAT_VERSIONS)}"
        )
    check_field_hashes(manifest, path)
    validate_manifest(manifest, path)
    return manifest


# --- field validation ----------------------------------------------------------------
def _fail(path, field: str, problem: str):
    raise PolicyFileError(f"{path}: field {field!r} {problem}")


def _is_int(v) -> TypeGuard[int]:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(float(v))


def _is_str_list(v) -> bool:
    return isinstance(v, list) and all(isinstance(x, str) for x in v)


def _is_hex64(v) -> bool:
    return isinstance(v, str) and re.fullmatch(r"[0-9a-f]{64}", v) is not None


def _is_file_name(v) -> bool:  # a file beside policy.json, never a path out of the directory
    return isinstance(v, str) and re.fullmatch(r"[A-Za-z0-9_.-]+", v) is not None and v[0] != "."


def _is_dict_or_none(v) -> bool:
    return v is None or isinstance(v, dict)


_FIELDS = {  # field: (check, what a valid value is); cross-field checks in validate_manifest
    "format": (lambda v: v == "lehpa_mjx.policy", "'lehpa_mjx.policy'"),
    "format_version": (lambda v: v in SUPPORTED_FORMAT_VERSIONS, "a supported version"),
    "bin_file": (_is_file_name, "a file name beside policy.json"),
    "dtype": (lambda v: v == "float32", "'float32'"),
    "byte_order": (lambda v: v == "little", "'little'"),
    "num_elements": (lambda v: _is_int(v) and v > 0, "an int > 0"),
    "sha256": (_is_hex64, "64 lower-case hex digits"),
    "bin_order": (lambda v: isinstance(v, str), "a string"),
    "kernel_layout": (lambda v: isinstance(v, str), "a string"),
    "tensors": (lambda v: isinstance(v, list) and len(v) > 0, "a non-empty list"),
    "forward": (lambda v: isinstance(v, str), "a string"),
    "normalizer": (
        lambda v: (
            isinstance(v, dict) and set(v) == {"mean", "std", "clip"} and all(isinstance(x, str) for x in v.values())
        ),
        "an object naming the tensors mean, std and clip",
    ),
    "layers": (lambda v: isinstance(v, list) and len(v) > 0, "a non-empty list"),
    "activations": (_is_str_list, "a list of strings"),
    "observation_size": (lambda v: _is_int(v) and v > 0, "an int > 0"),
    "action_size": (lambda v: _is_int(v) and v > 0, "an int > 0"),
    "action_scale": (lambda v: _is_number(v) and v > 0, "a finite number > 0"),
    "action_unit": (lambda v: v == "rad", "'rad'"),
    "action_meaning": (lambda v: isinstance(v, str), "a string"),
    "action_joints": (_is_str_list, "a list of joint names"),
    "observations": (
        lambda v: (
            isinstance(v, list)
            and all(
                isinstance(o, dict) and set(o) == {"name", "unit"} and all(isinstance(x, str) for x in o.values())
                for o in v
            )
        ),
        "a list of {name, unit} objects",
    ),
    "policy_dt_s": (lambda v: _is_number(v) and v > 0, "a finite number > 0"),
    "jax_file": (_is_file_name, "a file name beside policy.json"),
    "jax_sha256": (_is_hex64, "64 lower-case hex digits"),
    "jax_platforms": (lambda v: _is_str_list(v) and len(v) > 0, "a non-empty list of platforms"),
    "jax_input": (lambda v: isinstance(v, dict), "an object"),
    "training_config": (_is_dict_or_none, "an object or null"),
    "td3_config": (_is_dict_or_none, "an object or null"),
    "source": (_is_dict_or_none, "an object or null"),
    "created_utc": (lambda v: isinstance(v, str), "a string"),
    "versions": (lambda v: isinstance(v, dict), "an object"),
    HASH_FIELD: (lambda v: isinstance(v, dict), "an object"),
}


_OPTIONAL_FIELDS = {"mirror": 3, "regenerated_utc": 4, "subject": 4}  # field: the first format_version that may have it
_REQUIRED_FROM = {"deploy": 4}  # field: the first format_version that must have it
_DEPLOY_KEYS = {"files", "onnx_opset", "c_weights_dtype"}


def _is_deploy(v) -> bool:
    return (
        isinstance(v, dict)
        and set(v) == _DEPLOY_KEYS
        and isinstance(v["files"], dict)
        and all(_is_file_name(k) and _is_hex64(h) for k, h in v["files"].items())
        and _is_int(v["onnx_opset"])
        and v["c_weights_dtype"] in ("float32", "float16")
    )


def _is_subject(v, pool: bool = False) -> bool:
    """The walker a policy was trained on: {"name", "sha256" (or None)[, "pool": [...]]}."""
    keys = {"name", "sha256"} | ({"pool"} if pool and isinstance(v, dict) and "pool" in v else set())
    return (
        isinstance(v, dict)
        and set(v) == keys
        and isinstance(v["name"], str)
        and (v["sha256"] is None or _is_hex64(v["sha256"]))
        and ("pool" not in v or (isinstance(v["pool"], list) and all(_is_subject(x) for x in v["pool"])))
    )


def is_self_inverse_permutation(index, size: int) -> bool:
    """index is a list of ints that permutes range(size) and undoes itself (a mirror map)."""
    return (
        isinstance(index, list)
        and all(_is_int(i) for i in index)
        and sorted(index) == list(range(size))
        and [index[i] for i in index] == list(range(size))
    )


def validate_manifest(manifest: dict, path=MANIFEST_NAME) -> None:
    """PolicyFileError naming the field of the first value of the wrong type, shape or name."""
    version = manifest.get("format_version")
    since = {**_OPTIONAL_FIELDS, **_REQUIRED_FROM}
    for name in manifest:
        if name not in _FIELDS and not (name in since and _is_int(version) and version >= since[name]):
            _fail(path, name, f"is unknown to format_version {version}")
    for name, first in _REQUIRED_FROM.items():
        if _is_int(version) and version >= first and name not in manifest:
            _fail(path, name, f"is missing (format_version {version} has it)")
    if "deploy" in manifest and not _is_deploy(manifest["deploy"]):
        _fail(
            path,
            "deploy",
            "must be an object of files ({name: SHA-256}), onnx_opset and c_weights_dtype, "
            f"got {json.dumps(manifest['deploy'])[:80]}",
        )
    if "regenerated_utc" in manifest and not isinstance(manifest["regenerated_utc"], str):
        _fail(path, "regenerated_utc", "must be a string")
    if "subject" in manifest and not _is_subject(manifest["subject"], pool=True):
        _fail(path, "subject", "must be an object of name, sha256 (or null) and optionally pool (a list of such)")
    for name, (check, valid) in _FIELDS.items():
        if name not in manifest:
            _fail(path, name, "is missing")
        if not check(manifest[name]):
            _fail(path, name, f"must be {valid}, got {json.dumps(manifest[name])[:80]}")
    shapes, end = {}, 0
    for i, t in enumerate(manifest["tensors"]):
        where = f"tensors[{i}]"
        if not (isinstance(t, dict) and set(t) == {"name", "shape", "offset", "size"}):
            _fail(path, where, "must be an object with name, shape, offset and size")
        if not isinstance(t["name"], str) or t["name"] in shapes:
            _fail(path, f"{where}.name", f"must be a new tensor name, got {t['name']!r}")
        if not (isinstance(t["shape"], list) and all(_is_int(s) and s > 0 for s in t["shape"])):
            _fail(path, f"{where}.shape", f"must be a list of ints > 0, got {t['shape']!r}")
        if not (_is_int(t["size"]) and t["size"] == math.prod(t["shape"])):
            _fail(path, f"{where}.size", f"must be the product of shape {t['shape']}, got {t['size']!r}")
        if t["offset"] != end:  # packed in order, no gaps or overlaps
            _fail(path, f"{where}.offset", f"must be {end} (after the tensors before it), got {t['offset']!r}")
        shapes[t["name"]] = tuple(t["shape"])
        end += t["size"]
    if end != manifest["num_elements"]:
        _fail(path, "num_elements", f"must be {end} (the tensors' sizes), got {manifest['num_elements']}")
    n_obs, n_act = manifest["observation_size"], manifest["action_size"]
    if len(manifest["observations"]) != n_obs:
        _fail(
            path,
            "observations",
            f"must list observation_size = {n_obs} observations, got {len(manifest['observations'])}",
        )
    if len(manifest["action_joints"]) != n_act:
        _fail(path, "action_joints", f"must list action_size = {n_act} joints, got {len(manifest['action_joints'])}")
    expected: dict[str, tuple[int, ...]] = {"mean": (n_obs,), "std": (n_obs,), "clip": (1,)}
    for key, shape in expected.items():
        tensor = manifest["normalizer"][key]
        if shapes.get(tensor) != shape:
            _fail(
                path,
                f"normalizer.{key}",
                f"names tensor {tensor!r} of shape "
                f"{list(shapes[tensor]) if tensor in shapes else 'none (no such tensor)'}; "
                f"expected {list(shape)}",
            )
    width = n_obs
    for i, layer in enumerate(manifest["layers"]):
        where = f"layers[{i}]"
        if not (isinstance(layer, dict) and set(layer) == {"name", "kernel", "bias", "in", "out", "activation"}):
            _fail(path, where, "must be an object with name, kernel, bias, in, out and activation")
        if layer["activation"] not in ACTIVATIONS:
            _fail(
                path,
                f"{where}.activation",
                f"is an unknown activation {layer['activation']!r}; known: {sorted(ACTIVATIONS)}",
            )
        if layer["in"] != width or not (_is_int(layer["out"]) and layer["out"] > 0):
            _fail(
                path,
                where,
                f"maps {layer['in']!r} -> {layer['out']!r}; its input must be "
                f"{width} (the {'observation' if i == 0 else 'previous layer'} size)",
            )
        for key, shape in (("kernel", (layer["in"], layer["out"])), ("bias", (layer["out"],))):
            tensor = layer[key]
            if shapes.get(tensor) != shape:
                _fail(
                    path,
                    f"{where}.{key}",
                    f"names tensor {tensor!r} of shape "
                    f"{list(shapes[tensor]) if tensor in shapes else 'none (no such tensor)'}; "
                    f"expected {list(shape)} (in, out)",
                )
        width = layer["out"]
    if width != n_act:
        _fail(path, "layers", f"must end in action_size = {n_act} outputs, got {width}")
    if manifest["activations"] != [layer["activation"] for layer in manifest["layers"]]:
        _fail(
            path,
            "activations",
            f"{manifest['activations']} differ from the layers' "
            f"{[layer['activation'] for layer in manifest['layers']]}",
        )
    if "mirror" in manifest:
        mirror = manifest["mirror"]
        if not (isinstance(mirror, dict) and set(mirror) == {"observation_index", "action_index"}):
            _fail(path, "mirror", "must be an object with observation_index and action_index")
        for key, size in (("observation_index", n_obs), ("action_index", n_act)):
            if not is_self_inverse_permutation(mirror[key], size):
                _fail(
                    path,
                    f"mirror.{key}",
                    f"must be a self-inverse permutation of range({size}), got {json.dumps(mirror[key])[:80]}",
                )


# --- loading ---------------------------------------------------------------------------
def load_tensors(directory, manifest=None) -> dict:
    """{name: float32 array} from policy.bin, after checking its SHA-256 and size."""
    directory = pathlib.Path(directory)
    manifest = read_manifest(directory) if manifest is None else manifest
    path = directory / manifest["bin_file"]
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found (named by {directory / MANIFEST_NAME})")
    expected = manifest["sha256"]
    actual = sha256_file(path)
    if actual != expected:
        raise PolicyFileError(
            f"{path} fails its integrity check (truncated or altered?): SHA-256 is {actual}, "
            f"{directory / MANIFEST_NAME} expects {expected}"
        )
    flat = np.fromfile(path, dtype=DTYPE)
    if flat.size != manifest["num_elements"]:
        raise PolicyFileError(f"{path} holds {flat.size} float32 values, the manifest says {manifest['num_elements']}")
    return {
        t["name"]: np.ascontiguousarray(
            flat[t["offset"] : t["offset"] + t["size"]].reshape(t["shape"]), dtype=np.float32
        )
        for t in manifest["tensors"]
    }


class FlatPolicy:
    """`policy(obs) -> action`: the normaliser and the MLP of an exported policy, in numpy."""

    def __init__(self, tensors: dict, manifest: dict):
        """`manifest` as read_manifest returns it (validated), `tensors` as load_tensors."""
        norm = manifest["normalizer"]
        self.obs_mean = tensors[norm["mean"]]  # (25,)
        self.obs_std = tensors[norm["std"]]  # (25,)
        self.obs_clip = np.float32(tensors[norm["clip"]].reshape(()))
        self.layers = [
            (
                tensors[layer["kernel"]],
                tensors[layer["bias"]],  # (in, out), (out,)
                ACTIVATIONS[layer["activation"]],
            )
            for layer in manifest["layers"]
        ]
        self.action_scale = np.float32(manifest["action_scale"])
        self.observation_names = tuple(o["name"] for o in manifest["observations"])
        self.action_joints = tuple(manifest["action_joints"])
        self.observation_size = self.obs_mean.shape[0]
        mirror = manifest.get("mirror")
        self.mirror = (
            None if mirror is None else (np.asarray(mirror["observation_index"]), np.asarray(mirror["action_index"]))
        )
        self.manifest = manifest

    def __call__(self, obs) -> np.ndarray:
        """Action (rad) for obs (n_obs,) -> (4,) or (n, n_obs) -> (n, 4), float32."""
        x = np.asarray(obs, dtype=np.float32)
        if x.ndim not in (1, 2) or x.shape[-1] != self.observation_size:
            raise ValueError(
                f"obs must be ({self.observation_size},) or (n, {self.observation_size}), got shape {x.shape}"
            )
        if self.mirror is None:
            return self._mlp(x)
        obs_index, action_index = self.mirror
        return np.float32(0.5) * (self._mlp(x) + self._mlp(x[..., obs_index])[..., action_index])

    def _mlp(self, x):
        x = np.clip((x - self.obs_mean) / self.obs_std, -self.obs_clip, self.obs_clip)
        for kernel, bias, activation in self.layers:
            x = activation(x @ kernel + bias)
        return self.action_scale * x


def load_flat(directory) -> FlatPolicy:
    """The numpy policy of an exported directory (policy.json + policy.bin), verified."""
    manifest = read_manifest(directory)
    return FlatPolicy(load_tensors(directory, manifest), manifest)
