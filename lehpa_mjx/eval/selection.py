"""The paper's evaluation during training (lehpa_mjx.training): goals, selection, export.

Every evaluation runs each seed's deterministic policy through the walking-speed sweep
of lehpa_mjx.eval (five speeds, one warm-up and `run.eval_cycles` measured cycles,
from the same heel-strike start as passive mode) and scores it by the global ratio
lambda* (Eq. (9)). Each seed keeps the evaluated snapshot it scores best on (targets
met first, then all speeds completed, then the lowest lambda*): the "selected"
policy, which is exported (seed<k>/, and the best seed's at the top of the run).
"""

import concurrent.futures
import csv
import dataclasses
import json
import math
import pathlib
import threading
import time
from typing import NamedTuple, Optional

import jax
import numpy as np
import tqdm

from lehpa_mjx.infra import background, compile_cache, csv_log, tensorboard_log
from lehpa_mjx import export
from lehpa_mjx import td3 as td3_lib
from lehpa_mjx.eval import metrics, protocol, report
from lehpa_mjx.sim import constants, physics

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


class NothingToExport(RuntimeError):
    """The run stopped before every seed had an evaluation (Ctrl-C or a non-finite state
    early on): there is no selected policy to export; its checkpoints, if any, remain."""

    def __init__(self, stopped_by: str):
        super().__init__(f"stopped ({stopped_by}) before every seed was evaluated: nothing exported")
        self.stopped_by = stopped_by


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


def _seed_slice(tree, k: int):
    return jax.tree.map(lambda x: np.asarray(x[k]), tree)


def _policy_params(state) -> dict:
    return {"actor": state.learner.actor_params, "normalizer": state.normalizer}


def evaluates_on_host(run) -> bool:
    """RunConfig.eval_on resolved: True where evaluations run on the host's CPU beside
    training ("auto": whenever training runs on an accelerator)."""
    if run.eval_on == "auto":
        return jax.default_backend() != "cpu"
    return run.eval_on == "host"


class _Pending(NamedTuple):
    """An evaluation begun on the host, not yet recorded."""

    env_steps: int
    params: dict  # the evaluated policies' parameters (host numpy, a leading seed axis)
    future: concurrent.futures.Future  # of (list of Evaluation, run clock when it ended)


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


