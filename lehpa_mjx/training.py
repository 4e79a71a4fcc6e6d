"""The one training loop, behind `make train` (lehpa_mjx.train) and lehpa_mjx.experiment.

PureJaxRL's shape: the TD3 state of every seed is vmapped into one jitted chunk
program (one seed is the N = 1 case), and the host only calls it, logs, evaluates
and checkpoints between chunks:
  * `TrainConfig` (sections env, td3, run, description) and `load_config`;
  * `train(env, td3_config, run_config, out_dir, evaluation=...)`: the host loop for any
    Brax-API env, to `run.total_env_steps` per seed or `run.time_budget_s` of wall clock,
    checkpointing (td3.checkpoint) and resuming exactly from a checkpoint;
  * `run(config, out_dir)`: `train` on the E2EDRL env with the paper's evaluation
    (lehpa_mjx.eval.selection), then the report and summary.json.
What out_dir receives (config, logs, curves, checkpoints, exports, report, timeline) and
what Ctrl-C does: docs/getting-started.md.
"""

import concurrent.futures
import dataclasses
import json
import math
import pathlib
import sys
import time
from typing import Any, Mapping, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
import tqdm
from jax.sharding import NamedSharding, PartitionSpec

from lehpa_mjx.infra import (
    background,
    cli,
    compile_cache,
    csv_log,
    config_util,
    jax_util,
    tensorboard_log,
    timeline as timeline_lib,
)
from lehpa_mjx import env as env_lib
from lehpa_mjx import td3 as td3_lib
from lehpa_mjx.sim import constants
from lehpa_mjx.td3 import checkpoint as checkpoint_lib

SECTIONS = ("env", "td3", "run", "description")


EVAL_ON = ("auto", "host", "device")  # RunConfig.eval_on


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """The host loop: how long, how often to evaluate and checkpoint, how many seeds."""

    total_env_steps: int = 200_000  # per seed, rounded up to whole chunks; 0 = no limit
    time_budget_s: float = 0.0  # > 0: stop after this much wall clock, compile included
    seeds: int = 1  # vmapped in one program; seed k starts from key td3.seed + k
    chunk_iterations: int = 50  # iterations (one step of every env) per jitted chunk
    checkpoint_every_chunks: int = 10  # 0 = no checkpoints
    max_checkpoints: int = 3
    eval_every_chunks: int = 0  # the paper's sweep every this many chunks (0 = by time only)
    eval_every_s: float = 0.0  # ... or once this much wall clock passed since the last one
    eval_cycles: int = constants.EVAL_CYCLES  # measured gait cycles per speed in the sweep
    # Where evaluations run: "host", the host's CPU, beside training (the speeds on threads
    # of their own, while the accelerator trains on); "device", the training device, between
    # chunks; "auto", "host" when training on an accelerator, else "device".
    eval_on: str = "auto"
    devices: int = 1  # the first `devices` devices of the backend share envs and replay data

    def __post_init__(self):
        nonneg_int = (int, lambda v: v >= 0, "an int >= 0")
        pos_int = (int, lambda v: v >= 1, "an int >= 1")
        nonneg = (float, lambda v: 0 <= v < math.inf, "a finite float >= 0")
        config_util.check_fields(
            self,
            {
                "total_env_steps": nonneg_int,
                "time_budget_s": nonneg,
                "seeds": pos_int,
                "chunk_iterations": pos_int,
                "checkpoint_every_chunks": nonneg_int,
                "max_checkpoints": pos_int,
                "eval_every_chunks": nonneg_int,
                "eval_every_s": nonneg,
                "eval_cycles": pos_int,
                "eval_on": (str, lambda v: v in EVAL_ON, f"one of {EVAL_ON}"),
                "devices": pos_int,
            },
        )
        if not self.total_env_steps and not self.time_budget_s:
            raise ValueError("RunConfig: set total_env_steps or time_budget_s (both 0 never stops)")

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> "RunConfig":
        return config_util.strict_from_dict(cls, values)


# Run sections saved before this loop existed (a resume reads the run's config.json):
# the mean-|HEI| rollout's settings are gone, the sweep's cycles renamed.
_DROPPED_RUN_KEYS = ("eval_envs", "eval_seed")
_RENAMED_RUN_KEYS = {"eval_sweep_cycles": "eval_cycles"}


