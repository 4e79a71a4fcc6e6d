"""`make train`: TD3 (lehpa_mjx.td3) on the E2EDRL environment, lehpa_mjx.training's loop.

  python -m lehpa_mjx.train [--config NAME_OR_JSON] [--run-dir runs/<name>]
                            [--resume RUN_DIR [--step N]] [--total-steps N] [--devices N]
                            [--no-progress]

--config: a name in experiments/configs/ (best, cpu, paper, ...), a JSON file or inline
JSON (default: best.json on a GPU, cpu.json otherwise), with sections `env` (EnvConfig),
`td3` (TD3Config), `run` (training.RunConfig) and an optional `description`; an unknown
key is a ValueError before anything compiles. --resume continues a run exactly from its
newest checkpoint that restores (--step N: from checkpoints/N); --devices trains on that
many devices (td3.data_shards a multiple of it). What a run writes, resuming and rolling
back: docs/getting-started.md.
"""

import argparse
import datetime
import json
import os
import pathlib
import sys

from lehpa_mjx.infra import runtime

if __name__ == "__main__":  # before jax and mujoco load: their flags, GL backend and logging
    runtime.configure()

import jax

from lehpa_mjx.infra import cli
from lehpa_mjx import training
from lehpa_mjx.sim import constants


def _config_of(args, parser) -> tuple[str, training.TrainConfig, pathlib.Path]:
    """(name, config, run dir) of a fresh run or of the run that --resume continues."""
    if args.step is not None and args.resume is None:
        parser.error("--step N needs --resume RUN_DIR")
    if args.resume is None:
        name, config = training.load_config(args.config or training.default_config_name())
        stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
        return name, config, args.run_dir or constants.RUNS_DIR / f"{name}-{stamp}"
    if args.config is not None:
        parser.error("--resume uses the run's saved config; do not pass --config")
    saved = args.resume / "config.json"
    if not saved.is_file():
        parser.error(f"--resume {args.resume}: no config.json there")
    try:
        config = training.TrainConfig.from_recorded(json.loads(saved.read_text()))
    except (ValueError, TypeError, AttributeError) as err:  # a bad key or value, or not JSON
        raise ValueError(f"{saved}: {err}") from err  # one line and exit code 2 (lehpa_mjx.infra.cli)
    return args.resume.name, config, args.resume


def _print_summary(summary: dict) -> None:
    sel, t = summary["selected"]["global_ratio"], summary["training"]
    rate = t.get("env_steps_per_s")
    print(
        f"summary: {summary['env_steps_per_seed']} env steps per seed, {summary['train_wall_clock_s']:.0f} s "
        f"of training, {rate or float('nan'):.0f} env steps/s ({summary['device']})"
    )
    if "episode_return_first" in t:
        print(
            f"  episode return     first {t['episode_return_first']:.2f} -> last {t['episode_return_last']:.2f}; "
            f"termination rate {t['termination_rate_first']:.2f} -> {t['termination_rate_last']:.2f}"
        )
    print(
        f"  lambda* (Eq. 9) of the selected policy: {sel['values']} (oracle "
        f"{summary['oracle_global_ratio']:.3f}); stopped by {summary['stopped_by']}"
    )


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--config", help="name in experiments/configs, JSON file or inline JSON")
    parser.add_argument("--run-dir", type=pathlib.Path, help="default runs/<config>-<time>")
    parser.add_argument("--resume", type=pathlib.Path, help="continue the run in this directory")
    parser.add_argument(
        "--step",
        type=int,
        help="with --resume: the checkpoint (env step) to continue from (default: the newest that restores)",
    )
    parser.add_argument("--total-steps", type=int, help="override run.total_env_steps")
    parser.add_argument("--devices", type=int, help="override run.devices (default 1)")
    parser.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="a progress bar (default on; --no-progress for plain log lines)",
    )
    cli.add_verbose(parser)
    args = parser.parse_args(argv)
    # Full float32 matmuls in physics and networks (TF32 hurts RL, mujoco_playground#86).
    jax.config.update("jax_default_matmul_precision", os.environ.get("JAX_DEFAULT_MATMUL_PRECISION", "highest"))
    name, config, run_dir = _config_of(args, parser)
    if args.total_steps is not None:
        config = config.with_run(total_env_steps=args.total_steps)
    if args.devices is not None:
        config = config.with_run(devices=args.devices)
    print(f"config {name}: {config.description}".rstrip(": "))
    print(
        f"device {jax.devices()[0].device_kind} x{config.run.devices}; run dir {run_dir}; "
        f"{config.run.seeds} seed(s) x {config.td3.num_envs} envs, {config.run.total_env_steps} env steps, "
        f"K={config.td3.grad_updates_per_step}, batch {config.td3.batch_size}, "
        f"networks {config.td3.actor_hidden}/{config.td3.critic_hidden}",
        flush=True,
    )
    try:
        summary = training.run(
            config,
            run_dir,
            name=name,
            resume=args.resume is not None,
            resume_step=args.step,
            progress=args.progress,
            command="python -m lehpa_mjx.train " + " ".join(argv if argv is not None else sys.argv[1:]),
        )
    except KeyboardInterrupt:
        cli.exit_interrupted_before_training()
    except training.NothingToExport as stop:
        print(f"{stop}; continue with: make train RESUME={run_dir}", file=sys.stderr)
        return 130 if stop.stopped_by.startswith("interrupted") else 1
    _print_summary(summary)
    print(f"wrote {run_dir}/ (log.csv, curve.csv, checkpoints/, policy.json, report.json, summary.json)")
    if summary["stopped_by"] != "budget":
        print(f"stopped ({summary['stopped_by']}); continue with: make train RESUME={run_dir}", file=sys.stderr)
        return 130 if summary["stopped_by"].startswith("interrupted") else 1
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main))
