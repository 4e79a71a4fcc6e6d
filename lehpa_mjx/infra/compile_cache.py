"""JAX's persistent compilation cache, on by default for every lehpa_mjx command.

A second run (or a resume) on the same machine loads the compiled training step and
sweep from disk instead of compiling them again. The directory is, in order:
`$LEHPA_COMPILATION_CACHE` ("off" disables the cache), `.jax_cache/` in the repository
of a source checkout, `~/.cache/lehpa_mjx/jax` otherwise; a cache directory the user
already gave JAX (`jax_compilation_cache_dir`) is kept.

The cache skips XLA's compile, not JAX's tracing, so the long programs (the training
chunk and init, the sweeps) also keep their traced program in `traced/` beside it
(`trace`: jax.export's serialized StableHLO), keyed by what they were traced from; the
evaluation's passive/oracle baseline, a function of the env's config and model and the
code, is kept there as well (`computed`). What it saves: docs/performance.md.
"""

import functools
import hashlib
import importlib.metadata
import io
import logging
import os
import pathlib
import pickle
from typing import Any, Callable, NamedTuple, Optional

import jax
import numpy as np

from lehpa_mjx.infra import paths

ENV_VAR = "LEHPA_COMPILATION_CACHE"
# Programs that compile faster than this are not worth a disk entry; the env step,
# the training chunk and the sweep take seconds to minutes.
MIN_COMPILE_TIME_S = 0.5


def _option(name: str) -> Any:
    """A jax config option (typed Any: jax.config's attributes are not declared)."""
    return getattr(jax.config, name)


def default_dir():
    """The cache directory this process should use, or None when disabled."""
    chosen = os.environ.get(ENV_VAR, "")
    if chosen.lower() == "off":
        return None
    if chosen:
        return pathlib.Path(chosen).expanduser()
    if paths.IN_CHECKOUT:
        return paths.REPO_DIR / ".jax_cache"
    return pathlib.Path.home() / ".cache" / "lehpa_mjx" / "jax"


def enable(directory=None):
    """Points JAX's persistent cache at `directory` (default: `default_dir()`); returns
    the directory in use, or None when disabled."""
    if _option("jax_compilation_cache_dir"):
        return pathlib.Path(_option("jax_compilation_cache_dir"))
    directory = directory or default_dir()
    if directory is None:
        return None
    directory.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(directory))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_TIME_S)
    return directory


# --- traced programs ----------------------------------------------------------------------
TRACED_SUBDIR = "traced"
_TRACED_FORMAT = 1  # of the files in traced/; a change makes every old file a miss
# Everything a traced program can embed, besides its key: the package's code and model files.
_FINGERPRINTED_SUFFIXES = (".py", ".xml", ".mot", ".csv", ".json")
_LIBRARIES = ("jax", "jaxlib", "mujoco", "mujoco-mjx", "flax", "optax")
logger = logging.getLogger(__name__)


class Traced(NamedTuple):
    """A program traced (or read back) and lowered for its arguments, not yet compiled."""

    lowered: Any  # jax.stages.Lowered: of fn on the arguments, or of a kept program on their leaves
    out_tree: Any  # the outputs' treedef where `lowered` takes and gives flat leaves, else None
    abstract_output: Any  # the outputs' pytree of jax.ShapeDtypeStruct

    def compile(self) -> Callable:
        """The compiled program, called as the function it was traced from."""
        compiled = self.lowered.compile()
        if self.out_tree is None:
            return compiled
        return lambda *args: jax.tree.unflatten(self.out_tree, compiled(*jax.tree.leaves(args)))


@functools.cache
def code_fingerprint() -> str:
    """sha256 of the package's source and model files and of the libraries' versions."""
    digest = hashlib.sha256()
    for root in (paths.PACKAGE_DIR, paths.MODELS_DIR):
        for path in sorted(root.rglob("*")):
            if path.is_file() and path.suffix in _FINGERPRINTED_SUFFIXES and "__pycache__" not in path.parts:
                digest.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes())
    digest.update(repr([_version(name) for name in _LIBRARIES]).encode())
    return digest.hexdigest()


def _version(distribution: str) -> str:
    try:
        return importlib.metadata.version(distribution)
    except importlib.metadata.PackageNotFoundError:  # e.g. a source build without metadata
        return "unknown"


def traced_dir() -> Optional[pathlib.Path]:
    """Where traced programs are kept: `traced/` of the compilation cache, None if it is off."""
    directory = _option("jax_compilation_cache_dir")
    on = directory and _option("jax_enable_compilation_cache")
    return pathlib.Path(directory) / TRACED_SUBDIR if on else None


