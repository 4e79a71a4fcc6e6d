"""The one host loop (`train`) for any Brax-API env: it calls the seed-vmapped chunk
(lehpa_mjx.training.programs), logs each chunk (log.csv, TensorBoard), hands the state to
the evaluation during training (an `Evaluator`) and checkpoints (td3.checkpoint), to
`run.total_env_steps` per seed or `run.time_budget_s` of wall clock; a resume continues
exactly from a checkpoint. What Ctrl-C does: docs/getting-started.md.
"""

import concurrent.futures
import dataclasses
import math
import pathlib
import time
from typing import Any, Callable, Mapping, NamedTuple, Optional, Protocol

import jax
import numpy as np
import tqdm

from lehpa_mjx import td3 as td3_lib
from lehpa_mjx.infra import csv_log, jax_util, tensorboard_log, timeline as timeline_lib
from lehpa_mjx.td3 import checkpoint as checkpoint_lib
from lehpa_mjx.training import config as config_lib, programs as programs_lib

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


class Evaluator(Protocol):
    """The evaluation during training, as the loop sees it (Brax's acting.Evaluator, with
    what a loop needs that resumes, checkpoints and lets evaluations run beside training).
    lehpa_mjx.training.evaluation.PaperEvaluation is the paper's."""

    def compile(
        self, abstract_state, resume: bool, chunk: programs_lib.ChunkCompile
    ) -> Mapping[str, concurrent.futures.Future]:
        """Starts compiling its programs, ordered against the training chunk's trace and
        compile; returns their futures by what they do (marked on the timeline)."""
        ...

    def restore(self, host: Mapping[str, Any], selected) -> None:
        """Its state from a checkpoint (`checkpoint`'s), or ({}, None) where a resume found none."""
        ...

    def open(self, out_dir: pathlib.Path, clock: Callable[[], float], keep_until_env_steps, scalars, timeline) -> None:
        """The run's logs open (kept up to a resume's env step): training starts."""
        ...

    def training_began(self, wall: float) -> None:
        """The first chunk is done, at run clock `wall`."""
        ...

    def after_chunk(self, state, chunks: int, env_steps: int) -> None:
        """After each chunk's log row: records what has finished and evaluates if due."""
        ...

    def checkpoint(self, state) -> tuple[dict, Any]:
        """(JSON-able host state, a tree of policy parameters) for a checkpoint of `state`."""
        ...

    def evaluate(self, state, env_steps: int, what: str) -> Optional[list]:
        """Waits for the evaluations still running, then evaluates `state` (None: none)."""
        ...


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


@dataclasses.dataclass
class LoopState:
    """What the host loop carries from chunk to chunk, and what it works with."""

    state: Any  # the seeded TrainState (deleted while a chunk holds it: donated)
    chunks: int  # chunks of the whole run, resumed or not (the checkpoint cadence)
    env_steps: int  # per seed
    trained: bool  # a chunk has run (or the run resumed): Ctrl-C now saves and evaluates
    compiled_chunk: concurrent.futures.Future  # of the chunk, a function of the state
    clock: Clock
    config: td3_lib.TD3Config
    run: config_lib.RunConfig
    checkpoints: Any  # the orbax CheckpointManager, or None
    evaluation: Optional[Evaluator]
    timeline: timeline_lib.Timeline
    on_chunk: Optional[Callable[[int], None]]


def _start(programs: programs_lib.Programs, checkpoints, evaluation, resume: bool, resume_step, timeline):
    """(state, host dict) of a fresh run, or of the checkpoint a resume continues from."""
    if resume and checkpoints is not None and (checkpoints.latest_step() is not None or resume_step is not None):
        abstract_selected = programs_lib.policy_params(programs.abstract_state) if evaluation else None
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


def refuse_existing_checkpoints(out_dir: pathlib.Path) -> None:
    """A fresh run never starts over another run's checkpoints."""
    folder = out_dir / "checkpoints"
    if folder.is_dir() and any(p.name.isdigit() for p in folder.iterdir()):
        raise ValueError(f"{out_dir} has checkpoints: resume it or use a fresh directory")


