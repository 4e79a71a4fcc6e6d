"""Where an export's parameters are: a run, checkpoints, a checkpoint step or a policy
directory (`resolve_source`), read as numpy trees (`read_policy_params`, of one seed of a
checkpoint of several), and the training config beside them (`find_config`)."""

import dataclasses
import json
import pathlib
import warnings
from typing import Any, Mapping, Optional

import jax
import numpy as np
import orbax.checkpoint as ocp

from lehpa_mjx.td3 import checkpoint as checkpoint_lib
from lehpa_mjx.td3 import learner as td3_learner


CONFIG_NAME = "config.json"


TD3_CONFIG_NAME = "td3_config.json"  # the learner's config, beside config.json in runs before lehpa_mjx.training


CONFIG_SEARCH_LEVELS = 3  # folders above SOURCE searched for config.json


# The item folder of the TrainState inside checkpoints/<step>/: td3.checkpoint's (every seed
# on a leading axis), or orbax's single item of the runs before lehpa_mjx.training (one seed).
SEEDED_ITEM, UNSEEDED_ITEM = checkpoint_lib.STATE, "default"


@dataclasses.dataclass(frozen=True)
class PolicySource:
    """An orbax tree holding the actor parameters and normaliser."""

    item_dir: pathlib.Path  # the orbax item folder (has _METADATA)
    kind: str  # "policy" (export_policy) or "checkpoint" (a full TrainState)
    step: Optional[int]  # env step of a checkpoint
    seeded: bool = False  # the arrays have a leading seed axis (lehpa_mjx.training)


def _is_item(path: pathlib.Path) -> bool:
    return (path / "_METADATA").is_file()


def _state_item(step_dir: pathlib.Path) -> Optional[pathlib.Path]:
    """The TrainState's item folder of checkpoints/<step>/, or None."""
    return next((step_dir / n for n in (SEEDED_ITEM, UNSEEDED_ITEM) if _is_item(step_dir / n)), None)


def _steps(checkpoints: pathlib.Path) -> list[int]:
    return sorted(
        int(p.name) for p in checkpoints.iterdir() if p.is_dir() and p.name.isdigit() and _state_item(p) is not None
    )


def _step_source(step_dir: pathlib.Path) -> PolicySource:
    item = _state_item(step_dir)
    assert item is not None
    return PolicySource(item, "checkpoint", int(step_dir.name), seeded=item.name == SEEDED_ITEM)


def resolve_source(path, step: Optional[int] = None) -> PolicySource:
    """The orbax tree a run, checkpoints, checkpoint-step or policy directory points at."""
    path = pathlib.Path(path)
    if not path.exists():
        raise FileNotFoundError(f"policy source {path} not found")
    if not path.is_dir():
        raise ValueError(f"policy source {path} is not a directory (a run, checkpoint or policy directory)")
    if step is not None:
        for checkpoints in (path / "checkpoints", path):
            if _state_item(checkpoints / str(step)) is not None:
                return _step_source(checkpoints / str(step))
        raise FileNotFoundError(f"no checkpoint of step {step} in {path} or {path / 'checkpoints'}")
    if _state_item(path) is not None and path.name.isdigit():  # checkpoints/<step>/
        return _step_source(path)
    if _is_item(path) and path.name in (SEEDED_ITEM, UNSEEDED_ITEM) and path.parent.name.isdigit():
        return _step_source(path.parent)
    if _is_item(path):  # a policy/ directory
        return PolicySource(path, "policy", None)
    if path.name != "checkpoints" and _is_item(path / "policy"):  # a run directory
        source = PolicySource(path / "policy", "policy", None)
        steps = _steps(path / "checkpoints") if (path / "checkpoints").is_dir() else []
        if steps and (
            (path / "checkpoints" / str(steps[-1])).stat().st_mtime > (path / "policy").stat().st_mtime + 1.0
        ):
            warnings.warn(
                f"{path / 'policy'} is older than checkpoint {steps[-1]} (interrupted "
                f"run?); exporting policy/, pass step={steps[-1]} for the checkpoint"
            )
        return source
    for checkpoints in (path / "checkpoints", path):
        if checkpoints.is_dir():
            steps = _steps(checkpoints)
            if steps:
                return _step_source(checkpoints / str(steps[-1]))
    raise ValueError(
        f"{path} holds no policy: expected a run directory (policy/ or "
        f"checkpoints/<step>/), a checkpoint directory or an export_policy directory"
    )


