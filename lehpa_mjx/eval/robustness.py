"""The robustness suite: the paper's walking-speed sweep (section IV) against passive mode, on
named conditions (nominal; each randomised factor at the ends of its range,
lehpa_mjx.sim.randomize) and on random draws of every factor (fixed seed), with the oracle
beside the policy. Passive mode, the oracle and the policy run on the same condition from
the same start, so each condition has its own lambda (Eq. (7)) and lambda* (Eq. (9)-(10)).

All conditions, speeds and controllers are one vmapped batch of one compiled program
(run in chunks under a progress bar): robustness.json, table.md and robustness.png
(lambda* per condition, policy against oracle).
"""

import dataclasses
import json
import math
import pathlib
import time
from typing import Callable, Optional, cast

import jax
import jax.numpy as jnp
import numpy as np

from lehpa_mjx import env as env_lib
from lehpa_mjx.sim import constants, gait, model as model_lib, randomize, subject as subject_lib
from lehpa_mjx.infra import progress as progress_lib
from lehpa_mjx.eval import metrics, protocol

DEFAULT_RANDOM_WEARERS = 64
DEFAULT_CYCLES = 3  # measured gait cycles per speed (after one of warm-up)
DEFAULT_SEED = 0
CHUNK_STEPS = 25  # policy steps per call of the compiled chunk (1 s of walking)
# The suite's bounds (issue 15) for a controller that serves real wearers.
MAX_NAMED_GLOBAL_RATIO = 0.50
MAX_RANDOM_MEDIAN = 0.45
MAX_RANDOM_P95 = 0.55


@dataclasses.dataclass(frozen=True)
class Condition:
    """One named condition: the wearer of the suite's pool and the draw's fields that
    differ from `randomize.nominal` (host values)."""

    name: str
    body: tuple = ()  # ((Wearer field, value), ...): stature and mass as given, leg scales times the subject's
    fields: tuple = ()  # ((Variation field, value), ...)

    def wearer(self, base: model_lib.Wearer) -> model_lib.Wearer:
        """This condition's body: the subject's wearer `base` with `body` applied."""
        return _body(base, **dict(self.body))


def _body(base: model_lib.Wearer, **values) -> model_lib.Wearer:
    """`base` with a stature, mass or leg scales (relative to base's, clipped to the model's range)."""
    for leg in ("thigh_scale", "shank_scale"):
        if leg in values:
            values[leg] = float(np.clip(values[leg] * getattr(base, leg), 0.8, 1.2))
    return dataclasses.replace(base, **values)


