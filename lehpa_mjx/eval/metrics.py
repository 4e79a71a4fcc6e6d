"""The paper's evaluation metrics (section IV, Eq. (6)-(10)), on arrays.

Shapes used below: `n_speeds` evaluation speeds (constants.EVAL_SPEEDS_KMH),
`n_samples` uniform time samples, `n_hei` = 11 HEI components in the order of
constants.HEI_COMPONENTS.

The functions are pure and array-library agnostic: JAX arrays (or tracers) in,
`jax.numpy` out, so they jit and vmap (speed weights `mu` are static); numpy
arrays or lists in, float64 numpy out.
`summarise` is the host-side helper that turns per-speed RMS arrays into the
JSON-ready summary dict that `lehpa_mjx.eval.report` writes.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np

from lehpa_mjx.sim import constants

RIGHT_LEG_ONLY = "right"  # Eq. (10): left-leg ratios taken equal to the right's
BOTH_LEGS = "both"  # each leg's own ratios


def _left_to_right():
    """Left-leg component name -> right-leg counterpart, from the interface tables."""
    mirror = {}
    for i, interface in enumerate(constants.REWARD_INTERFACES):
        if interface.startswith("left_"):
            r = constants.REWARD_INTERFACES.index("right_" + interface[len("left_") :])
            for j_left, j_right in zip(constants.REWARD_COMPONENTS[i], constants.REWARD_COMPONENTS[r]):
                mirror[constants.HEI_COMPONENTS[j_left]] = constants.HEI_COMPONENTS[j_right]
    return mirror


LEFT_TO_RIGHT = _left_to_right()  # {"F_nLT": "F_nRT", "F_tLT": "F_tRT", ...}
# Components the paper evaluates (back + right leg): the rows of Table 4.
TABLE4_COMPONENTS = tuple(n for n in constants.HEI_COMPONENTS if n not in LEFT_TO_RIGHT)
LEFT_COMPONENTS = tuple(n for n in constants.HEI_COMPONENTS if n in LEFT_TO_RIGHT)


def _xp(*arrays):
    """jax.numpy if any input is a JAX array (or tracer), else numpy."""
    return jnp if any(isinstance(a, jax.Array) for a in arrays) else np


def _float_array(xp, x):
    """`x` as an array of xp's floats (keeps a float dtype, casts ints and bools)."""
    x = xp.asarray(x)
    return x if xp.issubdtype(x.dtype, xp.floating) else x.astype(xp.result_type(float))


def rms(force, axis=-1):
    """Eq. (6): RMS over time of uniformly sampled force histories.

    The time integral (1/T) int_0^T F^2 dt is the mean of the squared samples
    (rectangle rule on samples t_k = k dt, k = 0..n-1, covering [0, T)).

    Args:
      force: force history, time along `axis`, e.g. (n_speeds, n_samples, n_hei)
        with axis=-2.
    Returns:
      `force` with `axis` reduced, e.g. (n_speeds, n_hei).
    """
    xp = _xp(force)
    force = _float_array(xp, force)
    return xp.sqrt(xp.mean(xp.square(force), axis=axis))


def normalised_ratio(rms_policy, rms_passive):
    """Eq. (7): lambda(F) = RMS_policy / RMS_passive, elementwise (broadcasting).

    A zero passive RMS gives inf (or nan for 0/0): the ratio is undefined there.
    """
    xp = _xp(rms_policy, rms_passive)
    with np.errstate(divide="ignore", invalid="ignore"):
        return _float_array(xp, rms_policy) / _float_array(xp, rms_passive)


def _validated_speed_weights(mu, n_speeds):
    mu = np.asarray(mu, dtype=np.float64)  # static: must be concrete
    if mu.ndim != 1:
        raise ValueError(f"mu must be 1-D over speeds, got shape {mu.shape}")
    if mu.shape[0] != n_speeds:
        raise ValueError(f"mu has {mu.shape[0]} weights but there are {n_speeds} speeds")
    if not math.isclose(float(mu.sum()), 1.0, abs_tol=1e-6):
        raise ValueError(f"mu must sum to 1, sums to {mu.sum()!r}")
    return mu


