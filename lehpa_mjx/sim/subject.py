"""A subject: one walker's body and gait, as data (`python -m lehpa_mjx.subject import` makes one).

A subject folder holds `subject.json` (a versioned schema: name, body, the fitted wearer,
the stride's period, length and speed, the SHA-256 of every input file and of every data
file beside it, the importer's version), `stride.json` (the stride over phase: joint
angles, pelvis path, measured ground forces, gait events), `calibration.json` (the
segment and foot fit), `correction.json` (the reconciliation of the angles with the
subject's own ground forces), `reconciliation.json`, `delta_measured.json` (Delta by the
paper's procedure on this model) and `validation/` (the fidelity report and figures).

`load(spec)` takes a folder, the name of a bundled one (models/subjects/<name>), or ""
/ "subject01" for the default: subject01's gait (models/gait) on the default wearer, with
the committed foot calibration, correction and Delta.
"""

import dataclasses
import hashlib
import json
import pathlib
from typing import Any, Optional

import numpy as np

from lehpa_mjx.sim import constants, gait, model as model_lib, opensim, physics, stride as stride_lib, validation

SCHEMA_VERSION = 1
# Bump when the import writes something different from the same inputs.
IMPORTER_VERSION = 1
DEFAULT_NAME = "subject01"
SUBJECTS_DIR = constants.MODELS_DIR / "subjects"
SUBJECT_FILE = "subject.json"
STRIDE_FILE = "stride.json"
CALIBRATION_FILE = "calibration.json"
CORRECTION_FILE = "correction.json"
RECONCILIATION_FILE = "reconciliation.json"
DELTA_FILE = "delta_measured.json"
VALIDATION_DIR = "validation"
# The data files a subject is made of, each hashed in subject.json (the report is not).
DATA_FILES = (STRIDE_FILE, CALIBRATION_FILE, CORRECTION_FILE, DELTA_FILE)
# Gait events: a foot is loaded while its vertical force exceeds this fraction of body weight.
CONTACT_THRESHOLD_BW = 0.03


class SubjectError(ValueError):
    """A subject folder or name that cannot be used; the message names it and what is wrong."""


@dataclasses.dataclass(frozen=True)
class Subject:
    """One walker: the body the model is built for and the stride its wearer walks."""

    name: str
    wearer: model_lib.Wearer
    stride: stride_lib.Stride
    correction: Optional[dict]  # gait.add_correction's format; None: the IK angles as measured
    threshold_n: float  # gait events' contact threshold
    delta_path: pathlib.Path  # Delta measured on this subject's model (env delta="measured")
    sha256: str  # of subject.json (which hashes every data file); the default's: of its files
    folder: Optional[pathlib.Path] = None  # None for the default
    record: Any = None  # subject.json's content (None for the default)

    @property
    def is_default(self) -> bool:
        return self.folder is None

    @property
    def period_s(self) -> float:
        """The recorded stride's period."""
        return self.stride.period_s

    def identity(self) -> dict:
        """What an export or a report records of the subject."""
        return {"name": self.name, "sha256": self.sha256}

    def raw_series(self, n_harmonics: int = gait.DEFAULT_HARMONICS) -> gait.GaitSeries:
        """The Fourier series of the stride's angles as measured (no correction)."""
        return gait.fit_series(self.stride.phase, self.stride.angles_rad, n_harmonics)

    def reference_series(self, n_harmonics: int = gait.DEFAULT_HARMONICS) -> gait.GaitSeries:
        """The wearer's reference gait: the series plus the reconciled correction."""
        series = self.raw_series(n_harmonics)
        return series if self.correction is None else gait.add_correction(series, self.correction)

    def measured_forces(self):
        """The subject's ground forces over its stride (validation.FootForces)."""
        s = self.stride
        return validation.measured_forces(s.grf_phase, s.grf_vertical_n, s.grf_fore_aft_n, self.threshold_n)

    def double_support(self, phase) -> np.ndarray:
        """Mask of the subject's double support at `phase` (both feet loaded, from its events)."""
        ev = self.stride.events
        right = phase < ev["right_toe_off"]
        left = (phase < ev["left_toe_off"]) | (phase >= ev["left_heel_strike"])
        return right & left


def coupled_model(walker: Subject, exo=model_lib.ExoDesign(), config=None) -> physics.CoupledModel:
    """The coupled model of a subject: its wearer walking its reference gait."""
    config = config or physics.PhysicsConfig()
    series = None if walker.is_default else walker.reference_series(config.gait_harmonics)
    return physics.CoupledModel(walker.wearer, exo, config, series)


def sha256_file(path) -> str:
    return hashlib.sha256(pathlib.Path(path).read_bytes()).hexdigest()


def default() -> Subject:
    """subject01's walk (models/gait) on the default wearer: the bundled default."""
    stride = gait.stride_data()
    correction = json.loads(gait.CORRECTION_PATH.read_text()) if gait.CORRECTION_PATH.exists() else None
    digest = hashlib.sha256(repr(model_lib.Wearer()).encode())
    for path in (constants.GAIT_DIR / gait.IK_FILE, constants.GAIT_DIR / gait.GRF_FILE, gait.CORRECTION_PATH):
        if path.exists():
            digest.update(pathlib.Path(path).read_bytes())
    return Subject(
        name=DEFAULT_NAME,
        wearer=model_lib.Wearer(),
        stride=stride,
        correction=correction,
        threshold_n=gait.CONTACT_THRESHOLD_N,
        delta_path=constants.DELTA_MEASURED_JSON,
        sha256=digest.hexdigest(),
    )


