"""A walker's OpenSim data made into a subject folder (`python -m lehpa_mjx.subject import`):
the trial read (lehpa_mjx.sim.opensim), one periodic stride taken (sim.stride), the leg
and foot fitted to its kinematics (sim.calibrate), its angles reconciled with its own
ground forces (sim.reconcile), Delta measured in passive mode (sim.passive) and the walk
validated against its GRF (sim.fidelity), all into a temporary folder renamed at the
end: nothing is ever half-written.
"""

import dataclasses
import json
import pathlib
import shutil
import time
from typing import Optional

import numpy as np

from lehpa_mjx.sim import calibrate, constants, gait, model as model_lib, opensim, passive, physics, reconcile
from lehpa_mjx.sim import fidelity, stride as stride_lib, subject as subject_lib


@dataclasses.dataclass(frozen=True)
class ImportSettings:
    """How much work an import does. The reconciliation: at most `reconcile_iterations`
    fit-and-simulate rounds, stopping at the first that meets every GRF bound, each fit
    `reconcile_evaluations` evaluations to a relative tolerance, on a grid of
    `reconcile_phases` (subject01's committed fit used 400 phases and 30 evaluations):
    about the same fit at a quarter of the cost (docs/subjects.md)."""

    reconcile_iterations: int = 10
    reconcile_evaluations: int = 25
    reconcile_tolerance: float = 1e-3
    reconcile_phases: int = 200
    passive_cycles: int = 4  # passive-mode cycles per speed for Delta (the first is skipped)
    validation_cycles: int = 4
    validation_speeds_kmh: tuple = constants.EVAL_SPEEDS_KMH


def body_from_subject_json(path) -> tuple[float, float]:
    """(mass kg, height m) of an AddBiomechanics `_subject.json`."""
    path = pathlib.Path(path)
    try:
        record = json.loads(path.read_text())
        return float(record["massKg"]), float(record["heightM"])
    except FileNotFoundError:
        raise opensim.DataError(f"{path}: no such file") from None
    except (ValueError, KeyError, TypeError) as err:
        raise opensim.DataError(
            f"{path}: not an AddBiomechanics subject file with massKg and heightM ({err!r})"
        ) from None


