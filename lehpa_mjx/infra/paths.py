"""Where the package's data and outputs are: a checkout keeps the data beside the package
(models/, experiments/configs/); a wheel ships the same folders inside the package as
lehpa_mjx/sim/models and lehpa_mjx/configs (pyproject.toml's package-dir mapping)."""

import pathlib

PACKAGE_DIR = pathlib.Path(__file__).resolve().parents[1]
REPO_DIR = PACKAGE_DIR.parent  # the checkout, where IN_CHECKOUT
IN_CHECKOUT = (REPO_DIR / "pyproject.toml").is_file() and (REPO_DIR / "models").is_dir()
MODELS_DIR = REPO_DIR / "models" if IN_CHECKOUT else PACKAGE_DIR / "sim" / "models"
CONFIGS_DIR = REPO_DIR / "experiments" / "configs" if IN_CHECKOUT else PACKAGE_DIR / "configs"
RESULTS_DIR = REPO_DIR / "experiments" / "results"  # committed results (a checkout's): written only by --out
RUNS_DIR = (REPO_DIR if IN_CHECKOUT else pathlib.Path.cwd()) / "runs"  # untracked: where commands write by default
