"""A video of a controller walking (`python -m lehpa_mjx.render`): the rollout starts at right
heel strike like the evaluation, runs `warmup_cycles` unrendered, then each frame is the
physics state of the 0.5 ms substep nearest its time (lehpa_mjx.rendering.rollout), drawn
with its forces (rendering.scene) and overlaid with time, gait phase, speed and the running
lambda; written as MP4 (imageio-ffmpeg) or GIF (Pillow)."""

import dataclasses
import math
import pathlib
import warnings
from typing import Callable, Optional, Sequence

import jax
import numpy as np
import tqdm

from lehpa_mjx import env as env_lib
from lehpa_mjx.rendering import rollout, scene
from lehpa_mjx.sim import constants, physics, subject as subject_lib

SUFFIXES = (".mp4", ".gif")
COMPARE_CHOICES = ("passive",)


def check_out_path(path) -> pathlib.Path:
    path = pathlib.Path(path)
    if path.suffix.lower() not in SUFFIXES:
        raise ValueError(f"--out {str(path)!r}: the file must end in one of {SUFFIXES}")
    return path


def write_video(path, frames: Sequence[np.ndarray], interval_s: float) -> pathlib.Path:
    """frames (each (h, w, 3) uint8) into an .mp4 (H.264, imageio-ffmpeg) or a .gif
    (Pillow, one palette for all frames); returns the path."""
    path = check_out_path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not len(frames):
        raise ValueError("no frames to write")
    h, w = frames[0].shape[:2]
    if path.suffix.lower() == ".gif":
        from PIL import Image

        images = [Image.fromarray(f) for f in frames]
        # One adaptive palette from a few frames: smaller files, no flicker.
        sample = images[:: max(1, len(images) // 8)]
        sheet = Image.new("RGB", (w, h * len(sample)))
        for k, im in enumerate(sample):
            sheet.paste(im, (0, k * h))
        palette = sheet.quantize(colors=128, method=Image.Quantize.MEDIANCUT)
        paletted = [im.quantize(palette=palette, dither=Image.Dither.NONE) for im in images]
        paletted[0].save(
            path,
            save_all=True,
            append_images=paletted[1:],
            loop=0,
            duration=round(1000 * interval_s),
            optimize=False,
            disposal=1,
        )
    else:
        import imageio_ffmpeg

        with warnings.catch_warnings():  # ffmpeg is a subprocess (fork + exec): not JAX's concern
            warnings.filterwarnings("ignore", message="os.fork", category=RuntimeWarning)
            writer = imageio_ffmpeg.write_frames(
                str(path),
                (w, h),
                fps=1.0 / interval_s,
                codec="libx264",
                pix_fmt_out="yuv420p",
                quality=7,
                macro_block_size=4,
                ffmpeg_log_level="error",
            )
            writer.send(None)
        for f in frames:
            writer.send(np.ascontiguousarray(f))
        writer.close()
    return path


@dataclasses.dataclass(frozen=True)
class Video:
    """What `render` made: frames and what they show."""

    frames: list  # (height, width, 3) uint8 each
    interval_s: float
    global_ratio: np.ndarray  # (n_frames,) running lambda
    terminated: bool  # the controller met an early-termination condition in the window


def render(
    policy: str,
    policy_fn: Optional[Callable] = None,
    *,
    env_config: env_lib.EnvConfig = env_lib.EnvConfig(),
    speed_kmh: float = 4.2,
    cycles: float = 2.0,
    warmup_cycles: float = 1.0,
    compare: Optional[str] = None,
    config: scene.RenderConfig = scene.RenderConfig(),
    suffix: str = ".mp4",
    label: str = "",
    model: Optional[physics.CoupledModel] = None,
    progress: bool = False,
) -> Video:
    """Frames of `policy` ("passive", "oracle" or "policy" with `policy_fn(obs) -> action`)
    walking `cycles` gait cycles at `speed_kmh` after `warmup_cycles`; `compare="passive"`
    puts passive mode on the left. `suffix` decides the frame interval (a GIF's 10 ms)."""
    if cycles <= 0 or warmup_cycles < 0:
        raise ValueError(f"cycles ({cycles}) must be > 0 and warmup_cycles ({warmup_cycles}) >= 0")
    if compare is not None and compare not in COMPARE_CHOICES:
        raise ValueError(f"compare={compare!r}; choose one of {COMPARE_CHOICES}")
    if compare == "passive" and policy == "passive":
        raise ValueError("--compare passive needs a controller other than passive mode")
    model = model or subject_lib.coupled_model(subject_lib.load(env_config.subject))
    period = constants.period_from_speed_kmh(speed_kmh, model.wearer.stride_length_m)
    dt = model.dt
    interval = config.frame_interval_s(suffix)
    n_frames = int(math.floor(cycles * period / interval + 1e-9)) + 1
    start = int(round(warmup_cycles * period / dt))
    at = start + np.round(np.arange(n_frames) * interval / dt).astype(int)  # substep of each frame
    ours, passive, env = rollout.simulate(policy, policy_fn, env_config, period, int(at[-1]) + 1, model)
    lam = (
        np.ones(n_frames)
        if policy == "passive"
        else rollout.running_global_ratio(ours.info.hei, passive.info.hei, start, at)
    )

    shown = [passive, ours] if compare == "passive" else [ours]
    painter = scene.Painter(
        scene.render_model(model.wearer, model.exo_design, config), config, config.width_px // len(shown), env.delta
    )
    prepared = []
    for traj in shown:
        states = jax.tree.map(lambda x: x[at], traj.physics)
        prepared.append((traj, states, np.asarray(jax.vmap(model.human_angles)(states))))
    names = {"passive": "passive mode", "oracle": "oracle (privileged PD)", "policy": label or "policy"}
    legend = "arrows: HEI on the exo, |F|/Delta green 0 - red 1; GRF blue" if config.draw_forces else ""
    frames = []
    try:
        for f in tqdm.trange(n_frames, desc="rendering", unit="frame", disable=not progress, dynamic_ncols=True):
            t, phase = (at[f] - start) * dt, (at[f] * dt / period) % 1.0
            panels = []
            for traj, states, angles in prepared:
                forces = scene.frame_forces(traj.info, at[f]) if config.draw_forces else None
                image = painter.frame(states.human_root_pos[f], angles[f], states.exo_qpos[f], forces)
                value = 1.0 if traj.name == "passive" else lam[f]
                lines = [
                    names[traj.name] + ("  EARLY TERMINATION" if traj.terminated[at[f]] else ""),
                    f"t {t:5.2f} s   phase {100 * phase:3.0f} %",
                    f"{speed_kmh:.1f} km/h (T {period:.3f} s)",
                    "lambda so far " + (f"{value:.2f}" if np.isfinite(value) else "--"),
                ]
                panels.append(scene.overlay(image, lines, legend))
            frames.append(np.concatenate(panels, axis=1))
    finally:
        painter.close()
    return Video(frames, interval, lam, bool(ours.terminated[at].any()))
