"""The process set-up of every command: `configure()`, before jax, jaxlib and mujoco load.

Importing the package changes nothing; a command (`if __name__ == "__main__":` at the
top of its module, above its other imports) and the test suite (tests/conftest.py) call
`configure()`, which keeps library noise out of the output unless --verbose or
LEHPA_VERBOSE asks for it (lehpa_mjx.infra.cli), renders headless by default, adds the
GPU's XLA flags, and turns the persistent compilation cache on.
"""

import contextlib
import importlib
import io
import logging
import os

from lehpa_mjx.infra import cli

# XLA flags for a GPU backend, read when it starts; a flag already in $XLA_FLAGS is left as
# the caller set it; the CPU ignores them. Triton gemm off: every matmul is a cuBLAS call,
# which XLA autotunes in a fraction of the time it spends searching Triton tilings, for a
# few % of training speed (docs/performance.md).
GPU_XLA_FLAGS = {"--xla_gpu_enable_triton_gemm": "false"}


def with_gpu_xla_flags(xla_flags: str) -> str:
    """`xla_flags` (as $XLA_FLAGS) with each of GPU_XLA_FLAGS that it does not set added."""
    added = [f"{flag}={value}" for flag, value in GPU_XLA_FLAGS.items() if flag not in xla_flags]
    return " ".join([xla_flags, *added]).strip()


def configure() -> None:
    """Sets up this process for a command (module docstring); a second call changes nothing."""
    # mujoco picks its OpenGL backend when it is first imported: headless (EGL) unless set.
    os.environ.setdefault("MUJOCO_GL", "egl")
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
        # is absent (it always is here); import it once, quietly (sys.modules keeps it).
        with contextlib.redirect_stdout(io.StringIO()):
            importlib.import_module("mujoco.mjx")
    # Here, not at the top: this module is imported before jax loads, the cache imports it.
    from lehpa_mjx.infra import compile_cache

    compile_cache.enable()  # a second run loads its compiled programs from disk
