"""Subjects: OpenSim files read in every form they come in, one stride of a trial (treadmill
or overground), the import's refusals of bad input, and a trial's round trip through
import, validation and a one-cycle eval."""

import json
import pathlib

import numpy as np
import pytest

from lehpa_mjx.infra import cli
from lehpa_mjx import subject as subject_cli
from lehpa_mjx.sim import subject_import
from lehpa_mjx.eval import __main__ as eval_cli
from lehpa_mjx.sim import constants, gait, opensim, stride as stride_lib, subject as subject_lib

OPENCAP = constants.GAIT_DIR / "opencap"
TRIAL = OPENCAP / "subject4"  # overground, about one stride, radians, AddBiomechanics namings
IK, GRF = TRIAL / "walking1_ik.mot", TRIAL / "walking1_grf.mot"
MASS_KG, HEIGHT_M = 62.6, 1.68
THRESHOLD_N = subject_lib.CONTACT_THRESHOLD_BW * MASS_KG * constants.GRAVITY_M_PER_S2
ANGLES = tuple(c for c in opensim.required_coordinates() if c not in opensim.TRANSLATIONS)


def write_table(path: pathlib.Path, header: dict, names, values, sep: str = "\t") -> pathlib.Path:
    """An OpenSim table: a title line, `key=value` header lines, endheader, the table."""
    lines = [path.stem] + [f"{k}={v}" for k, v in header.items()] + ["endheader", sep.join(names)]
    lines += [sep.join(f"{x:.10g}" for x in row) for row in values]
    path.write_text("\n".join(lines) + "\n")
    return path


def stride_of(ik=IK, grf=GRF, **kwargs) -> stride_lib.Stride:
    return stride_lib.extract(opensim.read_coordinates(ik), opensim.read_grf(grf), THRESHOLD_N, 100, **kwargs)


def test_degrees_and_radians_give_the_same_stride(tmp_path):
    """The same trial with its angles in degrees (header keys in another order, space-
    separated) gives the stride of the radians file; its header's inDegrees is obeyed."""
    table = opensim.read_table(IK)
    values = table.values.copy()
    for k, name in enumerate(table.names):
        if name in ANGLES or name == "lumbar_extension":
            values[:, k] = np.rad2deg(values[:, k])
    header = {"inDegrees": "yes", "nColumns": len(table.names), "version": 1, "nRows": len(values)}
    degrees = write_table(tmp_path / "ik_degrees.mot", header, table.names, values, sep=" ")
    a, b = stride_of(IK), stride_of(degrees)
    np.testing.assert_allclose(b.angles_rad, a.angles_rad, atol=1e-8)
    assert b.period_s == a.period_s
    # Read as radians, the degrees would make a knee of 60 rad: refused, not scaled.
    as_radians = write_table(tmp_path / "ik_wrong.mot", {**header, "inDegrees": "no"}, table.names, values)
    with pytest.raises(opensim.DataError, match="not a walking trial"):
        opensim.read_coordinates(as_radians)


@pytest.mark.parametrize("naming", range(len(opensim.GRF_NAMINGS)))
def test_grf_namings(tmp_path, naming):
    """Each ExternalLoads naming in use is read, and so are columns named on the command line."""
    table = opensim.read_table(GRF)
    _, right, left = opensim.GRF_NAMINGS[naming]
    rename = {"ground_force_calcn_r_": right, "ground_force_calcn_l_": left}
    names = ["time"] + [
        next((new + n[len(old) :] for old, new in rename.items() if n.startswith(old)), n) for n in table.names[1:]
    ]
    path = write_table(tmp_path / "grf.mot", {"nColumns": len(names)}, names, table.values)
    expected = opensim.read_grf(GRF)
    got = opensim.read_grf(path)
    np.testing.assert_array_equal(got.vertical_n, expected.vertical_n)
    np.testing.assert_array_equal(got.fore_aft_n, expected.fore_aft_n)
    assert got.naming == opensim.GRF_NAMINGS[naming][0]
    custom = write_table(tmp_path / "custom.mot", {}, [n.replace("ground_force", "plate") for n in names], table.values)
    with pytest.raises(opensim.DataError, match="--grf-columns"):
        opensim.read_grf(custom)
    given = opensim.read_grf(
        custom, columns=(right.replace("ground_force", "plate") + "vy", left.replace("ground_force", "plate") + "vy")
    )
    np.testing.assert_array_equal(given.vertical_n, expected.vertical_n)


