"""The paper's evaluation during training: an Evaluator (lehpa_mjx.training.loop) of goals
and selection.

Every evaluation runs each seed's deterministic policy through the walking-speed sweep
of lehpa_mjx.eval (five speeds, one warm-up and `run.eval_cycles` measured cycles,
from the same heel-strike start as passive mode) and scores it by the global ratio
lambda* (Eq. (9)). Each seed keeps the evaluated snapshot it scores best on (targets
met first, then all speeds completed, then the lowest lambda*): the "selected"
policy, which the run exports (lehpa_mjx.training.summary).
"""

import concurrent.futures
import dataclasses
import math
import pathlib
import threading
import time
from typing import Any, Mapping, NamedTuple, Optional

import jax
import numpy as np
import tqdm

from lehpa_mjx import td3 as td3_lib
from lehpa_mjx.eval import metrics, protocol
from lehpa_mjx.infra import background, compile_cache, csv_log
from lehpa_mjx.sim import constants, physics
from lehpa_mjx.training import programs as programs_lib

# Goals of the project's issue 6 ("beat the paper"), on the paper's Table 4 components.
PAPER_TARGET_GLOBAL_RATIO = constants.PAPER_GLOBAL_RATIO  # 0.65, and no early termination
BEST_TARGET_GLOBAL_RATIO = 0.45  # and every lambda < 1 at every speed, every lambda_bar <= 1
TABLE4_INDEX = np.array([constants.HEI_COMPONENTS.index(n) for n in metrics.TABLE4_COMPONENTS])


@dataclasses.dataclass(frozen=True)
class Evaluation:
    """One seed's sweep result, reduced to what the goals and the log need."""

    rms: np.ndarray  # (n_speeds, 11) Eq. (6)
    ratios: np.ndarray  # (n_speeds, 11) Eq. (7)
    weighted: np.ndarray  # (11,) Eq. (8)
    global_ratio: float  # Eq. (9) with Eq. (10)
    terminated: np.ndarray  # (n_speeds,) bool

    @property
    def completed(self) -> bool:
        return not bool(self.terminated.any())

    @property
    def max_ratio(self) -> float:
        """Largest lambda of a Table 4 component at any speed."""
        return float(self.ratios[:, TABLE4_INDEX].max())

    @property
    def max_weighted_ratio(self) -> float:
        return float(self.weighted[TABLE4_INDEX].max())

    @property
    def paper_target_met(self) -> bool:
        return self.completed and self.global_ratio <= PAPER_TARGET_GLOBAL_RATIO

    @property
    def best_targets_met(self) -> bool:
        return (
            self.completed
            and self.global_ratio <= BEST_TARGET_GLOBAL_RATIO
            and self.max_ratio < 1.0
            and self.max_weighted_ratio <= 1.0
        )

    def score(self) -> tuple:
        """Larger is better: targets met, all speeds completed, lower lambda*."""
        return (self.best_targets_met, self.completed, -self.global_ratio)


def evaluation(rms_policy, rms_passive, terminated) -> Evaluation:
    ratios, weighted, lam = metrics.ratios_and_global(rms_policy, rms_passive)
    return Evaluation(
        np.asarray(rms_policy, np.float64),
        ratios,
        weighted,
        lam if math.isfinite(lam) else math.inf,
        np.asarray(terminated, bool),
    )


@dataclasses.dataclass
class Snapshot:
    """A seed's selected policy: its evaluation, when it was taken, its parameters (host)."""

    evaluation: Evaluation
    env_steps: int
    wall_clock_s: float
    params: dict  # {"actor": ..., "normalizer": ...} as numpy trees

    def host_state(self) -> dict:
        return {
            "env_steps": self.env_steps,
            "wall_clock_s": self.wall_clock_s,
            "rms": self.evaluation.rms.tolist(),
            "terminated": self.evaluation.terminated.tolist(),
        }


CURVE_COLUMNS = (
    "seed",
    "wall_clock_s",
    "env_steps",
    "global_ratio",
    "all_speeds_completed",
    "max_ratio",
    "max_weighted_ratio",
    "paper_target_met",
    "best_targets_met",
) + tuple(f"lambda_bar_{n}" for n in constants.HEI_COMPONENTS)