def bundled_names() -> tuple:
    names = sorted(p.parent.name for p in SUBJECTS_DIR.glob(f"*/{SUBJECT_FILE}")) if SUBJECTS_DIR.is_dir() else []
    return (DEFAULT_NAME, *names)


def resolve(spec: str) -> Optional[pathlib.Path]:
    """The folder a subject argument names (None: the default), or a SubjectError."""
    spec = str(spec or "")
    if spec in ("", DEFAULT_NAME):
        return None
    path = pathlib.Path(spec)
    if (path / SUBJECT_FILE).is_file():
        return path
    if "/" not in spec and (SUBJECTS_DIR / spec / SUBJECT_FILE).is_file():
        return SUBJECTS_DIR / spec
    raise SubjectError(
        f"subject {spec!r}: no {SUBJECT_FILE} there and no bundled subject of that name "
        f"(bundled: {', '.join(bundled_names())}; `python -m lehpa_mjx.subject import` makes one)"
    )


def load(spec: str = "") -> Subject:
    """The subject a name or folder gives (module docstring); a folder is checked against
    the hashes its subject.json records."""
    folder = resolve(spec)
    return default() if folder is None else load_folder(folder)


def load_folder(folder) -> Subject:
    folder = pathlib.Path(folder)
    record = _read_json(folder / SUBJECT_FILE, folder)
    version = record.get("schema_version")
    if version != SCHEMA_VERSION:
        raise SubjectError(
            f"subject {folder}: schema_version {version!r}, this code reads {SCHEMA_VERSION}; re-import it"
        )
    for name, digest in record.get("files", {}).items():
        path = folder / name
        if not path.is_file():
            raise SubjectError(f"subject {folder}: {name} is missing")
        if sha256_file(path) != digest:
            raise SubjectError(
                f"subject {folder}: {name} does not match its SHA-256 in {SUBJECT_FILE} (edited or corrupt)"
            )
    try:
        wearer = wearer_from_json(record["wearer"])
        stride = stride_from_json(_read_json(folder / STRIDE_FILE, folder))
        threshold = float(record["options"]["contact_threshold_n"])
        name = str(record["name"])
    except (KeyError, TypeError, ValueError) as err:
        raise SubjectError(
            f"subject {folder}: malformed {SUBJECT_FILE} or {STRIDE_FILE} ({err!r}); re-import it"
        ) from None
    correction = _read_json(folder / CORRECTION_FILE, folder) if (folder / CORRECTION_FILE).is_file() else None
    return Subject(
        name=name,
        wearer=wearer,
        stride=stride,
        correction=correction,
        threshold_n=threshold,
        delta_path=folder / DELTA_FILE,
        sha256=sha256_file(folder / SUBJECT_FILE),
        folder=folder,
        record=record,
    )


def _read_json(path: pathlib.Path, folder) -> Any:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise SubjectError(f"subject {folder}: {path.name} is missing") from None
    except ValueError as err:
        raise SubjectError(f"subject {folder}: {path.name} is not valid JSON ({err})") from None


# --- (de)serialisation ------------------------------------------------------------------
def wearer_to_json(wearer: model_lib.Wearer) -> dict:
    return dataclasses.asdict(wearer)


def wearer_from_json(values: dict) -> model_lib.Wearer:
    values = dict(values)
    foot = model_lib.FootCalibration(**values.pop("foot"))
    return model_lib.Wearer(foot=foot, **values)


_ARRAY_FIELDS = (
    "phase",
    "angles_rad",
    "raw_angles_rad",
    "end_gap_rad",
    "pelvis",
    "grf_phase",
    "grf_vertical_n",
    "grf_fore_aft_n",
)


def stride_to_json(stride: stride_lib.Stride) -> dict:
    out = {}
    for name, value in stride._asdict().items():
        if isinstance(value, np.ndarray):
            value = value.tolist()
        elif isinstance(value, tuple):
            value = list(value)
        out[name] = value
    return out


def stride_from_json(values: dict) -> stride_lib.Stride:
    fields = {}
    for name in stride_lib.Stride._fields:
        value = values[name]
        if name in _ARRAY_FIELDS:
            value = np.asarray(value, np.float64)
        elif name == "lumbar_extension_rad":
            value = None if value is None else np.asarray(value, np.float64)
        elif isinstance(value, list):
            value = tuple(value)
        fields[name] = value
    return stride_lib.Stride(**fields)


def read_trial(ik_path, grf_path, mass_kg: float, time_range_s=None, grf_columns=None):
    """(coordinates, ground forces, stride, GRF weight in N) of one trial, checked: the body
    mass against the weight its ground forces carry (within 15 %)."""
    if not 20.0 <= mass_kg <= 250.0:
        raise opensim.DataError(f"--mass {mass_kg:g} kg: outside 20-250 kg")
    coords = opensim.read_coordinates(ik_path)
    grf = opensim.read_grf(grf_path, grf_columns)
    weight_n = mass_kg * constants.GRAVITY_M_PER_S2
    stride = stride_lib.extract(
        coords, grf, CONTACT_THRESHOLD_BW * weight_n, gait.STRIDE_SAMPLES, time_range_s=time_range_s
    )
    measured = float(stride.grf_vertical_n.sum(1).mean())
    if abs(measured / weight_n - 1.0) > 0.15:
        raise opensim.DataError(
            f"{grf.path}: the ground forces carry {measured:.0f} N over the stride, {measured / weight_n:.2f} x "
            f"the weight of --mass {mass_kg:g} kg ({weight_n:.0f} N): more than 15 % apart (wrong mass, or a "
            "foot off the force plates)"
        )
    return coords, grf, stride, measured
