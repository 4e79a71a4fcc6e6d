"""The closed-loop check in C MuJoCo: an exported policy walks the sweep on `mujoco.mj_step`.

  python -m lehpa_mjx.sim2sim --policy DIR [--cycles 2] [--runtime c|onnx] [--dtype float16]

The same MJCF as the MJX env, on the CPU in float64: the hybrid dynamics of sim.physics in
numpy against C MuJoCo's data (the wearer's sites and centre of mass, the exo's points,
Jacobians, mass matrix and bias forces from mj_step1; the HEI, ground and knee-stop laws
of sim.hei and sim.contact), the implicit trapezoidal damper step solved here and applied
as qfrc_applied so that mj_step2 integrates it; the low-level law of the export's
contract.json, the policy its C build or policy.onnx. lambda* of the sweep is reported
beside the MJX sweep's over the same cycles (exit code 1 beyond --tolerance);
`DIFFERENCES` says where the two implementations differ (docs/deploy.md).
"""

import argparse
import json
import pathlib
import shutil
import sys
import tempfile

from lehpa_mjx.infra import runtime

if __name__ == "__main__":  # before jax and mujoco load: their flags, GL backend and logging
    runtime.configure()

import mujoco
import numpy as np

from lehpa_mjx.infra import cli
from lehpa_mjx import policy_numpy
from lehpa_mjx.export import latency, rewrite
from lehpa_mjx.deploy import c_source
from lehpa_mjx.sim import constants
from lehpa_mjx.eval import sim2sim as sim2sim_lib


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--policy", type=pathlib.Path, required=True, help="an exported policy directory")
    parser.add_argument(
        "--cycles",
        type=int,
        default=sim2sim_lib.DEFAULT_CYCLES,
        help=f"measured cycles (default {sim2sim_lib.DEFAULT_CYCLES})",
    )
    parser.add_argument("--warmup-cycles", type=int, default=1)
    parser.add_argument("--speeds", type=float, nargs="+", default=list(constants.EVAL_SPEEDS_KMH))
    parser.add_argument(
        "--runtime", choices=sim2sim_lib.RUNTIMES, default="c", help="the C build (default) or ONNX Runtime"
    )
    parser.add_argument(
        "--dtype", choices=c_source.WEIGHTS_DTYPES, default=None, help="the C build's kernels (default: the export's)"
    )
    parser.add_argument("--no-mjx", action="store_true", help="skip the MJX sweep")
    parser.add_argument(
        "--tolerance", type=float, default=sim2sim_lib.AGREEMENT_TOLERANCE, help="|C - MJX| lambda* allowed"
    )
    parser.add_argument("--out", type=pathlib.Path, help="the report (default runs/sim2sim/<policy>.json)")
    cli.add_verbose(parser)
    args = parser.parse_args(argv)
    if len(args.speeds) != len(constants.EVAL_SPEED_WEIGHTS):
        parser.error(f"--speeds needs {len(constants.EVAL_SPEED_WEIGHTS)} speeds (the weights mu of Eq. (8))")
    if args.cycles < 1 or args.warmup_cycles < 0:
        parser.error("--cycles must be >= 1 and --warmup-cycles >= 0")
    manifest = policy_numpy.read_manifest(args.policy)
    dtype = args.dtype or manifest.get("deploy", {}).get("c_weights_dtype", "float32")
    if args.runtime == "onnx" and dtype != "float32":
        parser.error("--dtype float16 is the C build's: policy.onnx holds float32 weights")
    with tempfile.TemporaryDirectory(prefix="lehpa_sim2sim_") as tmp:
        directory = args.policy
        if dtype != manifest.get("deploy", {}).get("c_weights_dtype"):  # the kit in that dtype, beside a copy
            directory = pathlib.Path(tmp)
            for name in (policy_numpy.BIN_NAME, policy_numpy.MANIFEST_NAME):
                shutil.copy(args.policy / name, directory / name)
            rewrite.regenerate(directory, dtype)
        c = sim2sim_lib.c_sweep(directory, args.runtime, args.speeds, args.cycles, args.warmup_cycles)
    report = {
        "policy_dir": str(args.policy.absolute()),
        "policy_sha256": manifest["sha256"],
        "runtime": args.runtime,
        "c_weights_dtype": dtype,
        "speeds_kmh": list(args.speeds),
        "cycles": args.cycles,
        "warmup_cycles": args.warmup_cycles,
        "c_mujoco": c,
        "device": latency.cpu_name(),
        "versions": {"mujoco": mujoco.__version__, "numpy": np.__version__},
        "differences": list(sim2sim_lib.DIFFERENCES),
    }
    print(
        f"C MuJoCo ({args.runtime}, {dtype}): lambda* = {c['global_ratio']:.4f} ({c['wall_clock_s']:.0f} s, "
        f"{c['us_per_substep']:.0f} us a substep)"
    )
    code = 0
    if not args.no_mjx:
        mjx = sim2sim_lib.mjx_sweep(args.policy, args.speeds, args.cycles, args.warmup_cycles, dtype)
        difference = c["global_ratio"] - mjx["global_ratio"]
        report.update(mjx=mjx, difference=difference, tolerance=args.tolerance, agree=abs(difference) <= args.tolerance)
        print(
            f"MJX: lambda* = {mjx['global_ratio']:.4f}; C - MJX = {difference:+.4f} "
            f"({'within' if report['agree'] else 'OUTSIDE'} {args.tolerance})"
        )
        code = 0 if report["agree"] else 1
    print("where the two implementations differ:\n" + "".join(f"  - {d}\n" for d in sim2sim_lib.DIFFERENCES), end="")
    out = args.out or constants.RUNS_DIR / "sim2sim" / f"{args.policy.absolute().name}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {out}")
    return code


if __name__ == "__main__":
    sys.exit(cli.run(main))
