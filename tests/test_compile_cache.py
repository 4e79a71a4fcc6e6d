"""lehpa_mjx.infra.compile_cache's traced programs: kept under their key and read back instead
of tracing, never for a key they were not traced for, and a bad file is traced again."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lehpa_mjx.infra import compile_cache
from lehpa_mjx import env as env_lib
from lehpa_mjx.sim import physics, randomize

# test_physics and test_validate turn the checker on globally when imported, and with it
# on nothing is kept (compile_cache.trace): these tests start from the default, off.
pytestmark = pytest.mark.usefixtures("no_key_reuse_checks")


@pytest.fixture
def traced_dir(tmp_path, monkeypatch):
    folder = tmp_path / "traced"
    monkeypatch.setattr(compile_cache, "traced_dir", lambda: folder)
    return folder


class Counted:
    """x -> {"y": x * w + 1} with a count of its traces."""

    def __init__(self):
        self.traces = 0

    def __call__(self, x, w):
        self.traces += 1
        return {"y": x * w + 1.0}


ARGS = (jnp.arange(3.0), jnp.float32(2.0))


def test_a_kept_program_is_read_back_not_traced(traced_dir):
    fn = Counted()
    first = compile_cache.trace(fn, *ARGS, name="affine", key="k")
    assert fn.traces == 1 and [p.name.split("-")[0] for p in traced_dir.iterdir()] == ["affine"]
    again = compile_cache.trace(fn, *ARGS, name="affine", key="k")
    assert fn.traces == 1  # read back
    assert again.abstract_output == {"y": jax.ShapeDtypeStruct((3,), jnp.float32)}
    np.testing.assert_array_equal(again.compile()(*ARGS)["y"], [1.0, 3.0, 5.0])
    np.testing.assert_array_equal(first.compile()(*ARGS)["y"], [1.0, 3.0, 5.0])
    compile_cache.trace(fn, *ARGS, name="affine", key="another config")
    compile_cache.trace(fn, jnp.arange(4.0), ARGS[1], name="affine", key="k")  # another shape
    assert fn.traces == 3 and len(list(traced_dir.iterdir())) == 3


def test_nothing_kept_without_a_key_or_with_the_key_reuse_checker(traced_dir):
    fn = Counted()
    compile_cache.trace(fn, *ARGS, name="affine", key=None)
    with jax.debug_key_reuse(True):  # it checks while tracing: always trace
        compile_cache.trace(fn, *ARGS, name="affine", key="k")
    assert fn.traces == 2 and not traced_dir.exists()


def test_an_unreadable_file_is_traced_again_and_replaced(traced_dir, caplog):
    fn = Counted()
    compile_cache.trace(fn, *ARGS, name="affine", key="k")
    (path,) = traced_dir.iterdir()
    path.write_bytes(path.read_bytes()[:100])  # truncated
    out = compile_cache.trace(fn, *ARGS, name="affine", key="k").compile()(*ARGS)
    assert fn.traces == 2 and "ignoring the unreadable traced program" in caplog.text
    np.testing.assert_array_equal(out["y"], [1.0, 3.0, 5.0])
    compile_cache.trace(fn, *ARGS, name="affine", key="k")
    assert fn.traces == 2  # the replacement reads back


def test_a_kept_result_is_read_back_and_a_bad_one_computed_again(traced_dir, caplog):
    calls = []
    compute = lambda: calls.append(1) or (np.arange(3.0), np.array([True, False]))
    first = compile_cache.computed("baseline", "k", compute)
    again = compile_cache.computed("baseline", "k", compute)
    assert len(calls) == 1 and [a.tolist() for a in again] == [[0.0, 1.0, 2.0], [True, False]]
    assert again[1].dtype == bool and all(np.array_equal(a, b) for a, b in zip(first, again))
    compile_cache.computed("baseline", "another config", compute)
    compile_cache.computed("baseline", None, compute)  # not kept
    assert len(calls) == 3 and len(list(traced_dir.iterdir())) == 2
    for path in traced_dir.iterdir():
        path.write_bytes(b"truncated")
    assert [a.tolist() for a in compile_cache.computed("baseline", "k", compute)][0] == [0.0, 1.0, 2.0]
    assert len(calls) == 4 and "unreadable kept result" in caplog.text


def test_donated_arguments_are_donated(traced_dir):
    for _ in range(2):  # traced, then read back
        x = jnp.arange(3.0) + 0.0
        out = compile_cache.trace(lambda v: v * 2.0, x, name="double", key="k", donate=True).compile()(x)
        np.testing.assert_array_equal(out, [0.0, 2.0, 4.0])
        assert x.is_deleted()


def test_env_program_key_names_config_and_model():
    """Two envs of one config share a key; another config, a varied model or a given
    wearer pool (host arrays) do not."""
    config = env_lib.EnvConfig()
    key = env_lib.ExoEnv(config).program_key()
    assert key == env_lib.ExoEnv(config).program_key()
    assert key != env_lib.ExoEnv(env_lib.EnvConfig(horizon_s=4.0)).program_key()
    model = physics.CoupledModel()
    varied = model.varied(actuator_strength=np.full(4, 0.9, np.float32))
    assert env_lib.ExoEnv(config, model).program_key() == key
    assert env_lib.ExoEnv(config, varied).program_key() != key
    randomized = env_lib.EnvConfig(randomization=randomize.RandomizationConfig(wearer_pool_size=1))
    pool = randomize.WearerPool([physics.model_lib.Wearer()])
    assert env_lib.ExoEnv(randomized, wearer_pool=pool).program_key() is None


class _Stop(Exception):
    pass


def test_a_policy_sweep_is_keyed_by_its_export_manifest(monkeypatch):
    """eval keys a policy's sweep by the hash of its whole manifest; run_sweep keeps a
    policy's traced sweep only under such a key (no compile here: the first trace stops it)."""
    from lehpa_mjx.eval import policies, protocol
    from lehpa_mjx.sim import constants

    best = policies.load_policy(str(constants.RESULTS_DIR / "best"))[1]["manifest_sha256"]
    assert best == policies.load_policy(str(constants.RESULTS_DIR / "best"))[1]["manifest_sha256"]
    assert best != policies.load_policy(str(constants.RESULTS_DIR / "robust"))[1]["manifest_sha256"]
    keys = []

    def first_trace(fn, *args, name, key, donate=False):
        keys.append(key)
        raise _Stop

    monkeypatch.setattr(compile_cache, "trace", first_trace)
    policy = lambda obs: jnp.zeros(4)
    for policy_key in (None, best):
        with pytest.raises(_Stop):
            protocol.run_sweep(policy, cycles=1, policy_key=policy_key)
    with pytest.raises(_Stop):
        protocol.run_sweep(None, cycles=1)
    assert keys[0] is None and best in keys[1] and keys[2] is not None and best not in keys[2]
