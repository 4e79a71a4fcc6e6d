"""Train a named config on several seeds at once, with the paper's evaluation during training.

  python -m lehpa_mjx.experiment --config best --seeds 3 --time-budget-s 480 \\
      --out experiments/results/best [--eval-every-s 15] [--progress]

The whole TD3 state is vmapped over seeds (one jitted program; seed k starts
from key `td3.seed + k`). Every `--eval-every-s` seconds of wall clock, every
seed's deterministic policy runs the walking-speed sweep of lehpa_mjx.eval
(five speeds, one warm-up and five measured cycles, from the same heel-strike
start as passive mode) and its global ratio lambda* (Eq. (9)) is logged.
Training stops when the time budget is spent; the final policies are evaluated
once more. Wall clock counts from the start of `run` (before the model is built):
compilation, the passive baseline and every evaluation are included.

Each seed keeps the evaluated snapshot it scores best on (targets met first,
then all speeds completed, then the lowest lambda*): the "selected" policy.
Writes into --out:
  config.json     the TrainConfig; command.txt: the command line
  log.csv         per chunk and seed: wall clock, env steps, training metrics
  events.out.tfevents.*   log.csv's and curve.csv's numbers for TensorBoard, per seed
                  (lehpa_mjx.tensorboard_log; `make tensorboard RUN=<out>`)
  curve.csv       per evaluation and seed: wall clock, env steps, lambda*, lambda_bar
                  of each component, the largest lambda, whether the targets are met
  curve.png       episode return, termination rate and lambda* against wall clock
  seed<k>/        seed k's selected policy, exported (lehpa_mjx.export layout)
  policy.bin, policy.json, policy.jax   the best seed's selected policy
  report.json, table.md, rms_*.png, ratios.png   its evaluation (lehpa_mjx.eval.report)
  summary.json    device, wall clock, time to the paper's lambda*, per seed and
                  mean/std: final and selected lambda*, targets met
`python -m lehpa_mjx.eval --policy <out>` re-evaluates the exported best policy
(with the cycle figures). Ctrl-C stops training and still writes everything.
"""

import argparse
import concurrent.futures
import csv
import dataclasses
import json
import math
import os
import pathlib
import sys
import threading
import time
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np
import tqdm

from lehpa_mjx import cli, env as env_lib, export, tensorboard_log
from lehpa_mjx.sim import constants
from lehpa_mjx import td3 as td3_lib
from lehpa_mjx import train as train_lib
from lehpa_mjx.eval import metrics, protocol, report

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
        return (self.completed and self.global_ratio <= BEST_TARGET_GLOBAL_RATIO
                and self.max_ratio < 1.0 and self.max_weighted_ratio <= 1.0)

    def score(self) -> tuple:
        """Larger is better: targets met, all speeds completed, lower lambda*."""
        return (self.best_targets_met, self.completed, -self.global_ratio)


def evaluation(rms_policy, rms_passive, terminated) -> Evaluation:
    ratios, weighted, lam = metrics.ratios_and_global(rms_policy, rms_passive)
    return Evaluation(np.asarray(rms_policy, np.float64), ratios, weighted,
                      lam if math.isfinite(lam) else math.inf, np.asarray(terminated, bool))


def _seed_slice(tree, k: int):
    return jax.tree.map(lambda x: np.asarray(x[k]), tree)


LOG_COLUMNS = ("seed", "wall_clock_s", "env_steps", "grad_updates", "steps_per_s", "episodes",
               "episode_return", "episode_length", "termination_rate", "reward_mean",
               "critic_loss", "actor_loss", "q_mean")
CURVE_COLUMNS = (("seed", "wall_clock_s", "env_steps", "global_ratio", "all_speeds_completed",
                  "max_ratio", "max_weighted_ratio", "paper_target_met", "best_targets_met")
                 + tuple(f"lambda_bar_{n}" for n in constants.HEI_COMPONENTS))


