"""OpenSim motion files (.mot, .sto): inverse-kinematics coordinates and ground reaction forces.

`read_table` takes a header of `key=value` lines in any order (and free text) up to
`endheader`, then a tab- or space-separated table. `read_coordinates` maps the sagittal
coordinates of gait10dof18musc, gait2354/2392, Rajagopal 2016 and the AddBiomechanics /
OpenCap skeleton to radians (`inDegrees` yes or no; any other value, or none, is refused);
`read_grf` finds each foot's vertical and fore-aft force under every ExternalLoads naming
in `GRF_NAMINGS` (or given columns). Every problem is a `DataError` naming the file.
"""

import pathlib
from typing import NamedTuple, Optional, Sequence

import numpy as np

MIN_RATE_HZ, MAX_RATE_HZ = 50.0, 2000.0
SIDES = ("r", "l")
# Sagittal coordinates: pelvis, then per side hip, knee, ankle (names shared by the
# OpenSim models this reads). lumbar_extension is optional.
PELVIS_COORDINATES = ("pelvis_tilt", "pelvis_tx", "pelvis_ty")
LEG_COORDINATES = ("hip_flexion", "knee_angle", "ankle_angle")
OPTIONAL_COORDINATES = ("lumbar_extension",)
TRANSLATIONS = ("pelvis_tx", "pelvis_ty")  # metres, never converted
# ExternalLoads namings of the two feet's force columns: (name, right prefix, left prefix);
# a column is prefix + v{x,y} (force) or p{x,y} (centre of pressure), OpenSim y vertical.
GRF_NAMINGS = (
    ("OpenSim examples (ground_force_ / 1_ground_force_)", "ground_force_", "1_ground_force_"),
    ("AddBiomechanics (ground_force_calcn_r_ / _l_)", "ground_force_calcn_r_", "ground_force_calcn_l_"),
    ("R_ / L_ prefixes", "R_ground_force_", "L_ground_force_"),
)


class DataError(ValueError):
    """A data file that cannot be used; the message names the file and what is wrong."""


class Table(NamedTuple):
    path: pathlib.Path
    header: dict  # lower-case key -> value, from the key=value lines
    names: tuple  # column names, "time" first
    values: np.ndarray  # (rows, columns) float64

    def column(self, name: str) -> np.ndarray:
        return self.values[:, self.names.index(name)]

    @property
    def time_s(self) -> np.ndarray:
        return self.values[:, 0]


def read_table(path) -> Table:
    """An OpenSim .mot/.sto table, checked: a `time` column first, strictly increasing at a
    rate in [MIN_RATE_HZ, MAX_RATE_HZ], as many values per row as names, no NaN."""
    path = pathlib.Path(path)
    try:
        lines = path.read_text().splitlines()
    except UnicodeDecodeError:
        raise DataError(f"{path}: not a text file (an OpenSim .mot or .sto table)") from None
    end = next((i for i, line in enumerate(lines) if line.strip().lower() == "endheader"), None)
    if end is None or end + 1 >= len(lines):
        raise DataError(f"{path}: no 'endheader' line followed by column names (not an OpenSim .mot/.sto file)")
    header = {}
    for line in lines[:end]:
        key, sep, value = line.partition("=")
        if sep and key.strip() and " " not in key.strip():
            header[key.strip().lower()] = value.strip()
    names = tuple(lines[end + 1].split())
    if not names or names[0].lower() != "time":
        raise DataError(f"{path}: the first column after 'endheader' must be 'time', got {names[:1]}")
    rows = [line.split() for line in lines[end + 2 :] if line.strip()]
    bad = next((i for i, row in enumerate(rows) if len(row) != len(names)), None)
    if bad is not None:
        raise DataError(f"{path}: data row {bad + 1} has {len(rows[bad])} values for {len(names)} columns")
    try:
        values = np.array(rows, dtype=np.float64).reshape(len(rows), len(names))
    except ValueError as err:
        raise DataError(f"{path}: a value that is not a number ({err})") from None
    if len(values) < 2:
        raise DataError(f"{path}: {len(values)} data rows; a trial needs many")
    nan_rows = np.flatnonzero(~np.isfinite(values).all(axis=1))
    if len(nan_rows):
        t = values[nan_rows[0], 0]
        raise DataError(f"{path}: {len(nan_rows)} rows with NaN or infinite values (the first at time {t:g} s)")
    step = np.diff(values[:, 0])
    if np.any(step <= 0):
        raise DataError(f"{path}: time is not strictly increasing (row {int(np.argmax(step <= 0)) + 2})")
    rate = 1.0 / float(np.median(step))
    if not MIN_RATE_HZ <= rate <= MAX_RATE_HZ:
        raise DataError(f"{path}: sampled at {rate:.0f} Hz; need {MIN_RATE_HZ:.0f}-{MAX_RATE_HZ:.0f} Hz")
    return Table(path, header, ("time",) + names[1:], values)