def _curve_row(seed, wall, env_steps, ev: Evaluation) -> dict:
    row = {
        "seed": seed,
        "wall_clock_s": round(wall, 2),
        "env_steps": env_steps,
        "global_ratio": ev.global_ratio,
        "all_speeds_completed": ev.completed,
        "max_ratio": ev.max_ratio,
        "max_weighted_ratio": ev.max_weighted_ratio,
        "paper_target_met": ev.paper_target_met,
        "best_targets_met": ev.best_targets_met,
    }
    row.update({f"lambda_bar_{n}": float(v) for n, v in zip(constants.HEI_COMPONENTS, ev.weighted)})
    return row


def seed_slice(tree, k: int):
    return jax.tree.map(lambda x: np.asarray(x[k]), tree)


class Selection:
    """Every seed's selected snapshot and the first time it met the paper's target, from
    the evaluations recorded in order; each also a row of curve.csv and TensorBoard's eval/."""

    def __init__(self, seeds: int):
        self.selected: list[Optional[Snapshot]] = [None] * seeds
        self.first_paper_target: list = [None] * seeds  # (wall, env_steps) per seed
        self.latest: list[Evaluation] = []  # the last evaluation recorded
        self.curve: Optional[csv_log.CsvLog] = None
        self.scalars = None  # the loop's lehpa_mjx.infra.tensorboard_log.ScalarLog

    def open(self, out_dir: pathlib.Path, keep_until_env_steps: Optional[int], scalars) -> None:
        """curve.csv (kept up to a resume's checkpoint) and the loop's TensorBoard writer."""
        self.curve = csv_log.CsvLog(out_dir / "curve.csv", CURVE_COLUMNS, keep_until_env_steps)
        self.scalars = scalars

    def record(self, params, evals: list[Evaluation], env_steps: int, when: float) -> None:
        """The curve's rows and the selection of an evaluation of the policies `params`
        (programs.policy_params: a leading seed axis), whose result came at run clock `when`."""
        assert self.curve is not None and self.scalars is not None, "open() first"
        self.latest = evals
        for k, ev in enumerate(evals):
            row = _curve_row(k, when, env_steps, ev)
            self.curve.write(row)
            self.scalars.write("eval", row, env_steps, seed=k)
            if self.first_paper_target[k] is None and ev.paper_target_met:
                self.first_paper_target[k] = (when, env_steps)
            best = self.selected[k]
            if best is None or ev.score() > best.evaluation.score():
                self.selected[k] = Snapshot(ev, env_steps, when, seed_slice(params, k))
        lams = ", ".join(f"{ev.global_ratio:.3f}{'' if ev.completed else ' (terminated)'}" for ev in evals)
        tqdm.tqdm.write(
            f"[{when:6.1f} s] eval at {env_steps} env steps/seed: lambda* {lams}; "
            f"max lambda {max(ev.max_ratio for ev in evals):.2f}"
        )

    def host_state(self) -> dict:
        return {
            "selected": [s.host_state() if s else None for s in self.selected],
            "first_paper_target": self.first_paper_target,
        }

    def selected_tree(self, current) -> Any:
        """Every seed's selected parameters, stacked (a seed with none yet: its `current` ones,
        host numpy with a leading seed axis)."""
        per_seed = [s.params if s else seed_slice(current, k) for k, s in enumerate(self.selected)]
        return jax.tree.map(lambda *xs: np.stack(xs), *per_seed)

    def restore(self, host: Mapping[str, Any], selected_tree, passive_rms) -> None:
        """The selection of a checkpoint's `host` state and selected parameters; `passive_rms()`
        gives the baseline the saved evaluations are scored against."""
        seeds = len(self.selected)
        for k, saved in enumerate(host.get("selected", [None] * seeds)):
            if saved is None or selected_tree is None:
                continue
            ev = evaluation(np.asarray(saved["rms"]), passive_rms(), np.asarray(saved["terminated"]))
            self.selected[k] = Snapshot(ev, saved["env_steps"], saved["wall_clock_s"], seed_slice(selected_tree, k))
        self.first_paper_target = [tuple(t) if t else None for t in host.get("first_paper_target", [None] * seeds)]