def _curve_row(seed, wall, env_steps, ev: Evaluation) -> dict:
    row = {"seed": seed, "wall_clock_s": round(wall, 2), "env_steps": env_steps,
           "global_ratio": ev.global_ratio, "all_speeds_completed": ev.completed,
           "max_ratio": ev.max_ratio, "max_weighted_ratio": ev.max_weighted_ratio,
           "paper_target_met": ev.paper_target_met, "best_targets_met": ev.best_targets_met}
    row.update({f"lambda_bar_{n}": float(v) for n, v in zip(constants.HEI_COMPONENTS, ev.weighted)})
    return row


def _mean_finite(values) -> float:
    """Mean over the seeds that finished episodes in the chunk (nan if none did)."""
    v = np.asarray(values, np.float64)
    return float(v[np.isfinite(v)].mean()) if np.isfinite(v).any() else math.nan


def _mean_std(values) -> dict:
    v = np.asarray(values, np.float64)
    return {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if v.size > 1 else 0.0,
            "min": float(v.min()), "max": float(v.max()), "values": v.tolist()}


def _in_background(fn, *args, **kwargs) -> concurrent.futures.Future:
    """fn(*args, **kwargs) in a daemon thread: Ctrl-C in the main thread ends the process
    at once instead of waiting minutes for a compile there (a pool's worker is joined)."""
    future: concurrent.futures.Future = concurrent.futures.Future()

    def work():
        try:
            future.set_result(fn(*args, **kwargs))
        except BaseException as err:  # handed to whoever waits on the result
            future.set_exception(err)
    threading.Thread(target=work, daemon=True).start()
    return future


