"""`make train`: TD3 (lehpa_mjx.td3) on the E2EDRL environment (lehpa_mjx.env).

  python -m lehpa_mjx.train [--config NAME_OR_JSON] [--run-dir runs/<name>]
                            [--resume RUN_DIR [--step N]] [--total-steps N] [--devices N]
                            [--no-progress]

--config: a name in experiments/configs/ (gpu, cpu, paper), a path to a JSON
file, or inline JSON; default: best.json on a GPU, cpu.json otherwise. A config
has sections `env` (EnvConfig), `td3` (TD3Config, optionally "preset"), `run`
(RunConfig) and an optional `description`; unknown keys are a ValueError before
anything compiles. --resume continues a run exactly from its newest checkpoint
that restores (a corrupt or partial one is named, set aside as <step>.corrupt, and
the next older one used), with its saved config (--total-steps may extend it);
--step N resumes from checkpoints/N instead, setting the newer ones aside as
<step>.rolled_back. --devices (run.devices,
default 1) trains on that many devices of the backend (td3.make_train with a
mesh); td3.data_shards must be a multiple of it, and a run may resume on another
device count, as the learner's math depends on td3.data_shards only.

Writes RUN_DIR/: config.json (the whole config), td3_config.json (the learner's,
checked on resume), log.csv (one row per chunk) and its TensorBoard events
(lehpa_mjx.tensorboard_log; `make tensorboard RUN=RUN_DIR`), eval.csv (deterministic policy
and passive mode on fixed starts, if run.eval_every_chunks), checkpoints/,
policy/ (final actor and normaliser, td3.load_policy) and summary.json (episode
return first vs last chunk, termination rate, env steps/s, wall clock).
"""

import argparse
import csv
import dataclasses
import datetime
import json
import math
import os
import pathlib
import sys
import time
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import tqdm

from lehpa_mjx import cli, config_util, env as env_lib, tensorboard_log
from lehpa_mjx.sim import constants
from lehpa_mjx import td3 as td3_lib
from lehpa_mjx.eval import metrics, protocol

CONFIG_DIR = constants.CONFIGS_DIR
RUNS_DIR = constants.RUNS_DIR
SECTIONS = ("env", "td3", "run", "description")


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """The host loop: how long, how often to checkpoint and evaluate."""

    total_env_steps: int = 200_000  # rounded up to whole chunks
    chunk_iterations: int = 50  # iterations (one step of every env) per jitted chunk
    checkpoint_every_chunks: int = 10
    max_checkpoints: int = 3
    eval_every_chunks: int = 0  # 0 = no evaluation
    eval_envs: int = 16  # fixed starts (eval_seed) of the evaluation, one episode each
    eval_seed: int = 12345
    # > 0: each evaluation also runs the paper's walking-speed sweep (lehpa_mjx.eval's,
    # this many measured cycles per speed) and logs lambda* (Eq. (9)) beside the episodes.
    eval_sweep_cycles: int = 0
    devices: int = 1  # the first `devices` devices of the backend share envs and replay data

    def __post_init__(self):
        for name, low in (("total_env_steps", 1), ("chunk_iterations", 1),
                          ("checkpoint_every_chunks", 1), ("max_checkpoints", 1),
                          ("eval_every_chunks", 0), ("eval_envs", 1), ("eval_seed", 0),
                          ("eval_sweep_cycles", 0), ("devices", 1)):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < low:
                raise ValueError(f"RunConfig.{name} must be an int >= {low}, got {value!r}")

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> "RunConfig":
        return config_util.strict_from_dict(cls, values)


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
                f"env.normalized_actions={self.env.normalized_actions}")
        if self.env.scale_observations and self.td3.normalize_observations:
            raise ValueError("env.scale_observations and td3.normalize_observations are both on: "
                             "keep one normaliser (the learner's running one is the default)")
        if not self.env.time_limit:
            raise ValueError("env.time_limit must be true for TD3 (the env owns the time limit)")
        if self.td3.data_shards % self.run.devices:
            raise ValueError(
                f"td3.data_shards ({self.td3.data_shards}) must be a multiple of run.devices "
                f"({self.run.devices}): envs and replay data are split over the devices")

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
        return cls(env=env_lib.EnvConfig.from_dict(values.get("env", {})),
                   td3=td3_lib.TD3Config.from_dict(values.get("td3", {})),
                   run=RunConfig.from_dict(values.get("run", {})), description=description)

    def to_dict(self) -> dict:
        return {"description": self.description, "env": self.env.to_dict(),
                "td3": self.td3.to_dict(), "run": dataclasses.asdict(self.run)}


