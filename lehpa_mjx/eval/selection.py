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
import time
from typing import Optional

import jax
import numpy as np
import tqdm

from lehpa_mjx import cli, compile_cache, export, tensorboard_log, training
from lehpa_mjx import td3 as td3_lib
from lehpa_mjx.eval import metrics, protocol, report
from lehpa_mjx.sim import constants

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


def _after(first: Optional[concurrent.futures.Future], fn):
    """fn, run once `first` (if any) is done, whatever its outcome (its own waiter sees it)."""

    def run():
        if first is not None:
            concurrent.futures.wait([first])
        return fn()

    return run


class PaperEvaluation:
    """The periodic sweep of every seed of a run, with its selection (module docstring)."""

    def __init__(self, env, config, name: str):
        self.env, self.config, self.name = env, config, name
        self.seeds, self.cycles = config.run.seeds, config.run.eval_cycles
        networks = td3_lib.make_networks_for(env.observation_size, env.action_size, config.td3, env.mirror_indices)
        self.sweep = jax.jit(
            jax.vmap(
                protocol.make_policy_sweep(
                    lambda p, obs: networks.policy(p["actor"], p["normalizer"], obs),
                    config.env,
                    cycles=self.cycles,
                    model=env.model,
                )
            )
        )
        self.selected: list[Optional[Snapshot]] = [None] * self.seeds
        self.first_paper_target: list = [None] * self.seeds  # (wall, env_steps) per seed
        self.last_wall = -math.inf
        self.curve: Optional[training.CsvLog] = None
        self.baseline: Optional[concurrent.futures.Future] = None
        self.compiled: Optional[concurrent.futures.Future] = None  # of the compiled sweep

    # --- lehpa_mjx.training's hooks ---------------------------------------------------
    def compile(
        self, abstract_state, resume: bool, after=None, baseline_after=None
    ) -> dict[str, concurrent.futures.Future]:
        """Starts the sweep's compile in the background once the future `after` is done, and
        the passive/oracle baseline (but where a resume may bring it, `restore`) once
        `baseline_after` is: the caller orders them against the training chunk's trace and
        compile (lehpa_mjx.training). Returns the futures by what they do."""
        abstract = _policy_params(abstract_state)
        env_key = self.env.program_key() if self.config.run.devices == 1 else None  # as training's
        key = None if env_key is None else repr((env_key, self.config.td3, self.seeds, self.cycles))
        self.compiled = cli.in_background(
            _after(after, lambda: compile_cache.trace(self.sweep, abstract, name="policy_sweep", key=key).compile())
        )
        started = {"evaluation sweep compiled": self.compiled}
        if not resume:
            baseline_key = None if env_key is None else repr((env_key, self.cycles))
            self.baseline = self._start_baseline(baseline_after, baseline_key)
            started["passive/oracle sweep compiled and run"] = self.baseline
        return started

    def _start_baseline(self, after=None, key: Optional[str] = None):
        """A future of the passive/oracle Baseline (numpy), once `after` (if any) is done;
        kept in the compilation cache under `key` (compile_cache.computed) where one is given."""
        sweep = protocol.make_baseline_sweep(self.config.env, cycles=self.cycles, model=self.env.model)

        def compute():  # jit's persistent cache keeps the program; `computed` its result
            return tuple(np.asarray(x) for x in jax.device_get(jax.jit(sweep)()))

        return cli.in_background(_after(after, lambda: compile_cache.computed("baseline", key, compute)))

    def open_log(
        self, out_dir: pathlib.Path, clock, keep_until_env_steps: Optional[int], scalars: tensorboard_log.ScalarLog
    ) -> None:
        """curve.csv (kept up to a resume's checkpoint) and the loop's TensorBoard writer.
        A fresh run's first evaluation by time comes eval_every_s into training, not on the
        untrained policy (lambda* 5.4 for the paper preset, 2.6 s of an H200's time that
        the first 30 s could not spare)."""
        self.out_dir, self.clock, self.scalars = out_dir, clock, scalars
        if self.last_wall == -math.inf:
            self.last_wall = clock()
        self.curve = training.CsvLog(out_dir / "curve.csv", CURVE_COLUMNS, keep_until_env_steps)

    def due(self, chunks: int, wall: float, run) -> bool:
        """By chunks: every eval_every_chunks (waiting for the sweep if it is still
        compiling, so that the evaluated steps do not depend on the machine); by time:
        once eval_every_s passed and the sweep and the baseline are ready (training goes
        on meanwhile)."""
        by_chunks = run.eval_every_chunks and chunks % run.eval_every_chunks == 0
        by_time = run.eval_every_s and wall - self.last_wall >= run.eval_every_s and self._ready()
        return bool(by_chunks or by_time)

    def wait_for_baseline(self) -> None:
        """Until the passive/oracle baseline is done (or failed: its waiter sees that)."""
        if self.baseline is not None:
            concurrent.futures.wait([self.baseline])

    def _ready(self) -> bool:
        return all(f is not None and f.done() for f in (self.compiled, self.baseline))

    def evaluate(self, state, env_steps: int) -> list[Evaluation]:
        assert self.compiled is not None, "compile() starts the sweep's compile"
        rms, terminated = jax.device_get(self.compiled.result()(_policy_params(state)))
        passive_rms = self.passive_and_oracle()[0]
        evals = [evaluation(rms[k], passive_rms, terminated[k]) for k in range(self.seeds)]
        self._record(state, evals, env_steps, self.clock())
        self.last_wall = self.clock()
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

    def _record(self, state, evals, env_steps: int, when: float) -> None:
        assert self.curve is not None
        for k, ev in enumerate(evals):
            row = _curve_row(k, when, env_steps, ev)
            self.curve.write(row)
            self.scalars.write("eval", row, env_steps, seed=k)
            if self.first_paper_target[k] is None and ev.paper_target_met:
                self.first_paper_target[k] = (when, env_steps)
            best = self.selected[k]
            if best is None or ev.score() > best.evaluation.score():
                self.selected[k] = Snapshot(ev, env_steps, when, _seed_slice(_policy_params(state), k))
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
