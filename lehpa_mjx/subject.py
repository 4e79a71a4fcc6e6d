"""`python -m lehpa_mjx.subject import ...`: a walker's OpenSim data made into a subject folder.

import --ik FILE --grf FILE (--mass KG --height M | --subject-json FILE) [--name NAME]
       [--time-range T0 T1] [--grf-columns RIGHT_VY LEFT_VY] [--force] --out DIR
    reads the trial (lehpa_mjx.sim.opensim), takes one periodic stride (sim.stride),
    fits the leg and foot to its kinematics (sim.calibrate), reconciles its angles
    with its own ground forces (sim.reconcile), measures Delta in passive mode
    (sim.passive) and validates the walk against its GRF (sim.fidelity), all
    into a temporary folder renamed to DIR at the end: nothing is ever half-written.
show DIR     the subject's record and its validation's bounds
list         the bundled subjects
"""

import argparse
import json
import pathlib
import sys

from lehpa_mjx.infra import runtime

if __name__ == "__main__":  # before jax and mujoco load: their flags, GL backend and logging
    runtime.configure()

from lehpa_mjx.infra import cli
from lehpa_mjx.sim import subject as subject_lib
from lehpa_mjx.sim import fidelity, subject_import


def show(folder) -> None:
    walker = subject_lib.load(folder)
    w = walker.wearer
    print(
        f"{walker.name}: {w.stature_m:.3f} m, {w.body_mass_kg:.1f} kg, legs x{w.thigh_scale:.3f}; stride "
        f"{w.stride_length_m:.3f} m in {walker.period_s:.3f} s ({3.6 * w.stride_length_m / walker.period_s:.2f} km/h); "
        f"sha256 {walker.sha256[:12]}"
    )
    if walker.folder is not None and (walker.folder / subject_lib.VALIDATION_DIR / "validation.json").is_file():
        fidelity.print_bounds(json.loads((walker.folder / subject_lib.VALIDATION_DIR / "validation.json").read_text()))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    add = commands.add_parser("import", help="import one walker's OpenSim IK and GRF files")
    add.add_argument("--ik", type=pathlib.Path, required=True, help="inverse kinematics .mot/.sto")
    add.add_argument("--grf", type=pathlib.Path, required=True, help="ground reaction forces .mot/.sto")
    add.add_argument("--mass", type=float, help="body mass, kg")
    add.add_argument("--height", type=float, help="stature, m")
    add.add_argument("--subject-json", type=pathlib.Path, help="AddBiomechanics _subject.json (massKg, heightM)")
    add.add_argument("--name", help="the subject's name (default: the IK file's name)")
    add.add_argument("--time-range", type=float, nargs=2, metavar=("T0", "T1"), help="use this part of the trial, s")
    add.add_argument(
        "--grf-columns", nargs=2, metavar=("RIGHT_VY", "LEFT_VY"), help="the feet's vertical force columns"
    )
    add.add_argument("--force", action="store_true", help="replace --out if it exists")
    add.add_argument("--out", type=pathlib.Path, required=True, help="the subject folder to write")
    cli.add_verbose(add)
    look = commands.add_parser("show", help="a subject's record and validation")
    look.add_argument("folder", help="a subject folder or bundled name")
    cli.add_verbose(look)
    commands.add_parser("list", help="the bundled subjects")
    cli.add_verbose(parser)
    args = parser.parse_args(argv)
    if args.command == "list":
        print("\n".join(subject_lib.bundled_names()))
        return 0
    if args.command == "show":
        show(args.folder)
        return 0
    extra = {}
    if args.subject_json is not None:
        if args.mass is not None or args.height is not None:
            parser.error("give --subject-json or --mass and --height, not both")
        mass, height = subject_import.body_from_subject_json(args.subject_json)
        extra["subject_json"] = args.subject_json
    elif args.mass is None or args.height is None:
        parser.error("give --mass KG and --height M, or --subject-json FILE")
    else:
        mass, height = args.mass, args.height
    for path in (args.ik, args.grf):
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such file")
    if args.time_range is not None and args.time_range[1] <= args.time_range[0]:
        parser.error("--time-range T0 T1 needs T1 > T0")
    subject_import.import_subject(
        args.ik,
        args.grf,
        mass,
        height,
        args.out,
        name=args.name,
        time_range_s=args.time_range,
        grf_columns=args.grf_columns,
        force=args.force,
        extra_inputs=extra,
    )
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main))
