"""lehpa_mjx: deep-RL high-level control of a lower-limb exoskeleton in MuJoCo MJX."""

import contextlib
import io
import os

__version__ = "0.1.0"

# mujoco.mjx prints "Failed to import warp..." on stdout when the optional Warp backend
# is absent (it always is here); import it once, quietly, unless LEHPA_VERBOSE is set.
if not os.environ.get("LEHPA_VERBOSE"):
    with contextlib.redirect_stdout(io.StringIO()):
        from mujoco import mjx as _mjx  # noqa: F401  (cached in sys.modules for every later import)

from lehpa_mjx import compile_cache as _compile_cache  # noqa: E402

_compile_cache.enable()  # a second run loads its compiled programs from disk