def recorded_run_dict(values: Mapping[str, Any]) -> dict:
    """A recorded run section in today's keys."""
    out = {_RENAMED_RUN_KEYS.get(k, k): v for k, v in values.items() if k not in _DROPPED_RUN_KEYS}
    if out.get("eval_cycles") == 0:  # "no sweep" then; every evaluation is a sweep now
        del out["eval_cycles"]
    return out


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    env: env_lib.EnvConfig = env_lib.EnvConfig()
    td3: td3_lib.TD3Config = td3_lib.TD3Config()
    run: RunConfig = RunConfig()
    description: str = ""

    def __post_init__(self):
        scale = 1.0 if self.env.normalized_actions else constants.ACTION_SCALE_RAD
        if not math.isclose(self.td3.action_scale, scale, rel_tol=1e-6):
            raise ValueError(
                f"td3.action_scale ({self.td3.action_scale}) must be {scale} for "
                f"env.normalized_actions={self.env.normalized_actions}"
            )
        if self.env.scale_observations and self.td3.normalize_observations:
            raise ValueError(
                "env.scale_observations and td3.normalize_observations are both on: "
                "keep one normaliser (the learner's running one is the default)"
            )
        if not self.env.time_limit:
            raise ValueError("env.time_limit must be true for TD3 (the env owns the time limit)")
        if self.td3.data_shards % self.run.devices:
            raise ValueError(
                f"td3.data_shards ({self.td3.data_shards}) must be a multiple of run.devices "
                f"({self.run.devices}): envs and replay data are split over the devices"
            )

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> "TrainConfig":
        if not isinstance(values, Mapping):
            raise ValueError(f"a config must be a JSON object, got {type(values).__name__}")
        unknown = sorted(set(values) - set(SECTIONS))
        if unknown:
            raise ValueError(f"unknown config section(s) {unknown}; valid: {list(SECTIONS)}")
        description = values.get("description", "")
        if not isinstance(description, str):
            raise ValueError(f"config description must be a string, got {description!r}")
        return cls(
            env=env_lib.EnvConfig.from_dict(values.get("env", {})),
            td3=td3_lib.TD3Config.from_dict(values.get("td3", {})),
            run=RunConfig.from_dict(values.get("run", {})),
            description=description,
        )

    @classmethod
    def from_recorded(cls, values: Mapping[str, Any]) -> "TrainConfig":
        """A config saved with a run (config.json), whatever version of the code wrote it."""
        values = dict(values)
        values["env"] = env_lib.recorded_env_dict(values.get("env", {}))
        values["run"] = recorded_run_dict(values.get("run", {}))
        return cls.from_dict(values)

    def to_dict(self) -> dict:
        return {
            "description": self.description,
            "env": self.env.to_dict(),
            "td3": self.td3.to_dict(),
            "run": dataclasses.asdict(self.run),
        }

    def with_run(self, **changes) -> "TrainConfig":
        return dataclasses.replace(self, run=dataclasses.replace(self.run, **changes))


def on_gpu() -> bool:
    return jax.default_backend() in ("gpu", "cuda", "rocm")


def default_config_name() -> str:
    """best (experiments/results/best) on a GPU backend, cpu otherwise."""
    return "best" if on_gpu() else "cpu"


def load_config(name_or_json: str) -> tuple[str, TrainConfig]:
    """(name, config) from a name in experiments/configs, a JSON file path, or inline JSON."""
    text = name_or_json.strip()
    if text.startswith("{"):
        name, source = "custom", text
    else:
        path = pathlib.Path(text)
        if not path.suffix:
            path = constants.CONFIGS_DIR / f"{text}.json"
        if not path.is_file():
            known = sorted(p.stem for p in constants.CONFIGS_DIR.glob("*.json"))
            raise FileNotFoundError(f"config {name_or_json!r}: no file {path}; known names: {known}")
        name, source = path.stem, path.read_text()
    try:
        values = json.loads(source)
    except json.JSONDecodeError as err:
        raise ValueError(f"config {name_or_json!r} is not valid JSON: {err}") from err
    return name, TrainConfig.from_dict(values)


# --- the compiled programs ------------------------------------------------------------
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


def make_programs(env, config: td3_lib.TD3Config, run: RunConfig) -> Programs:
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