def named_conditions(config: randomize.RandomizationConfig, n_harmonics: int, n_exo_bodies: int) -> list:
    """Nominal, then each factor at the ends of its range (the others nominal)."""
    c = config
    full = lambda shape, value: np.full(shape, value, np.float32)
    n_j = gait.NUM_JOINTS
    ends = lambda name, field, lo_hi, shape: [
        Condition(f"{name}_{tag}", fields=((field, full(shape, v)),)) for tag, v in zip(("low", "high"), lo_hi)
    ]
    out = [Condition("nominal")]
    lo, hi = c.stature_m
    out += [
        Condition("stature_low", (("stature_m", lo),)),
        Condition("stature_high", (("stature_m", hi),)),
    ]
    lo, hi = c.body_mass_kg
    out += [
        Condition("mass_low", (("body_mass_kg", lo),)),
        Condition("mass_high", (("body_mass_kg", hi),)),
    ]
    lo, hi = c.segment_scale
    out += [
        Condition("legs_short", (("thigh_scale", lo), ("shank_scale", lo))),
        Condition("legs_long", (("thigh_scale", hi), ("shank_scale", hi))),
        Condition("thigh_long_shank_short", (("thigh_scale", hi), ("shank_scale", lo))),
    ]
    out += ends("gait_amplitude", "amplitude_scale", c.amplitude_scale, (n_j,))
    out += ends("gait_harmonics", "harmonic_scale", c.harmonic_scale, (n_harmonics, n_j))
    out += ends("gait_offset", "angle_offset_rad", (-c.angle_offset_rad, c.angle_offset_rad), (n_j,))
    pace = lambda slow, jitter: (("pace_amplitude", np.array([slow, jitter], np.float32)),)
    out += [
        Condition("pace_jitter", fields=pace(0.0, c.period_jitter)),
        Condition("speed_change", fields=pace(c.speed_change, 0.0)),
    ]
    out += ends("strap_stiffness", "strap_stiffness_scale", c.strap_stiffness_scale, (randomize.N_STRAPS,))
    out += ends("strap_damping", "strap_damping_scale", c.strap_damping_scale, (randomize.N_STRAPS,))
    out += ends("cuff_offset", "cuff_offset_m", (-c.cuff_offset_m, c.cuff_offset_m), (len(randomize.CUFF_SITES),))
    out += ends("exo_mass", "exo_mass_scale", c.exo_mass_scale, (n_exo_bodies,))
    out += ends("actuator_strength", "actuator_strength", c.actuator_strength, (len(constants.ACTION_JOINTS),))
    out += [
        Condition(
            "joint_friction_high",
            fields=(("joint_friction_nms_per_rad", full(randomize.N_EXO_JOINTS, c.joint_friction_nms_per_rad[1])),),
        )
    ]
    out += ends("ground_friction", "ground_friction_scale", c.ground_friction_scale, ())
    noise_max = np.asarray(randomize.per_signal(c.angle_noise_rad, c.rate_noise_rad_per_s, c.hei_noise_n))
    offset_max = np.asarray(
        randomize.per_signal(c.angle_offset_max_rad, c.rate_offset_max_rad_per_s, c.hei_offset_max_n)
    )
    out += [
        Condition(
            "sensor_noise_high",
            fields=(("obs_noise_std", noise_max), ("hei_noise_fraction", np.float32(c.hei_noise_fraction))),
        ),
        Condition(
            "sensor_offset_drift_high",
            fields=(
                ("obs_offset", offset_max),
                ("obs_offset_max", offset_max),
                ("obs_drift_std", offset_max * np.float32(c.drift_fraction_per_sqrt_s)),
            ),
        ),
        Condition(
            "obs_latency_high", fields=(("obs_latency_substeps", np.int32(randomize.substeps_of(c.obs_latency_s[1]))),)
        ),
        Condition(
            "action_latency_high",
            fields=(("action_latency_substeps", np.int32(randomize.substeps_of(c.action_latency_s[1]))),),
        ),
    ]
    return out


def _with_fields(variation: randomize.Variation, fields, pace_frequency_hz) -> randomize.Variation:
    """`variation` with host `fields` set (the pace's amplitudes as "pace_amplitude")."""
    values = dict(fields)
    pace = variation.pace
    # .replace: added by flax.struct.dataclass, which mypy does not see.
    if "pace_amplitude" in values:
        pace = pace.replace(  # type: ignore[attr-defined]
            amplitude=jnp.asarray(values.pop("pace_amplitude")),
            frequency_hz=jnp.asarray(pace_frequency_hz, jnp.float32),
        )
    return variation.replace(pace=pace, **{k: jnp.asarray(v) for k, v in values.items()})  # type: ignore[attr-defined]


def _clip_pace(variation, speed_kmh, config):
    """Keeps a condition's slow speed change inside the config's speed range at this speed."""
    room = randomize.speed_change_room(speed_kmh, config.speed_range_kmh)
    amplitude = variation.pace.amplitude.at[0].set(jnp.minimum(variation.pace.amplitude[0], room))
    return variation.replace(pace=variation.pace.replace(amplitude=amplitude))


@dataclasses.dataclass
class Suite:
    """The conditions, their variations (C, S) and the pool of their wearers."""

    names: list
    kinds: list  # "named" or "random", per condition
    pool: randomize.WearerPool
    variations: randomize.Variation  # leading axes (C, S)
    periods_s: np.ndarray  # (C, S)


