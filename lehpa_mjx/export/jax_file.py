"""policy.jax: the jitted policy `jax.export`ed (`serialize_jax`) and read back with its
hash checked (`load_jax`, which falls back to policy.bin where this jax cannot read it),
and policy.bin as a traceable jnp function (`load_jnp`)."""

import contextlib
import os
import pathlib
import sys
import tempfile
from typing import Mapping, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from lehpa_mjx.infra import cli
from lehpa_mjx import policy_numpy
from lehpa_mjx.deploy import c_source
from lehpa_mjx.policy_numpy import MANIFEST_NAME, PolicyFileError, sha256_file
from lehpa_mjx.export import flatten


JAX_NAME = "policy.jax"


DEFAULT_PLATFORMS = ("cpu",)  # the exoskeleton's embedded computer


def policy_fn(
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


def serialize_jax(tensors, layout: flatten.PolicyLayout, platforms: Sequence[str] = DEFAULT_PLATFORMS) -> bytearray:
    """policy.jax: `jax.export` of the jitted policy with a symbolic batch dimension b."""
    (b,) = jax.export.symbolic_shape("b")
    obs_size = len(layout.observation_names)
    policy = policy_fn(tensors, layout.layers, layout.action_scale_rad, layout.mirror)
    exported = jax.export.export(jax.jit(policy), platforms=tuple(platforms))(
        jax.ShapeDtypeStruct((b, obs_size), jnp.float32)
    )
    try:
        return exported.serialize()
    except ImportError as err:
        raise ImportError(f"policy.jax needs the 'flatbuffers' package (pip install flatbuffers): {err}") from err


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
    return policy_fn(tensors, manifest["layers"], float(manifest["action_scale"]), manifest.get("mirror")), manifest
