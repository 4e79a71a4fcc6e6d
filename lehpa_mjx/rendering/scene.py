"""The scene of a video: the pair from the side, the wearer semi-transparent over the
exoskeleton, each cuff's HEI force on the exoskeleton as an arrow coloured by
max_j |F_j| / Delta_j of its components (green 0, yellow 0.5, red >= 1), each exo foot's
ground force at its centre of pressure (blue), and the overlay's text (Pillow).
"""

import dataclasses
import math
from typing import NamedTuple, Optional, Sequence

import mujoco
import numpy as np

from lehpa_mjx.sim import constants, model as model_lib, physics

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


class FrameForces(NamedTuple):
    """The forces of one frame (physics.SubstepInfo's, one substep)."""

    hei: np.ndarray  # (11,) constants.HEI_COMPONENTS, on the exo, in its segment frames
    contact_x: np.ndarray  # (n_contact,) world x of the contact points, right foot then left
    contact_normal_n: np.ndarray  # (n_contact,)
    contact_friction_n: np.ndarray  # (n_contact,) world x


def frame_forces(info: physics.SubstepInfo, k: int) -> FrameForces:
    # Trajectory.info holds host (numpy) arrays, though SubstepInfo declares jax.Array.
    return FrameForces(info.hei[k], info.contact_x[k], info.contact_normal_n[k], info.contact_friction_n[k])  # type: ignore[arg-type]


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