def in_degrees(table: Table) -> bool:
    """The header's `inDegrees` (yes / no); any other value, or none, is refused."""
    value = table.header.get("indegrees")
    if value is None:
        raise DataError(f"{table.path}: no 'inDegrees' header line: the unit of the angles is unknown")
    if value.lower() not in ("yes", "no"):
        raise DataError(f"{table.path}: inDegrees={value!r}: unknown unit (need yes or no)")
    return value.lower() == "yes"


class Coordinates(NamedTuple):
    """Sagittal coordinates of one IK file, angles in radians (OpenSim's signs)."""

    path: pathlib.Path
    time_s: np.ndarray  # (n,)
    values: dict  # name -> (n,) rad (angles) or m (pelvis_tx, pelvis_ty)
    in_degrees: bool  # what the file said
    knee_flexion_sign: float  # +1: knee_angle positive in flexion (Rajagopal, AddBiomechanics); -1: gait2392


def required_coordinates() -> tuple:
    return PELVIS_COORDINATES + tuple(f"{c}_{s}" for s in SIDES for c in LEG_COORDINATES)


def read_coordinates(path) -> Coordinates:
    """The sagittal coordinates of an IK .mot/.sto file, angles converted to radians."""
    table = read_table(path)
    degrees = in_degrees(table)
    missing = [c for c in required_coordinates() if c not in table.names]
    if missing:
        raise DataError(f"{table.path}: missing coordinate column(s) {missing} (have {list(table.names[1:])})")
    wanted = required_coordinates() + tuple(c for c in OPTIONAL_COORDINATES if c in table.names)
    values = {}
    for name in wanted:
        x = table.column(name)
        values[name] = np.deg2rad(x) if degrees and name not in TRANSLATIONS else x.copy()
    # gait2392's knee_angle is negative in flexion, Rajagopal's and AddBiomechanics' positive;
    # in walking the knee flexes to 60-70 deg and never hyperextends by more than ~10 deg.
    largest = max(float(np.abs(values[n]).max()) for n in values if n not in TRANSLATIONS)
    if largest > np.pi:
        raise DataError(
            f"{table.path}: angles up to {largest:.1f} rad, not a walking trial: degrees in a file marked inDegrees=no?"
        )
    knees = np.concatenate([values["knee_angle_r"], values["knee_angle_l"]])
    sign = 1.0 if knees.max() > -knees.min() else -1.0
    if max(knees.max(), -knees.min()) < np.deg2rad(20.0):
        raise DataError(
            f"{table.path}: the knees flex by at most {np.rad2deg(max(knees.max(), -knees.min())):.1f} deg: "
            "not a walking trial, or radians in a file marked inDegrees=yes"
        )
    return Coordinates(table.path, table.time_s.copy(), values, degrees, sign)


class GroundForces(NamedTuple):
    """Each foot's ground reaction force, N: columns (right, left)."""

    path: pathlib.Path
    time_s: np.ndarray  # (n,)
    vertical_n: np.ndarray  # (n, 2), OpenSim y
    fore_aft_n: np.ndarray  # (n, 2), OpenSim x (+ forward)
    floor_height_m: Optional[float]  # median centre-of-pressure height under load, where the file has it
    columns: tuple  # the two vertical columns read
    naming: str


def read_grf(path, columns: Optional[Sequence[str]] = None, load_n: float = 50.0) -> GroundForces:
    """Each foot's vertical and fore-aft force from a GRF .mot/.sto file: under the first
    of GRF_NAMINGS whose columns it has, or under `columns` = (right vertical, left
    vertical) column names ending in `vy` (the fore-aft ones are the same names ending in
    `vx`). The floor is the median centre-of-pressure height where a foot carries more
    than `load_n` (None without `py` columns)."""
    table = read_table(path)
    if columns is not None:
        columns = tuple(columns)
        if len(columns) != 2 or not all(c.endswith("vy") for c in columns):
            raise DataError("--grf-columns: need the right and the left vertical force columns (names ending in vy)")
        prefixes = [(f"given columns {columns}", columns[0][:-2], columns[1][:-2])]
    else:
        prefixes = list(GRF_NAMINGS)
    for naming, right, left in prefixes:
        needed = [p + c for p in (right, left) for c in ("vy", "vx")]
        if all(n in table.names for n in needed):
            break
    else:
        candidates = [n for n in table.names if n.endswith("vy")]
        raise DataError(
            f"{table.path}: no ground-force columns of a known naming "
            f"({', '.join(r + 'vy / ' + le + 'vy' for _, r, le in GRF_NAMINGS)}); "
            f"vertical-looking columns: {candidates}; name them with --grf-columns RIGHT_VY LEFT_VY"
        )
    vertical = np.stack([table.column(right + "vy"), table.column(left + "vy")], 1)
    fore_aft = np.stack([table.column(right + "vx"), table.column(left + "vx")], 1)
    floor = None
    if all(p + "py" in table.names for p in (right, left)):
        cop = np.stack([table.column(right + "py"), table.column(left + "py")], 1)
        loaded = vertical > load_n
        if loaded.any():
            floor = float(np.median(cop[loaded]))
    return GroundForces(table.path, table.time_s.copy(), vertical, fore_aft, floor, (right + "vy", left + "vy"), naming)