def evaluates_on_host(run) -> bool:
    """RunConfig.eval_on resolved: True where evaluations run on the host's CPU beside
    training ("auto": whenever training runs on an accelerator)."""
    if run.eval_on == "auto":
        return jax.default_backend() != "cpu"
    return run.eval_on == "host"


def _each_speed(inputs: protocol.SpeedInputs) -> list[protocol.SpeedInputs]:
    """Stacked SpeedInputs (n_speeds, ...) as one per speed."""
    return [protocol.SpeedInputs(*(x[i] for x in inputs)) for i in range(len(inputs.period_s))]


def _side_by_side(program, speeds: list[protocol.SpeedInputs], axis: int):
    """program(*inputs) of every speed on a thread of its own (a CPU runs a program on the
    thread that calls it: one thread's calls run one after the other), its outputs (a
    tuple of arrays) stacked at `axis` on the host."""
    runs = [background.in_background(lambda x=x: jax.device_get(program(*x))) for x in speeds]
    results = [run.result() for run in runs]
    return [np.stack(parts, axis=axis) for parts in zip(*results)]


class Sweeps:
    """The compiled sweep of a run's policies (every seed) and the passive/oracle baseline
    it is scored against, on the training device, or on the host's CPU, one compiled speed
    on a thread of its own per speed (`evaluates_on_host`)."""

    def __init__(self, env, config):
        self.env, self.config = env, config
        self.seeds, self.cycles = config.run.seeds, config.run.eval_cycles
        networks = td3_lib.make_networks_for(env.observation_size, env.action_size, config.td3, env.mirror_indices)
        self.policy_apply = lambda p, obs: networks.policy(p["actor"], p["normalizer"], obs)
        self.on_host = evaluates_on_host(config.run)
        self.host = jax.devices("cpu")[0]
        self.speed_inputs: list[protocol.SpeedInputs] = []  # on the host: each speed's (`trace`)
        self.program = None  # jit of the sweep over seeds, or of one speed on the host (`trace`)
        if not self.on_host:
            sweep = protocol.make_policy_sweep(self.policy_apply, config.env, cycles=self.cycles, model=env.model)
            self.program = jax.jit(jax.vmap(sweep))
        self.baseline: Optional[concurrent.futures.Future] = None  # of (passive RMS, oracle RMS, terminated)
        self.compiled: Optional[concurrent.futures.Future] = None  # of the compiled sweep
        self._host_lock = threading.Lock()  # `_host_model`'s
        self._host_coupled_model: Optional[physics.CoupledModel] = None

    def compile(self, abstract_state, resume: bool, after=None, baseline_after=None) -> dict:
        """Starts the sweep's compile in the background once the future `after` is done, and
        the passive/oracle baseline (but where a resume may bring it, `restore_baseline`)
        once `baseline_after` is. Returns the futures by what they do."""
        env_key = self.env.program_key() if self.config.run.devices == 1 else None  # as training's
        key = None if env_key is None else repr((env_key, self.config.td3, self.seeds, self.cycles, self.on_host))
        self.compiled = background.in_background(
            background.after(after, lambda: self.trace(abstract_state, key).compile())
        )
        started = {"evaluation sweep compiled": self.compiled}
        if not resume:
            baseline_key = None if env_key is None else repr((env_key, self.cycles, self.on_host))
            self.baseline = self._start_baseline(baseline_after, baseline_key)
            started["passive/oracle sweep compiled and run"] = self.baseline
        return started

    def trace(self, abstract_state, key: Optional[str] = None) -> compile_cache.Traced:
        """The evaluation's program traced for the policies of `abstract_state`: the
        seed-vmapped sweep on the device, or one speed of it on the host's CPU (a speed's
        SpeedInputs its other arguments)."""
        abstract = programs_lib.policy_params(abstract_state)
        if not self.on_host:
            return compile_cache.trace(self.program, abstract, name="policy_sweep", key=key)
        if self.program is None:
            with jax.default_device(self.host):
                speed, inputs = protocol.make_policy_speed(
                    self.policy_apply, self.config.env, cycles=self.cycles, model=self._host_model()
                )
            self.program = jax.jit(jax.vmap(speed, in_axes=(0, None, None, None)))  # over seeds
            self.speed_inputs = _each_speed(inputs)
        args = jax.tree.map(self._on_host_abstract, (abstract, *self.speed_inputs[0]))
        return compile_cache.trace(self.program, *args, name="policy_speed_host", key=key, platforms=("cpu",))

    def _host_model(self) -> physics.CoupledModel:
        """The env's model built again on the host, its arrays there (once: the sweep's
        compile and the baseline ask for it from threads of their own)."""
        with self._host_lock:
            if self._host_coupled_model is None:
                model = self.env.model
                with jax.default_device(self.host):
                    self._host_coupled_model = physics.CoupledModel(model.wearer, model.exo_design, model.config)
            return self._host_coupled_model

    def _on_host_abstract(self, x) -> jax.ShapeDtypeStruct:
        return jax.ShapeDtypeStruct(np.shape(x), x.dtype, sharding=jax.sharding.SingleDeviceSharding(self.host))

    def _start_baseline(self, after=None, key: Optional[str] = None):
        """A future of the passive/oracle baseline (numpy), once `after` (if any) is done,
        where the evaluations run (on the host: the speeds side by side, as theirs); kept
        in the compilation cache under `key` (compile_cache.computed) where one is given."""

        def on_device():  # jit's persistent cache keeps the program; `computed` its result
            sweep = protocol.make_baseline_sweep(self.config.env, cycles=self.cycles, model=self.env.model)
            return tuple(np.asarray(x) for x in jax.device_get(jax.jit(sweep)()))

        def on_host():
            with jax.default_device(self.host):
                speed, inputs = protocol.make_baseline_speed(
                    self.config.env, cycles=self.cycles, model=self._host_model()
                )
            each = _each_speed(inputs)
            program = jax.jit(speed).lower(*map(self._on_host_abstract, each[0])).compile()
            return tuple(_side_by_side(program, each, axis=0))

        compute = on_host if self.on_host else on_device
        return background.in_background(
            background.after(after, lambda: compile_cache.computed("baseline", key, compute))
        )

    def restore_baseline(self, saved: Optional[Mapping[str, Any]]) -> None:
        """The baseline a checkpoint saved (deterministic for the run's config: no second
        passive/oracle sweep), or, where it saved none, computed now."""
        if saved is None:
            self.baseline = self._start_baseline()
            return
        self.baseline = concurrent.futures.Future()
        self.baseline.set_result(
            tuple(np.asarray(saved[k]) for k in ("passive_rms", "oracle_rms", "oracle_terminated"))
        )

    def baseline_result(self) -> tuple:
        """(passive RMS (n_speeds, 11), oracle RMS, oracle terminated (n_speeds,))."""
        assert self.baseline is not None, "compile() or restore_baseline() starts the baseline"
        return self.baseline.result()

    def ready(self) -> bool:
        return all(f is not None and f.done() for f in (self.compiled, self.baseline))

    def run(self, params) -> tuple:
        """(RMS (seeds, speeds, 11), terminated (seeds, speeds)) of the policies `params`
        (device arrays; on the host, numpy): blocks until done."""
        assert self.compiled is not None, "compile() starts the sweep's compile"
        program = self.compiled.result()
        if not self.on_host:
            return jax.device_get(program(params))
        return _side_by_side(lambda *x: program(params, *x), self.speed_inputs, axis=1)