def run(config: train_lib.TrainConfig, out_dir, *, name: str = "custom", seeds: int = 3,
        time_budget_s: float = 480.0, max_env_steps: Optional[int] = None,
        eval_every_s: float = 15.0, eval_cycles: int = constants.EVAL_CYCLES, progress: bool = False,
        command: Optional[str] = None) -> dict:
    """Trains `seeds` seeds of `config` for `time_budget_s` (or until `max_env_steps` per
    seed), writes out_dir (module docstring)."""
    start = time.perf_counter()
    wall = lambda: time.perf_counter() - start
    if seeds < 1:
        raise ValueError(f"seeds must be >= 1, got {seeds}")
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "config.json").write_text(json.dumps(config.to_dict(), indent=2) + "\n")
    (out_dir / "command.txt").write_text((command or " ".join(sys.argv)) + "\n")

    env = env_lib.ExoEnv(config.env)
    cfg = config.td3
    learner = td3_lib.make_train(env, cfg)
    init = jax.jit(jax.vmap(learner.init_fn))
    chunk = jax.jit(jax.vmap(learner.chunk_fn, in_axes=(0, None)), static_argnums=1,
                    donate_argnums=0)
    networks = td3_lib.make_networks_for(env.observation_size, env.action_size, cfg, env.mirror_indices)
    policy_sweep = jax.jit(jax.vmap(protocol.make_policy_sweep(
        lambda p, obs: networks.policy(p["actor"], p["normalizer"], obs), config.env,
        cycles=eval_cycles, model=env.model)))

    keys = jax.vmap(jax.random.key)(cfg.seed + jnp.arange(seeds))
    eval_params = lambda ts: {"actor": ts.learner.actor_params, "normalizer": ts.normalizer}
    abstract_ts = jax.eval_shape(init, keys)
    abstract_params = eval_params(abstract_ts)
    # Every compile runs in a thread (XLA compiles release the GIL), the passive/oracle
    # sweep and the evaluation's beside the training's: minutes of wall clock on a GPU.
    # The main thread only waits, so Ctrl-C reaches it at once (in a compile it would
    # wait for the compile to end).
    baseline_future = _in_background(protocol.run_sweep, None, config.env, cycles=eval_cycles,
                                     model=env.model)
    sweep_future = _in_background(lambda: policy_sweep.lower(abstract_params).compile())
    chunk_future = _in_background(lambda: chunk.lower(abstract_ts, config.run.chunk_iterations).compile())
    print("compiling the training step, the evaluation sweep and the passive/oracle sweep...",
          flush=True)
    ts = _in_background(init, keys).result()

    def passive_and_oracle():
        baseline = baseline_future.result()
        return baseline.rms[0], evaluation(baseline.rms[1], baseline.rms[0], baseline.terminated[1])

    def evaluate_all(ts) -> list[Evaluation]:
        rms, terminated = jax.device_get(sweep_future.result()(eval_params(ts)))
        passive_rms, _ = passive_and_oracle()
        return [evaluation(rms[k], passive_rms, terminated[k]) for k in range(seeds)]

    log = td3_lib.learner.CsvLog(out_dir / "log.csv", LOG_COLUMNS)
    curve = td3_lib.learner.CsvLog(out_dir / "curve.csv", CURVE_COLUMNS)
    scalars = tensorboard_log.ScalarLog(out_dir)
    selected: list = [None] * seeds  # (Evaluation, env_steps, wall, params on the host)
    first_paper_target: list = [None] * seeds  # (wall, env_steps)
    last_eval_wall = -math.inf
    iterations = config.run.chunk_iterations
    bar = tqdm.tqdm(total=int(time_budget_s), unit="s", disable=not progress, dynamic_ncols=True)
    stopped_by = "budget"  # the time budget or max_env_steps
    state_nonfinite = False

    def record(ts, evals, when):
        env_steps = int(np.asarray(ts.iteration)[0]) * cfg.num_envs
        for k, ev in enumerate(evals):
            row = _curve_row(k, when, env_steps, ev)
            curve.write(row)
            scalars.write("eval", row, env_steps, seed=k)
            if first_paper_target[k] is None and ev.paper_target_met:
                first_paper_target[k] = (when, env_steps)
            if selected[k] is None or ev.score() > selected[k][0].score():
                params = {"actor": _seed_slice(ts.learner.actor_params, k),
                          "normalizer": _seed_slice(ts.normalizer, k)}
                selected[k] = (ev, env_steps, when, params)
        lams = ", ".join(f"{ev.global_ratio:.3f}{'' if ev.completed else ' (terminated)'}"
                         for ev in evals)
        tqdm.tqdm.write(f"[{when:6.1f} s] eval at {env_steps} env steps/seed: lambda* {lams}; "
                        f"max lambda {max(ev.max_ratio for ev in evals):.2f}")

    try:
        env_steps = 0
        while wall() < time_budget_s and (max_env_steps is None or env_steps < max_env_steps):
            t0 = time.perf_counter()
            ts, m = chunk_future.result()(ts)  # the compiled chunk of `iterations` iterations
            m = jax.device_get(m)
            seconds = time.perf_counter() - t0
            if np.any(m["nonfinite"]):
                state_nonfinite = True
                stopped_by = (f"non-finite parameters or metrics in seed(s) "
                              f"{np.flatnonzero(m['nonfinite']).tolist()} at iteration "
                              f"{int(m['iteration'][0])}")
                tqdm.tqdm.write(f"error: {stopped_by}; exporting the snapshots selected so far")
                break
            now = wall()
            env_steps = int(m["iteration"][0]) * cfg.num_envs
            for k in range(seeds):
                row = {"seed": k, "wall_clock_s": round(now, 2), "env_steps": env_steps,
                       "steps_per_s": iterations * cfg.num_envs * seeds / seconds,
                       **{c: float(m[c][k]) for c in LOG_COLUMNS[3:] if c in m}}
                log.write(row)
                scalars.write("train", row, env_steps, seed=k)
            bar.n = min(int(now), bar.total)
            bar.set_postfix(ret=f"{_mean_finite(m['episode_return']):.3g}",
                            term=f"{_mean_finite(m['termination_rate']):.2f}",
                            sps=f"{iterations * cfg.num_envs * seeds / seconds:.0f}", refresh=True)
            if now - last_eval_wall >= eval_every_s:
                evals = evaluate_all(ts)
                record(ts, evals, wall())
                last_eval_wall = wall()
    except KeyboardInterrupt:
        if env_steps == 0:  # still compiling the first chunk: nothing trained
            raise
        stopped_by = "interrupted (Ctrl-C)"
        tqdm.tqdm.write("interrupted: evaluating and writing what there is")
    finally:
        bar.close()
        log.close()
    final_wall = wall()
    final = None
    # Not a non-finite state, nor one donated to a chunk that Ctrl-C stopped.
    if not state_nonfinite and not any(x.is_deleted() for x in jax.tree.leaves(ts)):
        final = evaluate_all(ts)
        record(ts, final, wall())
    curve.close()
    scalars.close()
    if any(s is None for s in selected):
        raise RuntimeError(f"stopped ({stopped_by}) before every seed was evaluated; "
                           f"nothing to export (log: {out_dir / 'log.csv'})")

    best_seed = max(range(seeds), key=lambda k: selected[k][0].score())
    for k in [best_seed] + [j for j in range(seeds) if j != best_seed]:
        ev, env_steps, when, params = selected[k]
        source = {"kind": "lehpa_mjx.experiment", "config": name, "seed": cfg.seed + k,
                  "env_steps": env_steps, "wall_clock_s": when}
        for target in ([out_dir / f"seed{k}"] + ([out_dir] if k == best_seed else [])):
            export.export_params(target, params["actor"], params["normalizer"], cfg,
                                 training_config=config.to_dict(), env_config=config.env.to_dict(),
                                 source=source)
    passive_rms, oracle = passive_and_oracle()
    tqdm.tqdm.write(f"oracle lambda* {oracle.global_ratio:.3f}")
    ev_best = selected[best_seed][0]
    summary_eval = metrics.summarise(
        ev_best.rms, passive_rms, terminated=ev_best.terminated.tolist(),
        policy={"kind": "exported", "path": str(out_dir), "config": name, "seed": cfg.seed + best_seed},
        config={"env": config.env.to_dict(), "cycles": constants.EVAL_CYCLES, "warmup_cycles": 1})
    summary_eval["oracle_global_ratio"] = oracle.global_ratio
    summary_eval["device"] = jax.devices()[0].device_kind
    report.write_report(out_dir, summary_eval)

    summary = {
        "config": name, "description": config.description, "seeds": seeds,
        "device": jax.devices()[0].device_kind, "backend": jax.default_backend(),
        "date": time.strftime("%Y-%m-%d"), "time_budget_s": time_budget_s,
        "stopped_by": stopped_by, "train_wall_clock_s": final_wall, "wall_clock_s": wall(),
        "env_steps_per_seed": selected[0][1] if final is None else int(
            np.asarray(ts.iteration)[0]) * cfg.num_envs,
        "eval_cycles": eval_cycles,
        "oracle_global_ratio": oracle.global_ratio,
        "targets": {"paper": f"lambda* <= {PAPER_TARGET_GLOBAL_RATIO}, no early termination",
                    "best": f"lambda* <= {BEST_TARGET_GLOBAL_RATIO}, every Table 4 lambda < 1 at "
                            "every speed and lambda_bar <= 1, no early termination"},
        "time_to_paper_target_s": [t[0] if t else None for t in first_paper_target],
        "env_steps_to_paper_target": [t[1] if t else None for t in first_paper_target],
        "final": _seed_summary(final) if final is not None else None,
        "selected": _seed_summary([s[0] for s in selected]),
        "selected_env_steps": [s[1] for s in selected],
        "selected_wall_clock_s": [s[2] for s in selected],
        "best_seed": best_seed,
        "exported": {"seed": cfg.seed + best_seed, "global_ratio": ev_best.global_ratio},
    }
    reached = [t for t in summary["time_to_paper_target_s"] if t is not None]
    if reached:
        summary["time_to_paper_target_s_stats"] = _mean_std(reached)
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    plot_curve(out_dir / "curve.png", out_dir / "log.csv", out_dir / "curve.csv", name)
    tqdm.tqdm.write(f"[{wall():6.1f} s] wrote {out_dir} (training stopped at {final_wall:.0f} s: "
                    f"{stopped_by})")
    return summary


