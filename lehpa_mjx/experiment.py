"""Train a named config on several seeds at once, with the paper's evaluation during training.

  python -m lehpa_mjx.experiment --config best --seeds 3 --time-budget-s 480 \\
      --out experiments/results/best [--eval-every-s 15] [--max-env-steps N] [--no-progress]

The loop of `make train` (lehpa_mjx.training), with the config's run section set from
the command line: `--seeds` seeds vmapped in one program (seed k from key td3.seed + k),
stopped after `--time-budget-s` of wall clock (compile, the passive baseline and every
evaluation included) or at `--max-env-steps` per seed, the paper's sweep every
`--eval-every-s` seconds, and no checkpoints unless `--checkpoint-every-chunks N` (the
replay buffers make them gigabytes, and --out is often a committed results folder).
--out receives what a training run writes (docs/getting-started.md); summary.json adds the
time to the paper's lambda*, the final and selected lambda* and whether targets are met.
"""

import argparse
import math
import os
import pathlib
import sys

from lehpa_mjx.infra import runtime

if __name__ == "__main__":  # before jax and mujoco load: their flags, GL backend and logging
    runtime.configure()

import jax

from lehpa_mjx.infra import cli, timeline
from lehpa_mjx import training
from lehpa_mjx.sim import constants

timeline.mark_startup("imported")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--config", required=True, help="name in experiments/configs, JSON file or inline JSON")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument(
        "--time-budget-s",
        type=float,
        default=480.0,
        help="stop training after this much wall clock (then evaluate and export)",
    )
    parser.add_argument("--max-env-steps", type=int, default=0, help="also stop at this many env steps per seed")
    parser.add_argument("--eval-every-s", type=float, default=15.0)
    parser.add_argument(
        "--eval-cycles",
        type=int,
        default=constants.EVAL_CYCLES,
        help="measured gait cycles per speed in the evaluations",
    )
    parser.add_argument("--checkpoint-every-chunks", type=int, default=0, help="0 (default): no checkpoints")
    parser.add_argument("--out", type=pathlib.Path, required=True)
    parser.add_argument(
        "--progress", action=argparse.BooleanOptionalAction, default=True, help="a progress bar (default on)"
    )
    cli.add_verbose(parser)
    args = parser.parse_args(argv)
    jax.config.update("jax_default_matmul_precision", os.environ.get("JAX_DEFAULT_MATMUL_PRECISION", "highest"))
    name, config = training.load_config(args.config)
    config = config.with_run(
        seeds=args.seeds,
        time_budget_s=args.time_budget_s,
        total_env_steps=args.max_env_steps,
        eval_every_s=args.eval_every_s,
        eval_every_chunks=0,
        eval_cycles=args.eval_cycles,
        checkpoint_every_chunks=args.checkpoint_every_chunks,
    )
    device = jax.devices()[0].device_kind
    timeline.mark_startup("device up")
    print(
        f"config {name}: {config.description}; {args.seeds} seeds x {config.td3.num_envs} envs on "
        f"{device}; budget {args.time_budget_s:.0f} s",
        flush=True,
    )
    command = "python -m lehpa_mjx.experiment " + " ".join(argv if argv is not None else sys.argv[1:])
    try:
        summary = training.run(config, args.out, name=name, progress=args.progress, command=command)
    except KeyboardInterrupt:  # Ctrl-C once training runs is handled inside the loop
        cli.exit_interrupted_before_training()
    except training.NothingToExport as stop:
        print(f"{stop} (log: {args.out / 'log.csv'})", file=sys.stderr)
        return 130 if stop.stopped_by.startswith("interrupted") else 1
    sel = summary["selected"]["global_ratio"]
    fin = summary["final"]["global_ratio"] if summary["final"] else {"mean": math.nan, "std": math.nan}
    print(
        f"lambda* selected {sel['mean']:.3f} +- {sel['std']:.3f} (seeds {sel['values']}), final "
        f"{fin['mean']:.3f} +- {fin['std']:.3f}; oracle {summary['oracle_global_ratio']:.3f}; "
        f"time to lambda* <= 0.65: {summary['time_to_paper_target_s']}; best targets met "
        f"(selected): {summary['selected']['best_targets_met']}; stopped by {summary['stopped_by']}"
    )
    return 0 if summary["stopped_by"] == "budget" else 1


if __name__ == "__main__":
    sys.exit(cli.run(main))
