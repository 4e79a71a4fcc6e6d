"""One periodic stride of a walking trial: joint angles, pelvis path and ground forces over phase.

Phase 0 is a right heel strike (the right foot's vertical force rising through the
contact threshold). With two or more right heel strikes (a treadmill trial) the stride
is the mean over phase of every complete stride. With fewer (an overground trial of
about one stride) a cycle is assembled by periodic continuation: the period comes from
both feet's events (a heel strike or toe-off of one foot to the same event of the other
is half a period), and each signal over one period-long window of the recording is
read at phase ((t - t_heel_strike) / T) mod 1, the window placed where the signals'
ends meet best. Either way the angles' mismatch across the seam is removed by a drift
linear in the window's time (mean zero, so the stride mean is unchanged).
"""

from typing import NamedTuple, Optional

import numpy as np
from scipy import interpolate

from lehpa_mjx.sim import opensim

# Model joints (gait.JOINT_NAMES order) from OpenSim coordinates: model angle =
# sign * coordinate + tilt_coeff * mean(pelvis_tilt over the stride); the knee's sign is the
# file's own (opensim.Coordinates.knee_flexion_sign): + flexion in the model.
# (model joint, OpenSim coordinate, sign, tilt_coeff)
SIGN_TABLE = (
    ("trunk_pitch", "pelvis_tilt", -1.0, 1.0),
    ("hip_r", "hip_flexion_r", 1.0, 1.0),
    ("knee_r", "knee_angle_r", None, 0.0),
    ("ankle_r", "ankle_angle_r", 1.0, 0.0),
    ("hip_l", "hip_flexion_l", 1.0, 1.0),
    ("knee_l", "knee_angle_l", None, 0.0),
    ("ankle_l", "ankle_angle_l", 1.0, 0.0),
)
JOINT_NAMES = tuple(row[0] for row in SIGN_TABLE)
# A treadmill trial's pelvis stays in place: below this mean speed its stride length
# comes from the feet (calibrate.belt_speed_m_per_s), not from the pelvis.
TREADMILL_PELVIS_SPEED_M_PER_S = 0.2


class Stride(NamedTuple):
    """One stride on the phase grid k / N (host numpy; angles in the model's convention)."""

    phase: np.ndarray  # (N,) k / N, phase 0 = right heel strike
    angles_rad: np.ndarray  # (N, 7) seam mismatch removed: what the gait series is fitted to
    raw_angles_rad: np.ndarray  # (N, 7) before that
    end_gap_rad: np.ndarray  # (7,) the mismatch: angle at the window's end minus at its start
    heel_strike_s: tuple  # (start, end) of the stride (the first complete one; assembled: t_hs, t_hs + T)
    events: dict  # gait event name -> phase in (0, 1), from the stride's own vertical forces
    period_s: float
    kind: str  # "strides" (the mean of complete strides) or "assembled" (periodic continuation)
    n_strides: int  # complete strides averaged (1 for an assembled cycle)
    window_s: tuple  # the recording's time span the stride was read from
    pelvis: np.ndarray  # (N, 3) pelvis_tx less its mean progression, pelvis_ty (m), pelvis_tilt (rad, OpenSim)
    pelvis_speed_m_per_s: float  # mean forward speed of the pelvis over the stride
    grf_phase: np.ndarray  # (n,) phases of the force samples, sorted
    grf_vertical_n: np.ndarray  # (n, 2) right, left
    grf_fore_aft_n: np.ndarray  # (n, 2) + forward
    period_estimates_s: tuple  # what the period was taken from (one per pair of events)
    lumbar_extension_rad: Optional[np.ndarray]  # (N,), where the file has it (not used by the model)


def _crossings_s(time_s, force_n, threshold_n, rising: bool) -> np.ndarray:
    """Times at which `force_n` crosses `threshold_n`, linearly interpolated between samples."""
    above = force_n > threshold_n
    k = np.flatnonzero(above[1:] & ~above[:-1]) if rising else np.flatnonzero(~above[1:] & above[:-1])
    f0, f1 = force_n[k], force_n[k + 1]
    return time_s[k] + (threshold_n - f0) / (f1 - f0) * (time_s[k + 1] - time_s[k])


def foot_events(grf: opensim.GroundForces, threshold_n: float, span) -> dict:
    """{"right_heel_strike", "right_toe_off", "left_heel_strike", "left_toe_off"}: times (s)
    inside `span`, from each foot's vertical force crossing `threshold_n`."""
    out = {}
    for k, side in enumerate(("right", "left")):
        for name, rising in (("heel_strike", True), ("toe_off", False)):
            t = _crossings_s(grf.time_s, grf.vertical_n[:, k], threshold_n, rising)
            out[f"{side}_{name}"] = t[(t >= span[0]) & (t <= span[1])]
    return out