def _seed_summary(evals: list) -> dict:
    return {"global_ratio": _mean_std([e.global_ratio for e in evals]),
            "max_ratio": _mean_std([e.max_ratio for e in evals]),
            "max_weighted_ratio": _mean_std([e.max_weighted_ratio for e in evals]),
            "all_speeds_completed": [e.completed for e in evals],
            "paper_target_met": [e.paper_target_met for e in evals],
            "best_targets_met": [e.best_targets_met for e in evals],
            "weighted_ratio": {n: _mean_std([e.weighted[i] for e in evals])
                               for i, n in enumerate(constants.HEI_COMPONENTS)}}


def _read(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def plot_curve(out_path, log_path, curve_path, title: str):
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
        axes[2].plot([float(r["wall_clock_s"]) for r in evals],
                     [float(r["global_ratio"]) for r in evals], marker=".")
    axes[2].axhline(PAPER_TARGET_GLOBAL_RATIO, color="k", ls="--", lw=0.8, label="paper 0.65")
    axes[2].axhline(BEST_TARGET_GLOBAL_RATIO, color="g", ls=":", lw=0.8, label="goal 0.45")
    axes[2].axhline(1.0, color="grey", lw=0.5)
    axes[2].set_ylim(0.0, 1.5)
    for ax, label in zip(axes, ("training episode return", "training termination rate",
                                "lambda* (Eq. 9), periodic eval")):
        ax.set_xlabel("wall clock, compile included (s)")
        ax.set_title(label, fontsize=10)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    axes[2].legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(out_path, dpi=110)
    plt.close(fig)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--config", required=True, help="name in experiments/configs, JSON file or inline JSON")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--time-budget-s", type=float, default=480.0,
                        help="stop training after this much wall clock (then evaluate and export)")
    parser.add_argument("--max-env-steps", type=int, help="also stop at this many env steps per seed")
    parser.add_argument("--eval-every-s", type=float, default=15.0)
    parser.add_argument("--eval-cycles", type=int, default=constants.EVAL_CYCLES,
                        help="measured gait cycles per speed in the evaluations")
    parser.add_argument("--out", type=pathlib.Path, required=True)
    parser.add_argument("--progress", action="store_true")
    cli.add_verbose(parser)
    args = parser.parse_args(argv)
    jax.config.update("jax_default_matmul_precision",
                      os.environ.get("JAX_DEFAULT_MATMUL_PRECISION", "highest"))
    name, config = train_lib.load_config(args.config)
    print(f"config {name}: {config.description}; {args.seeds} seeds x {config.td3.num_envs} envs on "
          f"{jax.devices()[0].device_kind}; budget {args.time_budget_s:.0f} s", flush=True)
    try:
        summary = run(config, args.out, name=name, seeds=args.seeds, time_budget_s=args.time_budget_s,
                      max_env_steps=args.max_env_steps, eval_every_s=args.eval_every_s,
                      eval_cycles=args.eval_cycles, progress=args.progress,
                      command="python -m lehpa_mjx.experiment " + " ".join(
                          argv if argv is not None else sys.argv[1:]))
    except KeyboardInterrupt:  # Ctrl-C once training runs is handled inside `run`
        print("interrupted before the first training step: nothing to save", file=sys.stderr)
        sys.stdout.flush()
        sys.stderr.flush()
        # Not a normal shutdown: tearing down a daemon thread inside an XLA compile can
        # abort the interpreter ("FATAL: exception not rethrown").
        os._exit(130)
    sel = summary["selected"]["global_ratio"]
    fin = summary["final"]["global_ratio"] if summary["final"] else {"mean": math.nan, "std": math.nan}
    print(f"lambda* selected {sel['mean']:.3f} +- {sel['std']:.3f} (seeds {sel['values']}), final "
          f"{fin['mean']:.3f} +- {fin['std']:.3f}; oracle {summary['oracle_global_ratio']:.3f}; "
          f"time to lambda* <= 0.65: {summary['time_to_paper_target_s']}; best targets met "
          f"(selected): {summary['selected']['best_targets_met']}; stopped by {summary['stopped_by']}")
    return 0 if summary["stopped_by"] == "budget" else 1


if __name__ == "__main__":
    sys.exit(cli.run(main))
