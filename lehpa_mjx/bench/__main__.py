"""Benchmarks, with the device named; `--out experiments/results` records one (default runs/bench).

  physics   physics substeps/s of the coupled model (passive torques) at several env
            counts, and single-thread C MuJoCo on the same MJCF;
  compile   seconds to trace and to compile the training chunk and the sweep, cold;
  profile   time and kernels per substep of each stage of the substep (bench.profile);
  train     env steps/s and gradient updates/s of the jitted training iteration, and its
            weak scaling over `--devices` (bench.train).
Times exclude compilation: each measurement runs once to compile, then is timed over
`--repeats` calls (median), with block_until_ready. Options: docs/commands.md.
"""

import argparse
import datetime
import json
import pathlib
import sys

from lehpa_mjx.infra import runtime

if __name__ == "__main__":  # before jax and mujoco load: their flags, GL backend and logging
    runtime.configure()

import jax
import mujoco

from lehpa_mjx.infra import cli
from lehpa_mjx.bench import compile as bench_compile, physics as bench_physics, profile as bench_profile
from lehpa_mjx.bench import timing, train as bench_train
from lehpa_mjx.sim import constants, exo_dynamics


def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m lehpa_mjx.bench", description=__doc__.split("\n")[0])
    parser.add_argument("what", choices=("physics", "train", "compile", "profile"))
    parser.add_argument(
        "--configs", nargs="+", help="compile: the configs (default cpu paper); train: the one config (default best)"
    )
    parser.add_argument("--envs", type=int, nargs="+")
    parser.add_argument("--substeps", type=int, help="physics, profile: substeps per timed call (default 400, 200)")
    parser.add_argument(
        "--devices", type=int, nargs="+", help="train: device counts (weak scaling; --envs are per device)"
    )
    parser.add_argument("--unrolls", type=int, nargs="*", default=[2, 4, 8], help="profile: scan unroll factors")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--subjects",
        type=int,
        nargs="+",
        help="train: subject slots of the pool, one run each (e.g. 0 8: none, and 8 of the bundled subjects cycled)",
    )
    parser.add_argument(
        "--exo-dynamics",
        nargs="+",
        choices=exo_dynamics.EXO_DYNAMICS,
        default=["planar"],
        help="physics, profile: the exo's rigid-body terms, each in turn (default planar)",
    )
    parser.add_argument(
        "--out",
        type=pathlib.Path,
        default=constants.RUNS_DIR / "bench",
        help="default runs/bench; experiments/results to record a result",
    )
    cli.add_verbose(parser)
    args = parser.parse_args(argv)
    print(f"device: {timing.device_description()}")
    if args.what == "physics":
        data = bench_physics.bench_physics(
            tuple(args.envs or (1024, 4096, 16384, 65536)), args.substeps or 400, args.repeats, args.exo_dynamics
        )
    elif args.what == "compile":
        data = bench_compile.bench_compile(tuple(args.configs or ("cpu", "paper")))
    elif args.what == "profile":
        if args.envs and len(args.envs) > 1:
            raise ValueError("profile: one --envs value")
        data = bench_profile.profile(
            (args.envs or [16384])[0],
            args.substeps or 200,
            args.repeats,
            unrolls=args.unrolls,
            exo_dynamics_modes=args.exo_dynamics,
        )
    else:
        if args.configs and len(args.configs) > 1:
            raise ValueError("train: one --configs value")
        data = bench_train.bench_train(
            config=args.configs[0] if args.configs else None,
            **({"env_counts": tuple(args.envs)} if args.envs else {}),
            **({"devices": tuple(args.devices)} if args.devices else {}),
            **({"subject_slots": tuple(args.subjects)} if args.subjects else {}),
        )
    data.update(
        device=timing.device_description(),
        date=datetime.date.today().isoformat(),
        jax=jax.__version__,
        mujoco=mujoco.__version__,
    )
    args.out.mkdir(parents=True, exist_ok=True)
    kind = jax.devices()[0].device_kind.replace(" ", "_")
    scaling = "_scaling" if args.what == "train" and args.devices else ""
    scaling += "_subjects" if args.what == "train" and args.subjects else ""
    path = args.out / f"bench_{args.what}{scaling}_{kind}.json"
    path.write_text(json.dumps(data, indent=2))
    print(f"wrote {path}")


if __name__ == "__main__":
    sys.exit(cli.run(main))
