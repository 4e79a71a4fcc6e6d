"""The deployment files of an export, written together and checked on use.

`write_bundle` writes policy.onnx, policy.h, policy_main.c, contract.json and CONTRACT.md
beside policy.bin and returns the manifest's `deploy` field (each file's SHA-256, the
ONNX opset, the C weights' dtype); `verified_path` is one of them after checking its
SHA-256 against that field; `OnnxPolicy` and `CPolicy` run policy.onnx (ONNX Runtime)
and the C build (policy_main through a pipe).
"""

import pathlib
import shutil
import subprocess
import tempfile
from typing import Any, Mapping

import numpy as np

from lehpa_mjx import policy_numpy
from lehpa_mjx.deploy import c_source, contract as contract_lib, onnx_graph

FILES = (
    onnx_graph.ONNX_NAME,
    c_source.HEADER_NAME,
    c_source.MAIN_NAME,
    contract_lib.CONTRACT_NAME,
    contract_lib.MARKDOWN_NAME,
)


def write_bundle(out_dir, tensors, manifest: Mapping[str, Any], weights_dtype: str = "float32") -> dict:
    """Writes the deployment files of a policy (`tensors` as policy_numpy.load_tensors gives
    them, `manifest` its policy.json, `deploy` not needed); returns the `deploy` field."""
    out_dir = pathlib.Path(out_dir)
    (out_dir / onnx_graph.ONNX_NAME).write_bytes(onnx_graph.serialize(tensors, manifest))
    (out_dir / c_source.HEADER_NAME).write_text(c_source.header_text(tensors, manifest, weights_dtype))
    (out_dir / c_source.MAIN_NAME).write_text(c_source.main_text())
    named = (policy_numpy.BIN_NAME, onnx_graph.ONNX_NAME, c_source.HEADER_NAME, c_source.MAIN_NAME)
    contract = contract_lib.build_contract(manifest, {name: policy_numpy.sha256_file(out_dir / name) for name in named})
    (out_dir / contract_lib.CONTRACT_NAME).write_text(contract_lib.to_json(contract))
    (out_dir / contract_lib.MARKDOWN_NAME).write_text(contract_lib.render_markdown(contract))
    return {
        "files": {name: policy_numpy.sha256_file(out_dir / name) for name in FILES},
        "onnx_opset": onnx_graph.OPSET,
        "c_weights_dtype": weights_dtype,
    }


def verified_path(directory, manifest: Mapping[str, Any], name: str) -> pathlib.Path:
    """directory/name, a deployment file of the manifest's `deploy`, its SHA-256 checked."""
    directory = pathlib.Path(directory)
    deploy = manifest.get("deploy")
    if deploy is None:
        raise policy_numpy.PolicyFileError(
            f"{directory / policy_numpy.MANIFEST_NAME} (format_version {manifest.get('format_version')}) lists no "
            f"{name}: run `python -m lehpa_mjx.export --regenerate {directory}`"
        )
    path = directory / name
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found (named by {directory / policy_numpy.MANIFEST_NAME})")
    actual, expected = policy_numpy.sha256_file(path), deploy["files"].get(name)
    if actual != expected:
        raise policy_numpy.PolicyFileError(
            f"{path} fails its integrity check (altered, or written by another export?): SHA-256 is {actual}, "
            f"{directory / policy_numpy.MANIFEST_NAME} expects {expected}"
        )
    return path


def read_policy(directory) -> tuple[dict, dict]:
    """(manifest, tensors) of an export, both verified (policy_numpy.read_manifest, load_tensors)."""
    manifest = policy_numpy.read_manifest(directory)
    return manifest, policy_numpy.load_tensors(directory, manifest)


class OnnxPolicy:
    """`policy(obs) -> action` of policy.onnx in ONNX Runtime (a test dependency): obs
    (n_obs,) or (n, n_obs) float32."""

    def __init__(self, directory, threads: int = 1):
        try:
            import onnxruntime
        except ImportError as err:
            raise ImportError(f"policy.onnx runs in ONNX Runtime: pip install onnxruntime ({err})") from err
        manifest = policy_numpy.read_manifest(directory)
        path = verified_path(directory, manifest, onnx_graph.ONNX_NAME)
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = options.inter_op_num_threads = threads
        self.session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        self.observation_size = manifest["observation_size"]
        self.threads = threads

    def __call__(self, obs):
        x = np.asarray(obs, np.float32)
        out = self.session.run(None, {onnx_graph.INPUT: x if x.ndim == 2 else x[None]})[0]
        return out if x.ndim == 2 else out[0]


class CPolicy:
    """`policy(obs) -> action` of the export's C build: policy_main.c and policy.h compiled
    (the system's cc, c_source.CFLAGS) in a temporary folder, one process fed through a
    pipe, one observation per line. Use as a context manager (or call close())."""

    def __init__(self, directory, flags=c_source.CFLAGS):
        directory = pathlib.Path(directory)
        manifest = policy_numpy.read_manifest(directory)
        self._tmp = tempfile.TemporaryDirectory(prefix="lehpa_policy_c_")
        tmp = pathlib.Path(self._tmp.name)
        for name in (c_source.HEADER_NAME, c_source.MAIN_NAME):
            shutil.copy(verified_path(directory, manifest, name), tmp / name)
        exe = c_source.build(tmp, tmp / "policy", flags=flags)
        self.observation_size = manifest["observation_size"]
        self.process = subprocess.Popen(
            [str(exe)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, bufsize=1
        )

    def __call__(self, obs) -> np.ndarray:
        x = np.asarray(obs, np.float32)
        if x.ndim == 2:
            return np.stack([self(o) for o in x])
        assert self.process.stdin is not None and self.process.stdout is not None
        self.process.stdin.write(" ".join(repr(float(v)) for v in x) + "\n")
        self.process.stdin.flush()
        line = self.process.stdout.readline()
        if not line:
            raise RuntimeError(
                f"the C policy stopped: {self.process.stderr.read().strip() if self.process.stderr else ''}"
            )
        return np.array(line.split(), np.float32)

    def close(self) -> None:
        if self.process.poll() is None:
            if self.process.stdin is not None:
                self.process.stdin.close()
            self.process.wait(timeout=10)
        self._tmp.cleanup()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
