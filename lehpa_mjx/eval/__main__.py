"""`python -m lehpa_mjx.eval --policy {passive,oracle,<run or checkpoint dir>,<exported dir>}`

The walking-speed sweep against passive mode (paper section IV): writes
report.json, table.md and the figures into --out (lehpa_mjx.eval.report), and
prints the table.
"""

import argparse
import dataclasses
import pathlib
import sys
import tempfile
import time

from lehpa_mjx.infra import runtime

if __name__ == "__main__":  # before jax and mujoco load: their flags, GL backend and logging
    runtime.configure()

import jax

from lehpa_mjx.infra import cli
from lehpa_mjx import env as env_lib
from lehpa_mjx.sim import constants, subject as subject_lib
from lehpa_mjx.eval import metrics, protocol, report

BUILTIN = ("passive", "oracle")


def load_policy(spec: str):
    """(policy_fn obs -> action in jnp, identity dict, env config dict) for a policy argument."""
    from lehpa_mjx import export, policy_numpy

    path = pathlib.Path(spec)
    if not path.exists():
        raise FileNotFoundError(
            f"--policy {spec!r}: no such file or directory "
            f"(expected 'passive', 'oracle', a run/checkpoint dir or an exported dir)"
        )
    if (path / policy_numpy.MANIFEST_NAME).exists():
        fn, manifest = export.load_jnp(path)
        kind = "exported"
    else:
        # A training run or checkpoint: export it first (same code path as deployment);
        # the tensors are in memory once loaded, so the export is removed at once.
        with tempfile.TemporaryDirectory(prefix="lehpa_eval_") as tmp:
            export.export(path, pathlib.Path(tmp))
            fn, manifest = export.load_jnp(tmp)
        kind = "training run"
    identity = {"kind": kind, "path": str(path.resolve()), "sha256": manifest["sha256"]}
    # The whole manifest (the parameters' hash, layers, normaliser, mirror, scale) names the
    # policy's traced sweep (protocol.run_sweep's policy_key), hashed as its fields are.
    identity["manifest_sha256"] = policy_numpy.field_sha256(manifest)
    training = manifest.get("training_config") or {}
    return fn, identity, env_lib.recorded_env_dict(training.get("env", {}))


def subject_note(walker, trained_on: str, env_dict: dict, builtin: bool) -> str:
    """'' where the policy walks a subject it was trained on, else a sentence saying not."""
    if builtin:
        return ""
    pool = tuple((env_dict.get("randomization") or {}).get("subjects") or ())
    names = {subject_lib.DEFAULT_NAME if s in ("", subject_lib.DEFAULT_NAME) else pathlib.Path(s).name for s in pool}
    trained_name = (
        subject_lib.DEFAULT_NAME if trained_on in ("", subject_lib.DEFAULT_NAME) else pathlib.Path(trained_on).name
    )
    if walker.name == trained_name or walker.name in names:
        return ""
    seen = f"{trained_name}" + (f" and the pool {sorted(names)}" if names else "")
    return f"Evaluated on subject {walker.name}, which the policy was not trained on (trained on {seen})."


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--policy", required=True, help="passive, oracle, a training run or checkpoint dir, or an exported policy dir"
    )
    parser.add_argument("--speeds", type=float, nargs="+", default=list(constants.EVAL_SPEEDS_KMH))
    parser.add_argument("--cycles", type=int, default=constants.EVAL_CYCLES)
    parser.add_argument("--out", type=pathlib.Path, default=constants.RUNS_DIR / "eval", help="default runs/eval")
    parser.add_argument(
        "--subject", help="a subject folder or bundled name to walk (default: the one the policy was trained on)"
    )
    cli.add_verbose(parser)
    args = parser.parse_args(argv)
    if len(args.speeds) != len(constants.EVAL_SPEED_WEIGHTS):
        parser.error(f"--speeds needs {len(constants.EVAL_SPEED_WEIGHTS)} speeds (the weights mu of Eq. (8))")

    env_dict = {}
    if args.policy in BUILTIN:
        policy_fn, identity = None, {"kind": args.policy}
    else:
        policy_fn, identity, env_dict = load_policy(args.policy)
    env_config = env_lib.EnvConfig.from_dict(env_dict)
    trained_on = env_config.subject
    if args.subject is not None:
        env_config = dataclasses.replace(env_config, subject=args.subject)
    walker = subject_lib.load(env_config.subject)
    start = time.time()
    result = protocol.run_sweep(
        policy_fn,
        env_config,
        tuple(args.speeds),
        args.cycles,
        progress=True,
        policy_key=identity.get("manifest_sha256"),
    )
    elapsed = time.time() - start

    under_test = {"passive": 0, "oracle": 1}.get(args.policy, 2)
    summary = metrics.summarise(
        result.rms[under_test],
        result.rms[0],
        terminated=result.terminated[under_test].tolist(),
        speeds_kmh=tuple(args.speeds),
        policy=identity,
        config={"env": env_config.to_dict(), "cycles": args.cycles, "warmup_cycles": 1},
    )
    summary["oracle_global_ratio"] = float(
        metrics.global_ratio(
            dict(
                zip(
                    constants.HEI_COMPONENTS,
                    metrics.weighted_ratio(metrics.normalised_ratio(result.rms[1], result.rms[0]).T),
                )
            )
        )
    )
    summary["subject"] = walker.identity()
    summary["subject_note"] = subject_note(walker, trained_on, env_dict, args.policy in BUILTIN)
    summary["wall_clock_s"] = elapsed
    summary["device"] = jax.devices()[0].device_kind
    args.out.mkdir(parents=True, exist_ok=True)
    report.write_report(args.out, summary)

    nominal = protocol.nominal_speed_index(args.speeds)
    forces = {}
    for k, name in enumerate(result.controllers):
        phase, forces[name] = protocol.fold_cycle(result, nominal, result.hei[k, nominal])
    report.plot_hei_over_cycle(args.out / "hei_over_cycle.png", phase, forces)
    phase, exo = protocol.fold_cycle(result, nominal, result.exo_angles[under_test, nominal])
    _, human = protocol.fold_cycle(result, nominal, result.human_angles[nominal])
    report.plot_joint_angles_over_cycle(
        args.out / "joint_angles_over_cycle.png", phase, exo, human, constants.ACTION_JOINTS
    )
    print((args.out / "table.md").read_text())
    print(
        f"lambda* = {summary['global_ratio']:.3f} (oracle {summary['oracle_global_ratio']:.3f}); "
        f"{elapsed:.1f} s on {summary['device']}; wrote {args.out}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main))