def synthetic_trial(tmp_path, name: str, start_cycles: float, cycles: float, speed_m_per_s: float):
    """A periodic walk (subject01's reference series, T = 1.1 s; each foot's vertical force
    a half-sine over its 62 % stance, the left half a cycle later) recorded at 100 Hz from
    `start_cycles` for `cycles` cycles, the pelvis moving on at `speed_m_per_s`."""
    period = 1.1
    series = gait.load_reference_gait()
    t = np.arange(int(round(cycles * period * 100)) + 1) / 100.0 + start_cycles * period
    q = np.asarray(gait.angles_at_phase(series, t / period))  # (n, 7) model convention
    j = gait.JOINT_NAMES.index
    ik = {
        "pelvis_tilt": -q[:, j("trunk_pitch")],
        "pelvis_tx": speed_m_per_s * t,
        "pelvis_ty": 0.95 + 0.02 * np.cos(4 * np.pi * t / period),
        **{f"hip_flexion_{s}": q[:, j(f"hip_{s}")] for s in "rl"},
        **{f"knee_angle_{s}": -q[:, j(f"knee_{s}")] for s in "rl"},  # gait2392: negative in flexion
        **{f"ankle_angle_{s}": q[:, j(f"ankle_{s}")] for s in "rl"},
    }
    names = ["time", *ik]
    ik_path = write_table(tmp_path / f"{name}_ik.mot", {"inDegrees": "no"}, names, np.stack([t, *ik.values()], 1))
    weight = MASS_KG * constants.GRAVITY_M_PER_S2
    force = lambda phase: np.where(phase < 0.62, 1.1 * weight * np.sin(np.pi * phase / 0.62), 0.0)
    grf = {
        "ground_force_vx": 0.1 * np.sin(2 * np.pi * t / period),
        "ground_force_vy": force(np.mod(t / period, 1.0)),
        "1_ground_force_vx": -0.1 * np.sin(2 * np.pi * t / period),
        "1_ground_force_vy": force(np.mod(t / period - 0.5, 1.0)),
    }
    grf_path = write_table(tmp_path / f"{name}_grf.mot", {}, ["time", *grf], np.stack([t, *grf.values()], 1))
    return ik_path, grf_path


def test_treadmill_and_overground_paths_agree(tmp_path):
    """One periodic walk recorded over three strides in place (the mean of complete strides)
    and over 1.25 strides moving on (an assembled cycle) gives the same stride."""
    treadmill = stride_of(*synthetic_trial(tmp_path, "treadmill", 0.2, 3.0, 0.0))
    overground = stride_of(*synthetic_trial(tmp_path, "overground", 0.3, 1.25, 1.2))
    assert (treadmill.kind, overground.kind) == ("strides", "assembled")
    assert treadmill.n_strides == 2
    assert overground.period_s == pytest.approx(treadmill.period_s, abs=2e-3)
    np.testing.assert_allclose(overground.angles_rad, treadmill.angles_rad, atol=2e-3)
    for event, phase in treadmill.events.items():
        assert overground.events[event] == pytest.approx(phase, abs=5e-3), event
    assert overground.pelvis_speed_m_per_s == pytest.approx(1.2, abs=1e-3)
    assert abs(treadmill.pelvis_speed_m_per_s) < 1e-6


def _import_args(tmp_path, ik=IK, grf=GRF, *extra):
    return ["import", "--ik", str(ik), "--grf", str(grf), "--mass", str(MASS_KG), "--height", str(HEIGHT_M)] + [
        *extra,
        "--out",
        str(tmp_path / "out"),
    ]


def _edited(tmp_path, path, edit):
    table = opensim.read_table(path)
    names, values, header = edit(list(table.names), table.values.copy(), dict(table.header))
    return write_table(tmp_path / path.name, header, names, values)


def _drop(column):
    def edit(names, values, header):
        k = names.index(column)
        return names[:k] + names[k + 1 :], np.delete(values, k, axis=1), header

    return edit


def _nan_row(names, values, header):
    values[40, 3] = np.nan
    return names, values, header


def _unit(value):
    return lambda names, values, header: (names, values, {**header, "indegrees": value})


def _shift_time(names, values, header):
    values[:, 0] += 10.0
    return names, values, header