# --- the host loop ----------------------------------------------------------------------
LOG_COLUMNS = (
    "seed",
    "wall_clock_s",
    "env_steps",
    "iteration",
    "grad_updates",
    "steps_per_s",
    "episodes",
    "episode_return",
    "episode_length",
    "termination_rate",
    "reward_mean",
    "critic_loss",
    "actor_loss",
    "q_mean",
)


class Outcome(NamedTuple):
    state: Any  # the final TrainState (seeded), None where a chunk that Ctrl-C stopped held it
    stopped_by: str  # "budget" (env steps or time), "interrupted (Ctrl-C)" or the non-finite chunk
    wall_clock_s: float  # of the whole run, earlier sessions of a resumed one included
    env_steps: int  # per seed
    final_evaluations: Optional[list]  # the evaluation of `state`, if the run has an evaluation
    timeline: timeline_lib.Timeline  # when each stage happened (lehpa_mjx.infra.timeline)


class Clock:
    """Wall clock of a run: this session's plus what a resumed run had spent before."""

    def __init__(self, before_s: float = 0.0):
        self.start, self.before_s = time.perf_counter(), before_s

    def __call__(self) -> float:
        return self.before_s + time.perf_counter() - self.start


def _start(programs: Programs, checkpoints, evaluation, resume: bool, resume_step: Optional[int], timeline):
    """(state, host dict) of a fresh run, or of the checkpoint a resume continues from."""
    if resume and checkpoints is not None and (checkpoints.latest_step() is not None or resume_step is not None):
        abstract_selected = evaluation.abstract_selected(programs.abstract_state) if evaluation else None
        restored = checkpoint_lib.restore(
            checkpoints, programs.abstract_state, abstract_selected, resume_step, set_aside=True
        )
        if evaluation is not None:
            evaluation.restore(restored.host.get("evaluation", {}), restored.selected)
        tqdm.tqdm.write(
            f"resumed at env step {restored.step}: log rows up to that step kept, later ones (if any) dropped"
        )
        return restored.state, restored.host
    if resume_step is not None:
        raise FileNotFoundError("resume_step given, but the run has no checkpoints")
    if resume and evaluation is not None:  # nothing to resume: a fresh start after all
        evaluation.restore({}, None)
    initial = programs.compile_init()
    timeline.mark_when_done(initial, "init compiled and run")
    return initial.result(), {}


def _refuse_existing_checkpoints(out_dir: pathlib.Path) -> None:
    """A fresh run never starts over another run's checkpoints."""
    folder = out_dir / "checkpoints"
    if folder.is_dir() and any(p.name.isdigit() for p in folder.iterdir()):
        raise ValueError(f"{out_dir} has checkpoints: resume it or use a fresh directory")


def _checkpoint(checkpoints, state, clock: Clock, evaluation, chunks: int, num_envs: int) -> None:
    """A checkpoint of a finite, live state (not one donated to a chunk that Ctrl-C stopped)."""
    if checkpoints is None or not _live(state):
        return
    if not bool(jax.device_get(jax_util.all_finite((state.learner, state.normalizer)))):
        return
    if evaluation is not None:  # evaluations still running on the host belong in it
        evaluation.collect(wait=True)
    host = {"wall_clock_s": clock(), "chunks": chunks, "evaluation": evaluation.host_state() if evaluation else {}}
    selected = evaluation.selected_tree(state) if evaluation else None
    checkpoint_lib.save(checkpoints, int(np.asarray(state.iteration)[0]) * num_envs, state, host, selected)