def _item_tree(item_dir: pathlib.Path, checkpointer) -> dict:
    metadata = checkpointer.metadata(item_dir.absolute())
    tree = getattr(metadata, "item_metadata", metadata)
    return getattr(tree, "tree", tree)


def read_policy_params(source: PolicySource, seed: int = 0) -> tuple[dict, dict]:
    """(actor params, normaliser) as numpy trees; of a checkpoint only those leaves are read,
    of a checkpoint of several seeds seed `seed`'s."""
    try:
        with ocp.PyTreeCheckpointer() as checkpointer:
            tree = _item_tree(source.item_dir, checkpointer)
            if source.kind == "checkpoint":  # a TrainState: read learner.actor_params only
                wanted = {
                    "learner": {"actor_params": tree["learner"]["actor_params"]},
                    "normalizer": tree["normalizer"],
                }
            else:
                wanted = {"actor_params": tree["actor_params"], "normalizer": tree["normalizer"]}
            restored = checkpointer.restore(
                source.item_dir.absolute(),
                args=ocp.args.PyTreeRestore(
                    item=jax.tree.map(lambda m: np.zeros(m.shape, m.dtype), wanted),
                    restore_args=jax.tree.map(lambda m: ocp.RestoreArgs(restore_type=np.ndarray), wanted),
                    partial_restore=True,
                ),
            )
    except (KeyError, TypeError) as err:
        raise ValueError(
            f"{source.item_dir} is not a TD3 policy or checkpoint: no "
            f"actor_params/normalizer ({type(err).__name__}: {err})"
        ) from err
    except (OSError, ValueError) as err:
        raise ValueError(f"cannot read the orbax tree {source.item_dir}: {err}") from err
    actor = restored["learner"]["actor_params"] if source.kind == "checkpoint" else restored["actor_params"]
    normalizer = restored["normalizer"]
    if source.seeded:
        seeds = len(np.asarray(normalizer["count"]))
        if not 0 <= seed < seeds:
            raise ValueError(f"--seed {seed}: {source.item_dir} holds seeds 0-{seeds - 1}")
        actor, normalizer = jax.tree.map(lambda x: x[seed], (actor, normalizer))
    elif seed:
        raise ValueError(f"--seed {seed}: {source.item_dir} holds one seed")
    return actor, normalizer


def find_config(item_dir: pathlib.Path, config_path=None) -> tuple[pathlib.Path, dict, Optional[dict]]:
    """(path, config.json, td3_config.json or None): given, or the nearest above item_dir."""
    path: Optional[pathlib.Path]
    if config_path is not None:
        path = pathlib.Path(config_path)
        if not path.is_file():
            raise FileNotFoundError(f"training config {path} not found")
    else:
        candidates = [d / CONFIG_NAME for d in [item_dir, *item_dir.absolute().parents][: CONFIG_SEARCH_LEVELS + 1]]
        path = next((c for c in candidates if c.is_file()), None)
        if path is None:
            raise FileNotFoundError(
                f"no {CONFIG_NAME} for {item_dir}: looked in "
                f"{[str(c.parent) for c in candidates]}; pass the training config (--config)"
            )

    def read(p):
        try:
            values = json.loads(p.read_text())
        except (OSError, ValueError) as err:
            raise ValueError(f"training config {p} is unreadable: {err}") from err
        if not isinstance(values, dict):
            raise ValueError(f"training config {p} must hold a JSON object")
        return values

    td3_path = path.parent / TD3_CONFIG_NAME
    return path, read(path), (read(td3_path) if td3_path.is_file() and td3_path != path else None)


def learner_config(
    config: Mapping[str, Any], td3_config: Optional[Mapping[str, Any]] = None
) -> tuple[td3_learner.TD3Config, dict]:
    """(TD3Config, env section) of a run's config.json: a TD3Config's or a TrainConfig's (sections)."""
    if td3_config is not None:
        td3 = td3_learner.TD3Config.from_dict(td3_config)
    elif isinstance(config.get("td3"), Mapping):
        td3 = td3_learner.TD3Config.from_dict(config["td3"])
    else:
        td3 = td3_learner.TD3Config.from_dict(config)
    env = config.get("env", {}) if isinstance(config.get("env"), Mapping) else {}
    return td3, dict(env)
