"""The built wheel runs without the repository: its models, gait data, anthropometry,
measured Delta and configs are package data. Built with pip, installed with --target
(the test environment's dependencies serve it), run from a directory outside the
checkout: the eval of the committed exported policy (passive and oracle run beside it).
"""

import json
import os
import pathlib
import shutil
import subprocess
import sys
import zipfile

import pytest

REPO_DIR = pathlib.Path(__file__).resolve().parents[1]
BEST = REPO_DIR / "experiments" / "results" / "best"


def _run(args, cwd, env, timeout):
    done = subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert done.returncode == 0, (done.stdout[-2000:], done.stderr[-4000:])
    return done


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(site dir holding the installed wheel, env for a subprocess that imports it)."""
    wheels, site = tmp_path_factory.mktemp("wheels"), tmp_path_factory.mktemp("site")
    shutil.rmtree(REPO_DIR / "build", ignore_errors=True)  # setuptools reuses build/lib, stale modules too
    _run(
        [sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--wheel-dir", str(wheels), str(REPO_DIR)],
        cwd=wheels,
        env=dict(os.environ),
        timeout=600,
    )
    (wheel,) = wheels.glob("lehpa_mjx-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert "lehpa_mjx/sim/physics.py" in names and "lehpa_mjx/sim/models/scene.xml" in names
    assert "lehpa_mjx/physics.py" not in names and not [n for n in names if n.startswith("lehpa_mjx/models/")]
    packages = [p.parent.relative_to(REPO_DIR).as_posix() for p in (REPO_DIR / "lehpa_mjx").rglob("__init__.py")]
    assert not [p for p in packages if f"{p}/__init__.py" not in names]  # pyproject.toml lists every one
    _run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--target", str(site), str(wheel)],
        cwd=wheels,
        env=dict(os.environ),
        timeout=300,
    )
    # PYTHONPATH puts the installed copy ahead of the checkout's editable finder.
    env = dict(os.environ, PYTHONPATH=str(site), LEHPA_COMPILATION_CACHE="off")
    return site, env


def test_wheel_ships_its_data_and_runs_outside_the_checkout(installed, tmp_path):
    site, env = installed
    where = _run(
        [
            sys.executable,
            "-c",
            "from lehpa_mjx.infra import runtime; runtime.configure(); "  # quiet, as a command is
            "import lehpa_mjx.sim.constants as c, lehpa_mjx.env as e; print(c.__file__, "
            "c.MODELS_DIR, c.CONFIGS_DIR, c.IN_CHECKOUT, e.load_delta('measured')[0])",
        ],
        cwd=tmp_path,
        env=env,
        timeout=120,
    ).stdout.split()
    assert where[0].startswith(str(site)) and where[3] == "False", where  # not the checkout's copy
    measured = json.loads((REPO_DIR / "models" / "delta_measured.json").read_text())["delta_measured"]
    assert abs(float(where[4]) - measured["T_pitch"]) < 1e-5  # the measured Delta, read from the wheel
    assert where[1] == str(site / "lehpa_mjx" / "sim" / "models") and where[2] == str(site / "lehpa_mjx" / "configs")
    for name in (
        "scene.xml",
        "human.xml",
        "exo.xml",
        "delta_measured.json",
        "gait/subject01_walk_IK.mot",
        "gait/subject01_walk_grf.mot",
        "gait/reference_correction.json",
        "anthropometry/deleva1996_male.csv",
    ):
        assert (site / "lehpa_mjx" / "sim" / "models" / name).is_file(), name
    assert (site / "lehpa_mjx" / "configs" / "best.json").is_file()

    out = tmp_path / "eval"
    _run(
        [sys.executable, "-m", "lehpa_mjx.eval", "--policy", str(BEST), "--cycles", "1", "--out", str(out)],
        cwd=tmp_path,
        env=env,
        timeout=900,
    )
    report = json.loads((out / "report.json").read_text())
    assert 0.0 < report["global_ratio"] < 1.0 and 0.0 < report["oracle_global_ratio"] < 1.0
    assert not (tmp_path / "runs").exists() and not any(site.glob("**/runs"))