def import_subject(
    ik_path,
    grf_path,
    mass_kg: float,
    height_m: float,
    out,
    name: Optional[str] = None,
    time_range_s=None,
    grf_columns=None,
    force: bool = False,
    extra_inputs: Optional[dict] = None,
    log=print,
    settings: ImportSettings = ImportSettings(),
) -> subject_lib.Subject:
    """The whole import (module docstring) into `out`; returns the subject as loaded from it."""
    out = pathlib.Path(out)
    if out.exists() and not force:
        raise FileExistsError(f"--out {out} exists: choose another folder, or --force to replace it")
    if not 1.2 <= height_m <= 2.2:
        raise opensim.DataError(f"--height {height_m:g} m: outside 1.2-2.2 m")
    name = name or pathlib.Path(ik_path).stem
    clock = time.time()
    timing: dict[str, float] = {}

    def stage(label):
        timing[label] = round(time.time() - clock - sum(timing.values()), 2)
        log(f"{label}: {timing[label]:.1f} s")

    coords, grf, stride, grf_weight_n = subject_lib.read_trial(ik_path, grf_path, mass_kg, time_range_s, grf_columns)
    log(
        f"{name}: {stride.kind} stride of {stride.period_s:.3f} s ({stride.n_strides} complete)"
        f"; GRF weight {grf_weight_n / (mass_kg * constants.GRAVITY_M_PER_S2):.3f} x body weight"
    )
    calibration = calibrate.fit_subject(stride, coords, height_m, mass_kg, grf.floor_height_m)
    leg = calibration["leg_scale"]
    if not 0.8 <= leg <= 1.2:
        raise opensim.DataError(
            f"{coords.path}: the fitted legs are {leg:.2f} x the length a {height_m:g} m stature gives (need 0.8-1.2): "
            "a wrong --height, or coordinates of another model"
        )
    if abs(stride.pelvis_speed_m_per_s) >= stride_lib.TREADMILL_PELVIS_SPEED_M_PER_S:
        speed, speed_source = stride.pelvis_speed_m_per_s, "pelvis translation (overground)"
    else:
        speed, speed_source = calibration["belt_speed_m_per_s"], "stance foot against the pelvis (treadmill)"
    stride_length = speed * stride.period_s
    wearer = model_lib.Wearer(
        height_m,
        mass_kg,
        leg,
        leg,
        model_lib.FootCalibration(**calibration["foot_fractions_of_height"]),
        stride_length / height_m,
    )
    stage("read and calibrate")

    tmp = out.parent / f".{out.name}.importing"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        threshold_n = subject_lib.CONTACT_THRESHOLD_BW * mass_kg * constants.GRAVITY_M_PER_S2
        walker = subject_lib.Subject(name, wearer, stride, None, threshold_n, tmp / subject_lib.DELTA_FILE, "")
        raw = walker.raw_series()
        model = physics.CoupledModel(wearer, gait_series=raw)
        try:
            fit = reconcile.reconcile(
                model,
                stride.period_s,
                raw,
                walker.measured_forces(),
                settings.reconcile_iterations,
                settings.reconcile_evaluations,
                log=lambda line: log(f"  reconcile {line}"),
                stop_within_bounds=True,
                n_phases=settings.reconcile_phases,
                tolerance=settings.reconcile_tolerance,
            )
            correction, fit_report = fit["correction"], fit["report"]
        except RuntimeError as err:  # no iteration did better than the IK angles as measured
            correction, fit_report = None, {"failed": str(err)}
        stage("reconcile")
        _write_json(tmp / subject_lib.STRIDE_FILE, subject_lib.stride_to_json(stride))
        _write_json(tmp / subject_lib.CALIBRATION_FILE, calibration)
        _write_json(tmp / subject_lib.RECONCILIATION_FILE, fit_report)
        if correction is not None:
            _write_json(tmp / subject_lib.CORRECTION_FILE, correction)
        walker = subject_lib.Subject(name, wearer, stride, correction, threshold_n, tmp / subject_lib.DELTA_FILE, "")
        summary = passive.run(
            tmp / "passive", cycles=settings.passive_cycles, model=subject_lib.coupled_model(walker), figure=False
        )
        shutil.copy(tmp / "passive" / constants.DELTA_MEASURED_JSON.name, tmp / subject_lib.DELTA_FILE)
        stage("Delta (passive mode)")

        inputs = {"ik": pathlib.Path(ik_path), "grf": pathlib.Path(grf_path), **(extra_inputs or {})}
        record = {
            "schema_version": subject_lib.SCHEMA_VERSION,
            "name": name,
            "importer_version": subject_lib.IMPORTER_VERSION,
            "inputs": {k: {"file": p.name, "sha256": subject_lib.sha256_file(p)} for k, p in inputs.items()},
            "options": {
                "time_range_s": list(time_range_s) if time_range_s else None,
                "grf_columns": list(grf.columns),
                "grf_naming": grf.naming,
                "contact_threshold_bw": subject_lib.CONTACT_THRESHOLD_BW,
                "contact_threshold_n": threshold_n,
            },
            "body": {"height_m": height_m, "mass_kg": mass_kg, "grf_weight_n": grf_weight_n},
            "wearer": subject_lib.wearer_to_json(wearer),
            "stride": {
                "kind": stride.kind,
                "complete_strides": stride.n_strides,
                "period_s": stride.period_s,
                "period_estimates_s": list(stride.period_estimates_s),
                "length_m": stride_length,
                "speed_m_per_s": speed,
                "speed_kmh": 3.6 * speed,
                "speed_from": speed_source,
                "events_phase": stride.events,
                "window_s": list(stride.window_s),
                "seam_mismatch_deg_max": float(np.rad2deg(np.abs(stride.end_gap_rad)).max()),
            },
            "coordinates": {
                "in_degrees": coords.in_degrees,
                "knee_flexion_sign": coords.knee_flexion_sign,
                "skeleton_family": calibration["skeleton_family"],
                "lumbar_extension": (
                    "read, not used: the model's trunk is pelvis and head-arms-trunk as one segment"
                    if stride.lumbar_extension_rad is not None
                    else "absent"
                ),
            },
            "reconciliation": {
                "kept_iteration": fit_report.get("kept_iteration"),
                "bound_excess": fit_report.get("bound_excess"),
                "iterations": len(fit_report.get("iterations", [])) - 1,
            },
            "passive": {
                "terminated": any(s["terminated"] for s in summary["per_speed"]),
                "cycles": settings.passive_cycles,
            },
            "files": {f: subject_lib.sha256_file(tmp / f) for f in subject_lib.DATA_FILES if (tmp / f).is_file()},
        }
        _write_json(tmp / subject_lib.SUBJECT_FILE, record)
        report = fidelity.run(
            tmp / subject_lib.VALIDATION_DIR,
            subject_lib.load_folder(tmp),
            settings.validation_cycles,
            settings.validation_speeds_kmh,
        )
        gait.plot_reference_gait(
            tmp / subject_lib.VALIDATION_DIR / "stride.png",
            stride=stride,
            reference=walker.reference_series(),
            figure_title=f"{name}: its {stride.kind} stride of {stride.period_s:.3f} s, {3.6 * speed:.2f} km/h",
        )
        stage("validate")
        timing["total"] = round(time.time() - clock, 2)
        _write_json(
            tmp / "import.json",
            {"timing_s": timing, "device": report["device"], "settings": dataclasses.asdict(settings)},
        )
        if out.exists():
            shutil.rmtree(out)
        tmp.rename(out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    fidelity.print_bounds(report)
    log(f"wrote {out} ({timing['total']:.0f} s)")
    return subject_lib.load_folder(out)


def _write_json(path: pathlib.Path, value) -> None:
    path.write_text(json.dumps(value, indent=1) + "\n")