BAD_INPUTS = {  # case: (which file is edited, how, extra arguments, what the one line says)
    "missing coordinate": ("ik", _drop("knee_angle_l"), (), "missing coordinate column"),
    "missing GRF column": ("grf", _drop("ground_force_calcn_l_vy"), (), "no ground-force columns"),
    "unknown unit": ("ik", _unit("maybe"), (), "unknown unit"),
    "NaN rows": ("ik", _nan_row, (), "NaN"),
    "too short for a stride": (None, None, ("--time-range", "0.4", "1.1"), "too short for a stride"),
    "no heel strike": (None, None, ("--time-range", "0.0", "0.45"), "no heel strike"),
    "time ranges apart": ("grf", _shift_time, (), "do not overlap"),
    "mass against the GRF's weight": (None, None, ("--mass", "90"), "more than 15 %"),
}


@pytest.mark.parametrize("case", BAD_INPUTS)
def test_bad_input_is_one_line_exit_2_and_nothing_written(tmp_path, capsys, case):
    which, edit, extra, message = BAD_INPUTS[case]
    ik, grf = IK, GRF
    if which == "ik":
        ik = _edited(tmp_path, IK, edit)
    elif which == "grf":
        grf = _edited(tmp_path, GRF, edit)
    args = _import_args(tmp_path, ik, grf)
    if extra[:1] == ("--mass",):
        args[args.index("--mass") + 1] = extra[1]
    else:
        args[-2:-2] = list(extra)
    assert cli.run(subject_cli.main, args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and message in err[0], err
    named = grf if which == "grf" or case in ("no heel strike", "mass against the GRF's weight") else ik
    assert str(named) in err[0] or case == "time ranges apart"
    assert not (tmp_path / "out").exists() and not any(p.name.startswith(".") for p in tmp_path.iterdir())


QUICK = subject_import.ImportSettings(
    reconcile_iterations=1,
    reconcile_evaluations=4,
    reconcile_phases=100,
    passive_cycles=2,
    validation_cycles=2,
    validation_speeds_kmh=(4.2,),
)


def test_import_validate_and_eval_round_trip(tmp_path):
    """A shared trial through import (a short fit), validation and a one-cycle eval of the
    committed best on it; the folder's hashes catch an edit."""
    out = tmp_path / "opencap_subject4"
    walker = subject_import.import_subject(
        IK, GRF, MASS_KG, HEIGHT_M, out, name="s4", log=lambda line: None, settings=QUICK
    )
    record = json.loads((out / subject_lib.SUBJECT_FILE).read_text())
    assert record["schema_version"] == subject_lib.SCHEMA_VERSION and record["name"] == "s4"
    assert record["inputs"]["ik"]["sha256"] == subject_lib.sha256_file(IK)
    assert set(record["files"]) == set(subject_lib.DATA_FILES)
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())  # the temporary folder is gone
    assert walker.wearer.stature_m == HEIGHT_M and 0.8 <= walker.wearer.thigh_scale <= 1.2
    report = json.loads((out / subject_lib.VALIDATION_DIR / "validation.json").read_text())
    assert report["subject"]["name"] == "s4" and "vertical_r" in report["bounds"]
    assert report["grf"]["feet"]["right"]["vertical_r"] > 0.8  # one short fit already carries the force's shape

    code = eval_cli.main(
        [
            "--policy",
            str(constants.RESULTS_DIR / "best"),
            "--subject",
            str(out),
            "--cycles",
            "1",
            "--out",
            str(tmp_path / "eval"),
        ]
    )
    assert code == 0
    evaluated = json.loads((tmp_path / "eval" / "report.json").read_text())
    assert evaluated["subject"] == walker.identity()
    assert "not trained on" in evaluated["subject_note"]
    assert 0 < evaluated["global_ratio"] < 2

    stride_file = out / subject_lib.STRIDE_FILE
    stride_file.write_text(stride_file.read_text().replace("0.", "0.0", 1))
    with pytest.raises(subject_lib.SubjectError, match="does not match its SHA-256"):
        subject_lib.load(str(out))


