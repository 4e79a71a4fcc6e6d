"""JAX's persistent compilation cache, on by default for every lehpa_mjx command.

A second run (or a resume) on the same machine loads the compiled training step and
sweep from disk instead of compiling them again. The directory is, in order:
`$LEHPA_COMPILATION_CACHE` ("off" disables the cache), `.jax_cache/` in the repository
of a source checkout, `~/.cache/lehpa_mjx/jax` otherwise. A cache directory the user
already gave JAX (`jax_compilation_cache_dir`) is kept.
"""

import os
import pathlib

import jax

from lehpa_mjx.sim import constants

ENV_VAR = "LEHPA_COMPILATION_CACHE"
# Programs that compile faster than this are not worth a disk entry; the env step,
# the training chunk and the sweep take seconds to minutes.
MIN_COMPILE_TIME_S = 0.5


def default_dir():
    """The cache directory this process should use, or None when disabled."""
    chosen = os.environ.get(ENV_VAR, "")
    if chosen.lower() == "off":
        return None
    if chosen:
        return pathlib.Path(chosen).expanduser()
    if constants.IN_CHECKOUT:
        return constants.REPO_DIR / ".jax_cache"
    return pathlib.Path.home() / ".cache" / "lehpa_mjx" / "jax"


def enable(directory=None):
    """Points JAX's persistent cache at `directory` (default: `default_dir()`); returns
    the directory in use, or None when disabled."""
    if jax.config.jax_compilation_cache_dir:
        return pathlib.Path(jax.config.jax_compilation_cache_dir)
    directory = directory or default_dir()
    if directory is None:
        return None
    directory.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(directory))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_TIME_S)
    return directory
