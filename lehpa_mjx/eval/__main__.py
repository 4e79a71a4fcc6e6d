"""`python -m lehpa_mjx.eval --policy {passive,oracle,<run or checkpoint dir>,<exported dir>}`

The walking-speed sweep against passive mode (paper section IV): writes
report.json, table.md and the figures into --out (lehpa_mjx.eval.report), and
prints the table.
"""

import argparse
import dataclasses
import pathlib
import sys

from lehpa_mjx.infra import runtime

if __name__ == "__main__":  # before jax and mujoco load: their flags, GL backend and logging
    runtime.configure()

from lehpa_mjx.infra import cli
from lehpa_mjx import env as env_lib
from lehpa_mjx.sim import constants, subject as subject_lib
from lehpa_mjx.eval import policies, report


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

    policy_fn, identity, env_dict = policies.resolve(args.policy)
    env_config = env_lib.EnvConfig.from_dict(env_dict)
    trained_on = env_config.subject
    if args.subject is not None:
        env_config = dataclasses.replace(env_config, subject=args.subject)
    walker = subject_lib.load(env_config.subject)
    under_test = {"passive": 0, "oracle": 1}.get(args.policy, 2)
    note = policies.subject_note(walker, trained_on, env_dict, args.policy in policies.BUILTIN)
    summary = report.evaluate(
        args.out,
        policy_fn,
        identity,
        env_config,
        speeds_kmh=args.speeds,
        cycles=args.cycles,
        under_test=under_test,
        walker=walker,
        note=note,
    )
    print((args.out / "table.md").read_text())
    print(
        f"lambda* = {summary['global_ratio']:.3f} (oracle {summary['oracle_global_ratio']:.3f}); "
        f"{summary['wall_clock_s']:.1f} s on {summary['device']}; wrote {args.out}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main))