def weighted_ratio(ratios_per_speed, mu=constants.EVAL_SPEED_WEIGHTS, axis=-1):
    """Eq. (8): lambda_bar(F) = sum_s mu_s lambda_s(F), weights over the speed axis.

    Args:
      ratios_per_speed: lambda at each speed along `axis`, e.g. (n_speeds,) or
        (n_hei, n_speeds).
      mu: (n_speeds,) static speed weights summing to 1 (paper: 0.15 0.25 0.3 0.2 0.1).
    Returns:
      `ratios_per_speed` with `axis` reduced.
    """
    xp = _xp(ratios_per_speed)
    ratios = _float_array(xp, ratios_per_speed)
    mu = _validated_speed_weights(mu, ratios.shape[axis])
    return xp.tensordot(xp.moveaxis(ratios, axis, -1), xp.asarray(mu, dtype=ratios.dtype), axes=1)


def global_ratio(weighted_ratios_by_component, legs=RIGHT_LEG_ONLY):
    """Eq. (9): lambda* = sum_i w_i sum_j k_ij lambda_bar(F_ij) over the 5 interfaces.

    Args:
      weighted_ratios_by_component: name -> lambda_bar (scalar or any array,
        broadcast together) for the names of constants.HEI_COMPONENTS.
      legs: "right": the left-leg components take their right-leg counterparts'
        values (Eq. (10), as the paper does); only the 7 back + right-leg names
        are required and any left-leg values given are ignored. "both": each
        leg's own values; all 11 names are required.
    """
    if legs == RIGHT_LEG_ONLY:
        required = TABLE4_COMPONENTS
        source = {n: LEFT_TO_RIGHT.get(n, n) for n in constants.HEI_COMPONENTS}
    elif legs == BOTH_LEGS:
        required = constants.HEI_COMPONENTS
        source = {n: n for n in constants.HEI_COMPONENTS}
    else:
        raise ValueError(f"legs must be {RIGHT_LEG_ONLY!r} or {BOTH_LEGS!r}, got {legs!r}")
    missing = [n for n in required if n not in weighted_ratios_by_component]
    if missing:
        raise KeyError(f"global_ratio(legs={legs!r}) needs weighted ratios of {missing}")
    xp = _xp(*(weighted_ratios_by_component[n] for n in required))
    total = 0.0
    for w_i, components in zip(constants.REWARD_WEIGHTS, constants.REWARD_COMPONENTS):
        interface_sum = 0.0
        for j in components:
            name = constants.HEI_COMPONENTS[j]
            lam = _float_array(xp, weighted_ratios_by_component[source[name]])
            interface_sum = interface_sum + constants.REWARD_EXPONENT_WEIGHTS[j] * lam
        total = total + w_i * interface_sum
    return xp.asarray(total)


def ratios_and_global(rms_policy, rms_passive, mu=constants.EVAL_SPEED_WEIGHTS):
    """Eq. (7)-(10) in one go from (n_speeds, n_hei) RMS arrays: (lambda (n_speeds,
    n_hei), lambda_bar (n_hei,), lambda* (Eq. (9) with Eq. (10)), numpy float64)."""
    ratios = np.asarray(normalised_ratio(np.asarray(rms_policy, np.float64), np.asarray(rms_passive, np.float64)))
    weighted = np.asarray(weighted_ratio(ratios, mu, axis=0))
    return ratios, weighted, float(global_ratio(dict(zip(constants.HEI_COMPONENTS, weighted))))


def _finite_or_none(x):
    x = float(x)
    return x if math.isfinite(x) else None