def default_config_name() -> str:
    """best (experiments/results/best) on a GPU backend, cpu otherwise."""
    return "best" if on_gpu() else "cpu"


def on_gpu() -> bool:
    return jax.default_backend() in ("gpu", "cuda", "rocm")


def load_config(name_or_json: str) -> tuple[str, TrainConfig]:
    """(name, config) from a name in experiments/configs, a JSON file path, or inline JSON."""
    text = name_or_json.strip()
    if text.startswith("{"):
        name, source = "custom", text
    else:
        path = pathlib.Path(text)
        if not path.suffix:
            path = CONFIG_DIR / f"{text}.json"
        if not path.is_file():
            known = sorted(p.stem for p in CONFIG_DIR.glob("*.json"))
            raise FileNotFoundError(f"config {name_or_json!r}: no file {path}; known names: {known}")
        name, source = path.stem, path.read_text()
    try:
        values = json.loads(source)
    except json.JSONDecodeError as err:
        raise ValueError(f"config {name_or_json!r} is not valid JSON: {err}") from err
    return name, TrainConfig.from_dict(values)


# --- evaluation ---------------------------------------------------------------------
def make_rollout(env: env_lib.ExoEnv, n_envs: int, seed: int):
    """Jitted `rollout(policy_fn_params, ...)`: one episode from each of n fixed starts."""
    keys = jax.random.split(jax.random.key(seed), n_envs)
    steps = env.config.horizon_steps

    def rollout(policy):
        state = jax.vmap(env.reset)(keys)

        def body(carry, _):
            state, alive, ret, length, term, hei = carry
            nxt = jax.vmap(env.step)(state, policy(state))
            ret = ret + jnp.where(alive, nxt.reward, 0.0)
            hei = hei + jnp.where(alive, nxt.metrics["hei_abs_mean"], 0.0)
            term = term + jnp.where(alive, nxt.metrics["termination"], 0.0)
            length = length + alive
            alive = alive * (1.0 - nxt.done)
            return (nxt, alive, ret, length, term, hei), None

        z = jnp.zeros(n_envs)
        (_, _, ret, length, term, hei), _ = jax.lax.scan(
            body, (state, jnp.ones(n_envs), z, z, z, z), None, length=steps)
        return {"return": jnp.mean(ret), "length": jnp.mean(length),
                "termination_rate": jnp.mean(term),
                "hei_abs_mean": jnp.sum(hei) / jnp.maximum(jnp.sum(length), 1.0)}

    return rollout


