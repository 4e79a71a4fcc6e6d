"""The E2EDRL run (`make train`, lehpa_mjx.experiment): the host loop on the env with the
paper's evaluation during training, then the results (lehpa_mjx.training.summary). What
out_dir receives (config, logs, curves, checkpoints, exports, report, timeline) and what
Ctrl-C does: docs/getting-started.md.
"""

import json
import pathlib
import sys
from typing import Optional

from lehpa_mjx import env as env_lib
from lehpa_mjx.infra import cli, timeline as timeline_lib
from lehpa_mjx.training import evaluation as evaluation_lib, loop, summary as summary_lib
from lehpa_mjx.training.config import TrainConfig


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
    out_dir = pathlib.Path(out_dir)
    if not resume:  # before anything is written: a run's config.json stays its own
        loop.refuse_existing_checkpoints(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    _write_config(out_dir / "config.json", config, resume)
    if not resume or not (out_dir / "command.txt").exists():
        (out_dir / "command.txt").write_text((command or " ".join(sys.argv)) + "\n")
    timeline = timeline_lib.Timeline(startup=True)
    env = env_lib.ExoEnv(config.env)
    evaluation = evaluation_lib.PaperEvaluation(env, config, name)
    timeline.mark("environment built")
    outcome = loop.train(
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
        summary = summary_lib.write_results(evaluation, out_dir, outcome)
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
