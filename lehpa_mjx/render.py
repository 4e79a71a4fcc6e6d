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
import math
import pathlib
import sys
import warnings
from typing import Any, Callable, NamedTuple, Optional, Sequence

from lehpa_mjx.infra import runtime

if __name__ == "__main__":  # before jax and mujoco load: their flags, GL backend and logging
    runtime.configure()

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import tqdm

from lehpa_mjx.infra import cli
from lehpa_mjx import env as env_lib
from lehpa_mjx.sim import constants, model as model_lib, physics, subject as subject_lib

# By name too: in Trajectory the field `physics` hides the module from the type checker.
from lehpa_mjx.sim.physics import SubstepInfo
from lehpa_mjx.eval import metrics

SUFFIXES = (".mp4", ".gif")
COMPARE_CHOICES = ("passive",)
# The cuffs drawn (constants.HEI_SITES), their HEI components (HEI_COMPONENTS indices).
CUFFS = ("back", "thigh_r", "shank_r", "thigh_l", "shank_l")
CUFF_COMPONENTS = constants.REWARD_COMPONENTS  # back (T, F_S, F_V), thighs and shanks (F_n, F_t)
GRF_MIN_N = 5.0  # a foot's ground force is drawn above this
HEI_MIN_N = 1.0  # a cuff's force is drawn above this
GRF_RGBA = (0.15, 0.35, 0.95, 1.0)
# Arrows of the back, the right (near) side and its foot are drawn at this y, in front
# of the exo's near leg and trunk frame; the left side's at its own cuffs, behind.
NEAR_ARROW_Y_M = -0.22
# MuJoCo 4.0's renderer draws an mjGEOM_ARROW over this fraction of its size[2]
# (measured against a capsule of the same length; tests/test_render.py checks it).
ARROW_DRAWN_FRACTION = 0.5