def test_bundled_subjects_load_and_name_what_they_are():
    names = subject_lib.bundled_names()
    assert names[0] == subject_lib.DEFAULT_NAME and {f"opencap_subject{n}" for n in (2, 3, 4, 5)} <= set(names)
    s4 = subject_lib.load("opencap_subject4")
    assert s4.wearer.stature_m == HEIGHT_M and s4.wearer.body_mass_kg == MASS_KG
    assert s4.record["stride"]["kind"] == "assembled" and s4.correction is not None
    report = json.loads((s4.folder / subject_lib.VALIDATION_DIR / "validation.json").read_text())
    assert report["all_hold"], report["missed"]  # every subject bound, against its own GRF
    with pytest.raises(subject_lib.SubjectError, match="no bundled subject"):
        subject_lib.load("subject99")


def test_a_pool_of_subjects_walks_each_ones_body_and_gait():
    """RandomizationConfig.subjects: each subject's own body first, then drawn bodies that
    walk a subject's gait with its feet and stride; an episode of pool entry k gets entry
    k's gait."""
    from lehpa_mjx.sim import randomize

    config = randomize.RandomizationConfig(wearer_pool_size=4, subjects=("subject01", "opencap_subject4"))
    pool = randomize.WearerPool.draw(config)
    s4 = subject_lib.load("opencap_subject4")
    assert pool.subject_names == ("subject01", "opencap_subject4") * 2
    assert pool.wearers[0] == subject_lib.default().wearer and pool.wearers[1] == s4.wearer
    drawn = pool.wearers[3]
    assert drawn.foot == s4.wearer.foot and drawn.stride_length_per_stature == s4.wearer.stride_length_per_stature
    assert config.stature_m[0] <= drawn.stature_m <= config.stature_m[1] and drawn != s4.wearer
    model = pool.nominal_model
    episode = randomize.apply(model, pool, randomize.nominal(model).replace(wearer_index=1))
    own = s4.reference_series()
    np.testing.assert_allclose(episode.gait.cos, own.cos, rtol=1e-6)
    np.testing.assert_allclose(episode.gait.mean, own.mean, rtol=1e-6)
    np.testing.assert_allclose(episode.human.body_pos, subject_lib.coupled_model(s4).human.body_pos, rtol=1e-6)
    np.testing.assert_allclose(pool.stride_length_m[1], s4.wearer.stride_length_m, rtol=1e-6)
    with pytest.raises(ValueError, match="hold every one"):
        randomize.RandomizationConfig(wearer_pool_size=1, subjects=("subject01", "opencap_subject4"))


def test_an_env_on_a_subject_has_its_body_stride_and_delta():
    from lehpa_mjx import env as env_lib

    s4 = subject_lib.load("opencap_subject4")
    env = env_lib.ExoEnv(env_lib.EnvConfig(subject="opencap_subject4"))
    assert env.model.wearer == s4.wearer
    expected_delta = json.loads(s4.delta_path.read_text())["delta_measured"]
    np.testing.assert_allclose(env.delta, [expected_delta[c] for c in constants.HEI_COMPONENTS], rtol=1e-6)
    assert env.period_scale == pytest.approx(s4.wearer.stride_length_m / constants.DEFAULT_STRIDE_LENGTH_M)
    assert env_lib.ExoEnv(env_lib.EnvConfig()).period_scale == 1.0
    with pytest.raises(subject_lib.SubjectError, match="no bundled subject"):
        env_lib.ExoEnv(env_lib.EnvConfig(subject="nobody"))


def test_exports_record_the_subjects_they_were_trained_on():
    from lehpa_mjx import export, policy_numpy

    record = export.subject_record(
        {"subject": "", "randomization": {"subjects": ["subject01", "opencap_subject4", "elsewhere/walker7"]}}
    )
    assert record["name"] == "subject01" and record["sha256"] == subject_lib.default().sha256
    assert [s["name"] for s in record["pool"]] == ["subject01", "opencap_subject4", "walker7"]
    assert record["pool"][1]["sha256"] == subject_lib.load("opencap_subject4").sha256
    assert record["pool"][2]["sha256"] is None  # not here: its name kept, no hash
    manifest = policy_numpy.read_manifest(constants.RESULTS_DIR / "best")
    assert manifest["subject"] == export.subject_record({})
    bad = {**manifest, "subject": {"name": "x"}}
    bad[policy_numpy.HASH_FIELD] = policy_numpy.field_hashes(bad)
    with pytest.raises(policy_numpy.PolicyFileError, match="subject"):
        policy_numpy.validate_manifest(bad)