def make_eval_fn(env: env_lib.ExoEnv, config: TrainConfig):
    """eval_fn(TrainState) -> dict for td3.run_training: the deterministic policy and,
    for reference, passive mode from the same starts (computed once); with
    `run.eval_sweep_cycles`, also the paper's sweep: `eval_global_ratio` (lambda*,
    inf where a speed terminated early) and `eval_all_speeds_completed`."""
    networks = td3_lib.make_networks_for(env.observation_size, env.action_size, config.td3,
                                         env.mirror_indices)
    rollout = make_rollout(env, config.run.eval_envs, config.run.eval_seed)
    passive_env = env_lib.ExoEnv(dataclasses.replace(env.config, control="passive"), env.model)
    passive = jax.jit(lambda: make_rollout(passive_env, config.run.eval_envs, config.run.eval_seed)(
        passive_env.passive_policy))()
    passive = {k: float(v) for k, v in jax.device_get(passive).items()}

    @jax.jit
    def policy_rollout(actor_params, normalizer):
        return rollout(lambda s: networks.policy(actor_params, normalizer, s.obs))

    cycles = config.run.eval_sweep_cycles
    if cycles:
        passive_rms = protocol.run_sweep(None, env.config, cycles=cycles, model=env.model).rms[0]
        sweep = jax.jit(protocol.make_policy_sweep(
            lambda p, obs: networks.policy(p["actor"], p["normalizer"], obs), env.config, cycles=cycles,
            model=env.model))

    def eval_fn(ts) -> dict:
        out = jax.device_get(policy_rollout(ts.learner.actor_params, ts.normalizer))
        row = {f"eval_{k}": float(v) for k, v in out.items()}
        row.update({f"passive_{k}": v for k, v in passive.items()})
        row["eval_hei_vs_passive"] = row["eval_hei_abs_mean"] / max(passive["hei_abs_mean"], 1e-9)
        if cycles:
            rms, terminated = jax.device_get(sweep({"actor": ts.learner.actor_params, "normalizer": ts.normalizer}))
            completed = not bool(terminated.any())
            lam = metrics.ratios_and_global(rms, passive_rms)[2]
            row["eval_global_ratio"] = lam if completed and math.isfinite(lam) else math.inf
            row["eval_all_speeds_completed"] = float(completed)
        return row

    return eval_fn


# --- summary ---------------------------------------------------------------------------
EVAL_SUMMARY_KEYS = ("eval_return", "eval_termination_rate", "eval_hei_vs_passive", "passive_return",
                     "eval_global_ratio")


def _read_csv(path: pathlib.Path) -> list[dict]:
    if not path.exists():
        return []
    with path.open(newline="") as f:
        return [{k: float(v) if v not in ("", None) else math.nan for k, v in r.items()}
                for r in csv.DictReader(f)]


def summarise(run_dir: pathlib.Path, wall_clock_s: float, session_rows=None) -> dict:
    """Episode return / termination of the first and last chunks (of log.csv) that
    finished episodes; env steps/s over `session_rows` (this session's log rows,
    default all) but their first, which compiles; wall clock."""
    rows = _read_csv(run_dir / "log.csv")
    session_rows = rows if session_rows is None else session_rows
    with_episodes = [r for r in rows if r["episodes"] > 0 and math.isfinite(r["episode_return"])]
    first = with_episodes[0] if with_episodes else {}
    last = with_episodes[-1] if with_episodes else {}
    timed = session_rows[1:] if len(session_rows) > 1 else session_rows
    steps = sum(r["steps_per_s"] * r["wall_time_s"] for r in timed)
    seconds = sum(r["wall_time_s"] for r in timed)
    summary = {
        "env_steps": int(rows[-1]["env_steps"]) if rows else 0,
        "grad_updates": int(rows[-1]["grad_updates"]) if rows else 0,
        "episode_return_first": first.get("episode_return", math.nan),
        "episode_return_last": last.get("episode_return", math.nan),
        "episode_length_first": first.get("episode_length", math.nan),
        "episode_length_last": last.get("episode_length", math.nan),
        "termination_rate_first": first.get("termination_rate", math.nan),
        "termination_rate_last": last.get("termination_rate", math.nan),
        "env_steps_per_s": steps / seconds if seconds > 0 else math.nan,
        "wall_clock_s": wall_clock_s,
        "device": jax.devices()[0].device_kind,
    }
    evals = _read_csv(run_dir / "eval.csv")
    if evals:
        summary.update({k: evals[-1][k] for k in EVAL_SUMMARY_KEYS if k in evals[-1]})
        summary["eval_env_steps"] = int(evals[-1]["env_steps"])
    return summary


