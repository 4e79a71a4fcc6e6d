"""Render the coupled pair walking, with its forces: a video of any controller.

  python -m lehpa_mjx.render --policy {passive,oracle,DIR} [--compare passive] --out FILE.{mp4,gif}

The pair from the side (the camera tracks the wearer's pelvis), the wearer
semi-transparent over the exoskeleton. Arrows: each cuff's HEI force on the exoskeleton
(signs of docs/design.md), colour by max_j |F_j| / Delta_j of its components (green 0,
yellow 0.5, red >= 1), and each exo foot's ground reaction force at its centre of
pressure (blue). The overlay: time, gait phase, speed and the running lambda (Eq. (9)
of RMS so far against passive mode's from the same start, every 2 kHz substep). The
rollout starts at right heel strike like the evaluation, runs `--warmup-cycles`
unrendered, then each frame is the physics state of the 0.5 ms substep nearest its time.
Headless (MUJOCO_GL=egl by default): docs/getting-started.md.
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
from lehpa_mjx.eval import policies
from lehpa_mjx.rendering import scene, video


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--policy", required=True, help="passive, oracle, a training run or checkpoint dir, or an exported policy dir"
    )
    parser.add_argument("--speed", type=float, default=4.2, help="walking speed, km/h")
    parser.add_argument("--cycles", type=float, default=2.0, help="gait cycles rendered")
    parser.add_argument(
        "--warmup-cycles",
        type=float,
        default=1.0,
        help="gait cycles simulated before the first frame (as lehpa_mjx.eval)",
    )
    parser.add_argument("--compare", choices=video.COMPARE_CHOICES, help="render passive mode beside it")
    parser.add_argument("--out", type=pathlib.Path, required=True, help="FILE.mp4 or FILE.gif")
    parser.add_argument("--width", type=int, default=scene.RenderConfig.width_px, help="frame width, px")
    parser.add_argument("--height", type=int, default=scene.RenderConfig.height_px, help="frame height, px")
    parser.add_argument("--fps", type=float, default=scene.RenderConfig.fps)
    parser.add_argument("--no-forces", action="store_true", help="no force arrows")
    parser.add_argument(
        "--subject", help="a subject folder or bundled name (default: the one the policy was trained on)"
    )
    cli.add_verbose(parser)
    args = parser.parse_args(argv)
    out = video.check_out_path(args.out)
    config = scene.RenderConfig(
        width_px=args.width, height_px=args.height, fps=args.fps, draw_forces=not args.no_forces
    )
    env_dict, policy_fn, label, kind = {}, None, "", args.policy
    if args.policy not in policies.BUILTIN:
        policy_fn, _, env_dict = policies.load_policy(args.policy)
        kind, label = "policy", f"policy {pathlib.Path(args.policy).name}"
    env_config = env_lib.EnvConfig.from_dict(env_dict)
    if args.subject is not None:
        env_config = dataclasses.replace(env_config, subject=args.subject)
    made = video.render(
        kind,
        policy_fn,
        env_config=env_config,
        speed_kmh=args.speed,
        cycles=args.cycles,
        warmup_cycles=args.warmup_cycles,
        compare=args.compare,
        config=config,
        suffix=out.suffix.lower(),
        label=label,
        progress=True,
    )
    video.write_video(out, made.frames, made.interval_s)
    print(
        f"wrote {out} ({len(made.frames)} frames, {1 / made.interval_s:.1f} frames/s, "
        f"{out.stat().st_size / 1024:.0f} KiB); lambda over the window {made.global_ratio[-1]:.3f}"
        + ("; the controller met an early-termination condition" if made.terminated else "")
    )
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main))
