"""The exported high-level policy in plain numpy: policy.bin + policy.json -> action.

Self-contained (numpy and the standard library only), so this one file can be
copied into the exoskeleton's controller. Written by `lehpa_mjx.export`.

policy.bin: one flat little-endian float32 array. policy.json (the manifest)
names each tensor with its shape and offset (in float32 elements, C order),
the layer order with activations, the action scale, the observation and action
order, and the SHA-256 of policy.bin. The forward pass (format_version 1):

    x = clip((obs - obs_mean) / obs_std, -obs_clip, obs_clip)   # (n, 25)
    for each layer: x = activation(x @ kernel + bias)           # kernel (in, out)
    action = action_scale * x                                   # (n, 4), rad

    policy = load_flat("exported/")
    action = policy(obs)  # obs (25,) or (n, 25) -> (4,) or (n, 4) float32
"""

import hashlib
import json
import pathlib

import numpy as np

FORMAT_VERSION = 1
SUPPORTED_FORMAT_VERSIONS = (FORMAT_VERSION,)
BIN_NAME = "policy.bin"
MANIFEST_NAME = "policy.json"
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


def read_manifest(directory) -> dict:
    """policy.json of `directory`, its format version checked."""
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
    if version not in SUPPORTED_FORMAT_VERSIONS:
        raise PolicyFileError(
            f"{path}: unknown format_version {version!r}; this loader reads "
            f"{list(SUPPORTED_FORMAT_VERSIONS)}")
    return manifest


def load_tensors(directory, manifest=None) -> dict:
    """{name: float32 array} from policy.bin, after checking its SHA-256 and size."""
    directory = pathlib.Path(directory)
    manifest = read_manifest(directory) if manifest is None else manifest
    path = directory / manifest.get("bin_file", BIN_NAME)
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found (named by {directory / MANIFEST_NAME})")
    expected = manifest.get("sha256")
    actual = sha256_file(path)
    if actual != expected:
        raise PolicyFileError(
            f"{path} fails its integrity check (truncated or altered?): SHA-256 is {actual}, "
            f"{directory / MANIFEST_NAME} expects {expected}")
    flat = np.fromfile(path, dtype=DTYPE)
    if flat.size != manifest.get("num_elements"):
        raise PolicyFileError(
            f"{path} holds {flat.size} float32 values, the manifest says "
            f"{manifest.get('num_elements')}")
    tensors = {}
    for t in manifest["tensors"]:
        shape = tuple(int(s) for s in t["shape"])
        size = int(np.prod(shape, dtype=np.int64))
        offset = int(t["offset"])
        if offset < 0 or offset + size > flat.size:
            raise PolicyFileError(f"{path}: tensor {t['name']!r} (offset {offset}, {size} "
                                  f"values) lies outside the {flat.size} values of the file")
        tensors[t["name"]] = np.ascontiguousarray(
            flat[offset:offset + size].reshape(shape), dtype=np.float32)
    return tensors


class FlatPolicy:
    """`policy(obs) -> action`: the normaliser and the MLP of an exported policy, in numpy."""

    def __init__(self, tensors: dict, manifest: dict):
        norm = manifest["normalizer"]
        self.obs_mean = tensors[norm["mean"]]  # (25,)
        self.obs_std = tensors[norm["std"]]  # (25,)
        self.obs_clip = np.float32(tensors[norm["clip"]].reshape(()))
        self.layers = []  # (kernel (in, out), bias (out,), activation)
        for layer in manifest["layers"]:
            activation = layer["activation"]
            if activation not in ACTIVATIONS:
                raise PolicyFileError(
                    f"unknown activation {activation!r}; known: {sorted(ACTIVATIONS)}")
            self.layers.append((tensors[layer["kernel"]], tensors[layer["bias"]],
                                ACTIVATIONS[activation]))
        self.action_scale = np.float32(manifest["action_scale"])
        self.observation_names = tuple(o["name"] for o in manifest["observations"])
        self.action_joints = tuple(manifest["action_joints"])
        self.observation_size = self.obs_mean.shape[0]
        self.manifest = manifest

    def __call__(self, obs) -> np.ndarray:
        """Action (rad) for obs (25,) -> (4,) or (n, 25) -> (n, 4), float32."""
        x = np.asarray(obs, dtype=np.float32)
        if x.ndim not in (1, 2) or x.shape[-1] != self.observation_size:
            raise ValueError(
                f"obs must be ({self.observation_size},) or (n, {self.observation_size}), "
                f"got shape {x.shape}")
        x = np.clip((x - self.obs_mean) / self.obs_std, -self.obs_clip, self.obs_clip)
        for kernel, bias, activation in self.layers:
            x = activation(x @ kernel + bias)
        return self.action_scale * x


def load_flat(directory) -> FlatPolicy:
    """The numpy policy of an exported directory (policy.json + policy.bin), verified."""
    manifest = read_manifest(directory)
    return FlatPolicy(load_tensors(directory, manifest), manifest)