def build_suite(
    config: randomize.RandomizationConfig = randomize.RandomizationConfig(),
    n_random: int = DEFAULT_RANDOM_WEARERS,
    seed: int = DEFAULT_SEED,
    speeds_kmh=constants.EVAL_SPEEDS_KMH,
    only: Optional[list] = None,
    walker: Optional[subject_lib.Subject] = None,
) -> Suite:
    """Named conditions (optionally `only` those names) and `n_random` full random draws
    (wearers drawn on the host with `seed`, everything else by `randomize.sample`), around
    `walker` (default subject01): its body is the nominal one, its gait every wearer's."""
    walker = walker or subject_lib.default()
    nominal_model = subject_lib.coupled_model(walker)
    n_bodies = nominal_model.mj_exo.nbody - 1
    named = named_conditions(config, nominal_model.gait.n_harmonics, n_bodies)
    if only:
        unknown = sorted(set(only) - {c.name for c in named})
        if unknown:
            raise ValueError(f"unknown condition(s) {unknown}; named conditions: {[c.name for c in named]}")
        named = [c for c in named if c.name in only]
    rng = np.random.default_rng(seed)
    u = lambda r: float(rng.uniform(r[0], r[1]))
    base_wearer = walker.wearer
    random_wearers = []
    for _ in range(n_random):
        stature, mass, thigh, shank = (
            u(r) for r in (config.stature_m, config.body_mass_kg, *[config.segment_scale] * 2)
        )
        random_wearers.append(
            _body(base_wearer, stature_m=stature, body_mass_kg=mass, thigh_scale=thigh, shank_scale=shank)
        )
    wearers: list[model_lib.Wearer]
    wearers, index = [], {}
    for w in [c.wearer(base_wearer) for c in named] + random_wearers:
        if w not in index:
            index[w] = len(wearers)
            wearers.append(w)
    gaits = None if walker.is_default else [nominal_model.gait] * len(wearers)
    pool = randomize.WearerPool(wearers, gaits=gaits)
    stride = pool.stride_length_m

    base = randomize.nominal(nominal_model)
    rows, periods = [], []
    for c in named:
        w = index[c.wearer(base_wearer)]
        row_periods = [constants.period_from_speed_kmh(v, float(stride[w])) for v in speeds_kmh]
        # Pace terms at fixed, typical frequencies: a 10 s speed cycle, a jitter over 2.5 strides.
        # (.replace: added by flax.struct.dataclass, which mypy does not see.)
        rows.append(
            [
                _clip_pace(
                    _with_fields(
                        base.replace(wearer_index=jnp.int32(w)),  # type: ignore[attr-defined]
                        c.fields,
                        (0.1, 0.4 / period),
                    ),
                    v,
                    config,
                )
                for v, period in zip(speeds_kmh, row_periods)
            ]
        )
        periods.append(row_periods)
    keys = jax.random.split(jax.random.PRNGKey(seed), max(n_random, 1))
    for k in range(n_random):
        w = index[random_wearers[k]]
        row = []
        for v in speeds_kmh:  # the same key at every speed: the same draw, its pace clipped there
            row.append(randomize.sample(config, keys[k], nominal_model, pool, jnp.float32(v), wearer_index=w)[0])
        rows.append(row)
        periods.append([constants.period_from_speed_kmh(v, float(stride[w])) for v in speeds_kmh])
    variations = jax.tree.map(lambda *xs: jnp.stack(xs), *[jax.tree.map(lambda *ys: jnp.stack(ys), *r) for r in rows])
    names = [c.name for c in named] + [f"random_{k:02d}" for k in range(n_random)]
    kinds = ["named"] * len(named) + ["random"] * n_random
    return Suite(names, kinds, pool, variations, np.asarray(periods, np.float64))


