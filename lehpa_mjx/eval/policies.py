"""The controller a `--policy` argument names: passive and oracle (the env's built-in
policies), a training run or checkpoint (exported first, as for deployment) or an
exported directory, read back as a jnp function of the observation."""

import pathlib
import tempfile

from lehpa_mjx import env as env_lib, policy_numpy
from lehpa_mjx.export import jax_file, write
from lehpa_mjx.sim import subject as subject_lib

BUILTIN = ("passive", "oracle")


def resolve(spec: str):
    """(policy_fn or None for a built-in, identity dict, the env config dict it was trained
    with: {} for a built-in) of a policy argument."""
    if spec in BUILTIN:
        return None, {"kind": spec}, {}
    return load_policy(spec)


def load_policy(spec: str):
    """(policy_fn obs -> action in jnp, identity dict, env config dict) for a policy argument."""
    path = pathlib.Path(spec)
    if not path.exists():
        raise FileNotFoundError(
            f"--policy {spec!r}: no such file or directory "
            f"(expected 'passive', 'oracle', a run/checkpoint dir or an exported dir)"
        )
    if (path / policy_numpy.MANIFEST_NAME).exists():
        fn, manifest = jax_file.load_jnp(path)
        kind = "exported"
    else:
        # A training run or checkpoint: export it first (same code path as deployment);
        # the tensors are in memory once loaded, so the export is removed at once.
        with tempfile.TemporaryDirectory(prefix="lehpa_eval_") as tmp:
            write.export(path, pathlib.Path(tmp))
            fn, manifest = jax_file.load_jnp(tmp)
        kind = "training run"
    identity = {"kind": kind, "path": str(path.resolve()), "sha256": manifest["sha256"]}
    # The whole manifest (the parameters' hash, layers, normaliser, mirror, scale) names the
    # policy's traced sweep (protocol.run_sweep's policy_key), hashed as its fields are.
    identity["manifest_sha256"] = policy_numpy.field_sha256(manifest)
    training = manifest.get("training_config") or {}
    return fn, identity, env_lib.recorded_env_dict(training.get("env", {}))


def subject_note(walker, trained_on: str, env_dict: dict, builtin: bool) -> str:
    """'' where the policy walks a subject it was trained on, else a sentence saying not."""
    if builtin:
        return ""
    pool = tuple((env_dict.get("randomization") or {}).get("subjects") or ())
    names = {subject_lib.DEFAULT_NAME if s in ("", subject_lib.DEFAULT_NAME) else pathlib.Path(s).name for s in pool}
    trained_name = (
        subject_lib.DEFAULT_NAME if trained_on in ("", subject_lib.DEFAULT_NAME) else pathlib.Path(trained_on).name
    )
    if walker.name == trained_name or walker.name in names:
        return ""
    seen = f"{trained_name}" + (f" and the pool {sorted(names)}" if names else "")
    return f"Evaluated on subject {walker.name}, which the policy was not trained on (trained on {seen})."
