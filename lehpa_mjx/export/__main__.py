"""Policy export: the trained actor and its observation normaliser, out of the training stack.

  python -m lehpa_mjx.export RUN_OR_CHECKPOINT_DIR --out DIR [--step N] [--seed K] [--config PATH]
                             [--dtype float16] [--platform cuda]
  python -m lehpa_mjx.export --regenerate DIR [DIR ...] [--dtype float16]
  python -m lehpa_mjx.export --rehash DIR [DIR ...]
  python -m lehpa_mjx.export DIR --latency [--n 2000] [--results-dir experiments/results]

DIR receives policy.bin (every parameter, flat float32 in BIN_ORDER), policy.json (the
manifest, `build_manifest`, its field_sha256 checked by every loader), policy.jax (the
jitted function, `jax.export`ed) and the deployment kit (lehpa_mjx.deploy): formats and
readers in docs/exports.md, the kit in docs/deploy.md. `--rehash DIR` adds field_sha256 to
a format_version 1 export, `--regenerate DIR` rewrites what policy.bin and policy.json
derive with this install, `DIR --latency` times the readers.
"""

import argparse
import json
import pathlib
import sys
from typing import Optional, Sequence

from lehpa_mjx.infra import runtime

if __name__ == "__main__":  # before jax and mujoco load: their flags, GL backend and logging
    runtime.configure()

import jax

from lehpa_mjx.infra import cli
from lehpa_mjx.sim import constants
from lehpa_mjx import policy_numpy
from lehpa_mjx.deploy import c_source
from lehpa_mjx.policy_numpy import BIN_NAME, MANIFEST_NAME
from lehpa_mjx.export import jax_file, latency, rewrite, write


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m lehpa_mjx.export",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "source",
        nargs="?",
        type=pathlib.Path,
        help="run, checkpoints, checkpoints/<step> or policy directory (with --latency: an exported directory)",
    )
    parser.add_argument("--out", type=pathlib.Path, help="directory for the exported files")
    parser.add_argument("--step", type=int, help="export checkpoints/<step> of a run directory")
    parser.add_argument("--seed", type=int, default=0, help="the seed of a checkpoint of several (default 0)")
    parser.add_argument("--config", type=pathlib.Path, help="training config.json (default: found)")
    parser.add_argument(
        "--platform", action="append", dest="platforms", help="policy.jax platform (repeatable; default cpu)"
    )
    parser.add_argument(
        "--dtype",
        choices=c_source.WEIGHTS_DTYPES,
        help="policy.h's kernels (default float32; --regenerate: the export's)",
    )
    parser.add_argument(
        "--regenerate",
        type=pathlib.Path,
        nargs="+",
        metavar="DIR",
        help="rewrite policy.jax, the deployment kit and the manifest's hashes of exports from their "
        "policy.bin and policy.json, with this install",
    )
    parser.add_argument(
        "--rehash",
        type=pathlib.Path,
        nargs="+",
        metavar="DIR",
        help="add field_sha256 to exports written before format_version 2 "
        "(checked against their policy.bin and training config)",
    )
    parser.add_argument(
        "--latency", action="store_true", help="time single-observation inference of the exported SOURCE"
    )
    parser.add_argument("--bench", type=pathlib.Path, metavar="DIR", help="the same as DIR --latency")
    parser.add_argument("--n", type=int, default=2000, help="timed calls per reader (--latency)")
    parser.add_argument(
        "--results-dir",
        type=pathlib.Path,
        default=constants.RUNS_DIR / "export_bench",
        help="where --latency writes export_latency_<DIR>_<cpu>.json (default runs/export_bench)",
    )
    cli.add_verbose(parser)
    args = parser.parse_args(argv)
    latency_dir = args.bench if args.bench is not None else (args.source if args.latency else None)
    if args.latency and args.source is None:
        parser.error("--latency needs the exported DIR")
    if args.source is None and latency_dir is None and args.rehash is None and args.regenerate is None:
        parser.error("give SOURCE --out DIR to export, --regenerate DIR, --rehash DIR or DIR --latency")
    for directory in args.rehash or ():
        manifest = rewrite.rehash(directory)
        print(
            f"rehashed {directory / MANIFEST_NAME}: {len(manifest[policy_numpy.HASH_FIELD])} "
            f"fields hashed; {BIN_NAME} and {jax_file.JAX_NAME} unchanged"
        )
    for directory in args.regenerate or ():
        manifest = rewrite.regenerate(directory, args.dtype)
        print(
            f"regenerated {directory}/ from {BIN_NAME} (sha256 {manifest['sha256'][:16]}.., unchanged): "
            f"{jax_file.JAX_NAME} (jax {jax.__version__}), {', '.join(manifest['deploy']['files'])}, {MANIFEST_NAME}"
        )
    if args.source is not None and not args.latency:
        if args.out is None:
            parser.error("SOURCE needs --out DIR")
        manifest = write.export(
            args.source,
            args.out,
            step=args.step,
            seed=args.seed,
            config_path=args.config,
            platforms=tuple(args.platforms or jax_file.DEFAULT_PLATFORMS),
            weights_dtype=args.dtype or "float32",
        )
        src = manifest["source"]
        print(
            f"exported {src['kind']} {src['item']} -> {args.out}/ ({BIN_NAME}: "
            f"{manifest['num_elements']} float32, sha256 {manifest['sha256'][:16]}..; "
            f"{MANIFEST_NAME}; {jax_file.JAX_NAME}; {', '.join(manifest['deploy']['files'])})"
        )
    if latency_dir is not None:
        result = latency.bench_latency(latency_dir, n=args.n)
        path = latency.write_latency_result(result, args.results_dir)
        print(json.dumps(result, indent=2))
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main))