def _checkpoint(loop: LoopState) -> None:
    """A checkpoint of a finite, live state (not one donated to a chunk that Ctrl-C stopped)."""
    state = loop.state
    if loop.checkpoints is None or not _live(state):
        return
    if not bool(jax.device_get(jax_util.all_finite((state.learner, state.normalizer)))):
        return
    evaluation_host, selected = loop.evaluation.checkpoint(state) if loop.evaluation is not None else ({}, None)
    host = {"wall_clock_s": loop.clock(), "chunks": loop.chunks, "evaluation": evaluation_host}
    checkpoint_lib.save(
        loop.checkpoints, int(np.asarray(state.iteration)[0]) * loop.config.num_envs, state, host, selected
    )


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


def _progress_bar(run: config_lib.RunConfig, clock: Clock, env_steps: int, enabled: bool) -> tqdm.tqdm:
    """Over seconds where a time budget stops the run, else over env steps per seed."""
    if run.time_budget_s:
        return tqdm.tqdm(
            total=int(run.time_budget_s), initial=int(clock()), unit="s", disable=not enabled, dynamic_ncols=True
        )
    return tqdm.tqdm(total=run.total_env_steps, initial=env_steps, unit="step", disable=not enabled, dynamic_ncols=True)


def _done(loop: LoopState) -> bool:
    run = loop.run
    return bool(
        (run.total_env_steps and loop.env_steps >= run.total_env_steps)
        or (run.time_budget_s and loop.clock() >= run.time_budget_s)
    )


