"""Checkpoints of a training run and the actor-only policy tree (as Brax's checkpoint.py).

A checkpoint `checkpoints/<env_steps>/` (orbax) holds the items of `ITEMS`: `state`
(the whole TrainState, every seed), optionally `selected` (each seed's best evaluated
actor and normaliser, lehpa_mjx.training.evaluation) and `host` (JSON: wall clock, the
evaluations the selection rests on). A corrupt or partial one is named, step and
file, and a resume falls back to the newest that restores.
"""

import json
import pathlib
import re
import sys
from typing import Any, NamedTuple, Optional

import orbax.checkpoint as ocp


STATE, SELECTED, HOST = "state", "selected", "host"  # item folders of checkpoints/<step>/
ITEMS = (STATE, SELECTED, HOST)


class CheckpointError(ValueError):
    """A checkpoint that orbax cannot restore: corrupt or partial files."""


class Restored(NamedTuple):
    state: Any  # TrainState (with a leading seed axis in lehpa_mjx.training's runs)
    selected: Any  # the `selected` tree, or None where the checkpoint has none
    host: dict
    step: int  # env steps per seed


def manager(directory, max_to_keep: int) -> ocp.CheckpointManager:
    options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True, enable_async_checkpointing=False)
    return ocp.CheckpointManager(pathlib.Path(directory).absolute(), options=options)


def save(checkpoints: ocp.CheckpointManager, step: int, state, host: dict, selected=None) -> None:
    """Saves checkpoint `step` unless it exists (a Ctrl-C right after a periodic save)."""
    if step in checkpoints.all_steps():
        return
    items = {STATE: ocp.args.StandardSave(state), HOST: ocp.args.JsonSave(host)}
    if selected is not None:
        items[SELECTED] = ocp.args.StandardSave(selected)
    checkpoints.save(step, args=ocp.args.Composite(**items))


_JSON_FILES = (
    "_CHECKPOINT_METADATA",
    f"{STATE}/_METADATA",
    f"{STATE}/_sharding",
    f"{STATE}/array_metadatas/process_0",
    f"{HOST}/metadata",
)


def _bad_file(step_dir: pathlib.Path, err: BaseException) -> pathlib.Path:
    """The file of checkpoints/<step>/ that a failed restore points at: the one tensorstore
    names, else a missing or unparsable metadata file, else the step folder itself."""
    named = [pathlib.Path(m) for m in re.findall(r'local file "([^"]+)"', str(err))]
    named = [f for f in named if f.is_relative_to(step_dir.absolute()) and not f.is_dir()]
    if named:
        return named[-1]
    for name in (f"{STATE}/_METADATA", f"{STATE}/manifest.ocdbt", f"{HOST}/metadata"):
        if not (step_dir / name).is_file():
            return step_dir / name
    for name in _JSON_FILES:
        try:
            if (step_dir / name).is_file():
                json.loads((step_dir / name).read_text())
        except ValueError:
            return step_dir / name
    if isinstance(err, (KeyError, TypeError, ValueError)) and "tensorstore" not in str(err):
        return step_dir / STATE / "_METADATA"  # orbax read a tree it could not map
    return step_dir


def _reason(err: BaseException) -> str:
    """One line of a restore error; of tensorstore's long chains, the status and last clause."""
    text = str(err).split(" [tensorstore_spec")[0].strip()
    if 'local file "' in text:  # 'DATA_LOSS: Error opening ... of local file "...": <what>'
        code, tail = text.split(":", 1)[0], text.rsplit('": ', 1)
        return f"{code}: {tail[1]}" if len(tail) == 2 else code
    return f"{type(err).__name__}: {(text.splitlines() or [''])[0][:200]}"