def _log_chunk(log, scalars, bar, metrics, seconds: float, now: float, envs: int, iterations: int):
    """One log.csv row per seed, its TensorBoard scalars and the bar's postfix."""
    seeds = len(metrics["iteration"])
    env_steps = int(metrics["iteration"][0]) * envs
    rate = iterations * envs * seeds / seconds
    for k in range(seeds):
        row = {
            "seed": k,
            "wall_clock_s": round(now, 2),
            "env_steps": env_steps,
            "steps_per_s": rate,
            **{c: float(metrics[c][k]) for c in LOG_COLUMNS[3:] if c in metrics},
        }
        row["iteration"] = int(metrics["iteration"][k])
        log.write(row)
        scalars.write("train", row, env_steps, seed=k)
    ret, term = _mean_finite(metrics["episode_return"]), _mean_finite(metrics["termination_rate"])
    bar.set_postfix(ret=f"{ret:.3g}", term=f"{term:.2f}", sps=f"{rate:.0f}", refresh=False)
    if bar.disable:  # --no-progress: a plain line per chunk instead ("-" where no episode ended)
        shown = lambda v, f: format(v, f) if math.isfinite(v) else "-"
        tqdm.tqdm.write(
            f"[{now:7.1f} s] env steps {env_steps:>9d}/seed  return {shown(ret, '.2f')}  "
            f"termination {shown(term, '.2f')}  critic {shown(_mean_finite(metrics['critic_loss']), '.3g')}  "
            f"{rate:.0f} env steps/s"
        )
    return env_steps


def _mean_finite(values) -> float:
    """Mean over the seeds that finished episodes in the chunk (nan if none did)."""
    v = np.asarray(values, np.float64)
    return float(v[np.isfinite(v)].mean()) if np.isfinite(v).any() else math.nan


def _progress_bar(run: RunConfig, clock: Clock, env_steps: int, enabled: bool) -> tqdm.tqdm:
    """Over seconds where a time budget stops the run, else over env steps per seed."""
    if run.time_budget_s:
        return tqdm.tqdm(
            total=int(run.time_budget_s), initial=int(clock()), unit="s", disable=not enabled, dynamic_ncols=True
        )
    return tqdm.tqdm(total=run.total_env_steps, initial=env_steps, unit="step", disable=not enabled, dynamic_ncols=True)


def _done(run: RunConfig, clock: Clock, env_steps: int) -> bool:
    return bool(
        (run.total_env_steps and env_steps >= run.total_env_steps)
        or (run.time_budget_s and clock() >= run.time_budget_s)
    )


def train(
    env,
    config: td3_lib.TD3Config,
    run: RunConfig,
    out_dir,
    *,
    evaluation=None,
    resume: bool = False,
    resume_step: Optional[int] = None,
    progress: bool = True,
    on_chunk=None,
    timeline: Optional[timeline_lib.Timeline] = None,
) -> Outcome:
    """The host loop (module docstring) for any Brax-API env. `evaluation`: the periodic
    evaluation (lehpa_mjx.eval.selection.PaperEvaluation) or None; `on_chunk(env_steps)`
    after each chunk's log row (tests use it to interrupt). Outcome.timeline holds when each
    stage happened (`timeline`, where given, is the one to go on with)."""
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    checkpoints = (
        checkpoint_lib.manager(out_dir / "checkpoints", run.max_checkpoints) if run.checkpoint_every_chunks else None
    )
    timeline = timeline or timeline_lib.Timeline(startup=True)
    try:
        if not resume and checkpoints is not None:
            _refuse_existing_checkpoints(out_dir)
        clock = Clock()  # from the start: compiles, the baseline and a resume's restore count
        timeline.mark("run clock started")
        programs = make_programs(env, config, run)
        on_cpu = jax.default_backend() == "cpu"
        chunk = programs.compile_chunk(run.chunk_iterations)
        compiled_chunk = chunk.compiled
        timeline.mark_when_done(chunk.traced, "training chunk traced")
        timeline.mark_when_done(compiled_chunk, "training chunk compiled")
        if evaluation is not None:
            # On the CPU the sweeps compile after the chunk: beside it they compete for the
            # same cores and Python's lock, and delay training. An accelerator's host has
            # cores to spare, and there the first evaluation waits on the slowest program
            # instead: the evaluation sweep starts once the chunk is traced (its tracing
            # would hold up the chunk's), and the baseline at once (it runs on the device
            # while the chunk compiles). On the host's CPU (eval_on "host") the baseline
            # compiles once the chunk has, since beside it it slowed the chunk's compile;
            # training need not wait for it there. Measurements: docs/performance.md and
            # docs/history.md (the start of a run).
            after = compiled_chunk if on_cpu else chunk.traced
            baseline_after = compiled_chunk if on_cpu or evaluation.on_host else None
            started = evaluation.compile(programs.abstract_state, resume, after=after, baseline_after=baseline_after)
            for what, future in started.items():
                timeline.mark_when_done(future, what)
        # The TensorBoard writer comes in the background, after the chunk's trace (which
        # holds the interpreter's lock): the first chunks do not wait for it.
        scalars = tensorboard_log.ScalarLog(out_dir, after=chunk.traced)
        timeline.mark_when_done(scalars.ready, "TensorBoard writer ready")
        print(
            "compiling the training step"
            + (", the evaluation sweep and the passive/oracle sweep" if evaluation else "")
            + "...",
            flush=True,
        )
        state, host = _start(programs, checkpoints, evaluation, resume, resume_step, timeline)
        clock.before_s = host.get("wall_clock_s", 0.0)
        if evaluation is not None and not on_cpu and not evaluation.on_host:
            # Training waits for the passive/oracle baseline, which the first evaluation needs:
            # beside the chunks on the same device stream each of its loop iterations waits
            # behind theirs (docs/history.md, 2026-12-21). On the host's CPU it runs beside them.
            evaluation.wait_for_baseline()
        return _loop(
            compiled_chunk,
            state,
            host,
            clock,
            config,
            run,
            out_dir,
            (checkpoints, scalars),
            evaluation,
            progress,
            on_chunk,
            timeline,
        )
    except BaseException as err:  # a stop before the results: the timeline says how far it got
        timeline.mark(f"stopped ({type(err).__name__})")
        timeline.write(out_dir / "timeline.json")
        raise
    finally:
        if checkpoints is not None:
            checkpoints.close()


