"""The end of a run: every seed's selected policy exported (seed<k>/, and the best seed's
at the top of the run), the exported policy's report, summary.json (time to the paper's
lambda*, the final and selected lambda* over seeds, whether the targets are met) and
curve.png (`write_results`)."""

import csv
import json
import pathlib
import time

import jax
import numpy as np
import tqdm

from lehpa_mjx.eval import metrics, report
from lehpa_mjx.export import write as export_write
from lehpa_mjx.sim import constants
from lehpa_mjx.training import evaluation as evaluation_lib


class NothingToExport(RuntimeError):
    """The run stopped before every seed had an evaluation (Ctrl-C or a non-finite state
    early on): there is no selected policy to export; its checkpoints, if any, remain."""

    def __init__(self, stopped_by: str):
        super().__init__(f"stopped ({stopped_by}) before every seed was evaluated: nothing exported")
        self.stopped_by = stopped_by


def write_results(evaluation, out_dir: pathlib.Path, outcome) -> dict:
    """A run's results from its evaluation during training (a training.evaluation.PaperEvaluation)
    and its loop's Outcome: the exports, the report, summary.json (returned) and curve.png."""
    selection = evaluation.selection
    assert selection.curve is not None  # the loop opened it
    final = outcome.final_evaluations
    selection.curve.close()
    selected = [s for s in selection.selected if s is not None]
    if len(selected) < evaluation.seeds:
        raise NothingToExport(outcome.stopped_by)
    best_seed = max(range(evaluation.seeds), key=lambda k: selected[k].evaluation.score())
    _export(evaluation, out_dir, best_seed)
    passive_rms, oracle = evaluation.passive_and_oracle()
    tqdm.tqdm.write(f"oracle lambda* {oracle.global_ratio:.3f}")
    _report(evaluation, out_dir, best_seed, passive_rms, oracle)
    summary = _summary(evaluation, outcome, final, best_seed, oracle)
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    plot_curve(out_dir / "curve.png", out_dir / "log.csv", out_dir / "curve.csv", evaluation.name)
    tqdm.tqdm.write(
        f"[{evaluation.clock():6.1f} s] wrote {out_dir} (training stopped at "
        f"{outcome.wall_clock_s:.0f} s: {outcome.stopped_by})"
    )
    return summary


def _export(evaluation, out_dir: pathlib.Path, best_seed: int) -> None:
    """Every seed's selected policy into seed<k>/, the best seed's also at the top of the run."""
    cfg = evaluation.config.td3
    for k in [best_seed] + [j for j in range(evaluation.seeds) if j != best_seed]:
        snap = evaluation.selection.selected[k]
        assert snap is not None
        source = {
            "kind": "lehpa_mjx.training",
            "config": evaluation.name,
            "seed": cfg.seed + k,
            "env_steps": snap.env_steps,
            "wall_clock_s": snap.wall_clock_s,
        }
        for target in [out_dir / f"seed{k}"] + ([out_dir] if k == best_seed else []):
            export_write.export_params(
                target,
                snap.params["actor"],
                snap.params["normalizer"],
                cfg,
                training_config=evaluation.config.to_dict(),
                env_config=evaluation.config.env.to_dict(),
                source=source,
            )


def _report(evaluation, out_dir, best_seed, passive_rms, oracle) -> None:
    """report.json, table.md and the figures of the exported (the best seed's) policy."""
    snap = evaluation.selection.selected[best_seed]
    assert snap is not None
    ev = snap.evaluation
    summary = metrics.summarise(
        ev.rms,
        passive_rms,
        terminated=ev.terminated.tolist(),
        policy={
            "kind": "exported",
            "path": str(out_dir),
            "config": evaluation.name,
            "seed": evaluation.config.td3.seed + best_seed,
        },
        config={"env": evaluation.config.env.to_dict(), "cycles": evaluation.cycles, "warmup_cycles": 1},
    )
    summary["oracle_global_ratio"] = oracle.global_ratio
    summary["device"] = jax.devices()[0].device_kind
    report.write_report(out_dir, summary)


def _summary(evaluation, outcome, final, best_seed: int, oracle) -> dict:
    """summary.json's dict."""
    selection, config = evaluation.selection, evaluation.config
    selected = [s for s in selection.selected if s is not None]
    reached = [t for t in selection.first_paper_target if t is not None]
    summary = {
        "config": evaluation.name,
        "description": config.description,
        "seeds": evaluation.seeds,
        "device": jax.devices()[0].device_kind,
        "backend": jax.default_backend(),
        "date": time.strftime("%Y-%m-%d"),
        "time_budget_s": config.run.time_budget_s,
        "total_env_steps": config.run.total_env_steps,
        "stopped_by": outcome.stopped_by,
        "train_wall_clock_s": outcome.wall_clock_s,
        "wall_clock_s": evaluation.clock(),
        "env_steps_per_seed": outcome.env_steps,
        "eval_cycles": evaluation.cycles,
        "oracle_global_ratio": oracle.global_ratio,
        "targets": {
            "paper": f"lambda* <= {evaluation_lib.PAPER_TARGET_GLOBAL_RATIO}, no early termination",
            "best": f"lambda* <= {evaluation_lib.BEST_TARGET_GLOBAL_RATIO}, every Table 4 lambda < 1 at "
            "every speed and lambda_bar <= 1, no early termination",
        },
        "time_to_paper_target_s": [t[0] if t else None for t in selection.first_paper_target],
        "env_steps_to_paper_target": [t[1] if t else None for t in selection.first_paper_target],
        "final": seed_summary(final) if final is not None else None,
        "selected": seed_summary([s.evaluation for s in selected]),
        "selected_env_steps": [s.env_steps for s in selected],
        "selected_wall_clock_s": [s.wall_clock_s for s in selected],
        "best_seed": best_seed,
        "exported": {
            "seed": config.td3.seed + best_seed,
            "global_ratio": selected[best_seed].evaluation.global_ratio,
        },
        "training": training_summary(evaluation.out_dir / "log.csv"),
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
    axes[2].axhline(evaluation_lib.PAPER_TARGET_GLOBAL_RATIO, color="k", ls="--", lw=0.8, label="paper 0.65")
    axes[2].axhline(evaluation_lib.BEST_TARGET_GLOBAL_RATIO, color="g", ls=":", lw=0.8, label="goal 0.45")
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