def run_suite(
    policy_fn: Optional[Callable],
    suite: Suite,
    env_config: env_lib.EnvConfig = env_lib.EnvConfig(),
    cycles: int = DEFAULT_CYCLES,
    warmup_cycles: int = 1,
    progress: bool = False,
) -> dict:
    """RMS (3 controllers: passive, oracle, policy (a copy of the oracle's if None), C, S, 11)
    and early terminations (3, C, S) of the sweep on every condition."""
    randomization = env_config.randomization or randomize.RandomizationConfig()
    base = dataclasses.replace(
        env_config,
        time_limit=False,
        randomization=randomization,
        record_substep_hei=False,
        record_substep_physics=False,
    )
    pd_env = env_lib.ExoEnv(dataclasses.replace(base, control="pd"), wearer_pool=suite.pool)
    passive_env = env_lib.ExoEnv(dataclasses.replace(base, control="passive"), pd_env.model, suite.pool)
    dt = pd_env.dt
    n_conditions, n_speeds = suite.periods_s.shape
    steps_for = np.vectorize(lambda p, c: protocol.steps_for(p, c, dt))
    start = steps_for(suite.periods_s, warmup_cycles)[..., None]
    stop = steps_for(suite.periods_s, warmup_cycles + cycles)[..., None]
    n_steps = int(stop.max())
    index = np.arange(1, n_steps + 1)
    measured = (index > start) & (index <= stop)  # (C, S, n_steps)
    alive_window = index <= stop

    flat = lambda tree: jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), tree)
    variations = flat(suite.variations)
    periods = jnp.asarray(suite.periods_s.reshape(-1), jnp.float32)
    sensor_keys = jax.random.split(jax.random.PRNGKey(DEFAULT_SEED + 1), n_conditions * n_speeds)

    def start_states(env):
        return jax.vmap(lambda p, v, k: env.reset_to(0.0, p, v, k))(periods, variations, sensor_keys)

    def pd_action(state, is_oracle):
        oracle = pd_env.oracle_policy(state)
        if policy_fn is None:
            return oracle
        return jnp.where(is_oracle, oracle, jnp.asarray(policy_fn(state.obs), jnp.float32))

    use_oracle = jnp.asarray([True, False] if policy_fn is not None else [True])

    def init():
        pd = start_states(pd_env)
        return jax.tree.map(lambda x: jnp.stack([x] * len(use_oracle)), pd), start_states(passive_env)

    def rollout(env, action_fn, state):  # the sweep's rollout; the suite keeps what Eq. (6) needs
        state, out = protocol.rollout(env, action_fn, state, CHUNK_STEPS)
        return state, (out.hei_sq_mean, out.termination)

    def advance(states):
        pd_states, passive_states = states
        pd_states, pd_out = jax.vmap(
            lambda flag, st: jax.vmap(lambda s: rollout(pd_env, lambda x: pd_action(x, flag), s))(st)
        )(use_oracle, pd_states)
        passive_states, passive_out = jax.vmap(lambda s: rollout(passive_env, passive_env.passive_policy, s))(
            passive_states
        )
        return (pd_states, passive_states), jax.tree.map(
            lambda a, b: jnp.concatenate([a[None], b]), passive_out, pd_out
        )

    what = f"the robustness suite ({n_conditions} conditions x {n_speeds} speeds x 3 controllers)"
    states = progress_lib.compile_with_phase_line(init, what="the suite's start states", enabled=progress)()
    _, (hei_sq, termination) = progress_lib.run_chunked(
        advance, states, n_steps, CHUNK_STEPS, what=what, unit="step", label="suite", axis=2, enabled=progress
    )
    shape = lambda x: x.reshape((x.shape[0], n_conditions, n_speeds) + x.shape[2:])
    hei_sq, termination = shape(hei_sq), shape(termination)  # (controller, C, S, n_steps, ...)
    if policy_fn is None:  # the oracle under test
        hei_sq, termination = np.concatenate([hei_sq, hei_sq[1:]]), np.concatenate([termination, termination[1:]])
    window = measured[None, ..., None]
    rms = np.sqrt((hei_sq * window).sum(-2) / window.sum(-2))
    terminated = ((termination > 0) & alive_window[None]).any(-1)
    return {"rms": rms, "terminated": terminated}