def train(
    env,
    config: td3_lib.TD3Config,
    run: config_lib.RunConfig,
    out_dir,
    *,
    evaluation: Optional[Evaluator] = None,
    resume: bool = False,
    resume_step: Optional[int] = None,
    progress: bool = True,
    on_chunk: Optional[Callable[[int], None]] = None,
    timeline: Optional[timeline_lib.Timeline] = None,
) -> Outcome:
    """The host loop (module docstring) for any Brax-API env. `evaluation`: the periodic
    evaluation (an Evaluator) or None; `on_chunk(env_steps)` after each chunk's log row
    (tests use it to interrupt). Outcome.timeline holds when each stage happened
    (`timeline`, where given, is the one to go on with)."""
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    checkpoints = (
        checkpoint_lib.manager(out_dir / "checkpoints", run.max_checkpoints) if run.checkpoint_every_chunks else None
    )
    timeline = timeline or timeline_lib.Timeline(startup=True)
    try:
        if not resume and checkpoints is not None:
            refuse_existing_checkpoints(out_dir)
        clock = Clock()  # from the start: compiles, the baseline and a resume's restore count
        timeline.mark("run clock started")
        programs = programs_lib.make_programs(env, config, run)
        chunk = programs.compile_chunk(run.chunk_iterations)
        timeline.mark_when_done(chunk.traced, "training chunk traced")
        timeline.mark_when_done(chunk.compiled, "training chunk compiled")
        if evaluation is not None:
            started = evaluation.compile(programs.abstract_state, resume, chunk)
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
        # A fresh run starts at 0: reading its state's counter would wait for the init's run.
        iteration = int(np.asarray(state.iteration)[0]) if host else 0
        loop = LoopState(
            state=state,
            chunks=host.get("chunks", iteration // run.chunk_iterations),
            env_steps=iteration * config.num_envs,
            trained=bool(host),
            compiled_chunk=chunk.compiled,
            clock=clock,
            config=config,
            run=run,
            checkpoints=checkpoints,
            evaluation=evaluation,
            timeline=timeline,
            on_chunk=on_chunk,
        )
        return _loop(loop, out_dir, scalars, progress, resumed=bool(host))
    except BaseException as err:  # a stop before the results: the timeline says how far it got
        timeline.mark(f"stopped ({type(err).__name__})")
        timeline.write(out_dir / "timeline.json")
        raise
    finally:
        if checkpoints is not None:
            checkpoints.close()


def _live(state) -> bool:
    return state is not None and not any(x.is_deleted() for x in jax.tree.leaves(state))


def _loop(loop: LoopState, out_dir: pathlib.Path, scalars, progress: bool, resumed: bool) -> Outcome:
    """The chunks, then the final evaluation and checkpoint; returns the Outcome. One
    TensorBoard writer (`scalars`) for the log and the curve: two in one folder may pick the
    same event file name (its time in seconds) and overwrite each other."""
    kept = loop.env_steps if resumed else None  # a resume keeps the log up to its checkpoint
    log = csv_log.CsvLog(out_dir / "log.csv", LOG_COLUMNS, kept)
    if loop.evaluation is not None:
        loop.evaluation.open(out_dir, loop.clock, kept, scalars, loop.timeline)
    bar = _progress_bar(loop.run, loop.clock, loop.env_steps, progress)
    try:
        stopped_by = _chunks(loop, log, scalars, bar)
    except KeyboardInterrupt:
        if not loop.trained:  # still compiling the first chunk: nothing trained
            raise
        stopped_by = "interrupted (Ctrl-C)"
        _checkpoint(loop)  # before the evaluation, which a second Ctrl-C may stop
        where = f"; checkpoint {loop.checkpoints.latest_step()}" if loop.checkpoints is not None else ""
        tqdm.tqdm.write(f"interrupted{where}: evaluating and writing what there is")
    finally:
        bar.close()
        log.close()
    final = loop.state if _live(loop.state) and not stopped_by.startswith("non-finite") else None
    final_evaluations = None
    if loop.evaluation is not None:
        try:
            final_evaluations = loop.evaluation.evaluate(final, loop.env_steps, "final evaluation")
        except KeyboardInterrupt:
            stopped_by = "interrupted (Ctrl-C)"
    scalars.close()
    if stopped_by == "budget":
        _checkpoint(loop)  # after the final evaluation, so that its selection is in the checkpoint
    return Outcome(final, stopped_by, loop.clock(), loop.env_steps, final_evaluations, loop.timeline)


def _chunks(loop: LoopState, log: csv_log.CsvLog, scalars: tensorboard_log.ScalarLog, bar: tqdm.tqdm) -> str:
    """Runs chunks until the budget is spent; returns why it stopped."""
    envs = loop.config.num_envs
    while not _done(loop):
        if not loop.trained:  # the loop is set up; the first chunk (or its compile) is next
            loop.timeline.mark("host loop ready")
        t0 = time.perf_counter()
        loop.state, metrics = loop.compiled_chunk.result()(loop.state)
        if not loop.trained:  # dispatched: what is left is the device's run of it
            loop.timeline.mark("first training chunk dispatched")
        metrics = jax.device_get(metrics)
        if not loop.trained:
            loop.timeline.mark("first training chunk done", env_steps=int(metrics["iteration"][0]) * envs)
            if loop.evaluation is not None:
                loop.evaluation.training_began(loop.clock())
        loop.trained = True
        if np.any(metrics["nonfinite"]):
            last = loop.checkpoints.latest_step() if loop.checkpoints is not None else None
            stopped_by = (
                f"non-finite parameters or metrics in seed(s) "
                f"{np.flatnonzero(metrics['nonfinite']).tolist()} in the chunk ending at env "
                f"step {int(metrics['iteration'][0]) * envs} (last good checkpoint: {last})"
            )
            tqdm.tqdm.write(f"error: {stopped_by}")
            return stopped_by
        loop.chunks += 1
        loop.env_steps = _log_chunk(
            log, scalars, bar, metrics, time.perf_counter() - t0, loop.clock(), envs, loop.run.chunk_iterations
        )
        bar.update((int(loop.clock()) if loop.run.time_budget_s else loop.env_steps) - bar.n)
        if loop.on_chunk is not None:
            loop.on_chunk(loop.env_steps)
        if loop.evaluation is not None:
            loop.evaluation.after_chunk(loop.state, loop.chunks, loop.env_steps)
        if loop.run.checkpoint_every_chunks and loop.chunks % loop.run.checkpoint_every_chunks == 0:
            _checkpoint(loop)
    return "budget"