def summarise(
    rms_policy,
    rms_passive,
    *,
    terminated=None,
    speeds_kmh=constants.EVAL_SPEEDS_KMH,
    mu=constants.EVAL_SPEED_WEIGHTS,
    policy="unspecified",
    config=None,
):
    """The evaluation summary (the content of report.json) from per-speed RMS arrays.

    Args:
      rms_policy, rms_passive: (n_speeds, n_hei) Eq. (6) RMS of the controller
        and of passive mode from the same start, columns in HEI_COMPONENTS order.
      terminated: (n_speeds,) bool, True where the controller's episode ended
        early at that speed (default: none). The numbers at such a speed are
        those of the shortened run; the summary flags them, it never drops them.
      speeds_kmh, mu: the speeds and their Eq. (8) weights.
      policy: identity of the controller (str or JSON-able dict).
      config: JSON-able dict of the evaluation settings.
    Returns:
      A JSON-ready dict (floats, lists, bools; a non-finite ratio becomes None):
        global_ratio            Eq. (9) with Eq. (10) (left = right), as the paper
        global_ratio_both_legs  Eq. (9) with each leg's own ratios
        paper_global_ratio      constants.PAPER_GLOBAL_RATIO
        speeds_kmh, speed_weights
        terminated              [bool] * n_speeds
        all_speeds_completed    bool (False if any speed terminated)
        terminated_speeds_kmh   the speeds that terminated
        policy, config
        components: {name: {unit, rms_policy [n_speeds], rms_passive [n_speeds],
                            ratio [n_speeds], weighted_ratio}} for all 11 names
    """
    n_hei = len(constants.HEI_COMPONENTS)
    rms_policy = np.asarray(rms_policy, dtype=np.float64)
    rms_passive = np.asarray(rms_passive, dtype=np.float64)
    speeds_kmh = [float(s) for s in speeds_kmh]
    expected = (len(speeds_kmh), n_hei)
    for label, arr in (("rms_policy", rms_policy), ("rms_passive", rms_passive)):
        if arr.shape != expected:
            raise ValueError(f"{label} must have shape (n_speeds, n_hei) = {expected}, got {arr.shape}")
    if terminated is None:
        terminated = [False] * len(speeds_kmh)
    terminated = [bool(t) for t in np.asarray(terminated, dtype=bool).reshape(-1)]
    if len(terminated) != len(speeds_kmh):
        raise ValueError(f"terminated has {len(terminated)} entries for {len(speeds_kmh)} speeds")
    mu = _validated_speed_weights(mu, len(speeds_kmh))

    ratios = np.asarray(normalised_ratio(rms_policy, rms_passive))  # (n_speeds, n_hei)
    weighted = np.asarray(weighted_ratio(ratios, mu, axis=0))  # (n_hei,)
    by_name = dict(zip(constants.HEI_COMPONENTS, weighted))
    components = {
        name: {
            "unit": constants.HEI_UNITS[k],
            "rms_policy": [float(x) for x in rms_policy[:, k]],
            "rms_passive": [float(x) for x in rms_passive[:, k]],
            "ratio": [_finite_or_none(x) for x in ratios[:, k]],
            "weighted_ratio": _finite_or_none(weighted[k]),
        }
        for k, name in enumerate(constants.HEI_COMPONENTS)
    }
    return {
        "global_ratio": _finite_or_none(global_ratio(by_name, legs=RIGHT_LEG_ONLY)),
        "global_ratio_both_legs": _finite_or_none(global_ratio(by_name, legs=BOTH_LEGS)),
        "paper_global_ratio": constants.PAPER_GLOBAL_RATIO,
        "speeds_kmh": speeds_kmh,
        "speed_weights": [float(m) for m in mu],
        "terminated": terminated,
        "all_speeds_completed": not any(terminated),
        "terminated_speeds_kmh": [s for s, t in zip(speeds_kmh, terminated) if t],
        "policy": policy,
        "config": dict(config) if config is not None else {},
        "components": components,
    }