def summarise(suite: Suite, result: dict, speeds_kmh=constants.EVAL_SPEEDS_KMH) -> dict:
    """Per condition and controller (oracle, policy): lambda* (Eq. (10), right leg),
    lambda* of both legs, the largest Table 4 lambda_bar and lambda, and terminations;
    then the random draws' median and 95th percentile and the bounds of issue 15."""
    rms, terminated = result["rms"], result["terminated"]
    conditions = []
    for c, name in enumerate(suite.names):
        entry = {
            "name": name,
            "kind": suite.kinds[c],
            "wearer": dataclasses.asdict(suite.pool.wearers[int(suite.variations.wearer_index[c, 0])]),
        }
        for k, controller in ((1, "oracle"), (2, "policy")):
            s = metrics.summarise(rms[k, c], rms[0, c], terminated=terminated[k, c], speeds_kmh=speeds_kmh)
            comps = s["components"]
            table4 = [comps[n] for n in metrics.TABLE4_COMPONENTS]
            finite = lambda xs: [x for x in xs if x is not None]
            entry[controller] = {
                "global_ratio": s["global_ratio"],
                "global_ratio_both_legs": s["global_ratio_both_legs"],
                "max_weighted_ratio_table4": max(finite([t["weighted_ratio"] for t in table4]), default=None),
                "max_weighted_ratio_both_legs": max(finite([comps[n]["weighted_ratio"] for n in comps]), default=None),
                "max_ratio_table4": max(finite([r for t in table4 for r in t["ratio"]]), default=None),
                "terminated": bool(terminated[k, c].any()),
                "weighted_ratio": {n: comps[n]["weighted_ratio"] for n in comps},
            }
        conditions.append(entry)

    def stats(kind, controller):
        values = np.array(
            [
                e[controller]["global_ratio"]
                for e in conditions
                if e["kind"] == kind and e[controller]["global_ratio"] is not None
            ]
        )
        if not len(values):
            return None
        return {
            "n": int(len(values)),
            "median": float(np.median(values)),
            "p95": float(np.percentile(values, 95)),
            "max": float(values.max()),
            "min": float(values.min()),
            "terminated": sum(e[controller]["terminated"] for e in conditions if e["kind"] == kind),
        }

    named = [e for e in conditions if e["kind"] == "named"]
    policy_named_ok = all(
        (e["policy"]["global_ratio"] or math.inf) <= MAX_NAMED_GLOBAL_RATIO
        and (e["policy"]["max_weighted_ratio_table4"] or math.inf) <= 1.0
        and not e["policy"]["terminated"]
        for e in named
    )
    random_stats = {c: stats("random", c) for c in ("oracle", "policy")}
    p = random_stats["policy"]
    return {
        "conditions": conditions,
        "random": random_stats,
        "goals": {
            "named_global_ratio_max": MAX_NAMED_GLOBAL_RATIO,
            "random_median_max": MAX_RANDOM_MEDIAN,
            "random_p95_max": MAX_RANDOM_P95,
            "named_met": bool(policy_named_ok),
            "random_met": bool(
                p is not None
                and p["median"] <= MAX_RANDOM_MEDIAN
                and p["p95"] <= MAX_RANDOM_P95
                and p["terminated"] == 0
            ),
        },
        "speeds_kmh": [float(v) for v in speeds_kmh],
    }


def _fmt(x):
    return "n/a" if x is None else f"{x:.2f}"