@dataclasses.dataclass(frozen=True)
class RenderConfig:
    """How a video looks; defaults give a 640 x 360 video at 30 frames/s."""

    width_px: int = 640  # whole frame (--compare: two panels of half the width)
    height_px: int = 360
    fps: float = 30.0  # a GIF keeps 100 / round(100 / fps) (its delays are in 10 ms)
    human_alpha: float = 0.3  # opacity of the wearer
    hei_arrow_m_per_n: float = 0.0025  # cuff arrow length per newton
    grf_arrow_m_per_n: float = 0.0004  # ground force arrow length per newton
    draw_forces: bool = True
    camera_distance_m: float = 2.6
    camera_height_m: float = 0.8  # height of the point looked at (above the pelvis x)

    def __post_init__(self):
        for name in ("width_px", "height_px"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 64 or v % 4:
                raise ValueError(f"RenderConfig.{name} must be an int >= 64, a multiple of 4, got {v!r}")
        if not 1.0 <= self.fps <= 120.0:
            raise ValueError(f"RenderConfig.fps must be in [1, 120], got {self.fps!r}")
        if not 0.0 <= self.human_alpha <= 1.0:
            raise ValueError(f"RenderConfig.human_alpha must be in [0, 1], got {self.human_alpha!r}")
        for name in ("hei_arrow_m_per_n", "grf_arrow_m_per_n", "camera_distance_m"):
            if not 0.0 < getattr(self, name) < math.inf:
                raise ValueError(f"RenderConfig.{name} must be a finite float > 0")

    def frame_interval_s(self, suffix: str) -> float:
        """Seconds between frames: 1 / fps, for a GIF rounded to its 10 ms delay unit."""
        if suffix == ".gif":
            return max(1, round(100.0 / self.fps)) / 100.0
        return 1.0 / self.fps


def check_out_path(path) -> pathlib.Path:
    path = pathlib.Path(path)
    if path.suffix.lower() not in SUFFIXES:
        raise ValueError(f"--out {str(path)!r}: the file must end in one of {SUFFIXES}")
    return path


# --- simulation ------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Trajectory:
    """One controller's rollout, host arrays, one row per substep k (time k dt)."""

    name: str
    physics: physics.PhysicsState  # leading axis n + 1: the reset state, then after each substep
    info: SubstepInfo  # leading axis n: the forces that acted from state k to k + 1
    terminated: np.ndarray  # (n + 1,) bool: an early termination happened at or before k


def _rollout(env: env_lib.ExoEnv, action_fn: Callable, period_s: float, n_steps: int):
    """From right heel strike: substep states and infos, termination per policy step."""
    state = env.reset_to(0.0, period_s)

    def body(s, _):
        s = env.step(s, action_fn(s))
        return s, (s.info["physics_substeps"], s.info["substep_info"], s.metrics["termination"])

    _, (phys, info, term) = jax.lax.scan(body, state, None, length=n_steps)
    flat = lambda x: x.reshape((-1,) + x.shape[2:])
    phys = jax.tree.map(
        lambda first, rest: jnp.concatenate([first[None], flat(rest)]), state.pipeline_state.physics, phys
    )
    return phys, jax.tree.map(flat, info), term


def simulate(
    policy: str,
    policy_fn: Optional[Callable],
    env_config: env_lib.EnvConfig,
    period_s: float,
    n_substeps: int,
    model: Optional[physics.CoupledModel] = None,
):
    """(controller Trajectory, passive Trajectory, the controller's env) over at least
    `n_substeps`, both from the same start, in one jitted program.

    policy: "passive", "oracle" or "policy" (then `policy_fn(obs (n_obs,)) -> action (4,)`)."""
    record: dict[str, Any] = dict(time_limit=False, record_substep_physics=True)
    pd_env = env_lib.ExoEnv(dataclasses.replace(env_config, control="pd", **record), model)
    passive_env = env_lib.ExoEnv(dataclasses.replace(env_config, control="passive", **record), pd_env.model)
    substeps = env_config.substeps_per_step
    n_steps = -(-n_substeps // substeps)
    action_fn: Callable
    if policy == "oracle":
        action_fn = pd_env.oracle_policy
    elif policy == "policy":
        action_fn = lambda s: jnp.asarray(policy_fn(s.obs), jnp.float32)  # type: ignore[misc]  # given with "policy"
    elif policy != "passive":
        raise ValueError(f"policy={policy!r}; choose 'passive', 'oracle' or 'policy'")

    @jax.jit
    def run():
        passive = _rollout(passive_env, passive_env.passive_policy, period_s, n_steps)
        if policy == "passive":
            return passive, passive
        return _rollout(pd_env, action_fn, period_s, n_steps), passive

    def trajectory(name, out):
        phys, info, term = jax.tree.map(np.asarray, out)
        ended = np.concatenate([[False], np.repeat(np.cumsum(term) > 0, substeps)])
        return Trajectory(name, phys, info, ended)

    ours, passive = run()
    env = passive_env if policy == "passive" else pd_env
    return trajectory(policy, ours), trajectory("passive", passive), env


def running_global_ratio(hei, hei_passive, start: int, at) -> np.ndarray:
    """Running lambda at substeps `at` (>= start): Eq. (9) (left = right, Eq. (10)) of
    RMS(hei[start:k+1]) / RMS(hei_passive[start:k+1]) per component; nan where undefined."""
    at = np.asarray(at)
    cum = lambda h: np.cumsum(np.asarray(h[start:], np.float64) ** 2, axis=0)[at - start]
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.sqrt(cum(hei) / cum(hei_passive))  # (n_frames, 11); the 1 / n cancels
        lam = metrics.global_ratio(dict(zip(constants.HEI_COMPONENTS, ratio.T)))
    return np.where(np.isfinite(lam), lam, np.nan)


class FrameForces(NamedTuple):
    """The forces of one frame (physics.SubstepInfo's, one substep)."""

    hei: np.ndarray  # (11,) constants.HEI_COMPONENTS, on the exo, in its segment frames
    contact_x: np.ndarray  # (n_contact,) world x of the contact points, right foot then left
    contact_normal_n: np.ndarray  # (n_contact,)
    contact_friction_n: np.ndarray  # (n_contact,) world x


def frame_forces(info: physics.SubstepInfo, k: int) -> FrameForces:
    # Trajectory.info holds host (numpy) arrays, though SubstepInfo declares jax.Array.
    return FrameForces(info.hei[k], info.contact_x[k], info.contact_normal_n[k], info.contact_friction_n[k])  # type: ignore[arg-type]


# --- drawing ---------------------------------------------------------------------------
def render_model(wearer: model_lib.Wearer, exo: model_lib.ExoDesign, config: RenderConfig) -> mujoco.MjModel:
    """The scene (human, exo, floor) for viewing: a floor with a 0.5 m grid, a light background,
    the wearer at `config.human_alpha`, an offscreen buffer of the frame's size."""
    spec = model_lib.scene_spec(wearer, exo)
    spec.add_texture(
        name="floor",
        type=mujoco.mjtTexture.mjTEXTURE_2D,
        builtin=mujoco.mjtBuiltin.mjBUILTIN_FLAT,
        rgb1=[0.85, 0.85, 0.85],
        rgb2=[0.85, 0.85, 0.85],
        mark=mujoco.mjtMark.mjMARK_EDGE,
        markrgb=[0.55, 0.55, 0.55],
        width=64,
        height=64,
    )
    spec.add_texture(
        name="sky",
        type=mujoco.mjtTexture.mjTEXTURE_SKYBOX,
        builtin=mujoco.mjtBuiltin.mjBUILTIN_FLAT,
        rgb1=[1, 1, 1],
        rgb2=[1, 1, 1],
        width=16,
        height=16,
    )
    material = spec.add_material(name="floor", texuniform=True, texrepeat=[2, 2])
    material.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "floor"
    floor = spec.geom("floor")
    floor.material, floor.rgba = "floor", [1, 1, 1, 1]
    spec.visual.global_.offwidth = config.width_px
    spec.visual.global_.offheight = config.height_px
    m = spec.compile()
    for g in range(m.ngeom):
        if m.body(m.geom_bodyid[g]).name.startswith("human_"):
            m.geom_rgba[g, 3] = config.human_alpha
    return m


def force_rgba(normalised) -> tuple:
    """Green (0) -> yellow (0.5) -> red (>= 1) for |F| / Delta."""
    x = float(np.clip(normalised, 0.0, 1.0))
    return (min(1.0, 2 * x), min(1.0, 2 * (1 - x)) * 0.8, 0.1, 1.0)


class Painter:
    """Renders frames of the scene from the side, tracking the pelvis, with force arrows."""

    def __init__(self, m: mujoco.MjModel, config: RenderConfig, width_px: int, delta):
        self.m, self.config, self.delta = m, config, np.asarray(delta)
        self.data = mujoco.MjData(m)
        self.renderer = mujoco.Renderer(m, config.height_px, width_px)
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        self.camera.azimuth, self.camera.elevation = 90.0, -4.0
        self.camera.distance = config.camera_distance_m
        jid = lambda name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
        self.human_qpos = m.jnt_qposadr[jid("human_root_x")] + np.arange(9)  # x, z, gait.JOINT_NAMES
        self.exo_qpos = m.jnt_qposadr[jid("exo_root_x")] + np.arange(9)
        self.root_offset = np.asarray(m.body("human_trunk").pos[[0, 2]])
        self.cuff_sites = [m.site(f"exo_{c}").id for c in CUFFS]
        self.cuff_near = [not c.endswith("_l") for c in CUFFS]
        self.cuff_bodies = [m.body(f"exo_{'trunk' if c == 'back' else c}").id for c in CUFFS]
        self.foot_sites = [m.site(f"exo_contact_{side}_0").id for side in constants.SIDES]

    def arrows(self, forces: FrameForces) -> list:
        """(from (3,), to (3,), rgba, width_m) of each cuff's HEI force on the exo and each
        foot's ground force at its centre of pressure; the data's kinematics must be current."""
        d, cfg, out = self.data, self.config, []
        for site, body, components, near in zip(self.cuff_sites, self.cuff_bodies, CUFF_COMPONENTS, self.cuff_near):
            axes = d.xmat[body].reshape(3, 3)  # columns: the body's x, y, z axes in the world
            along, normal_to = forces.hei[components[-2]], forces.hei[components[-1]]
            force = along * axes[:, 0] + normal_to * axes[:, 2]  # (F_n or F_S) x + (F_t or F_V) z
            if np.linalg.norm(force) < HEI_MIN_N:
                continue
            level = max(abs(forces.hei[j]) / self.delta[j] for j in components)
            start = d.site_xpos[site].copy()
            start[1] = NEAR_ARROW_Y_M if near else start[1]
            out.append((start, start + cfg.hei_arrow_m_per_n * force, force_rgba(level), 0.012))
        per_foot = len(forces.contact_x) // len(constants.SIDES)
        for foot in range(len(constants.SIDES)):
            rows = slice(foot * per_foot, (foot + 1) * per_foot)
            normal = np.asarray(forces.contact_normal_n[rows], np.float64)
            total = normal.sum()
            if total < GRF_MIN_N:
                continue
            x = float((normal * forces.contact_x[rows]).sum() / total)
            near = constants.SIDES[foot] == "r"
            start = np.array([x, NEAR_ARROW_Y_M if near else d.site_xpos[self.foot_sites[foot]][1], 0.0])
            force = np.array([float(np.sum(forces.contact_friction_n[rows])), 0.0, total])
            out.append((start, start + cfg.grf_arrow_m_per_n * force, GRF_RGBA, 0.018))
        return out

    def frame(self, human_root_pos, human_angles, exo_qpos, forces: Optional[FrameForces] = None) -> np.ndarray:
        """(height, width, 3) uint8 of one state; arrows where `forces` are non-zero."""
        d = self.data
        d.qpos[self.human_qpos] = np.concatenate([np.asarray(human_root_pos) - self.root_offset, human_angles])
        d.qpos[self.exo_qpos] = exo_qpos
        mujoco.mj_forward(self.m, d)
        self.camera.lookat[:] = (human_root_pos[0], 0.0, self.config.camera_height_m)
        self.renderer.update_scene(d, self.camera)
        scene = self.renderer.scene
        for start, end, rgba, width in self.arrows(forces) if forces is not None else ():
            if scene.ngeom >= scene.maxgeom:
                break
            geom = scene.geoms[scene.ngeom]
            mujoco.mjv_initGeom(
                geom,
                mujoco.mjtGeom.mjGEOM_ARROW,
                np.zeros(3),
                np.zeros(3),
                np.eye(3).reshape(-1),
                np.asarray(rgba, np.float32),
            )
            mujoco.mjv_connector(
                geom, mujoco.mjtGeom.mjGEOM_ARROW, width, start, start + (end - start) / ARROW_DRAWN_FRACTION
            )
            scene.ngeom += 1
        return self.renderer.render()

    def close(self):
        self.renderer.close()


def overlay(image: np.ndarray, lines: Sequence[str], bottom: str = "") -> np.ndarray:
    """Text lines at the top left and one line at the bottom left, with Pillow."""
    from PIL import Image, ImageDraw, ImageFont

    img = Image.fromarray(image)
    draw = ImageDraw.Draw(img)
    size = max(9, image.shape[0] // 26)
    font = ImageFont.load_default(size=size)
    for k, line in enumerate(lines):
        draw.text((6, 4 + k * (size + 3)), line, fill=(20, 20, 20), font=font)
    if bottom:
        small = ImageFont.load_default(size=max(8, size * 3 // 4))
        draw.text((6, image.shape[0] - size - 4), bottom, fill=(60, 60, 60), font=small)
    return np.asarray(img)


# --- writing ---------------------------------------------------------------------------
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


# --- the whole video -------------------------------------------------------------------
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
    config: RenderConfig = RenderConfig(),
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
    ours, passive, env = simulate(policy, policy_fn, env_config, period, int(at[-1]) + 1, model)
    lam = np.ones(n_frames) if policy == "passive" else running_global_ratio(ours.info.hei, passive.info.hei, start, at)

    shown = [passive, ours] if compare == "passive" else [ours]
    painter = Painter(
        render_model(model.wearer, model.exo_design, config), config, config.width_px // len(shown), env.delta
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
                forces = frame_forces(traj.info, at[f]) if config.draw_forces else None
                image = painter.frame(states.human_root_pos[f], angles[f], states.exo_qpos[f], forces)
                value = 1.0 if traj.name == "passive" else lam[f]
                lines = [
                    names[traj.name] + ("  EARLY TERMINATION" if traj.terminated[at[f]] else ""),
                    f"t {t:5.2f} s   phase {100 * phase:3.0f} %",
                    f"{speed_kmh:.1f} km/h (T {period:.3f} s)",
                    "lambda so far " + (f"{value:.2f}" if np.isfinite(value) else "--"),
                ]
                panels.append(overlay(image, lines, legend))
            frames.append(np.concatenate(panels, axis=1))
    finally:
        painter.close()
    return Video(frames, interval, lam, bool(ours.terminated[at].any()))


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
    parser.add_argument("--compare", choices=COMPARE_CHOICES, help="render passive mode beside it")
    parser.add_argument("--out", type=pathlib.Path, required=True, help="FILE.mp4 or FILE.gif")
    parser.add_argument("--width", type=int, default=RenderConfig.width_px, help="frame width, px")
    parser.add_argument("--height", type=int, default=RenderConfig.height_px, help="frame height, px")
    parser.add_argument("--fps", type=float, default=RenderConfig.fps)
    parser.add_argument("--no-forces", action="store_true", help="no force arrows")
    parser.add_argument(
        "--subject", help="a subject folder or bundled name (default: the one the policy was trained on)"
    )
    cli.add_verbose(parser)
    args = parser.parse_args(argv)
    from lehpa_mjx.eval.__main__ import BUILTIN, load_policy

    out = check_out_path(args.out)
    config = RenderConfig(width_px=args.width, height_px=args.height, fps=args.fps, draw_forces=not args.no_forces)
    env_dict, policy_fn, label, kind = {}, None, "", args.policy
    if args.policy not in BUILTIN:
        policy_fn, identity, env_dict = load_policy(args.policy)
        kind, label = "policy", f"policy {pathlib.Path(args.policy).name}"
    env_config = env_lib.EnvConfig.from_dict(env_dict)
    if args.subject is not None:
        env_config = dataclasses.replace(env_config, subject=args.subject)
    video = render(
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
    write_video(out, video.frames, video.interval_s)
    print(
        f"wrote {out} ({len(video.frames)} frames, {1 / video.interval_s:.1f} frames/s, "
        f"{out.stat().st_size / 1024:.0f} KiB); lambda over the window {video.global_ratio[-1]:.3f}"
        + ("; the controller met an early-termination condition" if video.terminated else "")
    )
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main))