def _format_summary(s: dict) -> str:
    lines = [f"summary: {s['env_steps']} env steps, {s['grad_updates']} gradient updates, "
             f"{s['wall_clock_s']:.0f} s wall clock, {s['env_steps_per_s']:.0f} env steps/s "
             f"({s['device']} x{s['devices']})",
             f"  episode return     first {s['episode_return_first']:.2f} -> last {s['episode_return_last']:.2f}"
             f"  (length {s['episode_length_first']:.1f} -> {s['episode_length_last']:.1f} of "
             f"{s['horizon_steps']})",
             f"  termination rate   first {s['termination_rate_first']:.2f} -> last {s['termination_rate_last']:.2f}"]
    if "eval_return" in s:
        lines.append(f"  deterministic eval at {s['eval_env_steps']} steps: return {s['eval_return']:.2f} "
                     f"(passive {s['passive_return']:.2f}), "
                     f"termination {s['eval_termination_rate']:.2f}, mean |HEI| / passive "
                     f"{s['eval_hei_vs_passive']:.3f}"
                     + (f", lambda* {s['eval_global_ratio']:.3f}" if s.get("eval_global_ratio") is not None
                        else ", lambda* n/a (a speed terminated early)" if "eval_global_ratio" in s else ""))
    return "\n".join(lines)