def _restore_step(checkpoints: ocp.CheckpointManager, step: int, abstract_state, abstract_selected) -> Restored:
    """One checkpoint, or CheckpointError naming the step and the file."""
    step_dir = pathlib.Path(checkpoints.directory) / str(step)
    items = {STATE: ocp.args.StandardRestore(abstract_state), HOST: ocp.args.JsonRestore()}
    has_selected = (step_dir / SELECTED).is_dir()
    if has_selected and abstract_selected is not None:
        items[SELECTED] = ocp.args.StandardRestore(abstract_selected)
    try:
        out = checkpoints.restore(step, args=ocp.args.Composite(**items))
    except Exception as err:  # noqa: BLE001 (orbax and tensorstore raise many kinds)
        raise CheckpointError(
            f"checkpoint {step} is corrupt or partial: {_bad_file(step_dir, err)}: {_reason(err)}"
        ) from err
    if not isinstance(out[HOST], dict):
        raise CheckpointError(f"checkpoint {step} is corrupt or partial: {step_dir / HOST}: not a JSON object")
    return Restored(out[STATE], out[SELECTED] if SELECTED in items else None, out[HOST], step)


def _set_aside(directory: pathlib.Path, steps, suffix: str) -> None:
    for s in steps:
        target = directory / f"{s}.{suffix}"
        while target.exists():
            target = target.with_name(target.name + "_")
        (directory / str(s)).rename(target)
        print(f"moved checkpoint {s} to {target}", file=sys.stderr, flush=True)


def restore(
    checkpoints: ocp.CheckpointManager,
    abstract_state,
    abstract_selected=None,
    step: Optional[int] = None,
    set_aside: bool = False,
) -> Restored:
    """Checkpoint `step`, or the newest one that restores.

    A checkpoint that does not restore is CheckpointError where `step` names it; else one
    line on stderr names it and the next older is tried. `set_aside` (a resume, which
    saves again): the unreadable checkpoints and those newer than `step` are renamed
    <step>.corrupt or <step>.rolled_back, since orbax saves no step below its latest.
    """
    directory = pathlib.Path(checkpoints.directory)
    steps = sorted(checkpoints.all_steps(), reverse=True)
    if step is not None and step not in steps:
        raise FileNotFoundError(f"no checkpoint of step {step} in {directory}; saved steps: {sorted(steps)}")
    failed = []
    for candidate in [step] if step is not None else steps:
        try:
            restored = _restore_step(checkpoints, candidate, abstract_state, abstract_selected)
        except CheckpointError as err:
            if step is not None:
                raise
            print(f"warning: {err}; trying an older checkpoint", file=sys.stderr, flush=True)
            failed.append(candidate)
            continue
        if set_aside:
            _set_aside(directory, failed, "corrupt")
            _set_aside(directory, [s for s in steps if s > candidate and s not in failed], "rolled_back")
            checkpoints.reload()
        if failed:
            print(
                f"{'resuming from' if set_aside else 'using'} checkpoint {candidate}, the newest "
                f"intact one in {directory}",
                file=sys.stderr,
                flush=True,
            )
        return restored
    if not steps:
        raise FileNotFoundError(f"no checkpoint in {directory}")
    raise CheckpointError(
        f"no intact checkpoint in {directory}: steps {sorted(failed)} are all corrupt or partial (see the lines above)"
    )


def load(run_dir, abstract_state, step: Optional[int] = None) -> Restored:
    """A run's checkpoint, read only (nothing set aside): `step`, or the newest that restores."""
    with manager(pathlib.Path(run_dir) / "checkpoints", 1) as checkpoints:
        return restore(checkpoints, abstract_state, None, step)


# --- the actor-only tree ----------------------------------------------------------------
def export_policy(path, train_state) -> None:
    """Saves what the deterministic policy needs, actor parameters and normaliser, as the
    policy/ folder of runs before lehpa_mjx.training (which lehpa_mjx.export still reads)."""
    tree = {"actor_params": train_state.learner.actor_params, "normalizer": train_state.normalizer}
    with ocp.Checkpointer(ocp.StandardCheckpointHandler()) as checkpointer:
        checkpointer.save(pathlib.Path(path).absolute(), args=ocp.args.StandardSave(tree), force=True)