def write_table(path: pathlib.Path, summary: dict, policy_name: str) -> None:
    lines = [
        f"# Robustness suite: {policy_name}",
        "",
        "lambda* (Eq. (10), right leg), lambda* of both legs and the largest Table 4 lambda_bar per "
        "condition; ✗ = an early termination. The oracle is privileged (it sees the wearer's true angles).",
        "",
        "| condition | policy lambda* | both legs | max lambda_bar | oracle lambda* | oracle max lambda_bar |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for e in summary["conditions"]:
        if e["kind"] != "named":
            continue
        p, o = e["policy"], e["oracle"]
        mark = " ✗" if p["terminated"] else ""
        lines.append(
            f"| {e['name']} | {_fmt(p['global_ratio'])}{mark} | {_fmt(p['global_ratio_both_legs'])} | "
            f"{_fmt(p['max_weighted_ratio_table4'])} | {_fmt(o['global_ratio'])} | "
            f"{_fmt(o['max_weighted_ratio_table4'])} |"
        )
    for controller in ("policy", "oracle"):
        r = summary["random"][controller]
        if r:
            lines.append("")
            lines.append(
                f"{r['n']} random draws, {controller}: median lambda* {r['median']:.3f}, "
                f"95th percentile {r['p95']:.3f}, range {r['min']:.3f}-{r['max']:.3f}, "
                f"{r['terminated']} with an early termination."
            )
    g = summary["goals"]
    lines += [
        "",
        f"Goals (issue 15): every named condition lambda* <= {g['named_global_ratio_max']}, "
        f"every Table 4 lambda_bar <= 1, no termination: {'met' if g['named_met'] else 'not met'}; "
        f"random median <= {g['random_median_max']}, 95th percentile <= {g['random_p95_max']}: "
        f"{'met' if g['random_met'] else 'not met'}.",
    ]
    path.write_text("\n".join(lines) + "\n")


def plot(path: pathlib.Path, summary: dict, policy_name: str) -> None:
    """lambda* per named condition (policy and oracle), and the random draws' spread."""
    from matplotlib.figure import Figure

    named = [e for e in summary["conditions"] if e["kind"] == "named"]
    random = [e for e in summary["conditions"] if e["kind"] == "random"]
    value = lambda e, c: np.nan if e[c]["global_ratio"] is None else e[c]["global_ratio"]
    fig = Figure(figsize=(12, 5.5))
    ax = fig.add_axes([0.06, 0.32, 0.72, 0.6])  # type: ignore[call-overload]  # a list rect works too
    x = np.arange(len(named))
    ax.bar(x - 0.2, [value(e, "policy") for e in named], 0.4, label=policy_name, color="tab:blue")
    ax.bar(x + 0.2, [value(e, "oracle") for e in named], 0.4, label="oracle", color="tab:orange")
    for i, e in enumerate(named):
        if e["policy"]["terminated"]:
            ax.text(i - 0.2, 0.02, "✗", ha="center", color="red")
    ax.axhline(1.0, color="gray", lw=1, label="passive mode")
    ax.axhline(MAX_NAMED_GLOBAL_RATIO, color="tab:red", ls="--", lw=1, label=f"goal {MAX_NAMED_GLOBAL_RATIO}")
    ax.set_xticks(x, [e["name"] for e in named], rotation=75, fontsize=8)
    ax.set_ylabel("λ* (Eq. (10))")
    ax.set_title("Robustness suite: named conditions")
    ax.legend(fontsize=8, loc="upper left")
    ax2 = fig.add_axes([0.84, 0.32, 0.14, 0.6])  # type: ignore[call-overload]  # a list rect works too
    if random:
        data = [[value(e, "policy") for e in random], [value(e, "oracle") for e in random]]
        ax2.boxplot([[v for v in d if np.isfinite(v)] for d in data])
        ax2.set_xticks([1, 2], [policy_name[:10], "oracle"])
        ax2.axhline(MAX_RANDOM_MEDIAN, color="tab:red", ls="--", lw=1)
        ax2.set_title(f"{len(random)} random draws", fontsize=9)
    ax2.axhline(1.0, color="gray", lw=1)
    fig.savefig(path, dpi=110)


def run(out_dir, policy_fn, identity, env_config, *, n_random, seed, cycles, only=None, name="policy") -> dict:
    """The suite of `policy_fn` (None: `identity["kind"]`, passive or oracle) on `env_config`'s
    subject, over the default ranges of randomisation whatever the policy was trained on:
    robustness.json, table.md and robustness.png into out_dir (`name` in their labels);
    returns the summary."""
    env_config = dataclasses.replace(env_config, randomization=randomize.RandomizationConfig())
    config = cast(randomize.RandomizationConfig, env_config.randomization)
    walker = subject_lib.load(env_config.subject)
    started = time.time()
    suite = build_suite(config, n_random, seed, only=only, walker=walker)
    result = run_suite(policy_fn, suite, env_config, cycles, progress=True)
    if identity.get("kind") == "passive":  # passive against itself
        result["rms"][2] = result["rms"][0]
        result["terminated"][2] = result["terminated"][0]
    summary = summarise(suite, result)
    summary.update(
        policy=identity,
        subject=walker.identity(),
        cycles=cycles,
        seed=seed,
        wall_clock_s=time.time() - started,
        device=jax.devices()[0].device_kind,
        randomization=config.to_dict(),
    )
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "robustness.json").write_text(json.dumps(summary, indent=1))
    write_table(out_dir / "table.md", summary, name)
    plot(out_dir / "robustness.png", summary, name)
    return summary
