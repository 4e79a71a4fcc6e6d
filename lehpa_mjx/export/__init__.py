"""Policy export: the trained actor and its observation normaliser, out of the training stack.

An export is policy.bin (every parameter, flat float32), policy.json (the manifest),
policy.jax and the deployment kit (lehpa_mjx.deploy); formats and readers: docs/exports.md.
The modules: source (where the parameters are), flatten (policy.bin's tensors), manifest
(policy.json), jax_file (policy.jax, and policy.bin in jnp), write (`export`,
`export_params`), rewrite (`regenerate`, `rehash`), latency (`bench_latency`), and
__main__ (`python -m lehpa_mjx.export`). Each name below loads its module on first use, so
that the command sets its process up (lehpa_mjx.infra.runtime) before jax loads.
"""

import importlib
from typing import Any

# The package's API by the module that holds it (the package's own modules import those
# modules, which the type checker sees; the API's names are typed Any to it).
_API = {
    "source": ("PolicySource", "find_config", "learner_config", "read_policy_params", "resolve_source"),
    "flatten": ("BIN_ORDER", "NO_CLIP", "PolicyLayout", "flatten_policy", "policy_layout"),
    "manifest": ("POLICY_FIELDS", "build_manifest", "fields_env", "subject_record"),
    "jax_file": ("DEFAULT_PLATFORMS", "JAX_NAME", "JaxPolicy", "load_jax", "load_jnp", "serialize_jax"),
    "write": ("export", "export_params"),
    "rewrite": ("regenerate", "rehash"),
    "latency": ("bench_latency", "cpu_name", "cpu_slug", "write_latency_result"),
    "__main__": ("main",),
    # The numpy reader's, as this module has always offered them.
    "lehpa_mjx.policy_numpy": ("BIN_NAME", "FORMAT_VERSION", "MANIFEST_NAME", "PolicyFileError", "load_flat"),
}
_HOME = {name: module for module, names in _API.items() for name in names}
__all__ = sorted(_HOME)


def __getattr__(name: str) -> Any:
    """A name of the API (PEP 562), from its module, imported now."""
    if name not in _HOME:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    module = _HOME[name]
    value = getattr(importlib.import_module(module if "." in module else f"{__name__}.{module}"), name)
    globals()[name] = value  # the next lookup is a plain attribute
    return value


def __dir__() -> list:
    return sorted(set(globals()) | set(__all__))