def trace(fn, *args, name: str, key: Optional[str], donate: bool = False, platforms=None) -> Traced:
    """`fn` (a function of pytrees) traced and lowered for `args` (arrays or
    ShapeDtypeStructs, with their shardings), its traced program read from or kept in
    `traced_dir()`.

    `key` must name everything the trace depends on besides the package's code, the
    libraries and the arguments' shapes (configs, model fingerprints). With None, the
    cache off, or the key-reuse checker on (it checks while tracing), `fn` is traced as
    usual. `donate`: the arguments' buffers are donated to the call; `platforms`: those a
    kept program is exported for (jax.export's names; default: the default backend's),
    which must be the arguments' (("cpu",) for a host program beside an accelerator)."""
    leaves, in_tree = jax.tree.flatten(args)
    directory = traced_dir()
    if key is None or directory is None or _option("jax_debug_key_reuse"):
        lowered = jax.jit(fn, donate_argnums=tuple(range(len(args))) if donate else ()).lower(*args)
        abstract = jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype), lowered.out_info)
        return Traced(lowered, None, abstract)
    path = directory / f"{name}-{_signature_digest(key, leaves, in_tree)}.pkl"
    kept = _read(path)
    if kept is None:
        try:
            kept = _export(fn, leaves, in_tree, platforms)
        except Exception as err:  # not exportable (a host callback, ...): traced as usual
            logger.info("%s: not keeping its traced program (%s)", name, err)
            return trace(fn, *args, name=name, key=None, donate=donate)
        _write(path, *kept)
    exported, out_tree = kept
    try:
        lowered = jax.jit(exported.call, donate_argnums=tuple(range(len(leaves))) if donate else ()).lower(*leaves)
    except ValueError as err:  # e.g. exported for several devices, called without their mesh
        logger.info("%s: tracing it, its kept program does not apply here (%s)", name, err)
        return trace(fn, *args, name=name, key=None, donate=donate)
    abstract = jax.tree.unflatten(out_tree, [jax.ShapeDtypeStruct(a.shape, a.dtype) for a in exported.out_avals])
    return Traced(lowered, out_tree, abstract)


def computed(name: str, key: Optional[str], compute: Callable[[], tuple]) -> tuple:
    """`compute()`, a tuple of numpy arrays determined by `key`, the code and the backend,
    read from or kept in `traced_dir()` (as a traced program is; with None or the cache
    off, computed as usual). The evaluation's passive/oracle baseline: a warm start would
    otherwise run it again beside training, and wait for it before its first evaluation."""
    directory = traced_dir()
    if key is None or directory is None:
        return compute()
    path = directory / f"{name}-{_signature_digest(key, [], None)}.npz"
    if path.is_file():
        try:
            with np.load(path) as kept:
                return tuple(kept[f"arr_{i}"] for i in range(len(kept.files)))
        except Exception as err:  # a truncated or foreign file: compute again and replace it
            logger.warning("ignoring the unreadable kept result %s (%s)", path, err)
    result = tuple(np.asarray(a) for a in compute())
    buffer = io.BytesIO()
    np.savez(buffer, *result)
    _write_atomically(path, buffer.getvalue())
    return result


def _signature_digest(key: str, leaves, in_tree) -> str:
    backend = [(d.platform, d.device_kind) for d in jax.devices()]
    numerics = (_option("jax_default_matmul_precision"), _option("jax_enable_x64"))
    shapes = [(x.shape, str(x.dtype), repr(getattr(x, "sharding", None))) for x in leaves]
    text = repr((_TRACED_FORMAT, code_fingerprint(), key, str(in_tree), shapes, backend, numerics))
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def _export(fn, leaves, in_tree, platforms=None):
    """(jax.export.Exported of `fn` on flat leaves for `platforms`, the outputs' treedef)."""
    out_trees = []

    def flat(*xs):
        out_leaves, out_tree = jax.tree.flatten(fn(*jax.tree.unflatten(in_tree, xs)))
        out_trees.append(out_tree)
        return out_leaves

    exported = jax.export.export(jax.jit(flat), platforms=platforms)(*leaves)
    return exported, out_trees[0]


def _read(path: pathlib.Path):
    """(Exported, out treedef) of a kept file, or None (none, or one that cannot be read)."""
    if not path.is_file():
        return None
    try:
        with path.open("rb") as f:
            kept = pickle.load(f)
        return jax.export.deserialize(kept["exported"]), kept["out_tree"]
    except Exception as err:  # a truncated or foreign file: trace again and replace it
        logger.warning("ignoring the unreadable traced program %s (%s)", path, err)
        return None


def _write(path: pathlib.Path, exported, out_tree) -> None:
    _write_atomically(path, pickle.dumps({"exported": exported.serialize(), "out_tree": out_tree}))


def _write_atomically(path: pathlib.Path, data: bytes) -> None:
    """A concurrent reader sees the old file or the whole new one."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = path.with_name(f"{path.name}.{os.getpid()}.partial")
        partial.write_bytes(data)
        partial.replace(path)
    except OSError as err:  # a read-only cache: the run goes on, doing the work again next time
        logger.warning("could not keep %s (%s)", path, err)