def period_estimates(events: dict) -> list:
    """Estimates of the stride period from pairs of consecutive events of one kind (heel
    strike or toe-off): from one foot to the other, half a period; to the same foot, one."""
    estimates = []
    for kind in ("heel_strike", "toe_off"):
        merged = sorted([(t, "r") for t in events[f"right_{kind}"]] + [(t, "l") for t in events[f"left_{kind}"]])
        for (t0, a), (t1, b) in zip(merged[:-1], merged[1:]):
            estimates.append(float(t1 - t0) * (2.0 if a != b else 1.0))
    return estimates


def _periodic_crossing(phase, force, threshold_n, rising: bool) -> float:
    """The first crossing of a periodic signal sampled at sorted `phase` in [0, 1): its phase,
    linearly interpolated (nan if none)."""
    p = np.append(phase, phase[0] + 1.0)
    f = np.append(force, force[0])
    above = f > threshold_n
    k = np.flatnonzero(above[1:] & ~above[:-1]) if rising else np.flatnonzero(~above[1:] & above[:-1])
    if not len(k):
        return float("nan")
    k = k[0]
    return float((p[k] + (threshold_n - f[k]) / (f[k + 1] - f[k]) * (p[k + 1] - p[k])) % 1.0)


def _to_model(coords: opensim.Coordinates, opensim_rad, tilt_mean_rad: float) -> np.ndarray:
    """(..., 7) model angles from (..., 7) OpenSim coordinates in SIGN_TABLE's column order."""
    sign = np.array([coords.knee_flexion_sign if row[2] is None else row[2] for row in SIGN_TABLE])
    tilt_coeff = np.array([row[3] for row in SIGN_TABLE])
    return sign * opensim_rad + tilt_coeff * tilt_mean_rad


class _Read(NamedTuple):
    """A stride as read (OpenSim signs), before the conversion to the model's joints."""

    raw: np.ndarray  # (N, 7) SIGN_TABLE's columns, before the seam is handled
    stride: np.ndarray  # (N, 7) after
    gap: np.ndarray  # (7,) the seam's mismatch
    pelvis: np.ndarray  # (N, 3) pelvis_tx less its mean progression, pelvis_ty, pelvis_tilt
    lumbar: Optional[np.ndarray]  # (N,)
    grf: tuple  # (phase (n,), vertical (n, 2), fore-aft (n, 2))
    period_s: float
    progression_m_per_s: float
    heel_strike_s: tuple
    window_s: tuple
    estimates_s: tuple