class _Pending(NamedTuple):
    """An evaluation begun on the host, not yet recorded."""

    env_steps: int
    params: dict  # the evaluated policies' parameters (host numpy, a leading seed axis)
    future: concurrent.futures.Future  # of (list of Evaluation, run clock when it ended)


class PaperEvaluation:
    """The periodic sweep of every seed of a run, with its selection (module docstring):
    the loop's Evaluator.

    Where evaluations run on the host (`evaluates_on_host`), `start` hands the policies'
    parameters to background threads, one per speed, and returns: the accelerator trains
    on meanwhile, and what has finished is recorded after the next chunk. A batch of five
    speeds is latency-bound on a GPU and stops training, where one speed runs fast on a CPU
    core (docs/performance.md, Evaluations beside training). Otherwise `start` runs the
    vmapped sweep on the training device and records it before it returns."""

    def __init__(self, env, config, name: str):
        self.env, self.config, self.name = env, config, name
        self.seeds, self.cycles = config.run.seeds, config.run.eval_cycles
        self.sweeps = Sweeps(env, config)
        self.selection = Selection(self.seeds)
        self.last_wall = -math.inf
        self.clock = lambda: 0.0  # the run's Clock (open)
        self.out_dir: Optional[pathlib.Path] = None
        self.timeline = None  # the run's lehpa_mjx.infra.timeline.Timeline (open)
        self._pending: list[_Pending] = []  # begun on the host, in order

    # --- the loop's Evaluator -----------------------------------------------------------
    def compile(self, abstract_state, resume: bool, chunk: programs_lib.ChunkCompile) -> dict:
        """The sweep's compile and the passive/oracle baseline, in the background, ordered
        against the training chunk's. On the CPU the sweeps compile after the chunk: beside
        it they compete for the same cores and Python's lock, and delay training. An
        accelerator's host has cores to spare, and there the first evaluation waits on the
        slowest program instead: the evaluation sweep starts once the chunk is traced (its
        tracing would hold up the chunk's), and the baseline at once (it runs on the device
        while the chunk compiles). On the host's CPU (eval_on "host") the baseline compiles
        once the chunk has, since beside it it slowed the chunk's compile; training need not
        wait for it there. Measurements: docs/performance.md and docs/history.md (the start
        of a run)."""
        on_cpu = jax.default_backend() == "cpu"
        after = chunk.compiled if on_cpu else chunk.traced
        baseline_after = chunk.compiled if on_cpu or self.sweeps.on_host else None
        return self.sweeps.compile(abstract_state, resume, after=after, baseline_after=baseline_after)

    def restore(self, host: Mapping[str, Any], selected) -> None:
        """The selection, its evaluations and the baseline of a checkpoint's `host` state."""
        self.sweeps.restore_baseline(host.get("baseline"))
        self.selection.restore(host, selected, lambda: self.passive_and_oracle()[0])
        self.last_wall = host.get("last_wall", -math.inf)

    def open(self, out_dir: pathlib.Path, clock, keep_until_env_steps: Optional[int], scalars, timeline=None) -> None:
        """curve.csv (kept up to a resume's checkpoint), the loop's TensorBoard writer and
        the run's timeline (each evaluation marked when its result is in). On an accelerator
        evaluating on itself, training waits for the passive/oracle baseline, which the first
        evaluation needs: beside the chunks on the same device stream each of its loop
        iterations waits behind theirs (docs/history.md, 2026-12-21); on the host's CPU it
        runs beside them."""
        if jax.default_backend() != "cpu" and not self.sweeps.on_host and self.sweeps.baseline is not None:
            concurrent.futures.wait([self.sweeps.baseline])  # done or failed: its waiter sees that
        self.out_dir, self.clock, self.timeline = out_dir, clock, timeline
        self.selection.open(out_dir, keep_until_env_steps, scalars)

    def training_began(self, wall: float) -> None:
        """The first chunk is done (run clock `wall`): a fresh run's first evaluation by
        time comes eval_every_s after it, not on the untrained policy, whose result is known
        and costs the start of a run its time (docs/performance.md)."""
        if self.last_wall == -math.inf:
            self.last_wall = wall

    def after_chunk(self, state, chunks: int, env_steps: int) -> None:
        """Records the evaluations the host has finished, then starts one if `due`."""
        self.collect()
        if self.due(chunks, self.clock(), self.config.run):
            self.start(state, env_steps)

    def checkpoint(self, state) -> tuple[dict, Any]:
        """(host state, every seed's selected parameters) once the evaluations still running
        on the host are recorded."""
        self.collect(wait=True)
        passive, oracle, oracle_terminated = self.sweeps.baseline_result()
        host = {
            **self.selection.host_state(),
            "last_wall": self.last_wall,
            "baseline": {
                "passive_rms": passive.tolist(),
                "oracle_rms": oracle.tolist(),
                "oracle_terminated": oracle_terminated.tolist(),
            },
        }
        return host, self.selection.selected_tree(jax.device_get(programs_lib.policy_params(state)))

    def evaluate(self, state, env_steps: int, what: str = "evaluation") -> Optional[list[Evaluation]]:
        """Waits for the evaluations still running on the host, then (where `state` is not
        None) evaluates it and returns its evaluations."""
        self.collect(wait=True)
        if state is None:
            return None
        self.start(state, env_steps, what)
        self.collect(wait=True)
        return self.selection.latest

    # --- the schedule -------------------------------------------------------------------
    def due(self, chunks: int, wall: float, run) -> bool:
        """By chunks: every eval_every_chunks (waiting for the sweep if it is still
        compiling, so that the evaluated steps do not depend on the machine); by time:
        once eval_every_s passed since the last one began (on the device: ended), no
        evaluation is running on the host, and the sweep and the baseline are ready
        (training goes on meanwhile)."""
        by_chunks = run.eval_every_chunks and chunks % run.eval_every_chunks == 0
        idle = not self._pending and self.sweeps.ready()
        by_time = run.eval_every_s and wall - self.last_wall >= run.eval_every_s and idle
        return bool(by_chunks or by_time)

    def start(self, state, env_steps: int, what: str = "evaluation") -> None:
        """An evaluation of `state`'s policies, marked `what` on the timeline: on the host,
        begun (after any still running has been recorded: evaluations by chunks keep their
        steps); on the device, run and recorded."""
        self.collect(wait=True)
        params, began = programs_lib.policy_params(state), time.perf_counter()
        if not self.sweeps.on_host:
            rms, terminated = self.sweeps.run(params)
            evals = self._evaluations(rms, terminated, env_steps, what, began)
            self.selection.record(params, evals, env_steps, self.clock())
            self.last_wall = self.clock()
            return
        host_params = jax.device_get(params)  # before the next chunk takes the state's buffers
        future = background.in_background(self._on_host, host_params, env_steps, what, began)
        self._pending.append(_Pending(env_steps, host_params, future))
        self.last_wall = self.clock()

    def collect(self, wait: bool = False) -> None:
        """Records the evaluations the host has finished, in the order they began
        (`wait`: all of them, waiting for those still running)."""
        while self._pending and (wait or self._pending[0].future.done()):
            pending = self._pending.pop(0)
            evals, when = pending.future.result()
            self.selection.record(pending.params, evals, pending.env_steps, when)

    def _on_host(self, params, env_steps: int, what: str, began: float):
        """(evaluations, run clock at their end) of the host's sweep, its speeds side by side."""
        rms, terminated = self.sweeps.run(params)  # (seeds, speeds, ...)
        return self._evaluations(rms, terminated, env_steps, what, began), self.clock()

    def _evaluations(self, rms, terminated, env_steps: int, what: str, began: float) -> list[Evaluation]:
        """Every seed's Evaluation of a sweep's RMS (seeds, speeds, 11), marked on the
        timeline with how long it took since `began` (time.perf_counter)."""
        passive_rms = self.passive_and_oracle()[0]
        evals = [evaluation(rms[k], passive_rms, terminated[k]) for k in range(self.seeds)]
        if self.timeline is not None:
            lams = [round(float(e.global_ratio), 4) for e in evals]
            self.timeline.mark(
                what, env_steps=env_steps, global_ratio=lams, took_s=round(time.perf_counter() - began, 3)
            )
        return evals

    def passive_and_oracle(self):
        """(passive RMS (n_speeds, 11), the oracle's Evaluation) on the same sweep."""
        passive, oracle, oracle_terminated = self.sweeps.baseline_result()
        return passive, evaluation(oracle, passive, oracle_terminated)