class PaperEvaluation:
    """The periodic sweep of every seed of a run, with its selection (module docstring).

    Where evaluations run on the host (`evaluates_on_host`), `start` hands the policies'
    parameters to background threads, one per speed, and returns: the accelerator trains
    on meanwhile, and `collect` records what has finished. A batch of five speeds is
    latency-bound on a GPU and stops training, where one speed runs fast on a CPU core
    (docs/performance.md, Evaluations beside training). Otherwise `start` runs the vmapped
    sweep on the training device and records it before it returns."""

    def __init__(self, env, config, name: str):
        self.env, self.config, self.name = env, config, name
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
        self.selected: list[Optional[Snapshot]] = [None] * self.seeds
        self.first_paper_target: list = [None] * self.seeds  # (wall, env_steps) per seed
        self.last_wall = -math.inf
        self.latest: list[Evaluation] = []  # the last evaluation recorded
        self.curve: Optional[csv_log.CsvLog] = None
        self.timeline = None  # the run's lehpa_mjx.infra.timeline.Timeline (open_log)
        self.baseline: Optional[concurrent.futures.Future] = None
        self.compiled: Optional[concurrent.futures.Future] = None  # of the compiled sweep
        self._pending: list[_Pending] = []  # begun on the host, in order
        self._host_lock = threading.Lock()  # `_host_model`'s
        self._host_coupled_model: Optional[physics.CoupledModel] = None

    # --- lehpa_mjx.training's hooks ---------------------------------------------------
    def compile(
        self, abstract_state, resume: bool, after=None, baseline_after=None
    ) -> dict[str, concurrent.futures.Future]:
        """Starts the sweep's compile in the background once the future `after` is done, and
        the passive/oracle baseline (but where a resume may bring it, `restore`) once
        `baseline_after` is: the caller orders them against the training chunk's trace and
        compile (lehpa_mjx.training). Returns the futures by what they do."""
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
        abstract = _policy_params(abstract_state)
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
        """A future of the passive/oracle Baseline (numpy), once `after` (if any) is done,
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

    def open_log(
        self,
        out_dir: pathlib.Path,
        clock,
        keep_until_env_steps: Optional[int],
        scalars: tensorboard_log.ScalarLog,
        timeline=None,
    ) -> None:
        """curve.csv (kept up to a resume's checkpoint), the loop's TensorBoard writer and
        the run's timeline (each evaluation marked when its result is in)."""
        self.out_dir, self.clock, self.scalars, self.timeline = out_dir, clock, scalars, timeline
        self.curve = csv_log.CsvLog(out_dir / "curve.csv", CURVE_COLUMNS, keep_until_env_steps)

    def training_began(self, wall: float) -> None:
        """The first chunk is done (run clock `wall`): a fresh run's first evaluation by
        time comes eval_every_s after it, not on the untrained policy, whose result is known
        and costs the start of a run its time (docs/performance.md)."""
        if self.last_wall == -math.inf:
            self.last_wall = wall

    def due(self, chunks: int, wall: float, run) -> bool:
        """By chunks: every eval_every_chunks (waiting for the sweep if it is still
        compiling, so that the evaluated steps do not depend on the machine); by time:
        once eval_every_s passed since the last one began (on the device: ended), no
        evaluation is running on the host, and the sweep and the baseline are ready
        (training goes on meanwhile)."""
        by_chunks = run.eval_every_chunks and chunks % run.eval_every_chunks == 0
        idle = not self._pending and self._ready()
        by_time = run.eval_every_s and wall - self.last_wall >= run.eval_every_s and idle
        return bool(by_chunks or by_time)

    def wait_for_baseline(self) -> None:
        """Until the passive/oracle baseline is done (or failed: its waiter sees that)."""
        if self.baseline is not None:
            concurrent.futures.wait([self.baseline])

    def _ready(self) -> bool:
        return all(f is not None and f.done() for f in (self.compiled, self.baseline))

    def start(self, state, env_steps: int, what: str = "evaluation") -> None:
        """An evaluation of `state`'s policies, marked `what` on the timeline: on the host,
        begun (after any still running has been recorded: evaluations by chunks keep their
        steps); on the device, run and recorded."""
        assert self.compiled is not None, "compile() starts the sweep's compile"
        self.collect(wait=True)
        params, began = _policy_params(state), time.perf_counter()
        if not self.on_host:
            rms, terminated = jax.device_get(self.compiled.result()(params))
            evals = self._evaluations(rms, terminated, env_steps, what, began)
            self._record(params, evals, env_steps, self.clock())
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
            self._record(pending.params, evals, pending.env_steps, when)

    def evaluate(self, state, env_steps: int, what: str = "evaluation") -> list[Evaluation]:
        """`start`, then waits for it and returns its evaluations."""
        self.start(state, env_steps, what)
        self.collect(wait=True)
        return self.latest

    def _on_host(self, params, env_steps: int, what: str, began: float):
        """(evaluations, run clock at their end) of the host's sweep, its speeds side by side."""
        assert self.compiled is not None  # start() checked
        program = self.compiled.result()
        rms, terminated = _side_by_side(
            lambda *x: program(params, *x), self.speed_inputs, axis=1
        )  # (seeds, speeds, ...)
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

    def host_state(self) -> dict:
        passive, oracle, oracle_terminated = self._baseline()
        return {
            "selected": [s.host_state() if s else None for s in self.selected],
            "first_paper_target": self.first_paper_target,
            "last_wall": self.last_wall,
            "baseline": {
                "passive_rms": passive.tolist(),
                "oracle_rms": oracle.tolist(),
                "oracle_terminated": oracle_terminated.tolist(),
            },
        }

    def abstract_selected(self, abstract_state):
        return _policy_params(abstract_state)

    def selected_tree(self, state):
        """Every seed's selected parameters, stacked (a seed with none yet: its current ones)."""
        current = jax.device_get(_policy_params(state))
        per_seed = [s.params if s else _seed_slice(current, k) for k, s in enumerate(self.selected)]
        return jax.tree.map(lambda *xs: np.stack(xs), *per_seed)

    def restore(self, host: dict, selected_tree) -> None:
        """The selection, its evaluations and the baseline of a checkpoint's `host` state."""
        saved_baseline = host.get("baseline")
        if saved_baseline is None:
            self.baseline = self._start_baseline()
        else:  # deterministic for the run's config: no second passive/oracle sweep
            self.baseline = concurrent.futures.Future()
            self.baseline.set_result(
                tuple(np.asarray(saved_baseline[k]) for k in ("passive_rms", "oracle_rms", "oracle_terminated"))
            )
        for k, saved in enumerate(host.get("selected", [None] * self.seeds)):
            if saved is None or selected_tree is None:
                continue
            passive_rms = self.passive_and_oracle()[0]  # at hand where a selection was saved
            ev = evaluation(np.asarray(saved["rms"]), passive_rms, np.asarray(saved["terminated"]))
            self.selected[k] = Snapshot(ev, saved["env_steps"], saved["wall_clock_s"], _seed_slice(selected_tree, k))
        self.first_paper_target = [tuple(t) if t else None for t in host.get("first_paper_target", [None] * self.seeds)]
        self.last_wall = host.get("last_wall", -math.inf)

    # --- the evaluation's record ------------------------------------------------------
    def passive_and_oracle(self):
        """(passive RMS (n_speeds, 11), the oracle's Evaluation) on the same sweep."""
        passive, oracle, oracle_terminated = self._baseline()
        return passive, evaluation(oracle, passive, oracle_terminated)

    def _baseline(self):
        assert self.baseline is not None, "compile() or restore() starts the baseline"
        return self.baseline.result()

    def _record(self, params, evals, env_steps: int, when: float) -> None:
        """The curve's rows and the selection of an evaluation of the policies `params`
        (`_policy_params`: a leading seed axis), whose result came at run clock `when`."""
        assert self.curve is not None
        self.latest = evals
        for k, ev in enumerate(evals):
            row = _curve_row(k, when, env_steps, ev)
            self.curve.write(row)
            self.scalars.write("eval", row, env_steps, seed=k)
            if self.first_paper_target[k] is None and ev.paper_target_met:
                self.first_paper_target[k] = (when, env_steps)
            best = self.selected[k]
            if best is None or ev.score() > best.evaluation.score():
                self.selected[k] = Snapshot(ev, env_steps, when, _seed_slice(params, k))
        lams = ", ".join(f"{ev.global_ratio:.3f}{'' if ev.completed else ' (terminated)'}" for ev in evals)
        tqdm.tqdm.write(
            f"[{when:6.1f} s] eval at {env_steps} env steps/seed: lambda* {lams}; "
            f"max lambda {max(ev.max_ratio for ev in evals):.2f}"
        )

    # --- the end of a run ----------------------------------------------------------------
    def finish(self, out_dir: pathlib.Path, outcome) -> dict:
        """The final evaluation, the exports, the report, curve.png and summary.json."""
        assert self.curve is not None  # open_log ran
        final = outcome.final_evaluations
        self.curve.close()
        selected = [s for s in self.selected if s is not None]
        if len(selected) < self.seeds:
            raise NothingToExport(outcome.stopped_by)
        best_seed = max(range(self.seeds), key=lambda k: selected[k].evaluation.score())
        self._export(out_dir, best_seed)
        passive_rms, oracle = self.passive_and_oracle()
        tqdm.tqdm.write(f"oracle lambda* {oracle.global_ratio:.3f}")
        self._report(out_dir, best_seed, passive_rms, oracle)
        summary = self._summary(outcome, final, best_seed, oracle)
        (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        plot_curve(out_dir / "curve.png", out_dir / "log.csv", out_dir / "curve.csv", self.name)
        tqdm.tqdm.write(
            f"[{self.clock():6.1f} s] wrote {out_dir} (training stopped at "
            f"{outcome.wall_clock_s:.0f} s: {outcome.stopped_by})"
        )
        return summary

    def _export(self, out_dir: pathlib.Path, best_seed: int) -> None:
        cfg = self.config.td3
        for k in [best_seed] + [j for j in range(self.seeds) if j != best_seed]:
            snap = self.selected[k]
            assert snap is not None
            source = {
                "kind": "lehpa_mjx.training",
                "config": self.name,
                "seed": cfg.seed + k,
                "env_steps": snap.env_steps,
                "wall_clock_s": snap.wall_clock_s,
            }
            for target in [out_dir / f"seed{k}"] + ([out_dir] if k == best_seed else []):
                export.export_params(
                    target,
                    snap.params["actor"],
                    snap.params["normalizer"],
                    cfg,
                    training_config=self.config.to_dict(),
                    env_config=self.config.env.to_dict(),
                    source=source,
                )

    def _report(self, out_dir, best_seed, passive_rms, oracle) -> None:
        snap = self.selected[best_seed]
        assert snap is not None
        ev = snap.evaluation
        summary = metrics.summarise(
            ev.rms,
            passive_rms,
            terminated=ev.terminated.tolist(),
            policy={
                "kind": "exported",
                "path": str(out_dir),
                "config": self.name,
                "seed": self.config.td3.seed + best_seed,
            },
            config={"env": self.config.env.to_dict(), "cycles": self.cycles, "warmup_cycles": 1},
        )
        summary["oracle_global_ratio"] = oracle.global_ratio
        summary["device"] = jax.devices()[0].device_kind
        report.write_report(out_dir, summary)

    def _summary(self, outcome, final, best_seed: int, oracle) -> dict:
        selected = [s for s in self.selected if s is not None]
        reached = [t for t in self.first_paper_target if t is not None]
        summary = {
            "config": self.name,
            "description": self.config.description,
            "seeds": self.seeds,
            "device": jax.devices()[0].device_kind,
            "backend": jax.default_backend(),
            "date": time.strftime("%Y-%m-%d"),
            "time_budget_s": self.config.run.time_budget_s,
            "total_env_steps": self.config.run.total_env_steps,
            "stopped_by": outcome.stopped_by,
            "train_wall_clock_s": outcome.wall_clock_s,
            "wall_clock_s": self.clock(),
            "env_steps_per_seed": outcome.env_steps,
            "eval_cycles": self.cycles,
            "oracle_global_ratio": oracle.global_ratio,
            "targets": {
                "paper": f"lambda* <= {PAPER_TARGET_GLOBAL_RATIO}, no early termination",
                "best": f"lambda* <= {BEST_TARGET_GLOBAL_RATIO}, every Table 4 lambda < 1 at "
                "every speed and lambda_bar <= 1, no early termination",
            },
            "time_to_paper_target_s": [t[0] if t else None for t in self.first_paper_target],
            "env_steps_to_paper_target": [t[1] if t else None for t in self.first_paper_target],
            "final": seed_summary(final) if final is not None else None,
            "selected": seed_summary([s.evaluation for s in selected]),
            "selected_env_steps": [s.env_steps for s in selected],
            "selected_wall_clock_s": [s.wall_clock_s for s in selected],
            "best_seed": best_seed,
            "exported": {
                "seed": self.config.td3.seed + best_seed,
                "global_ratio": selected[best_seed].evaluation.global_ratio,
            },
            "training": training_summary(self.out_dir / "log.csv"),
        }
        if reached:
            summary["time_to_paper_target_s_stats"] = mean_std([t[0] for t in reached])
        return summary


def mean_std(values) -> dict:
    v = np.asarray(values, np.float64)
    return {
        "mean": float(v.mean()),
        "std": float(v.std(ddof=1)) if v.size > 1 else 0.0,
        "min": float(v.min()),
        "max": float(v.max()),
        "values": v.tolist(),
    }


def seed_summary(evals: list) -> dict:
    return {
        "global_ratio": mean_std([e.global_ratio for e in evals]),
        "max_ratio": mean_std([e.max_ratio for e in evals]),
        "max_weighted_ratio": mean_std([e.max_weighted_ratio for e in evals]),
        "all_speeds_completed": [e.completed for e in evals],
        "paper_target_met": [e.paper_target_met for e in evals],
        "best_targets_met": [e.best_targets_met for e in evals],
        "weighted_ratio": {n: mean_std([e.weighted[i] for e in evals]) for i, n in enumerate(constants.HEI_COMPONENTS)},
    }


def _read(path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def training_summary(log_path: pathlib.Path) -> dict:
    """Episode return and termination rate of the first and last chunks that ended episodes
    (mean over seeds), and env steps/s over the chunks after the first (which compiles)."""
    rows = [r for r in _read(log_path)] if log_path.exists() else []
    ended = [r for r in rows if r["episode_return"] not in ("", "nan")]
    by_chunk = sorted({int(r["env_steps"]) for r in ended})

    def at(step, column):
        return float(np.mean([float(r[column]) for r in ended if int(r["env_steps"]) == step]))

    rates = [float(r["steps_per_s"]) for r in rows if r["seed"] == "0"][1:]
    out = {"env_steps_per_s": float(np.median(rates)) if rates else None}
    if by_chunk:
        out.update(
            {
                f"{c}_{end}": at(step, c)
                for c in ("episode_return", "termination_rate")
                for end, step in (("first", by_chunk[0]), ("last", by_chunk[-1]))
            }
        )
    return out


def plot_curve(out_path, log_path, curve_path, title: str) -> None:
    """Episode return, termination rate and lambda* of every seed against wall clock."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    log, curve = _read(log_path), _read(curve_path)
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for seed in sorted({int(r["seed"]) for r in curve}):
        rows = [r for r in log if int(r["seed"]) == seed and r["episode_return"] not in ("", "nan")]
        t = [float(r["wall_clock_s"]) for r in rows]
        axes[0].plot(t, [float(r["episode_return"]) for r in rows], label=f"seed {seed}")
        axes[1].plot(t, [float(r["termination_rate"]) for r in rows])
        evals = [r for r in curve if int(r["seed"]) == seed]
        axes[2].plot([float(r["wall_clock_s"]) for r in evals], [float(r["global_ratio"]) for r in evals], marker=".")
    axes[2].axhline(PAPER_TARGET_GLOBAL_RATIO, color="k", ls="--", lw=0.8, label="paper 0.65")
    axes[2].axhline(BEST_TARGET_GLOBAL_RATIO, color="g", ls=":", lw=0.8, label="goal 0.45")
    axes[2].axhline(1.0, color="grey", lw=0.5)
    axes[2].set_ylim(0.0, 1.5)
    for ax, label in zip(
        axes, ("training episode return", "training termination rate", "lambda* (Eq. 9), periodic eval")
    ):
        ax.set_xlabel("wall clock, compile included (s)")
        ax.set_title(label, fontsize=10)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    axes[2].legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(out_path, dpi=110)
    plt.close(fig)