def extract(
    coords: opensim.Coordinates,
    grf: opensim.GroundForces,
    threshold_n: float,
    n_samples: int,
    time_range_s: Optional[tuple] = None,
) -> Stride:
    """The stride of a trial (module docstring); `threshold_n` the contact threshold of the
    gait events, `time_range_s` an optional (t0, t1) part of the recording to use."""
    lo = max(coords.time_s[0], grf.time_s[0])
    hi = min(coords.time_s[-1], grf.time_s[-1])
    if time_range_s is not None:
        lo, hi = max(lo, time_range_s[0]), min(hi, time_range_s[1])
    if hi <= lo:
        raise opensim.DataError(
            f"{coords.path} ({coords.time_s[0]:g}-{coords.time_s[-1]:g} s) and {grf.path} "
            f"({grf.time_s[0]:g}-{grf.time_s[-1]:g} s)"
            + (f" within --time-range {time_range_s[0]:g} {time_range_s[1]:g}" if time_range_s else "")
            + ": their time ranges do not overlap"
        )
    events = foot_events(grf, threshold_n, (lo, hi))
    if not len(events["right_heel_strike"]) and not len(events["left_heel_strike"]):
        raise opensim.DataError(
            f"{grf.path}: no heel strike in {lo:g}-{hi:g} s (no vertical force rising through {threshold_n:.1f} N)"
        )
    # Cubic splines through the IK samples: exact at the samples, smooth in between.
    columns = [row[1] for row in SIGN_TABLE] + list(opensim.PELVIS_COORDINATES)
    if "lumbar_extension" in coords.values:
        columns.append("lumbar_extension")
    spline = interpolate.CubicSpline(coords.time_s, np.stack([coords.values[c] for c in columns], 1), axis=0)
    phase = np.arange(n_samples) / n_samples
    if len(events["right_heel_strike"]) >= 2:
        kind, read = "strides", _mean_of_strides(spline, grf, events["right_heel_strike"], phase)
    else:
        kind, read = "assembled", _assembled(spline, coords, grf, events, (lo, hi), phase)

    raw = _to_model(coords, read.raw, float(read.raw[:, 0].mean()))  # offset: mean(pelvis_tilt over the stride)
    angles = _to_model(coords, read.stride, float(read.raw[:, 0].mean()))
    gap = _to_model(coords, read.gap, 0.0)  # a difference: the offset cancels
    right_hip, left_hip = JOINT_NAMES.index("hip_r"), JOINT_NAMES.index("hip_l")
    if not raw[0, right_hip] > raw[0, left_hip]:
        raise opensim.DataError(
            f"{grf.path}: at the right heel strike the right hip ({np.rad2deg(raw[0, right_hip]):.0f} deg) does not "
            f"lead the left ({np.rad2deg(raw[0, left_hip]):.0f} deg): are the feet's force columns "
            f"{grf.columns} swapped?"
        )
    grf_phase, grf_v, grf_h = read.grf
    events_phase = {
        "left_toe_off": _periodic_crossing(grf_phase, grf_v[:, 1], threshold_n, rising=False),
        "left_heel_strike": _periodic_crossing(grf_phase, grf_v[:, 1], threshold_n, rising=True),
        "right_toe_off": _periodic_crossing(grf_phase, grf_v[:, 0], threshold_n, rising=False),
    }
    return Stride(
        phase=phase,
        angles_rad=angles,
        raw_angles_rad=raw,
        end_gap_rad=gap,
        heel_strike_s=read.heel_strike_s,
        events=events_phase,
        period_s=read.period_s,
        kind=kind,
        n_strides=len(events["right_heel_strike"]) - 1 if kind == "strides" else 1,
        window_s=read.window_s,
        pelvis=read.pelvis,
        pelvis_speed_m_per_s=read.progression_m_per_s,
        grf_phase=grf_phase,
        grf_vertical_n=grf_v,
        grf_fore_aft_n=grf_h,
        period_estimates_s=read.estimates_s,
        lumbar_extension_rad=read.lumbar,
    )


def _split(values) -> tuple:
    """(angles (..., 7), pelvis (..., 3) as tilt, tx, ty, lumbar (...) or None) of the spline's columns."""
    n = len(SIGN_TABLE)
    return values[..., :n], values[..., n : n + 3], values[..., n + 3] if values.shape[-1] > n + 3 else None


def _pelvis(pelvis_tilt_tx_ty) -> np.ndarray:
    """(..., 3) as (tx, ty, tilt)."""
    return pelvis_tilt_tx_ty[..., [1, 2, 0]]


def _mean_of_strides(spline, grf: opensim.GroundForces, strikes, phase) -> _Read:
    """Complete strides between consecutive right heel strikes, their mean over phase; the
    seam's mismatch removed by a drift linear in phase with mean zero."""
    starts, ends = strikes[:-1], strikes[1:]
    period = float(np.mean(ends - starts))
    times = starts[:, None] + (ends - starts)[:, None] * np.append(phase, 1.0)[None]  # (strides, N + 1)
    at = spline(times)  # (strides, N + 1, columns)
    raw_all, gap_all = at[:, :-1].mean(0), (at[:, -1] - at[:, 0]).mean(0)
    progression = float(np.mean((at[:, -1] - at[:, 0])[:, len(SIGN_TABLE) + 1] / (ends - starts)))
    gap_all[len(SIGN_TABLE) + 1] -= progression * period
    raw_all[:, len(SIGN_TABLE) + 1] -= progression * period * phase
    drift = phase - phase.mean()
    fixed = raw_all - np.outer(drift, gap_all)
    raw, _, _ = _split(raw_all)
    angles, pelvis, lumbar = _split(fixed)
    pelvis = _pelvis(pelvis)
    pelvis[:, 0] -= pelvis[:, 0].mean()
    return _Read(
        raw=raw,
        stride=angles,
        gap=_split(gap_all)[0],
        pelvis=pelvis,
        lumbar=lumbar,
        grf=_strides_grf(grf, starts, ends),
        period_s=period,
        progression_m_per_s=progression,
        heel_strike_s=(float(starts[0]), float(ends[0])),
        window_s=(float(starts[0]), float(ends[-1])),
        estimates_s=tuple(float(e - s) for s, e in zip(starts, ends)),
    )


