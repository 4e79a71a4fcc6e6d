"""The one training loop, behind `make train` (lehpa_mjx.train) and lehpa_mjx.experiment.

PureJaxRL's shape: the TD3 state of every seed is vmapped into one jitted chunk program
(one seed is the N = 1 case), and the host only calls it, logs, evaluates and
checkpoints between chunks. config: `TrainConfig` (sections env, td3, run, description)
and `load_config`; programs: the seed-vmapped programs; loop: `train(env, td3_config,
run_config, out_dir, evaluation=...)` for any Brax-API env and its `Evaluator`;
evaluation: the paper's evaluation during training and its selection; summary: the
results of a run; runner: `run(config, out_dir)`, all of it on the E2EDRL env.
"""

from lehpa_mjx.training.config import (
    EVAL_ON,
    SECTIONS,
    RunConfig,
    TrainConfig,
    default_config_name,
    load_config,
    on_gpu,
    recorded_run_dict,
)
from lehpa_mjx.training.evaluation import PaperEvaluation
from lehpa_mjx.training.loop import LOG_COLUMNS, Clock, Evaluator, LoopState, Outcome, train
from lehpa_mjx.training.programs import ChunkCompile, Programs, make_programs, over_seeds, policy_params
from lehpa_mjx.training.runner import run
from lehpa_mjx.training.summary import NothingToExport

__all__ = [
    "EVAL_ON",
    "LOG_COLUMNS",
    "SECTIONS",
    "ChunkCompile",
    "Clock",
    "Evaluator",
    "LoopState",
    "NothingToExport",
    "Outcome",
    "PaperEvaluation",
    "Programs",
    "RunConfig",
    "TrainConfig",
    "default_config_name",
    "load_config",
    "make_programs",
    "on_gpu",
    "over_seeds",
    "policy_params",
    "recorded_run_dict",
    "run",
    "train",
]
