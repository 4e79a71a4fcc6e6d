"""Single-observation latency of every reader of an export on this CPU (numpy, ONNX
Runtime, the C builds, policy.jax) and its agreement with the numpy reader
(`bench_latency`, `python -m lehpa_mjx.export DIR --latency`)."""

import json
import os
import pathlib
import platform
import re
import sys
import tempfile
import time
from typing import Any, Mapping, Optional

import jax
import numpy as np

from lehpa_mjx.sim import constants
from lehpa_mjx import policy_numpy
from lehpa_mjx.deploy import bundle, c_source
from lehpa_mjx.policy_numpy import PolicyFileError, load_flat
from lehpa_mjx.export import jax_file, manifest as manifest_lib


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
        raise ValueError(f"{directory / jax_file.JAX_NAME} is not exported for the CPU ({manifest['jax_platforms']})")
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
    jax_policy = jax_file.load_jax(directory)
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
        "date": manifest_lib.now_utc(),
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
