"""Physics fidelity of a subject's simulated walk against its own measured ground forces.

`python -m lehpa_mjx.validate --out DIR [--subject DIR] [--policy DIR]` writes
DIR/validation.json and figures, every measure from per-substep data: passive mode at
the subject's stride period against its measured GRF (`grf.png`, `com_acceleration.png`),
substep-to-substep oscillation and 1 kHz content of the foot forces and every HEI
component at the five sweep speeds, touchdown jumps (`substeps.png`), 2 kHz against
4 kHz, and the two feet's lowest sole points in the subject's double support
(`geometry.png`). `--policy`: the oscillation measures under the oracle and that policy
too (`controlled`). The bounds are lehpa_mjx.sim.validation.BOUNDS; the report says which
hold, and for each missed one, why; the figures and what they mean: docs/fidelity.md.
"""

import argparse
import pathlib
import sys

from lehpa_mjx.infra import runtime

if __name__ == "__main__":  # before jax and mujoco load: their flags, GL backend and logging
    runtime.configure()

from lehpa_mjx.infra import cli
from lehpa_mjx import policy_numpy
from lehpa_mjx.sim import subject as subject_lib
from lehpa_mjx.sim import fidelity
from lehpa_mjx.eval import oscillation


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=pathlib.Path, required=True)
    parser.add_argument("--subject", default="", help="a subject folder or bundled name (default subject01)")
    parser.add_argument("--cycles", type=int, default=4, help="gait cycles per run; the last is measured")
    parser.add_argument(
        "--policy",
        default="",
        help="an exported policy dir: also measure the oscillation under it and the oracle (the eval sweep)",
    )
    cli.add_verbose(parser)
    args = parser.parse_args(argv)
    if args.policy and not (pathlib.Path(args.policy) / policy_numpy.MANIFEST_NAME).is_file():
        parser.exit(2, f"error: --policy {args.policy}: no exported policy (policy.json) there\n")
    walker = subject_lib.load(args.subject)
    controlled = None
    if args.policy:  # the oracle and the policy on the same subject, named as given
        controlled = lambda speeds: oscillation.controlled_oscillation(
            args.policy, walker, args.subject, speeds_kmh=speeds
        )
    report = fidelity.run(args.out, walker, args.cycles, controlled=controlled)
    fidelity.print_bounds(report)
    print(f"wrote {args.out}/validation.json and figures ({report['wall_clock_s']:.0f} s)")


if __name__ == "__main__":
    sys.exit(cli.run(main))
