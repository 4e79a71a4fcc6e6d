"""`python -m lehpa_mjx.robustness --policy {passive,oracle,DIR} --out DIR`

The robustness suite: the paper's walking-speed sweep (section IV) against passive
mode, on named conditions (nominal; each randomised factor at the ends of its range,
lehpa_mjx.sim.randomize) and on `--random` random draws of every factor (fixed seed), with
the oracle beside the policy. Passive mode, the oracle and the policy run on the same
condition from the same start, so each condition has its own lambda (Eq. (7)) and
lambda* (Eq. (9)-(10)).

All conditions, speeds and controllers are one vmapped batch of one compiled program
(run in chunks under a progress bar). Writes robustness.json, table.md and
robustness.png (lambda* per condition, policy against oracle) into --out.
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
from lehpa_mjx.sim import constants
from lehpa_mjx.eval import policies, robustness as robustness_lib


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--policy", required=True, help="passive, oracle, a training run or an exported policy dir")
    parser.add_argument(
        "--out", type=pathlib.Path, default=constants.RUNS_DIR / "robustness", help="default runs/robustness"
    )
    parser.add_argument(
        "--random", type=int, default=robustness_lib.DEFAULT_RANDOM_WEARERS, help="random draws (default 64)"
    )
    parser.add_argument(
        "--cycles", type=int, default=robustness_lib.DEFAULT_CYCLES, help="measured cycles per speed (default 3)"
    )
    parser.add_argument("--seed", type=int, default=robustness_lib.DEFAULT_SEED)
    parser.add_argument("--only", nargs="+", help="run only these named conditions")
    parser.add_argument("--subject", help="the subject whose body and gait are nominal (default: the policy's own)")
    cli.add_verbose(parser)
    args = parser.parse_args(argv)
    policy_fn, identity, env_dict = policies.resolve(args.policy)
    env_config = env_lib.EnvConfig.from_dict(env_dict)
    if args.subject is not None:
        env_config = dataclasses.replace(env_config, subject=args.subject)
    name = pathlib.Path(args.policy).name if args.policy not in policies.BUILTIN else args.policy
    summary = robustness_lib.run(
        args.out,
        policy_fn,
        identity,
        env_config,
        n_random=args.random,
        seed=args.seed,
        cycles=args.cycles,
        only=args.only,
        name=name,
    )
    print((args.out / "table.md").read_text())
    print(f"{summary['wall_clock_s']:.0f} s on {summary['device']}; wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main))
