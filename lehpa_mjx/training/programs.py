"""The seed-vmapped TD3 programs of a run (PureJaxRL's shape: one seed is the N = 1 case):
jit(vmap(init)) and jit(vmap(chunk)), envs and replay data split over the run's devices,
traced and compiled in the background, their traced programs kept where the env has a
`program_key()` (lehpa_mjx.infra.compile_cache)."""

import concurrent.futures
from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp
from jax.sharding import NamedSharding, PartitionSpec

from lehpa_mjx import td3 as td3_lib
from lehpa_mjx.infra import background, compile_cache
from lehpa_mjx.training import config as config_lib


class Programs(NamedTuple):
    """The seed-vmapped TD3 programs of one run, compiling in the background."""

    chunk: Any  # jit: (state, iterations) -> (state, metrics (seeds,)); donates state
    abstract_state: Any  # shapes and shardings of the seeded state (what orbax restores onto)
    keys: jax.Array  # (seeds,) one key per seed
    traced_init: compile_cache.Traced  # jit(vmap(init)) traced for `keys`: -> seeded TrainState
    cache_key: Optional[str]  # of the traced programs (compile_cache.trace); None: not kept

    def compile_init(self):
        """A future of the seeded initial TrainState (compiled and run in the background)."""
        return background.in_background(lambda: self.traced_init.compile()(self.keys))

    def compile_chunk(self, iterations: int) -> "ChunkCompile":
        """The chunk for `iterations`, a function of the state, traced then compiled in the
        background: futures of each stage."""
        key = None if self.cache_key is None else f"{self.cache_key} iterations={iterations}"
        traced: concurrent.futures.Future = concurrent.futures.Future()

        def compile_():
            chunk = lambda state: self.chunk(state, iterations)
            try:
                program = compile_cache.trace(chunk, self.abstract_state, name="chunk", key=key, donate=True)
            except BaseException as err:
                traced.set_exception(err)
                raise
            traced.set_result(None)
            return program.compile()

        return ChunkCompile(traced, background.in_background(compile_))


class ChunkCompile(NamedTuple):
    """Futures of the training chunk's trace (Python, holding the interpreter's lock) and of
    its compile (XLA, which lets other threads run)."""

    traced: concurrent.futures.Future  # of None
    compiled: concurrent.futures.Future  # of the compiled chunk, a function of the state


def _seeded(sharding: NamedSharding) -> NamedSharding:
    """The same sharding with an unsharded leading seed axis."""
    return NamedSharding(sharding.mesh, PartitionSpec(None, *sharding.spec))


def over_seeds(fn, seeds: int, in_axes=0):
    """`fn` vmapped over a leading seed axis of its arguments (those `in_axes` maps) and
    results. One seed is the same program unbatched, its axis dropped and added back: vmap's
    batching re-traces every scan body, and turns the learner's lax.conds (warm-up, delayed
    actor update, resets) into selects that compute both branches (docs/performance.md,
    The start of a run)."""
    if seeds > 1:
        return jax.vmap(fn, in_axes=in_axes)

    def one_seed(*args):
        mapped = in_axes if isinstance(in_axes, tuple) else (in_axes,) * len(args)
        inner = [jax.tree.map(lambda x: x[0], a) if ax == 0 else a for a, ax in zip(args, mapped, strict=True)]
        return jax.tree.map(lambda x: x[None], fn(*inner))

    return one_seed


def make_programs(env, config: td3_lib.TD3Config, run: config_lib.RunConfig) -> Programs:
    """jit(vmap(init)) and jit(vmap(chunk)) over the seeds (`over_seeds`), envs and replay
    data split over `run.devices` devices (td3.make_train); their traced programs are kept
    where `env` has a `program_key()` (lehpa_mjx.infra.compile_cache)."""
    mesh = td3_lib.make_mesh(run.devices)
    learner = td3_lib.make_train(env, config, mesh)
    keys = jax.vmap(jax.random.key)(config.seed + jnp.arange(run.seeds))
    sharding = jax.tree.map(_seeded, learner.state_sharding)
    replicated = NamedSharding(mesh, PartitionSpec())
    init = jax.jit(over_seeds(learner.init_fn, run.seeds), out_shardings=sharding)
    chunk = jax.jit(
        over_seeds(learner.chunk_fn, run.seeds, in_axes=(0, None)),
        static_argnums=1,
        donate_argnums=0,
        in_shardings=(sharding,),
        out_shardings=(sharding, replicated),
    )
    # Kept traced programs are single-device ones: an exported program of several devices
    # must be called under their mesh, which this loop does not set up.
    env_key = env.program_key() if hasattr(env, "program_key") and run.devices == 1 else None
    cache_key = None if env_key is None else repr((env_key, config, run.seeds))
    traced_init = compile_cache.trace(init, keys, name="init", key=cache_key)
    abstract = jax.tree.map(
        lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), traced_init.abstract_output, sharding
    )
    return Programs(chunk, abstract, keys, traced_init, cache_key)


def policy_params(state) -> dict:
    """What an evaluation evaluates and a run exports of a TrainState: the actor's parameters
    and the observation normaliser (the same tree of ShapeDtypeStructs for an abstract state)."""
    return {"actor": state.learner.actor_params, "normalizer": state.normalizer}