# --- entry point --------------------------------------------------------------------
def train(config: TrainConfig, run_dir, resume: bool = False, progress: bool = False,
          resume_step=None) -> dict:
    """Trains, writes run_dir (module docstring), returns the summary; `resume_step`: the
    checkpoint to resume from (default: the newest that restores)."""
    start = time.perf_counter()
    run_dir = pathlib.Path(run_dir)
    if not resume and any((run_dir / "checkpoints").glob("*")):
        raise ValueError(f"{run_dir} has checkpoints: resume it (--resume) or use a fresh run dir")
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.json").write_text(json.dumps(config.to_dict(), indent=2) + "\n")
    env = env_lib.ExoEnv(config.env)
    scalars = tensorboard_log.ScalarLog(run_dir)
    eval_fn = None
    if config.run.eval_every_chunks:
        evaluate = make_eval_fn(env, config)

        def eval_fn(ts):
            row = evaluate(ts)
            scalars.write("eval", row, int(ts.iteration) * config.td3.num_envs)
            lam = f", lambda* {row['eval_global_ratio']:.3f}" if "eval_global_ratio" in row else ""
            tqdm.tqdm.write(
                f"[{time.perf_counter() - start:7.1f} s] eval: return {row['eval_return']:.2f} "
                f"(passive {row['passive_return']:.2f}), length {row['eval_length']:.1f}, "
                f"termination {row['eval_termination_rate']:.2f}, "
                f"mean |HEI| / passive {row['eval_hei_vs_passive']:.3f}{lam}")
            return row

    session_rows = []

    def log_fn(row, ts):
        del ts
        session_rows.append(row)
        scalars.write("train", row, row["env_steps"])
        tqdm.tqdm.write(
            f"[{time.perf_counter() - start:7.1f} s] steps {row['env_steps']:>9d}  "
            f"return {row['episode_return']:7.2f}  length {row['episode_length']:5.1f}  "
            f"term {row['termination_rate']:.2f}  reward {row['reward_mean']:.3f}  "
            f"critic {row['critic_loss']:.3g}  q {row['q_mean']:.3g}  {row['steps_per_s']:.0f} steps/s")

    run = config.run
    try:
        final = td3_lib.run_training(
            env, config.td3, run_dir, run.total_env_steps, run.chunk_iterations,
            checkpoint_every_chunks=run.checkpoint_every_chunks, max_checkpoints=run.max_checkpoints,
            eval_fn=eval_fn, eval_every_chunks=max(run.eval_every_chunks, 1), log_fn=log_fn,
            resume=resume, resume_step=resume_step, progress=progress, config_file="td3_config.json",
            mesh=td3_lib.make_mesh(run.devices))
    finally:
        scalars.close()
    final_eval = evaluate(final) if config.run.eval_every_chunks else None
    summary = summarise(run_dir, time.perf_counter() - start, session_rows)
    summary["horizon_steps"] = config.env.horizon_steps
    summary["devices"] = config.run.devices
    if final_eval is not None:  # the final policy (the last eval.csv row may be older)
        summary.update({k: final_eval[k] for k in EVAL_SUMMARY_KEYS if k in final_eval})
        summary["eval_env_steps"] = summary["env_steps"]
    if "eval_global_ratio" in summary and not math.isfinite(summary["eval_global_ratio"]):
        summary["eval_global_ratio"] = None  # strict JSON; inf means a speed terminated early
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--config", help="name in experiments/configs, JSON file or inline JSON")
    parser.add_argument("--run-dir", type=pathlib.Path, help="default runs/<config>-<time>")
    parser.add_argument("--resume", type=pathlib.Path, help="continue the run in this directory")
    parser.add_argument("--step", type=int,
                        help="with --resume: the checkpoint (env step) to continue from "
                             "(default: the newest that restores)")
    parser.add_argument("--total-steps", type=int, help="override run.total_env_steps")
    parser.add_argument("--devices", type=int, help="override run.devices (default 1)")
    parser.add_argument("--progress", action=argparse.BooleanOptionalAction, default=True,
                        help="a progress bar (default on; --no-progress for plain log lines)")
    cli.add_verbose(parser)
    args = parser.parse_args(argv)
    # Full float32 matmuls in physics and networks (TF32 hurts RL, mujoco_playground#86).
    jax.config.update("jax_default_matmul_precision",
                      os.environ.get("JAX_DEFAULT_MATMUL_PRECISION", "highest"))

    if args.step is not None and args.resume is None:
        parser.error("--step N needs --resume RUN_DIR")
    if args.resume is not None:
        if args.config is not None:
            parser.error("--resume uses the run's saved config; do not pass --config")
        saved = args.resume / "config.json"
        if not saved.is_file():
            parser.error(f"--resume {args.resume}: no config.json there")
        try:
            values = json.loads(saved.read_text())
            values["env"] = env_lib.recorded_env_dict(values.get("env", {}))
            config = TrainConfig.from_dict(values)
        except (ValueError, TypeError, AttributeError) as err:  # a bad key or value, or not JSON
            raise ValueError(f"{saved}: {err}") from err  # one line and exit code 2 (lehpa_mjx.cli)
        name, run_dir = args.resume.name, args.resume
    else:
        name, config = load_config(args.config or default_config_name())
        stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
        run_dir = args.run_dir or RUNS_DIR / f"{name}-{stamp}"
    if args.total_steps is not None:
        config = dataclasses.replace(config, run=dataclasses.replace(config.run, total_env_steps=args.total_steps))
    if args.devices is not None:
        config = dataclasses.replace(config, run=dataclasses.replace(config.run, devices=args.devices))
    print(f"config {name}: {config.description}".rstrip(": "))
    print(f"device {jax.devices()[0].device_kind} x{config.run.devices}; run dir {run_dir}; "
          f"{config.td3.num_envs} envs, "
          f"{config.run.total_env_steps} env steps, K={config.td3.grad_updates_per_step}, "
          f"batch {config.td3.batch_size}, networks {config.td3.actor_hidden}/{config.td3.critic_hidden}")
    sys.stdout.flush()
    try:
        summary = train(config, run_dir, resume=args.resume is not None, progress=args.progress,
                        resume_step=args.step)
    except KeyboardInterrupt:  # run_training has saved a checkpoint already
        print(f"stopped; continue with: make train RESUME={run_dir}", file=sys.stderr)
        sys.exit(130)
    print(_format_summary(summary))
    print(f"wrote {run_dir}/ (config.json, log.csv, checkpoints/, policy/, summary.json)")


if __name__ == "__main__":
    sys.exit(cli.run(main))
