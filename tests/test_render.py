"""lehpa_mjx.render on the CPU: frames, force arrows, the running lambda, the writers.

One short jitted rollout (oracle and passive mode, a few frames of small images)."""

import numpy as np
import pytest

from lehpa_mjx.infra import cli
from lehpa_mjx import render
from lehpa_mjx.rendering import rollout, scene, video as video_lib
from lehpa_mjx.sim import constants, physics

WIDTH, HEIGHT = 192, 96


@pytest.fixture(scope="module")
def model():
    return physics.CoupledModel()


@pytest.fixture(scope="module")
def video(model):
    config = scene.RenderConfig(width_px=WIDTH, height_px=HEIGHT)
    return video_lib.render(
        "oracle",
        compare="passive",
        speed_kmh=4.2,
        cycles=0.1,
        warmup_cycles=0.05,
        config=config,
        suffix=".gif",
        model=model,
    )


@pytest.fixture(scope="module")
def painter(model):
    config = scene.RenderConfig(width_px=WIDTH, height_px=HEIGHT * 2)
    p = scene.Painter(
        scene.render_model(model.wearer, model.exo_design, config), config, WIDTH, delta=np.full(11, 100.0)
    )
    yield p
    p.close()


def _standing(painter):
    """Both models standing at the origin: every joint at zero."""
    return painter.root_offset.copy(), np.zeros(7), np.zeros(9)


def test_frames_have_the_requested_size_and_are_not_blank(video):
    assert len(video.frames) == 4  # 0.1 cycle of 1.104 s at 100 / 3 frames/s, and the first
    for frame in video.frames:
        assert frame.shape == (HEIGHT, WIDTH, 3) and frame.dtype == np.uint8
        for panel in (frame[:, : WIDTH // 2], frame[:, WIDTH // 2 :]):  # passive, oracle
            assert panel.std() > 20 and len(np.unique(panel.reshape(-1, 3), axis=0)) > 50
    assert not np.array_equal(video.frames[0], video.frames[-1])  # the pair moves
    assert video.interval_s == pytest.approx(0.03)  # a GIF's 10 ms delays, 33.3 frames/s


def test_running_lambda(video):
    assert np.all(np.isfinite(video.global_ratio)) and np.all(video.global_ratio > 0)
    rng = np.random.default_rng(0)
    passive = rng.normal(size=(50, 11))
    # Half the passive force everywhere: every ratio 0.5, and sum_i w_i sum_j k_ij = 1.
    lam = rollout.running_global_ratio(0.5 * passive, passive, start=10, at=[10, 30, 49])
    np.testing.assert_allclose(lam, 0.5, rtol=1e-6)
    assert np.isnan(rollout.running_global_ratio(passive, np.zeros((50, 11)), 0, [5]))[0]


def test_arrows_only_where_a_force_is_nonzero(painter, model):
    pose = _standing(painter)
    n = model.n_contact
    zero = scene.FrameForces(np.zeros(11), np.zeros(n), np.zeros(n), np.zeros(n))
    bare = painter.frame(*pose)
    np.testing.assert_array_equal(painter.frame(*pose, forces=zero), bare)
    hei = np.zeros(11)
    hei[constants.HEI_COMPONENTS.index("F_nRT")] = 150.0  # the right thigh cuff pushed forward
    thigh = painter.frame(*pose, forces=zero._replace(hei=hei))
    changed = np.any(thigh != bare, axis=-1)
    assert changed.sum() > 30
    rows, cols = np.nonzero(changed)
    # At the thigh cuff's height (0.7 m; the frame shows about -0.3 to 1.9 m), forward of it.
    height = painter.config.height_px
    assert 0.4 * height < rows.mean() < 0.7 * height
    assert cols.mean() > WIDTH / 2
    loaded = zero._replace(contact_normal_n=np.r_[np.full(n // 2, 60.0), np.zeros(n // 2)])
    assert np.any(painter.frame(*pose, forces=loaded) != bare)  # the right foot's GRF


def test_arrow_length_matches_its_force(painter):
    """An arrow drawn by `Painter` is as long as a capsule between the same points
    (pins scene.ARROW_DRAWN_FRACTION to this MuJoCo's renderer)."""
    import mujoco

    spans = {}
    for kind in (mujoco.mjtGeom.mjGEOM_ARROW, mujoco.mjtGeom.mjGEOM_CAPSULE):
        painter.renderer.update_scene(painter.data, painter.camera)
        mjv_scene = painter.renderer.scene
        mjv_scene.ngeom = 0  # this geom alone
        start, length = np.array([painter.camera.lookat[0], -0.5, 0.3]), np.array([0.0, 0.0, 1.0])
        if kind == mujoco.mjtGeom.mjGEOM_ARROW:  # as Painter.frame draws it
            length = length / scene.ARROW_DRAWN_FRACTION
        geom = mjv_scene.geoms[0]
        mujoco.mjv_initGeom(
            geom, kind, np.zeros(3), np.zeros(3), np.eye(3).reshape(-1), np.array([0, 0, 1, 1], np.float32)
        )
        mujoco.mjv_connector(geom, kind, 0.01, start, start + length)
        mjv_scene.ngeom = 1
        image = painter.renderer.render().astype(int)
        rows = np.flatnonzero(((image[..., 2] > 100) & (image[..., 0] < 80)).any(axis=1))
        spans[kind] = rows.max() - rows.min()
    assert spans[mujoco.mjtGeom.mjGEOM_ARROW] == pytest.approx(spans[mujoco.mjtGeom.mjGEOM_CAPSULE], rel=0.15)


@pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")  # ffmpeg's subprocess
def test_gif_and_mp4_read_back(video, tmp_path):
    from PIL import Image
    import imageio_ffmpeg

    gif = video_lib.write_video(tmp_path / "pair.gif", video.frames, video.interval_s)
    with Image.open(gif) as im:
        assert im.n_frames == len(video.frames) and im.size == (WIDTH, HEIGHT)
        assert im.info["duration"] == 30
        im.seek(1)
        assert np.asarray(im.convert("RGB")).std() > 20
    mp4 = video_lib.write_video(tmp_path / "pair.mp4", video.frames, video.interval_s)
    reader = imageio_ffmpeg.read_frames(str(mp4))
    meta = reader.__next__()
    frames = list(reader)
    assert tuple(meta["size"]) == (WIDTH, HEIGHT) and len(frames) == len(video.frames)
    decoded = np.frombuffer(frames[1], np.uint8).reshape(HEIGHT, WIDTH, 3).astype(float)
    assert np.abs(decoded - video.frames[1]).mean() < 12  # lossy, but the same picture


def test_cli_errors_are_one_line(tmp_path, capsys):
    assert cli.run(render.main, ["--policy", "passive", "--out", str(tmp_path / "x.avi")]) == 2
    assert "must end in one of" in capsys.readouterr().err
    assert cli.run(render.main, ["--policy", str(tmp_path / "nowhere"), "--out", str(tmp_path / "x.gif")]) == 2
    assert "no such file or directory" in capsys.readouterr().err
    with pytest.raises(ValueError, match="multiple of 4"):
        scene.RenderConfig(width_px=100 + 2)
    with pytest.raises(ValueError, match="other than passive"):
        video_lib.render("passive", compare="passive")
