"""A training run's configuration: `TrainConfig` (sections env, td3, run, description),
`RunConfig` (the host loop's), and `load_config` of a named preset (experiments/configs),
a JSON file or inline JSON."""

import dataclasses
import json
import math
import pathlib
from typing import Any, Mapping

import jax

from lehpa_mjx import env as env_lib
from lehpa_mjx import td3 as td3_lib
from lehpa_mjx.infra import config_util
from lehpa_mjx.sim import constants

SECTIONS = ("env", "td3", "run", "description")


EVAL_ON = ("auto", "host", "device")  # RunConfig.eval_on


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """The host loop: how long, how often to evaluate and checkpoint, how many seeds."""

    total_env_steps: int = 200_000  # per seed, rounded up to whole chunks; 0 = no limit
    time_budget_s: float = 0.0  # > 0: stop after this much wall clock, compile included
    seeds: int = 1  # vmapped in one program; seed k starts from key td3.seed + k
    chunk_iterations: int = 50  # iterations (one step of every env) per jitted chunk
    checkpoint_every_chunks: int = 10  # 0 = no checkpoints
    max_checkpoints: int = 3
    eval_every_chunks: int = 0  # the paper's sweep every this many chunks (0 = by time only)
    eval_every_s: float = 0.0  # ... or once this much wall clock passed since the last one
    eval_cycles: int = constants.EVAL_CYCLES  # measured gait cycles per speed in the sweep
    # Where evaluations run: "host", the host's CPU, beside training (the speeds on threads
    # of their own, while the accelerator trains on); "device", the training device, between
    # chunks; "auto", "host" when training on an accelerator, else "device".
    eval_on: str = "auto"
    devices: int = 1  # the first `devices` devices of the backend share envs and replay data

    def __post_init__(self):
        nonneg_int = (lambda v: v >= 0, "an int >= 0")
        pos_int = (lambda v: v >= 1, "an int >= 1")
        nonneg = (lambda v: 0 <= v < math.inf, "a finite float >= 0")
        config_util.check_fields(
            self,
            {
                "total_env_steps": nonneg_int,
                "time_budget_s": nonneg,
                "seeds": pos_int,
                "chunk_iterations": pos_int,
                "checkpoint_every_chunks": nonneg_int,
                "max_checkpoints": pos_int,
                "eval_every_chunks": nonneg_int,
                "eval_every_s": nonneg,
                "eval_cycles": pos_int,
                "eval_on": (lambda v: v in EVAL_ON, f"one of {EVAL_ON}"),
                "devices": pos_int,
            },
        )
        if not self.total_env_steps and not self.time_budget_s:
            raise ValueError("RunConfig: set total_env_steps or time_budget_s (both 0 never stops)")

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> "RunConfig":
        return config_util.strict_from_dict(cls, values)


# Run sections saved before this loop existed (a resume reads the run's config.json):
# the mean-|HEI| rollout's settings are gone, the sweep's cycles renamed.
_DROPPED_RUN_KEYS = ("eval_envs", "eval_seed")
_RENAMED_RUN_KEYS = {"eval_sweep_cycles": "eval_cycles"}


def recorded_run_dict(values: Mapping[str, Any]) -> dict:
    """A recorded run section in today's keys."""
    out = {_RENAMED_RUN_KEYS.get(k, k): v for k, v in values.items() if k not in _DROPPED_RUN_KEYS}
    if out.get("eval_cycles") == 0:  # "no sweep" then; every evaluation is a sweep now
        del out["eval_cycles"]
    return out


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
                f"env.normalized_actions={self.env.normalized_actions}"
            )
        if self.env.scale_observations and self.td3.normalize_observations:
            raise ValueError(
                "env.scale_observations and td3.normalize_observations are both on: "
                "keep one normaliser (the learner's running one is the default)"
            )
        if not self.env.time_limit:
            raise ValueError("env.time_limit must be true for TD3 (the env owns the time limit)")
        if self.td3.data_shards % self.run.devices:
            raise ValueError(
                f"td3.data_shards ({self.td3.data_shards}) must be a multiple of run.devices "
                f"({self.run.devices}): envs and replay data are split over the devices"
            )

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
        return cls(
            env=env_lib.EnvConfig.from_dict(values.get("env", {})),
            td3=td3_lib.TD3Config.from_dict(values.get("td3", {})),
            run=RunConfig.from_dict(values.get("run", {})),
            description=description,
        )

    @classmethod
    def from_recorded(cls, values: Mapping[str, Any]) -> "TrainConfig":
        """A config saved with a run (config.json), whatever version of the code wrote it."""
        values = dict(values)
        values["env"] = env_lib.recorded_env_dict(values.get("env", {}))
        values["run"] = recorded_run_dict(values.get("run", {}))
        return cls.from_dict(values)

    def to_dict(self) -> dict:
        return {
            "description": self.description,
            "env": self.env.to_dict(),
            "td3": self.td3.to_dict(),
            "run": dataclasses.asdict(self.run),
        }

    def with_run(self, **changes) -> "TrainConfig":
        return dataclasses.replace(self, run=dataclasses.replace(self.run, **changes))


def on_gpu() -> bool:
    return jax.default_backend() in ("gpu", "cuda", "rocm")


def default_config_name() -> str:
    """best (experiments/results/best) on a GPU backend, cpu otherwise."""
    return "best" if on_gpu() else "cpu"


def load_config(name_or_json: str) -> tuple[str, TrainConfig]:
    """(name, config) from a name in experiments/configs, a JSON file path, or inline JSON."""
    text = name_or_json.strip()
    if text.startswith("{"):
        name, source = "custom", text
    else:
        path = pathlib.Path(text)
        if not path.suffix:
            path = constants.CONFIGS_DIR / f"{text}.json"
        if not path.is_file():
            known = sorted(p.stem for p in constants.CONFIGS_DIR.glob("*.json"))
            raise FileNotFoundError(f"config {name_or_json!r}: no file {path}; known names: {known}")
        name, source = path.stem, path.read_text()
    try:
        values = json.loads(source)
    except json.JSONDecodeError as err:
        raise ValueError(f"config {name_or_json!r} is not valid JSON: {err}") from err
    return name, TrainConfig.from_dict(values)
