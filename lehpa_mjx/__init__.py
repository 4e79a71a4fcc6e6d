"""lehpa_mjx: deep-RL high-level control of a lower-limb exoskeleton in MuJoCo MJX."""

import contextlib
import importlib
import io
import logging
import os

from lehpa_mjx import cli

__version__ = "0.1.0"

# Library noise stays out of every command's output unless --verbose or LEHPA_VERBOSE asks
# for it (lehpa_mjx.cli). This runs before anything here imports jax, jaxlib or mujoco.
# Headless rendering (lehpa_mjx.render) by default: mujoco picks its OpenGL backend when
# its rendering module is first imported, which importing mjx below already does.
os.environ.setdefault("MUJOCO_GL", "egl")
# XLA flags for a GPU backend, read when it starts (after this, unless the caller started
# one already); a flag already in $XLA_FLAGS is left as the caller set it; the CPU ignores them.
# Triton gemm off: every matmul is a cuBLAS call, which XLA autotunes in a fraction of the
# time it spends searching Triton tilings, for a few % of training speed (docs/performance.md).
GPU_XLA_FLAGS = {"--xla_gpu_enable_triton_gemm": "false"}


def with_gpu_xla_flags(xla_flags: str) -> str:
    """`xla_flags` (as $XLA_FLAGS) with each of GPU_XLA_FLAGS that it does not set added."""
    added = [f"{flag}={value}" for flag, value in GPU_XLA_FLAGS.items() if flag not in xla_flags]
    return " ".join([xla_flags, *added]).strip()


os.environ["XLA_FLAGS"] = with_gpu_xla_flags(os.environ.get("XLA_FLAGS", ""))
if not cli.verbose_requested():
    # XLA's C++ log lines below FATAL; read once, when jaxlib loads. Level 3, not 2: XLA
    # logs its "Very slow compile?" banner (slow_operation_alarm.cc, no flag turns it off)
    # at ERROR, and its real errors reach Python as exceptions with their messages anyway.
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    # absl's Python logger, through which orbax warns ("Metadata file does not exist").
    # absl.logging first, so that the "absl" logger is its ABSLLogger.
    with contextlib.suppress(ImportError):
        importlib.import_module("absl.logging")
    logging.getLogger("absl").setLevel(logging.ERROR)
    # asyncio's "Future exception was never retrieved" dumps of orbax's read tasks, after
    # a corrupt checkpoint that td3.checkpoint has already named in one line.
    logging.getLogger("asyncio").setLevel(logging.CRITICAL)
    # mujoco.mjx prints "Failed to import warp..." on stdout when the optional Warp backend
    # is absent (it always is here); import it once, quietly.
    with contextlib.redirect_stdout(io.StringIO()):
        from mujoco import mjx as _mjx  # noqa: F401  (cached in sys.modules for every later import)

from lehpa_mjx import compile_cache as _compile_cache  # noqa: E402

_compile_cache.enable()  # a second run loads its compiled programs from disk
