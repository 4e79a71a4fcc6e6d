"""The MJCF generator: committed files, names, masses, wearer scaling."""

import mujoco
import pytest

from lehpa_mjx.sim import constants, model


def test_committed_models_match_the_generator(tmp_path):
    paths = model.write_models(tmp_path)
    for name, path in paths.items():
        committed = constants.MODELS_DIR / f"{name}.xml"
        stale = f"models/{name}.xml is stale: run python -m lehpa_mjx.sim.model"
        assert committed.read_text() == path.read_text(), stale


def test_scene_has_every_named_site_and_human_never_collides():
    m = mujoco.MjModel.from_xml_path(str(constants.SCENE_XML))
    names = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_SITE, i) for i in range(m.nsite)}
    for site in constants.HEI_SITES:
        assert f"human_{site}" in names and f"exo_{site}" in names
    n_contact = 2 * model.ExoDesign().contact_points_per_foot
    assert sum(n.startswith("exo_contact_") for n in names) == n_contact
    for g in range(m.ngeom):
        body = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, m.geom_bodyid[g])
        if body.startswith("human"):
            assert m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0
    assert m.nu == 4 and m.nq == 18


def test_masses_and_human_segments():
    wearer, exo = model.Wearer(), model.ExoDesign()
    mh = model.human_spec(wearer, exo).compile()
    me = model.exo_spec(wearer, exo).compile()
    assert mh.body_subtreemass[0] == pytest.approx(wearer.body_mass_kg, rel=1e-9)
    assert me.body_subtreemass[0] == pytest.approx(exo.mass_kg, rel=1e-9)
    seg = model.human_segments(wearer)
    # de Leva: the head-arms-trunk is 60.3 % of body mass, its CoM above the hips.
    assert seg["trunk"][0] == pytest.approx(0.6028 * wearer.body_mass_kg, rel=1e-3)
    assert 0.15 * wearer.stature_m < seg["trunk"][1][1] < 0.25 * wearer.stature_m
    # Standing, the soles are on the floor: lowest contact point at z = 0.
    d = mujoco.MjData(me)
    mujoco.mj_kinematics(me, d)
    contact = [
        i for i in range(me.nsite) if mujoco.mj_id2name(me, mujoco.mjtObj.mjOBJ_SITE, i).startswith("exo_contact")
    ]
    assert d.site_xpos[contact, 2].min() == pytest.approx(0.0, abs=1e-9)


def test_wearer_scales_segments():
    small, tall = model.Wearer(1.583, 48.0), model.Wearer(1.775, 75.0)
    ms = model.exo_spec(small).compile()
    mt = model.exo_spec(tall).compile()
    knee = lambda m: -m.body_pos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "exo_shank_r"), 2]
    assert knee(ms) == pytest.approx(0.245 * 1.583)
    assert knee(mt) / knee(ms) == pytest.approx(1.775 / 1.583)
    with pytest.raises(ValueError, match="stature"):
        model.Wearer(3.0, 70.0)