@dataclasses.dataclass
class _Session:
    """What the host loop carries from chunk to chunk."""

    state: Any  # the seeded TrainState (deleted while a chunk holds it: donated)
    chunks: int  # chunks of the whole run, resumed or not (the checkpoint cadence)
    env_steps: int  # per seed
    trained: bool  # a chunk has run (or the run resumed): Ctrl-C now saves and evaluates
    timeline: timeline_lib.Timeline


def _live(state) -> bool:
    return state is not None and not any(x.is_deleted() for x in jax.tree.leaves(state))


def _loop(compiled_chunk, state, host, clock, config, run, out_dir, writers, evaluation, progress, on_chunk, timeline):
    """The chunks, then the final evaluation and checkpoint; returns the Outcome.
    `writers`: the checkpoint manager (or None) and the ScalarLog."""
    checkpoints, scalars = writers
    # A fresh run starts at 0: reading its state's counter would wait for the init's run.
    iteration = int(np.asarray(state.iteration)[0]) if host else 0
    session = _Session(
        state,
        host.get("chunks", iteration // run.chunk_iterations),
        iteration * config.num_envs,
        trained=bool(host),
        timeline=timeline,
    )
    kept = session.env_steps if host else None  # a resume keeps the log up to its checkpoint
    # One TensorBoard writer for the log and the curve: two in one folder may pick the same
    # event file name (its time in seconds) and overwrite each other.
    log = csv_log.CsvLog(out_dir / "log.csv", LOG_COLUMNS, kept)
    if evaluation is not None:
        evaluation.open_log(out_dir, clock, kept, scalars, timeline)
    bar = _progress_bar(run, clock, session.env_steps, progress)
    save = lambda: _checkpoint(checkpoints, session.state, clock, evaluation, session.chunks, config.num_envs)
    try:
        stopped_by = _chunks(
            session, compiled_chunk, config, run, clock, (log, scalars, bar), save, evaluation, checkpoints, on_chunk
        )
    except KeyboardInterrupt:
        if not session.trained:  # still compiling the first chunk: nothing trained
            raise
        stopped_by = "interrupted (Ctrl-C)"
        save()  # before the evaluation, which a second Ctrl-C may stop
        where = f"; checkpoint {checkpoints.latest_step()}" if checkpoints is not None else ""
        tqdm.tqdm.write(f"interrupted{where}: evaluating and writing what there is")
    finally:
        bar.close()
        log.close()
    final = session.state if _live(session.state) and not stopped_by.startswith("non-finite") else None
    final_evaluations = None
    if evaluation is not None:
        try:
            evaluation.collect(wait=True)  # those still running on the host
            if final is not None:
                final_evaluations = evaluation.evaluate(final, session.env_steps, "final evaluation")
        except KeyboardInterrupt:
            stopped_by = "interrupted (Ctrl-C)"
    scalars.close()
    if stopped_by == "budget":
        save()  # after the final evaluation, so that its selection is in the checkpoint
    return Outcome(final, stopped_by, clock(), session.env_steps, final_evaluations, timeline)


def _chunks(session, compiled_chunk, config, run, clock, logs, save, evaluation, checkpoints, on_chunk) -> str:
    """Runs chunks until the budget is spent; returns why it stopped."""
    log, scalars, bar = logs
    while not _done(run, clock, session.env_steps):
        if not session.trained:  # the loop is set up; the first chunk (or its compile) is next
            session.timeline.mark("host loop ready")
        t0 = time.perf_counter()
        session.state, metrics = compiled_chunk.result()(session.state)
        if not session.trained:  # dispatched: what is left is the device's run of it
            session.timeline.mark("first training chunk dispatched")
        metrics = jax.device_get(metrics)
        if not session.trained:
            session.timeline.mark("first training chunk done", env_steps=int(metrics["iteration"][0]) * config.num_envs)
            if evaluation is not None:
                evaluation.training_began(clock())
        session.trained = True
        if np.any(metrics["nonfinite"]):
            last = checkpoints.latest_step() if checkpoints is not None else None
            stopped_by = (
                f"non-finite parameters or metrics in seed(s) "
                f"{np.flatnonzero(metrics['nonfinite']).tolist()} in the chunk ending at env "
                f"step {int(metrics['iteration'][0]) * config.num_envs} (last good checkpoint: {last})"
            )
            tqdm.tqdm.write(f"error: {stopped_by}")
            return stopped_by
        session.chunks += 1
        session.env_steps = _log_chunk(
            log, scalars, bar, metrics, time.perf_counter() - t0, clock(), config.num_envs, run.chunk_iterations
        )
        bar.update((int(clock()) if run.time_budget_s else session.env_steps) - bar.n)
        if on_chunk is not None:
            on_chunk(session.env_steps)
        if evaluation is not None:
            evaluation.collect()
            if evaluation.due(session.chunks, clock(), run):
                evaluation.start(session.state, session.env_steps)
        if run.checkpoint_every_chunks and session.chunks % run.checkpoint_every_chunks == 0:
            save()
    return "budget"


# --- the E2EDRL run with the paper's evaluation -------------------------------------------
def run(
    config: TrainConfig,
    out_dir,
    *,
    name: str = "custom",
    resume: bool = False,
    resume_step: Optional[int] = None,
    progress: bool = True,
    command: Optional[str] = None,
) -> dict:
    """Trains `config` on the E2EDRL env and writes out_dir (module docstring); returns
    summary.json's dict."""
    from lehpa_mjx.eval import selection  # the sweep's stack: only where a run evaluates

    out_dir = pathlib.Path(out_dir)
    if not resume:  # before anything is written: a run's config.json stays its own
        _refuse_existing_checkpoints(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    _write_config(out_dir / "config.json", config, resume)
    if not resume or not (out_dir / "command.txt").exists():
        (out_dir / "command.txt").write_text((command or " ".join(sys.argv)) + "\n")
    timeline = timeline_lib.Timeline(startup=True)
    env = env_lib.ExoEnv(config.env)
    evaluation = selection.PaperEvaluation(env, config, name)
    timeline.mark("environment built")
    outcome = train(
        env,
        config.td3,
        config.run,
        out_dir,
        evaluation=evaluation,
        resume=resume,
        resume_step=resume_step,
        progress=progress,
        timeline=timeline,
    )
    with cli.interrupt_deferred("writing the results"):  # a Ctrl-C now would lose the run
        summary = evaluation.finish(out_dir, outcome)
        outcome.timeline.mark("results written")
        outcome.timeline.write(out_dir / "timeline.json")
    return summary


def _write_config(path: pathlib.Path, config: TrainConfig, resume: bool) -> None:
    """config.json; a resume must continue with the config it was saved with (but its length)."""
    if resume and path.exists():
        saved = TrainConfig.from_recorded(json.loads(path.read_text()))
        length = dict(total_env_steps=config.run.total_env_steps, time_budget_s=config.run.time_budget_s)
        if saved.with_run(**length) != config:
            raise ValueError(f"resume with a config different from {path}")
    path.write_text(json.dumps(config.to_dict(), indent=2) + "\n")