def _assembled(spline, coords, grf: opensim.GroundForces, events, span, phase) -> _Read:
    """About one stride: the period from both feet's events, each phase read where the
    recording has it, the two occurrences cross-faded where it has both (`_CrossFade`)."""
    lo, hi = span
    estimates = period_estimates(events)
    if not estimates:
        raise opensim.DataError(
            f"{grf.path}: cannot tell the stride period from {lo:g}-{hi:g} s: it needs a heel strike or "
            "toe-off of each foot (or two of one foot)"
        )
    period = float(np.mean(estimates))
    if hi - lo < period:
        raise opensim.DataError(
            f"{coords.path}: {hi - lo:.3f} s of data in {lo:g}-{hi:g} s is too short for a stride "
            f"(its period is about {period:.3f} s)"
        )
    strikes = events["right_heel_strike"]
    t_hs = float(strikes[0]) if len(strikes) else float(events["left_heel_strike"][0] + period / 2)
    blend = _CrossFade(lo, hi, period, t_hs)
    inside = (coords.time_s >= lo) & (coords.time_s <= hi)
    progression = float(np.polyfit(coords.time_s[inside], coords.values["pelvis_tx"][inside], 1)[0])
    tx = len(SIGN_TABLE) + 1
    steady = lambda t: spline(t) - np.outer(np.asarray(t) - lo, np.eye(spline(lo).shape[-1])[tx] * progression)
    raw_all, fixed = steady(blend.first(phase)), blend(steady, phase)
    angles, pelvis, lumbar = _split(fixed)
    pelvis = _pelvis(pelvis)
    pelvis[:, 0] -= pelvis[:, 0].mean()
    n_grf = int(round(period / float(np.median(np.diff(grf.time_s)))))
    grf_phase = np.arange(n_grf) / n_grf
    force = lambda f: lambda t: np.stack([np.interp(t, grf.time_s, f[:, k]) for k in range(2)], -1)
    return _Read(
        raw=_split(raw_all)[0],
        stride=angles,
        gap=_split(spline(lo + period) - spline(lo))[0],
        pelvis=pelvis,
        lumbar=lumbar,
        grf=(grf_phase, blend(force(grf.vertical_n), grf_phase), blend(force(grf.fore_aft_n), grf_phase)),
        period_s=period,
        progression_m_per_s=progression,
        heel_strike_s=(t_hs, t_hs + period),
        window_s=(float(lo), float(hi)),
        estimates_s=tuple(estimates),
    )


def _strides_grf(grf: opensim.GroundForces, starts, ends):
    """The force samples of complete strides on phase: one stride's own samples, or for
    several the mean over strides on a grid as fine as the samples."""
    if len(starts) == 1:
        inside = (grf.time_s >= starts[0]) & (grf.time_s < ends[0])
        return (grf.time_s[inside] - starts[0]) / (ends[0] - starts[0]), grf.vertical_n[inside], grf.fore_aft_n[inside]
    n = int(round(np.mean(ends - starts) / np.median(np.diff(grf.time_s))))
    phase = np.arange(n) / n
    times = starts[:, None] + (ends - starts)[:, None] * phase[None]
    along = lambda f: np.stack([np.interp(times, grf.time_s, f[:, k]).mean(0) for k in range(2)], 1)
    return phase, along(grf.vertical_n), along(grf.fore_aft_n)


class _CrossFade:
    """Periodic continuation of a recording [lo, hi] longer than one period T: phase phi
    reads time t1 = lo + ((t_hs + phi T - lo) mod T) and, where t1 + T is recorded too (the
    first hi - lo - T seconds), blends the two occurrences with a raised cosine, wholly
    the later one at t1 = lo and the earlier one from t1 = hi - T on. Values and rates
    stay continuous across the cycle's end; the mismatch between the two occurrences is
    spread over the overlap instead of left as a step."""

    def __init__(self, lo: float, hi: float, period_s: float, heel_strike_s: float):
        self.lo, self.period, self.t_hs = lo, period_s, heel_strike_s
        self.overlap = max(hi - lo - period_s, 0.0)

    def first(self, phase):
        return self.lo + np.mod(self.t_hs + np.asarray(phase) * self.period - self.lo, self.period)

    def __call__(self, fn, phase):
        t1 = self.first(phase)
        if self.overlap <= 0:
            return fn(t1)
        x = np.clip((t1 - self.lo) / self.overlap, 0.0, 1.0)
        later = 0.5 * (1.0 + np.cos(np.pi * x))  # 1 at lo, 0 from lo + overlap on
        later = later.reshape(later.shape + (1,) * (np.ndim(fn(t1[:1])) - 1))
        return (1.0 - later) * fn(t1) + later * fn(np.minimum(t1 + self.period, self.lo + self.period + self.overlap))
